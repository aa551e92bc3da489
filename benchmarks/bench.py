"""Benchmarks: jaxflex against what a user would pick instead, and against the compiled-loop limit.

``jaxflex bench [--quick] [--out DIR]`` times, with a warm-up, repeated runs and medians, the
paper's closed loop (decoupling + ``tanh`` SMC, RK4 with the controller at every stage):

1. one simulation (2 s at dt = 1e-4, 20 000 steps): ``jaxflex.simulate`` under ``jit``
   (compile time apart) against scipy ``solve_ivp`` on the same right-hand side, a plain
   numpy RK4 loop, python-control (``nlsys`` plant and controller, ``interconnect``,
   ``input_output_response``) and an allocation-free numba RK4 loop of the same arithmetic;
2. batches of simulations with different gains: ``vmap`` (on one device, and sharded over
   the CPU cores when JAX sees several) against the numba loop under ``prange``;
3. ``value_and_grad`` of the default tuning cost (``tuning.cost``) against one forward
   simulation of the same horizon and against central finite differences of all gains;
4. a Monte Carlo study (``tuning.monte_carlo``) including the per-sample model builds;
5. the default tuner (``tuning.tune`` on ``tuning.default_problem()``) end to end.

Every row checks that its implementations agree on the final state (or gradient) and
writes the raw numbers, the check and the machine to ``DIR/bench.json``. The baselines
(scipy, numba, python-control) come from the optional ``bench`` extra and are imported
only inside the functions that use them; ``--no-baselines`` runs the jaxflex rows alone.

Agreement on a final state x against the jaxflex reference x_ref is measured per state
component relative to that component's scale, the peak |x_ref,i(t)| over the run:
max_i |x_i - x_ref,i| / max_t |x_ref,i(t)|. The states end near rest, so their final
values alone are no scale (a velocity that has decayed to 1e-9 of its peak would turn
round-off into a large "relative" error).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import math
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

AGREEMENT_RTOL = 1e-6
"""Largest relative disagreement on the final state accepted between implementations of a row."""

GRADIENT_RTOL = 1e-4
"""Largest relative disagreement accepted between the AD gradient and central differences."""

SOLVE_IVP_RTOL = 1e-10
"""solve_ivp's relative tolerance (RK45): tight enough that its answer is the exact flow's."""

SOLVE_IVP_ATOL = 1e-14
"""solve_ivp's absolute tolerance: below the smallest state scale (modal rates of ~1e-13 at 2 s)."""

FD_STEP = 1e-5
"""Central-difference step in the tuner's log-gain coordinates (relative step of every gain)."""

TARGETS = {
    "single_vs_numba": 2.0,  # jaxflex time per step at most 2x the numba loop's
    "single_vs_solve_ivp": 30.0,  # jaxflex at least 30x faster than solve_ivp
    "batch_vs_numba_prange": 1.0,  # vmap time below the parallel numba loop's
    "grad_vs_forward": 3.0,  # value_and_grad at most 3x one forward simulation
}


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Problem sizes and repetitions of one benchmark run.

    Attributes:
        t_final, dt: horizon and RK4 step of row 1 [s] (and row 2's step).
        batch_sizes: batch sizes of row 2; batch_t_final its horizon [s] (shorter than row 1's
            so that the 4096 batch fits the run's time: row 2 is reported per trajectory-step).
        grad_t_final: horizon of row 3's tuning problem [s] (its dt is the problem's default).
        mc_samples: Monte Carlo samples of row 4; mc_t_final its horizon [s] (``None``: the
            default problem's); mc_repeats its timed runs after the first (compiling) one.
        tune_iterations: iterations of row 5 (``None``: the tuner's default); tune_t_final
            its horizon (``None``: the default problem's).
        repeats: timed runs per measurement (after a warm-up run); the median is reported.
        slow_repeats: timed runs of the slow entries (solve_ivp, python-control, the numpy
            loop, the batches, central differences).
        label: ``"full"``, ``"quick"`` or ``"custom"``.
    """

    t_final: float = 2.0
    dt: float = 1e-4
    batch_sizes: tuple[int, ...] = (512, 4096)
    batch_t_final: float = 0.25
    grad_t_final: float | None = None
    mc_samples: int = 4096
    mc_t_final: float | None = None
    mc_repeats: int = 1
    tune_iterations: int | None = None
    tune_t_final: float | None = None
    repeats: int = 7
    slow_repeats: int = 3
    label: str = "full"

    @classmethod
    def full(cls) -> Sizes:
        """The sizes of the issue: 20 000 steps, batches of 512 and 4096, 4096 Monte Carlo samples."""
        return cls()

    @classmethod
    def quick(cls) -> Sizes:
        """A smaller run (about a minute or two on a 2-core machine): same rows, shorter horizons."""
        return cls(
            t_final=2.0,
            batch_sizes=(64, 512),
            batch_t_final=0.1,
            grad_t_final=10.0,
            mc_samples=256,
            mc_t_final=10.0,
            mc_repeats=1,
            tune_iterations=10,
            tune_t_final=10.0,
            repeats=3,
            slow_repeats=1,
            label="quick",
        )

    def validate(self) -> None:
        if not (self.t_final > 0 and self.dt > 0):
            raise ValueError(f"bench: t_final and dt must be > 0, got {self.t_final!r}, {self.dt!r}")
        if not self.batch_sizes or any(int(b) < 1 for b in self.batch_sizes):
            raise ValueError(f"bench: batch sizes must be positive integers, got {self.batch_sizes!r}")
        if self.mc_samples < 1:
            raise ValueError(f"bench: mc_samples must be >= 1, got {self.mc_samples!r}")
        if min(self.repeats, self.slow_repeats, self.mc_repeats) < 1:
            raise ValueError(
                f"bench: repeats must be >= 1, got {self.repeats!r}, {self.slow_repeats!r}, {self.mc_repeats!r}"
            )


# --------------------------------------------------------------------------------------
# Machine and timing


def machine_info() -> dict[str, Any]:
    """CPU model, core count, load average, Python / JAX / baseline versions and JAX devices."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {"python": platform.python_version(), "jax": jax.__version__, "numpy": np.__version__}
    for name in ("jaxlib", "scipy", "numba", "control"):
        try:
            versions[name] = __import__(name).__version__
        except ImportError:
            versions[name] = None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "versions": versions,
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "x64": bool(jax.config.jax_enable_x64),
    }


def time_call(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> dict[str, Any]:
    """Median, min and every run [s] of ``fn()`` (its result is blocked on), after ``warmup`` runs."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(runs), "min_s": min(runs), "runs_s": runs}


def compile_time(fn: Callable[[], Any]) -> tuple[float, Any]:
    """Wall time [s] of a first call (tracing and compilation included) and its result."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - t0, out


def state_disagreement(x: Any, x_ref: Any, scale: Any) -> float:
    """max_i |x_i - x_ref,i| / scale_i over the last axis (and any batch axes)."""
    x, x_ref, scale = (np.asarray(a, dtype=float) for a in (x, x_ref, scale))
    return float(np.max(np.abs(x - x_ref) / scale))


# --------------------------------------------------------------------------------------
# The closed loop, as plain arrays for the baselines


@dataclasses.dataclass(frozen=True)
class Loop:
    """The paper's closed loop as numpy arrays (nominal plant = model).

    u = F x + G v,  v = -lam e' - k tanh(s / eps),  s = lam e + e',  e = C x - y_ref,
    e' = CA x,  x' = A x + B clip(u, -u_limit, u_limit).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    CA: np.ndarray
    F: np.ndarray
    G: np.ndarray
    lam: np.ndarray
    k: np.ndarray
    eps: np.ndarray
    y_ref: np.ndarray
    u_limit: np.ndarray
    x0: np.ndarray
    dt: float
    n_steps: int
    model: Any = dataclasses.field(repr=False, compare=False)
    decoupling: Any = dataclasses.field(repr=False, compare=False)

    @property
    def t_final(self) -> float:
        return self.dt * self.n_steps

    def gains(self) -> jf.SMCGains:
        return jf.SMCGains.create(self.lam, self.k, self.eps)


def paper_loop(t_final: float, dt: float) -> Loop:
    """The paper's scenario (§5.2): 45° joint set-point, modal set-points 0.1 mm and 0.01 mm.

    The non-zero modal set-points keep every state component active, so that the final
    states of the implementations are compared on all of them. ``tanh`` switching with
    the paper's gains (eps = k / 1000) and no voltage limit (u_limit = inf: the clip is
    still evaluated, as in ``jaxflex.simulate``).
    """
    model = jf.build_model(jf.LinkParams.paper())
    dec = jf.decouple(model)
    gains = jf.SMCGains.paper()
    length = float(model.length)
    n_steps = round(t_final / dt)
    if n_steps < 1 or abs(t_final / dt - n_steps) > 1e-6 * max(1.0, n_steps):
        raise ValueError(f"bench: t_final = {t_final:g} s must be a positive multiple of dt = {dt:g} s")

    def a(v):
        return np.ascontiguousarray(np.asarray(v, dtype=np.float64))

    return Loop(
        A=a(model.A),
        B=a(model.B),
        C=a(model.C),
        CA=a(model.C @ model.A),
        F=a(dec.F),
        G=a(dec.G),
        lam=a(gains.lam),
        k=a(gains.k),
        eps=a(gains.eps),
        y_ref=np.array([length * math.pi / 4, 1e-4, 1e-5]),
        u_limit=np.full(model.n_inputs, np.inf),
        x0=np.zeros(model.n_states),
        dt=float(dt),
        n_steps=n_steps,
        model=model,
        decoupling=dec,
    )


def numpy_rhs(loop: Loop, lam: np.ndarray | None = None, k: np.ndarray | None = None, eps: np.ndarray | None = None):
    """x -> x' of the closed loop in numpy (the right-hand side a scipy user writes)."""
    A, B, C, CA, F, G = loop.A, loop.B, loop.C, loop.CA, loop.F, loop.G
    lam = loop.lam if lam is None else lam
    k = loop.k if k is None else k
    eps = loop.eps if eps is None else eps
    y_ref, lo, hi = loop.y_ref, -loop.u_limit, loop.u_limit

    def rhs(x: np.ndarray) -> np.ndarray:
        e = C @ x - y_ref
        e_dot = CA @ x
        v = -lam * e_dot - k * np.tanh((lam * e + e_dot) / eps)
        return A @ x + B @ np.clip(F @ x + G @ v, lo, hi)

    return rhs


@functools.cache
def numba_kernels() -> tuple[Callable, Callable]:
    """(rk4_final, rk4_batch): the closed loop as allocation-free numba loops (compiled lazily).

    ``rk4_final`` integrates one trajectory and returns its final state; every work array
    is allocated once before the time loop. ``rk4_batch`` runs it for each row of
    per-sample gains with ``prange`` over the cores. The arithmetic is jaxflex's: the
    controller at each of the four RK4 stages, the same mat-vecs in the same order.
    """
    import numba

    @numba.njit(cache=False, fastmath=False, inline="always")
    def _rhs(x, out, u, v, A, B, C, CA, F, G, lam, k, eps, y_ref, u_limit):
        nx, nu, ny = A.shape[0], B.shape[1], C.shape[0]
        for i in range(ny):
            e = -y_ref[i]
            e_dot = 0.0
            for j in range(nx):
                e += C[i, j] * x[j]
                e_dot += CA[i, j] * x[j]
            v[i] = -lam[i] * e_dot - k[i] * math.tanh((lam[i] * e + e_dot) / eps[i])
        for i in range(nu):
            acc = 0.0
            for j in range(nx):
                acc += F[i, j] * x[j]
            for j in range(ny):
                acc += G[i, j] * v[j]
            u[i] = min(max(acc, -u_limit[i]), u_limit[i])
        for i in range(nx):
            acc = 0.0
            for j in range(nx):
                acc += A[i, j] * x[j]
            for j in range(nu):
                acc += B[i, j] * u[j]
            out[i] = acc

    @numba.njit(cache=False, fastmath=False)
    def rk4_final(A, B, C, CA, F, G, lam, k, eps, y_ref, u_limit, x0, dt, n_steps):
        nx, nu, ny = A.shape[0], B.shape[1], C.shape[0]
        x = x0.copy()
        xs = np.empty(nx)
        k1 = np.empty(nx)
        k2 = np.empty(nx)
        k3 = np.empty(nx)
        k4 = np.empty(nx)
        u = np.empty(nu)
        v = np.empty(ny)
        half = 0.5 * dt
        sixth = dt / 6.0
        for _ in range(n_steps):
            _rhs(x, k1, u, v, A, B, C, CA, F, G, lam, k, eps, y_ref, u_limit)
            for i in range(nx):
                xs[i] = x[i] + half * k1[i]
            _rhs(xs, k2, u, v, A, B, C, CA, F, G, lam, k, eps, y_ref, u_limit)
            for i in range(nx):
                xs[i] = x[i] + half * k2[i]
            _rhs(xs, k3, u, v, A, B, C, CA, F, G, lam, k, eps, y_ref, u_limit)
            for i in range(nx):
                xs[i] = x[i] + dt * k3[i]
            _rhs(xs, k4, u, v, A, B, C, CA, F, G, lam, k, eps, y_ref, u_limit)
            for i in range(nx):
                x[i] = x[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        return x

    @numba.njit(cache=False, fastmath=False, parallel=True)
    def rk4_batch(A, B, C, CA, F, G, lam, k, eps, y_ref, u_limit, x0, dt, n_steps):
        n = lam.shape[0]
        out = np.empty((n, x0.shape[0]))
        for b in numba.prange(n):
            out[b] = rk4_final(A, B, C, CA, F, G, lam[b], k[b], eps[b], y_ref, u_limit, x0, dt, n_steps)
        return out

    return rk4_final, rk4_batch


def _numba_args(loop: Loop, lam=None, k=None, eps=None) -> tuple:
    lam = loop.lam if lam is None else np.ascontiguousarray(lam)
    k = loop.k if k is None else np.ascontiguousarray(k)
    eps = loop.eps if eps is None else np.ascontiguousarray(eps)
    return (loop.A, loop.B, loop.C, loop.CA, loop.F, loop.G, lam, k, eps, loop.y_ref, loop.u_limit, loop.x0)


def numpy_rk4(loop: Loop) -> np.ndarray:
    """The final state of the closed loop by a plain Python/numpy RK4 loop (same arithmetic)."""
    rhs = numpy_rhs(loop)
    x, dt = loop.x0.copy(), loop.dt
    for _ in range(loop.n_steps):
        k1 = rhs(x)
        k2 = rhs(x + 0.5 * dt * k1)
        k3 = rhs(x + 0.5 * dt * k2)
        k4 = rhs(x + dt * k3)
        x = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def solve_ivp_final(loop: Loop, rtol: float = SOLVE_IVP_RTOL, atol: float = SOLVE_IVP_ATOL) -> tuple[np.ndarray, dict]:
    """Final state by scipy ``solve_ivp`` (RK45) on the numpy right-hand side, and its statistics."""
    from scipy.integrate import solve_ivp

    rhs = numpy_rhs(loop)
    sol = solve_ivp(lambda t, x: rhs(x), (0.0, loop.t_final), loop.x0, method="RK45", rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    return sol.y[:, -1], {"nfev": int(sol.nfev), "n_steps": int(sol.t.size - 1)}


def control_system(loop: Loop):
    """The closed loop in python-control: an ``nlsys`` plant and an ``nlsys`` static controller."""
    import control as ct

    n_x, n_u = loop.A.shape[0], loop.B.shape[1]
    A, B, C, CA, F, G = loop.A, loop.B, loop.C, loop.CA, loop.F, loop.G
    lam, k, eps, y_ref, lim = loop.lam, loop.k, loop.eps, loop.y_ref, loop.u_limit

    def plant_update(t, x, u, params):
        return A @ x + B @ np.clip(u, -lim, lim)

    def controller_output(t, x, xm, params):
        e = C @ xm - y_ref
        e_dot = CA @ xm
        v = -lam * e_dot - k * np.tanh((lam * e + e_dot) / eps)
        return F @ xm + G @ v

    xs = [f"x[{i}]" for i in range(n_x)]
    us = [f"u[{i}]" for i in range(n_u)]
    plant = ct.nlsys(plant_update, lambda t, x, u, p: x, inputs=us, outputs=xs, states=n_x, name="plant")
    ctrl = ct.nlsys(None, controller_output, inputs=xs, outputs=us, name="smc")
    return ct.interconnect([plant, ctrl], inplist=[], outlist=xs, name="closed_loop")


def control_final(system, loop: Loop, rtol: float = SOLVE_IVP_RTOL) -> np.ndarray:
    """Final state by python-control's ``input_output_response`` on the jaxflex time grid."""
    import control as ct

    timepts = np.linspace(0.0, loop.t_final, loop.n_steps + 1)
    resp = ct.input_output_response(
        system, timepts, 0.0, loop.x0, solve_ivp_method="RK45", solve_ivp_kwargs={"rtol": rtol, "atol": SOLVE_IVP_ATOL}
    )
    return np.asarray(resp.states)[:, -1]


# --------------------------------------------------------------------------------------
# The jaxflex side


def jaxflex_final_state(loop: Loop, *, save_every: int | None = None) -> Callable:
    """jit(gains -> final state) of ``jaxflex.simulate`` on the loop (``save_every`` default: final only).

    The gains are traced arguments, so the jitted function skips ``simulate``'s eager
    checks (they need concrete values) and is compiled once for every gain set.
    """
    every = loop.n_steps if save_every is None else save_every

    def run(lam, k, eps):
        traj = jf.simulate(
            loop.model,
            loop.decoupling,
            jf.SMCGains(lam, k, eps),
            loop.y_ref,
            t_final=loop.t_final,
            dt=loop.dt,
            u_limit=loop.u_limit,
            save_every=every,
        )
        return traj.x[-1]

    return run


def state_major_batch(loop: Loop) -> Callable:
    """jit((lam, k, eps) of shape (B, n_out) -> final states (B, n_x)) with a (n_x, B) state.

    The same closed loop and RK4 arithmetic as ``jaxflex.simulate``, written for a batch:
    the state is one (n_x, B) array and every mat-vec is a matrix product over the whole
    batch. Not part of the jaxflex API: row 2 reports it as a probe of what the batched
    state update could cost in this layout (see the README's Benchmarks section).
    """
    A, B, C, CA, F, G = (jnp.asarray(getattr(loop, name)) for name in ("A", "B", "C", "CA", "F", "G"))
    y_ref = jnp.asarray(loop.y_ref)[:, None]
    lim = jnp.asarray(loop.u_limit)[:, None]
    x0 = jnp.asarray(loop.x0)[:, None]
    dt, n_steps = loop.dt, loop.n_steps

    def run(lam, k, eps):
        lam, k, eps = lam.T, k.T, eps.T

        def rhs(X):
            e = C @ X - y_ref
            e_dot = CA @ X
            v = -lam * e_dot - k * jnp.tanh((lam * e + e_dot) / eps)
            return A @ X + B @ jnp.clip(F @ X + G @ v, -lim, lim)

        def step(X, _):
            k1 = rhs(X)
            k2 = rhs(X + 0.5 * dt * k1)
            k3 = rhs(X + 0.5 * dt * k2)
            k4 = rhs(X + dt * k3)
            return X + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4), None

        X0 = jnp.broadcast_to(x0, (x0.shape[0], lam.shape[1]))
        X, _ = jax.lax.scan(step, X0, None, length=n_steps)
        return X.T

    return jax.jit(run)


def batch_gains(loop: Loop, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n gain sets around the paper's: lam and k log-uniform within a factor 2, eps = k / 1000.

    The switching rate k/eps stays 1000 1/s and lam <= 20 1/s, inside RK4's limit at the
    loop's dt (checked by ``check_batch_stable``).
    """
    rng = np.random.default_rng(seed)
    lam = loop.lam * np.exp(rng.uniform(-math.log(2), math.log(2), (n, loop.lam.size)))
    k = loop.k * np.exp(rng.uniform(-math.log(2), math.log(2), (n, loop.k.size)))
    rate = loop.k / loop.eps
    return np.ascontiguousarray(lam), np.ascontiguousarray(k), np.ascontiguousarray(k / rate)


def check_batch_stable(loop: Loop, lam: np.ndarray, k: np.ndarray, eps: np.ndarray) -> None:
    """Raise ValueError unless every gain set of the batch is inside RK4's limit at the loop's dt."""
    worst = min(
        jf.max_stable_dt(loop.model, loop.decoupling, jf.SMCGains.create(lam[i], k[i], eps[i]))
        for i in np.unique(np.r_[np.argmax(lam, axis=0), np.argmax(k / eps, axis=0)])
    )
    if loop.dt > worst:
        raise ValueError(f"bench: the batch gains need dt <= {worst:.3g} s, the loop uses {loop.dt:g} s")


# --------------------------------------------------------------------------------------
# Rows


def _entry(name: str, timing: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return {"name": name, **timing, **extra}


def row_single(loop: Loop, sizes: Sizes, baselines: bool) -> dict[str, Any]:
    """Row 1: one simulation; every implementation against the jaxflex reference final state."""
    gains = loop.gains()
    g = (gains.lam, gains.k, gains.eps)
    n = loop.n_steps
    out: dict[str, Any] = {"n_steps": n, "dt": loop.dt, "t_final": loop.t_final, "entries": []}

    full = jax.jit(jaxflex_final_state(loop, save_every=1))
    # The stored trajectory of the full run gives the reference final state and each state's scale.
    traj_fn = jax.jit(
        lambda lam, k, eps: (
            jf.simulate(
                loop.model, loop.decoupling, jf.SMCGains(lam, k, eps), loop.y_ref, t_final=loop.t_final, dt=loop.dt
            ).x
        )
    )
    xs = np.asarray(traj_fn(*g))
    x_ref = xs[-1]
    scale = np.max(np.abs(xs), axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    out["reference_final_state"] = x_ref.tolist()
    out["state_scale"] = scale.tolist()

    final = jax.jit(jaxflex_final_state(loop))
    c_final, x = compile_time(lambda: final(*g))
    t = time_call(lambda: final(*g), sizes.repeats)
    out["entries"].append(
        _entry("jaxflex jit, final state", t, compile_s=c_final, disagreement=state_disagreement(x, x_ref, scale))
    )
    c_full, x = compile_time(lambda: full(*g))
    t = time_call(lambda: full(*g), sizes.repeats)
    out["entries"].append(
        _entry("jaxflex jit, every step stored", t, compile_s=c_full, disagreement=state_disagreement(x, x_ref, scale))
    )

    def api_call():
        return jf.simulate(loop.model, loop.decoupling, gains, loop.y_ref, t_final=loop.t_final, dt=loop.dt).x[-1]

    t = time_call(api_call, sizes.repeats)
    out["entries"].append(
        _entry(
            "jaxflex simulate() call (eager checks included)",
            t,
            disagreement=state_disagreement(api_call(), x_ref, scale),
        )
    )
    if baselines:
        rk4, _ = numba_kernels()
        args = _numba_args(loop)
        c_nb, x = compile_time(lambda: rk4(*args, loop.dt, n))
        t = time_call(lambda: rk4(*args, loop.dt, n), sizes.repeats)
        out["entries"].append(
            _entry("numba RK4 loop", t, compile_s=c_nb, disagreement=state_disagreement(x, x_ref, scale))
        )
        ivp = {}

        def run_ivp():
            x, stats = solve_ivp_final(loop)
            ivp.update(stats)
            return x

        t = time_call(run_ivp, sizes.slow_repeats)
        out["entries"].append(
            _entry(
                f"scipy solve_ivp RK45 (rtol {SOLVE_IVP_RTOL:g}, atol {SOLVE_IVP_ATOL:g})",
                t,
                disagreement=state_disagreement(run_ivp(), x_ref, scale),
                rhs_evaluations=ivp["nfev"],
                adaptive_steps=ivp["n_steps"],
            )
        )
        t = time_call(lambda: numpy_rk4(loop), sizes.slow_repeats)
        out["entries"].append(
            _entry("numpy RK4 loop", t, disagreement=state_disagreement(numpy_rk4(loop), x_ref, scale))
        )
        system = control_system(loop)
        t = time_call(lambda: control_final(system, loop), sizes.slow_repeats)
        out["entries"].append(
            _entry(
                f"python-control nlsys + input_output_response (RK45, rtol {SOLVE_IVP_RTOL:g})",
                t,
                disagreement=state_disagreement(control_final(system, loop), x_ref, scale),
            )
        )
    for e in out["entries"]:
        e["ns_per_step"] = e["median_s"] / n * 1e9
    return out


def _sharded_args(arrays: Sequence[np.ndarray]) -> tuple[list[Any], int]:
    """The arrays split along their first axis over every JAX device (when it divides evenly)."""
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    devices = jax.devices()
    if len(devices) < 2 or arrays[0].shape[0] % len(devices):
        return [], len(devices)
    mesh = Mesh(np.array(devices), ("batch",))
    spec = NamedSharding(mesh, P("batch", None))
    return [jax.device_put(jnp.asarray(a), spec) for a in arrays], len(devices)


def row_batch(loop: Loop, sizes: Sizes, baselines: bool) -> dict[str, Any]:
    """Row 2: batches with different gains; vmap (one device / sharded) against numba prange."""
    out: dict[str, Any] = {"n_steps": loop.n_steps, "t_final": loop.t_final, "batches": []}
    vmapped = jax.jit(jax.vmap(jaxflex_final_state(loop)))
    probe = state_major_batch(loop)
    rk4_batch = numba_kernels()[1] if baselines else None
    for n_batch in sizes.batch_sizes:
        lam, k, eps = batch_gains(loop, int(n_batch))
        check_batch_stable(loop, lam, k, eps)
        gj = [jnp.asarray(a) for a in (lam, k, eps)]
        steps = int(n_batch) * loop.n_steps
        res: dict[str, Any] = {"batch": int(n_batch), "trajectory_steps": steps, "entries": []}
        c, x_ref = compile_time(lambda gj=gj: vmapped(*gj))
        x_ref = np.asarray(x_ref)
        scale = np.max(np.abs(x_ref), axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        t = time_call(lambda gj=gj: vmapped(*gj), sizes.slow_repeats, warmup=0)
        res["entries"].append(_entry("jaxflex vmap, one device", t, compile_s=c, disagreement=0.0))
        sharded, n_dev = _sharded_args([lam, k, eps])
        if sharded:
            c, x = compile_time(lambda sharded=sharded: vmapped(*sharded))
            t = time_call(lambda sharded=sharded: vmapped(*sharded), sizes.slow_repeats, warmup=0)
            res["entries"].append(
                _entry(
                    f"jaxflex vmap, sharded over {n_dev} CPU devices",
                    t,
                    compile_s=c,
                    disagreement=state_disagreement(x, x_ref, scale),
                )
            )
        else:
            res["sharded_note"] = (
                f"JAX sees {n_dev} device(s): start with --cpu-devices N (N > 1 dividing the batch) to shard"
            )
        c, x = compile_time(lambda gj=gj: probe(*gj))
        t = time_call(lambda gj=gj: probe(*gj), sizes.slow_repeats, warmup=0)
        res["entries"].append(
            _entry(
                "probe: state-major batched RK4, one device (not jaxflex API)",
                t,
                compile_s=c,
                disagreement=state_disagreement(x, x_ref, scale),
            )
        )
        if baselines:
            import numba

            args = _numba_args(loop, lam, k, eps)
            c, x = compile_time(lambda args=args: rk4_batch(*args, loop.dt, loop.n_steps))
            t = time_call(lambda args=args: rk4_batch(*args, loop.dt, loop.n_steps), sizes.slow_repeats, warmup=0)
            res["entries"].append(
                _entry(
                    f"numba RK4 loop, prange over {numba.get_num_threads()} threads",
                    t,
                    compile_s=c,
                    disagreement=state_disagreement(x, x_ref, scale),
                )
            )
        for e in res["entries"]:
            e["ns_per_trajectory_step"] = e["median_s"] / steps * 1e9
        out["batches"].append(res)
    return out


def _tuning_start(problem: Any) -> jf.SMCGains:
    """The tuner's starting gains: the paper's lam and k with eps from the problem's rule."""
    paper = jf.SMCGains.paper(problem.model.n_modes)
    return jf.SMCGains(paper.lam, paper.k, problem.eps_for(paper.k))


def _problem(t_final: float | None) -> Any:
    from .problem import default_problem

    return default_problem() if t_final is None else default_problem(t_final=t_final)


def row_gradient(sizes: Sizes) -> dict[str, Any]:
    """Row 3: value_and_grad of the default tuning cost against a forward simulation and FD."""
    from .cost import evaluate, simulate_gains
    from .space import gain_space

    problem = _problem(sizes.grad_t_final)
    space = gain_space(problem, _tuning_start(problem))
    theta0 = space.initial()
    n_params = space.n_params

    def cost(theta):
        return evaluate(problem, space.gains(theta))["cost"]

    forward_sim = jax.jit(lambda theta: simulate_gains(problem, space.gains(theta)))
    forward_cost = jax.jit(cost)
    value_and_grad = jax.jit(jax.value_and_grad(cost))
    basis = np.eye(n_params) * FD_STEP
    probes = [jnp.asarray(theta0 + sign * basis[i]) for i in range(n_params) for sign in (1.0, -1.0)]

    def central_differences():
        values = [forward_cost(p) for p in probes]
        return jnp.stack([(values[2 * i] - values[2 * i + 1]) / (2 * FD_STEP) for i in range(n_params)])

    out: dict[str, Any] = {
        "t_final": problem.t_final,
        "dt": problem.dt,
        "n_steps": problem.n_steps,
        "n_params": n_params,
        "params": space.names(),
        "fd_step": FD_STEP,
        "entries": [],
    }
    c, _ = compile_time(lambda: forward_sim(theta0))
    out["entries"].append(
        _entry(
            "forward simulation (jaxflex.simulate)", time_call(lambda: forward_sim(theta0), sizes.repeats), compile_s=c
        )
    )
    c, value = compile_time(lambda: forward_cost(theta0))
    out["entries"].append(
        _entry(
            "forward cost (simulate + tuning.cost)", time_call(lambda: forward_cost(theta0), sizes.repeats), compile_s=c
        )
    )
    c, (vg_value, grad) = compile_time(lambda: value_and_grad(theta0))
    out["entries"].append(
        _entry("value_and_grad of the cost", time_call(lambda: value_and_grad(theta0), sizes.repeats), compile_s=c)
    )
    fd_grad = central_differences()
    out["entries"].append(
        _entry(
            f"central differences, {2 * n_params} cost evaluations", time_call(central_differences, sizes.slow_repeats)
        )
    )
    grad, fd_grad = np.asarray(grad), np.asarray(fd_grad)
    out["cost"] = float(value)
    out["gradient"] = grad.tolist()
    out["fd_gradient"] = fd_grad.tolist()
    out["value_disagreement"] = abs(float(vg_value) - float(value)) / max(abs(float(value)), 1e-300)
    out["gradient_disagreement"] = float(np.max(np.abs(grad - fd_grad)) / max(np.max(np.abs(grad)), 1e-300))
    return out


def row_monte_carlo(sizes: Sizes) -> dict[str, Any]:
    """Row 4: ``tuning.monte_carlo`` with per-sample model builds, checked against direct simulations."""
    from .montecarlo import monte_carlo
    from .sampling import sample

    problem = _problem(sizes.mc_t_final)
    gains = _tuning_start(problem)
    samples = sample(jax.random.key(0), sizes.mc_samples)
    n_elements = int(problem.model.nodal.shape[0]) // 2 - 1  # nodal holds 2 dofs per node

    def study():
        # One device: with several CPU devices (--cpu-devices) the sharded study does not
        # return on jax 0.10 (its result never becomes ready); the batch row shards instead.
        return monte_carlo(gains, samples, problem, progress=False, devices=1)

    t_first = time.perf_counter()
    result = study()
    t_first = time.perf_counter() - t_first
    timing = time_call(study, sizes.mc_repeats, warmup=0)
    builds = jax.jit(jax.vmap(lambda p: jf.build_model(p, n_elements, problem.model.n_modes)))
    c_build, _ = compile_time(lambda: builds(samples.params))
    t_build = time_call(lambda: builds(samples.params), sizes.repeats)

    # Three samples re-run through jaxflex.simulate on their own built plant.
    worst = 0.0
    checked = sorted({0, sizes.mc_samples // 2, sizes.mc_samples - 1})
    for i in checked:
        params_i = jax.tree_util.tree_map(lambda a, i=i: a[i], samples.params)
        plant = jf.build_model(params_i, n_elements, problem.model.n_modes)
        traj = jf.simulate(
            problem.model,
            problem.decoupling,
            gains,
            problem.y_ref,
            t_final=problem.t_final,
            dt=problem.dt,
            switching=problem.switching,
            plant=plant,
        )
        for key, direct in (
            ("peak_voltage_V", jf.peak_voltage(traj)),
            ("max_modal_tip_m", jf.max_modal_tip(traj)),
        ):
            mc = np.asarray(result.per_sample[key][i], dtype=float)
            direct = np.asarray(direct, dtype=float)
            worst = max(worst, float(np.max(np.abs(mc - direct) / np.abs(direct))))
    steps = sizes.mc_samples * problem.n_steps
    return {
        "samples": sizes.mc_samples,
        "t_final": problem.t_final,
        "dt": problem.dt,
        "n_steps": problem.n_steps,
        "n_devices": result.summary.get("n_devices"),
        "batch_size": result.summary.get("batch_size"),
        "entries": [
            _entry("tuning.monte_carlo (sample builds + closed loops)", timing, first_call_s=t_first),
            _entry("model builds alone (vmap of build_model)", t_build, compile_s=c_build),
        ],
        "ns_per_trajectory_step": timing["median_s"] / steps * 1e9,
        "checked_samples": checked,
        "disagreement": worst,
        "pass_rate": result.pass_rate,
    }


def row_tune(sizes: Sizes, work_dir: str | os.PathLike) -> dict[str, Any]:
    """Row 5: ``jaxflex tune`` end to end, as a user runs it (a fresh process, one run).

    The wall time includes the interpreter start, the imports, the compilations, the
    iterations, the re-simulation of the initial and tuned gains and the plots. Iterations,
    simulations and the costs come from the run's ``summary.json`` and ``history.json``.
    """
    import json
    import tempfile

    work = pathlib.Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=work, prefix="tune-") as tmp:
        cmd = [sys.executable, "-m", "jaxflex.cli", "tune", "--out", tmp, "--quiet"]
        if sizes.tune_t_final is not None:
            config = pathlib.Path(tmp) / "bench.toml"
            config.write_text(f"[problem]\nt_final = {sizes.tune_t_final!r}\n")
            cmd += ["--config", str(config)]
        if sizes.tune_iterations is not None:
            cmd += ["--iterations", str(sizes.tune_iterations)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(
                f"bench: {' '.join(cmd[2:])} failed (exit {proc.returncode}): {proc.stderr.strip()[-2000:]}"
            )
        summary = json.loads((pathlib.Path(tmp) / "summary.json").read_text())
        history = json.loads((pathlib.Path(tmp) / "history.json").read_text())
    costs = [float(r["cost"]) for r in history["history"]]
    shown = ["jaxflex", *cmd[3:]]
    shown[shown.index("--out") + 1] = "DIR"
    if "--config" in shown:
        shown[shown.index("--config") + 1] = f"(t_final = {sizes.tune_t_final:g})"
    iterations = int(summary["iterations"])
    return {
        "command": " ".join(shown),
        "t_final": summary["t_final"],
        "dt": summary["dt"],
        "wall_s": wall,
        "tune_reported_wall_s": float(summary["wall_time_s"]),
        "iterations": iterations,
        "simulations": int(history["n_simulations"]),
        "rejected_steps": int(history["n_rejected"]),
        "compilations": int(history["compilations"]),
        "stopped": history["stopped"],
        "initial_cost": costs[0] if costs else None,
        "best_cost": min(costs) if costs else None,
        "per_iteration_s": wall / max(iterations, 1),
    }


# --------------------------------------------------------------------------------------
# The run, the table and the command line

ROWS = ("single", "batch", "gradient", "monte_carlo", "tune")


def _by_name(entries: list[dict], prefix: str) -> dict | None:
    return next((e for e in entries if e["name"].startswith(prefix)), None)


def evaluate_targets(rows: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets against the measured ratios (one record per target and batch size)."""
    out = []
    single = rows.get("single")
    if single:
        jx = _by_name(single["entries"], "jaxflex jit, final state")
        nb = _by_name(single["entries"], "numba RK4 loop")
        ivp = _by_name(single["entries"], "scipy solve_ivp")
        if jx and nb:
            r = jx["median_s"] / nb["median_s"]
            lim = TARGETS["single_vs_numba"]
            out.append({"target": f"row 1: jaxflex / numba time <= {lim:g}", "measured": r, "met": r <= lim})
        if jx and ivp:
            r = ivp["median_s"] / jx["median_s"]
            lim = TARGETS["single_vs_solve_ivp"]
            out.append({"target": f"row 1: solve_ivp / jaxflex time >= {lim:g}", "measured": r, "met": r >= lim})
    for batch in (rows.get("batch") or {}).get("batches", []):
        nb = _by_name(batch["entries"], "numba RK4 loop, prange")
        if not nb:
            continue
        lim = TARGETS["batch_vs_numba_prange"]
        for prefix in ("jaxflex vmap, one device", "jaxflex vmap, sharded"):
            jx = _by_name(batch["entries"], prefix)
            if jx:
                r = jx["median_s"] / nb["median_s"]
                out.append(
                    {
                        "target": f"row 2 (batch {batch['batch']}): {jx['name']} / numba prange < {lim:g}",
                        "measured": r,
                        "met": r < lim,
                    }
                )
    grad = rows.get("gradient")
    if grad:
        vg = _by_name(grad["entries"], "value_and_grad")
        fwd = _by_name(grad["entries"], "forward simulation")
        lim = TARGETS["grad_vs_forward"]
        r = vg["median_s"] / fwd["median_s"]
        out.append({"target": f"row 3: value_and_grad / forward simulation <= {lim:g}", "measured": r, "met": r <= lim})
    return out


def agreement_checks(rows: dict[str, Any]) -> list[dict[str, Any]]:
    """Every agreement measured in the run, with its tolerance and verdict."""
    checks = []

    def add(what, value, tol):
        checks.append({"check": what, "disagreement": value, "tolerance": tol, "ok": bool(value <= tol)})

    for e in (rows.get("single") or {}).get("entries", []):
        add(f"row 1 final state: {e['name']}", e["disagreement"], AGREEMENT_RTOL)
    for batch in (rows.get("batch") or {}).get("batches", []):
        for e in batch["entries"]:
            add(f"row 2 (batch {batch['batch']}) final states: {e['name']}", e["disagreement"], AGREEMENT_RTOL)
    grad = rows.get("gradient")
    if grad:
        add("row 3 cost value: value_and_grad vs forward", grad["value_disagreement"], 1e-12)
        add("row 3 gradient: AD vs central differences", grad["gradient_disagreement"], GRADIENT_RTOL)
    mc = rows.get("monte_carlo")
    if mc:
        add(
            f"row 4 peak voltages and modal tips of samples {mc['checked_samples']} vs jaxflex.simulate",
            mc["disagreement"],
            AGREEMENT_RTOL,
        )
    return checks


def run_benchmarks(
    sizes: Sizes,
    out_dir: str | os.PathLike | None = None,
    *,
    baselines: bool = True,
    rows: Sequence[str] = ROWS,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the benchmark rows, return the results and write ``out_dir/bench.json`` (if given).

    Args:
        sizes: ``Sizes.full()``, ``Sizes.quick()`` or a custom ``Sizes``.
        out_dir: folder for ``bench.json`` (written atomically; ``None``: nothing written).
        baselines: run the scipy / numba / python-control baselines (the ``bench`` extra).
        rows: a subset of ``ROWS``.
        log: called with a line before each row (default: print to stderr).

    Returns:
        A JSON-ready dict: ``machine``, ``sizes``, ``rows``, ``targets``, ``agreement``,
        ``all_agree``, ``date``, ``wall_s``, ``load_average_start``/``_end``.
    """
    sizes.validate()
    unknown = sorted(set(rows) - set(ROWS))
    if unknown:
        raise ValueError(f"bench: unknown rows {unknown}; choose from {list(ROWS)}")
    if baselines:
        missing = [name for name in ("scipy", "numba", "control") if _missing(name)]
        if missing:
            raise ValueError(
                f"bench: the baselines need {', '.join(missing)} (pip install 'jaxflex[bench]'), "
                "or run with --no-baselines"
            )
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    results: dict[str, Any] = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "sizes": dataclasses.asdict(sizes),
        "baselines": baselines,
        "rows": {},
    }
    steps = {
        "single": lambda: row_single(paper_loop(sizes.t_final, sizes.dt), sizes, baselines),
        "batch": lambda: row_batch(paper_loop(sizes.batch_t_final, sizes.dt), sizes, baselines),
        "gradient": lambda: row_gradient(sizes),
        "monte_carlo": lambda: row_monte_carlo(sizes),
        "tune": lambda: row_tune(sizes, out_dir if out_dir is not None else "."),
    }
    for name in ROWS:
        if name in rows:
            log(f"bench: row {ROWS.index(name) + 1} ({name}) ...")
            results["rows"][name] = steps[name]()
    results["targets"] = evaluate_targets(results["rows"])
    results["agreement"] = agreement_checks(results["rows"])
    results["all_agree"] = all(c["ok"] for c in results["agreement"])
    results["wall_s"] = time.perf_counter() - t0
    results["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    results["load_average_start"] = results["machine"]["load_average"]
    if out_dir is not None:
        jf.io.atomic_write_json(pathlib.Path(out_dir) / "bench.json", results)
    return results


def _missing(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is None


def _fmt_time(s: float | None) -> str:
    if s is None:
        return "-"
    if s >= 1.0:
        return f"{s:.2f} s"
    if s >= 1e-3:
        return f"{s * 1e3:.2f} ms"
    return f"{s * 1e6:.1f} us"


def format_table(results: dict[str, Any]) -> str:
    """One table of every row's times and ratios, then the targets and the agreement checks."""
    lines = []
    header = (
        f"{'row':<4} {'implementation':<66} {'median':>10} {'compile':>9} {'per step':>12} {'ratio':>9} {'agree':>9}"
    )
    lines.append(header)
    lines.append("-" * len(header))

    def line(row, e, per_step, ratio, agree=None):
        compile_s = e.get("compile_s", e.get("first_call_s"))
        lines.append(
            f"{row:<4} {e['name'][:66]:<66} {_fmt_time(e['median_s']):>10} {_fmt_time(compile_s):>9} "
            f"{per_step:>12} {ratio:>9} {'-' if agree is None else f'{agree:.1e}':>9}"
        )

    rows = results["rows"]
    if "single" in rows:
        r = rows["single"]
        base = _by_name(r["entries"], "jaxflex jit, final state")["median_s"]
        for e in r["entries"]:
            line("1", e, f"{e['ns_per_step']:.0f} ns", f"{e['median_s'] / base:.2f}x", e["disagreement"])
    for b in (rows.get("batch") or {}).get("batches", []):
        base = _by_name(b["entries"], "jaxflex vmap, one device")["median_s"]
        for e in b["entries"]:
            e = {**e, "name": f"[{b['batch']}] {e['name']}"}
            line("2", e, f"{e['ns_per_trajectory_step']:.1f} ns/tr", f"{e['median_s'] / base:.2f}x", e["disagreement"])
    if "gradient" in rows:
        r = rows["gradient"]
        base = _by_name(r["entries"], "forward simulation")["median_s"]
        for e in r["entries"]:
            line("3", e, f"{e['median_s'] / r['n_steps'] * 1e9:.0f} ns", f"{e['median_s'] / base:.2f}x")
        lines.append(
            f"     gradient vs central differences: {r['gradient_disagreement']:.1e} relative "
            f"({r['n_params']} log-gains, {r['n_steps']} steps)"
        )
    if "monte_carlo" in rows:
        r = rows["monte_carlo"]
        base = r["entries"][0]["median_s"]
        for i, e in enumerate(r["entries"]):
            per = (
                f"{r['ns_per_trajectory_step']:.1f} ns/tr"
                if i == 0
                else f"{e['median_s'] / r['samples'] * 1e6:.0f} us/smp"
            )
            line("4", e, per, f"{e['median_s'] / base:.2f}x", r["disagreement"] if i == 0 else None)
    if "tune" in rows:
        r = rows["tune"]
        lines.append(
            f"5    {r['command']}: {_fmt_time(r['wall_s'])} wall, {r['iterations']} iterations, "
            f"{r['simulations']} simulations ({_fmt_time(r['per_iteration_s'])} per iteration), "
            f"cost {r['initial_cost']:.4g} -> {r['best_cost']:.4g}"
        )
    lines.append("")
    lines.append("ratio: time / the row's first jaxflex entry; per step: ns per (trajectory-)step; agree: relative")
    lines.append("disagreement of the final state with the row's jaxflex reference (per state, to its peak |x_i|).")
    for t in results["targets"]:
        lines.append(f"target {'met   ' if t['met'] else 'MISSED'} {t['target']}: measured {t['measured']:.3g}")
    bad = [c for c in results["agreement"] if not c["ok"]]
    lines.append(
        "agreement: all checks pass"
        if not bad
        else "agreement FAILED: "
        + "; ".join(f"{c['check']} ({c['disagreement']:.2e} > {c['tolerance']:g})" for c in bad)
    )
    m = results["machine"]
    lines.append(
        f"machine: {m['cpu']}, {m['cores']} cores, jax {m['versions']['jax']} on {m['jax_backend']} "
        f"({len(m['jax_devices'])} device(s)); load average {results['load_average_start'][0]:.2f} -> "
        f"{results['load_average_end'][0]:.2f}; wall {results['wall_s']:.0f} s"
    )
    return "\n".join(lines)


def _configure_cpu_devices(n: int) -> str | None:
    """Ask JAX for n CPU devices (only possible before its backend starts); a note if it could not."""
    if n < 1:
        raise ValueError(f"bench: --cpu-devices must be >= 1, got {n}")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except Exception as exc:  # the backend already started in this process
        return f"could not set {n} CPU devices ({exc}); using {jax.device_count()}"
    if jax.device_count() != n:
        return f"asked for {n} CPU devices, JAX sees {jax.device_count()}"
    return None


def _run_cli(args: argparse.Namespace) -> int:
    note = _configure_cpu_devices(args.cpu_devices) if args.cpu_devices else None
    if note:
        print(f"bench: {note}", file=sys.stderr)
    sizes = Sizes.quick() if args.quick else Sizes.full()
    rows = ROWS if args.rows is None else tuple(r.strip() for r in args.rows.split(","))
    results = run_benchmarks(sizes, args.out, baselines=not args.no_baselines, rows=rows)
    print(format_table(results))
    print(f"wrote {pathlib.Path(args.out) / 'bench.json'}")
    if not results["all_agree"]:
        print("bench: error: the implementations disagree (see 'agreement' in bench.json)", file=sys.stderr)
        return 1
    return 0


def register(subparsers: Any) -> None:
    """Add the ``bench`` subcommand to the ``jaxflex`` command line."""
    p = subparsers.add_parser(
        "bench", help="time jaxflex against scipy, python-control and numba, and the gradient and tuning rows"
    )
    p.add_argument("--quick", action="store_true", help="smaller batches and horizons (a few minutes at most)")
    p.add_argument("--out", default="bench", help="output folder for bench.json (default ./bench)")
    p.add_argument(
        "--no-baselines", action="store_true", help="jaxflex rows only (no scipy, numba or python-control needed)"
    )
    p.add_argument("--rows", default=None, help=f"comma-separated subset of {','.join(ROWS)} (default: all)")
    p.add_argument(
        "--cpu-devices",
        type=int,
        default=os.cpu_count() or 1,
        help="CPU devices JAX splits a batch over (default: the core count; 1 = one device)",
    )
    p.set_defaults(func=_run_cli)


if __name__ == "__main__":  # pragma: no cover
    from jaxflex.cli import main

    sys.exit(main(["bench", *sys.argv[1:]]))
