"""Benchmarks: jaxflex against what a user would pick instead, and against the compiled-loop limit.

``jaxflex bench [--quick] [--out DIR] [--rows ...] [--compare OLD/bench.json]`` times, with a warm-up,
repeated runs and medians, the paper's closed loop (``jf.DecoupledSMC`` with ``tanh`` switching, RK4
with the controller at every stage):

1. one simulation (2 s at dt = 1e-4, 20 000 steps): ``jaxflex.simulate`` under ``jit`` (compile
   time apart) and through its public call (``save_every`` 1 and 100) against the allocation-free
   numba RK4 loop of the same arithmetic (``benchmarks.numba_rk4``), diffrax (``benchmarks.diffrax_loop``:
   the same vector field with the classical RK4 at the same dt, and adaptive Tsit5), scipy
   ``solve_ivp`` on the same right-hand side, a plain numpy RK4 loop and python-control (``nlsys``
   plant and controller, ``interconnect``, ``input_output_response``);
2. batches of simulations with different gains: ``vmap`` of ``jaxflex.simulate`` over a batch of
   controllers (on one device, and sharded over the CPU cores when JAX sees several) against the
   numba loop under ``prange`` and ``vmap`` of the diffrax solves (on the largest batch <= 512);
3. ``value_and_grad`` of the default tuning cost (``tuning.cost.evaluate`` through the tuner's
   space, ``tuning.gain_space``) against one forward simulation of the same horizon and against
   central finite differences of all its parameters; and a like-for-like pair, jaxflex against
   diffrax's RK4 (default adjoint), of the forward and ``value_and_grad`` of one final-state quantity;
4. a Monte Carlo study (``tuning.monte_carlo``) including the per-sample model builds;
5. the default tuner (``jaxflex tune --out DIR --quiet``) end to end, in a fresh process;
6. ``precision``: the work-precision study (``benchmarks.work_precision``): every simulator's
   time against its error in y over a sweep of its dt or rtol, the times at equal accuracy and
   ``DIR/work_precision.png``.

Every JAX row runs on jaxflex's one RK4 loop (``jaxflex.simulate``); the numpy, numba, scipy,
python-control and diffrax entries are those libraries' own loops. Every row checks that its
implementations agree on the final state (or gradient) and writes the raw numbers, the checks and
the machine to ``DIR/bench.json``; a failed check makes ``jaxflex bench`` exit with 1. The baselines
(scipy, numba, python-control, diffrax) come from the optional ``bench`` extra and are imported only
inside the functions that use them (diffrax's entries are skipped, with a note, when it is missing);
``--no-baselines`` runs the jaxflex rows alone.

Agreement on a final state x against the jaxflex reference x_ref is measured per state
component relative to that component's scale, the peak |x_ref,i(t)| over the run:
max_i |x_i - x_ref,i| / max_t |x_ref,i(t)|. The states end near rest, so their final
values alone are no scale (a velocity that has decayed to 1e-9 of its peak would turn
round-off into a large "relative" error).

Before/after comparisons: ``--compare OLD/bench.json`` adds, per entry matched by row and name,
the old median and the ratio new/old to the table and to ``bench.json`` (``comparison``). Run the
old code right before the new one on the same machine, e.g. with a worktree of the previous
commit in OLD_SRC::

    cd OLD_SRC && PYTHONPATH=OLD_SRC python -m jaxflex.cli bench --quick --out /tmp/old
    cd NEW_SRC && python -m jaxflex.cli bench --quick --out /tmp/new --compare /tmp/old/bench.json
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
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
from benchmarks import diffrax_loop, numba_rk4
from tuning.argtypes import positive_int

AGREEMENT_RTOL = 1e-6
"""Largest relative disagreement on the final state accepted between implementations of a row."""

GRADIENT_RTOL = 1e-4
"""Largest relative disagreement accepted between the AD gradient and central differences."""

DIFFRAX_GRADIENT_RTOL = 1e-6
"""Largest relative disagreement accepted between diffrax's RK4 and jaxflex on the final-state quantity
and its gradient (the same discretisation: they differ by round-off, ~1e-9 of the largest component)."""

GRADIENT_PAIR_T_FINAL = 0.5
"""Horizon [s] of row 3's like-for-like gradient pair (at row 1's dt: 5000 steps). Short enough that the
final state still depends on the gains: at 2 s the loop has settled and the gradient of a final-state
quantity is close to the round-off of the state (jaxflex and diffrax then differ by ~1e-6 of it)."""

SOLVE_IVP_RTOL = 1e-10
"""solve_ivp's relative tolerance (RK45): tight enough that its answer is the exact flow's."""

SOLVE_IVP_ATOL = 1e-14
"""solve_ivp's absolute tolerance: below the smallest state scale (modal rates of ~1e-13 at 2 s)."""

DIFFRAX_TSIT5_RTOL = 1e-9
"""rtol of row 1's and row 2's diffrax Tsit5 entries (atol_i = rtol * the state's peak): the work-precision
study's tolerance at which Tsit5's error in y (4e-11) is below jaxflex's RK4 at dt = 1e-4 (2e-10)."""

DIFFRAX_MAX_BATCH = 512
"""Row 2's diffrax entries run on its largest batch up to this size (the issue's B = 512; one batch
size only, for the run's time: the full run's 4096 and the quick run's 64 have none)."""

API_SAVE_EVERY = 100
"""``save_every`` of row 1's public-API entry (the issue's measurement)."""

FD_STEP = 1e-5
"""Central-difference step in the tuner's log-gain coordinates (relative step of every gain)."""

TARGETS = {
    "single_vs_numba": 1.2,  # jaxflex time per step at most 1.2x the allocation-free numba loop's
    "batch_vs_numba_prange": 0.5,  # vmap of B >= 512 at most half the numba prange loop's time (all cores)
    "grad_vs_forward": 2.0,  # value_and_grad at most 2x one forward simulation
    "jaxflex_vs_diffrax": 1.0,  # jaxflex faster than diffrax in every like-for-like entry
    "solve_ivp_equal_accuracy": 30.0,  # solve_ivp at least 30x slower than jaxflex at equal accuracy (a goal)
}
"""The issue's targets, judged by ``evaluate_targets`` (a missed one is printed as such)."""

TARGET_BATCH = 512
"""Smallest batch of row 2 whose vmap entries are judged against numba prange."""


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Problem sizes and repetitions of one benchmark run.

    Attributes:
        t_final, dt: horizon and RK4 step of row 1 [s] (and row 2's step).
        batch_sizes: batch sizes of row 2; batch_t_final its horizon [s] (shorter than row 1's
            so that the 4096 batch fits the run's time: row 2 is reported per trajectory-step).
        grad_t_final: horizon of row 3's paper job [s] (its dt is the problem's default);
            grad_slew_t_final that of its default tuning job (``None``: the job's 1.5 s);
            grad_pair_t_final the horizon of its like-for-like jaxflex / diffrax pair (at dt).
        mc_samples: Monte Carlo samples of row 4; mc_t_final its horizon [s] (``None``: the
            default problem's); mc_repeats its timed runs after the first (compiling) one.
        tune_iterations: iterations of row 5 (``None``: the tuner's default); tune_t_final
            its horizon (``None``: the default problem's).
        precision_sweep: ``"full"`` or ``"quick"``: the work-precision sweeps of row 6
            (``work_precision.Settings``); precision_t_final its horizon (``None``: t_final).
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
    grad_slew_t_final: float | None = None
    grad_pair_t_final: float = GRADIENT_PAIR_T_FINAL
    mc_samples: int = 4096
    mc_t_final: float | None = None
    mc_repeats: int = 1
    tune_iterations: int | None = None
    tune_t_final: float | None = None
    precision_sweep: str = "full"
    precision_t_final: float | None = None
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
            precision_sweep="quick",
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
        if self.precision_sweep not in ("full", "quick"):
            raise ValueError(f"bench: precision_sweep must be 'full' or 'quick', got {self.precision_sweep!r}")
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
    for name in ("jaxlib", "scipy", "numba", "control", "diffrax"):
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
        "benchmarks_sha256": benchmarks_fingerprint(),
    }


# The libraries whose loops are the baselines: a change of version changes their code.
BASELINE_LIBRARIES = ("python", "numpy", "scipy", "numba", "control", "diffrax")


def benchmarks_fingerprint() -> str:
    """SHA-256 of the benchmark code (``benchmarks/*.py``, by name): two runs with the same one ran the
    same baseline loops, so ``--compare`` can read their spread as the noise of the pair."""
    digest = hashlib.sha256()
    for path in sorted(pathlib.Path(__file__).resolve().parent.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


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
    """The paper's closed loop: the jaxflex controller and reference, and their matrices as numpy arrays.

    u = F x + G v,  v = -lam e' - k tanh(s / eps),  s = lam e + e',  e = C x - y_ref,
    e' = CA x,  x' = A x + B clip(u, -u_limit, u_limit)  (nominal plant = model).

    The numpy arrays (for the baselines) are the controller's own: C, CA and F are the rows of
    its ``feedback`` = [C; CA; F], G its input gain.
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
    controller: Any = dataclasses.field(repr=False, compare=False)
    reference: Any = dataclasses.field(repr=False, compare=False)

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
    controller = jf.DecoupledSMC.build(model, jf.SMCGains.paper(), "tanh")
    length = float(model.length)
    n_steps = round(t_final / dt)
    if n_steps < 1 or abs(t_final / dt - n_steps) > 1e-6 * max(1.0, n_steps):
        raise ValueError(f"bench: t_final = {t_final:g} s must be a positive multiple of dt = {dt:g} s")
    y_ref = np.array([length * math.pi / 4, 1e-4, 1e-5])

    def a(v):
        return np.ascontiguousarray(np.asarray(v, dtype=np.float64))

    gains = controller.gains
    return Loop(
        A=a(model.A),
        B=a(model.B),
        C=a(controller.C),
        CA=a(controller.CA),
        F=a(controller.F),
        G=a(controller.G),
        lam=a(gains.lam),
        k=a(gains.k),
        eps=a(gains.eps),
        y_ref=y_ref,
        u_limit=np.full(model.n_inputs, np.inf),
        x0=np.zeros(model.n_states),
        dt=float(dt),
        n_steps=n_steps,
        model=model,
        controller=controller,
        reference=jf.Setpoint(jnp.asarray(y_ref)),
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


def numba_kernels(loop: Loop) -> numba_rk4.Kernels:
    """The numba RK4 kernels for the loop's sizes (``benchmarks.numba_rk4``; compiled lazily, cached).

    One trajectory is straight-line code generated for (n_x, n_u, n_y) with every operand in a
    local scalar: no allocation and no array in the time loop, no ``fastmath``, the controller at
    each of the four RK4 stages and jaxflex's mat-vecs. ``rk4_final``, ``rk4_store`` and the
    ``prange`` batch ``rk4_batch`` run that one trajectory loop.
    """
    return numba_rk4.kernels(loop.A.shape[0], loop.B.shape[1], loop.C.shape[0])


def _numba_args(loop: Loop, lam=None, k=None, eps=None) -> tuple:
    """The kernels' arrays (``numba_rk4.ARGUMENTS``); lam, k, eps of shape (n, n_y) for ``rk4_batch``."""
    return numba_rk4.arrays(
        loop.A,
        loop.B,
        loop.C,
        loop.CA,
        loop.F,
        loop.G,
        loop.lam if lam is None else lam,
        loop.k if k is None else k,
        loop.eps if eps is None else eps,
        loop.y_ref,
        loop.u_limit,
        loop.x0,
    )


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


def jaxflex_final_state(loop: Loop, *, every: int | None = None) -> Callable:
    """(controller, reference) -> final state of ``jaxflex.simulate`` on the loop's plant.

    ``every``: the recorder's ``jf.Store(every)`` (default ``loop.n_steps``: the initial and the
    final state only; 1: every step stored). Under ``jit`` the controller and the reference are
    traced arguments, so ``simulate``'s eager checks (they need concrete values) are skipped
    and one compilation serves every gain set.
    """
    record = jf.Store(loop.n_steps if every is None else every)

    def run(controller: Any, reference: Any) -> jax.Array:
        traj = jf.simulate(
            loop.model, controller, reference, t_final=loop.t_final, dt=loop.dt, u_limit=loop.u_limit, record=record
        )
        return traj.x[-1]

    return run


def batch_controllers(loop: Loop, lam: Any, k: Any, eps: Any) -> Any:
    """The loop's controller with a batch of gains (leading axis) and its one [C; CA; F] and G."""
    return loop.controller.replace(gains=jf.SMCGains(*(jnp.asarray(g) for g in (lam, k, eps))))


def batch_axes(loop: Loop) -> Any:
    """``vmap`` axes of ``batch_controllers``: the gains are batched, the feedback matrices shared.

    With shared matrices every mat-vec of a stage is one (n, k) x (k, B) matrix product over the
    batch; a controller batch with per-sample matrices (``vmap`` of ``DecoupledSMC.build``) is a
    batched (B, n, k) product instead, slower on the CPU.
    """
    return loop.controller.replace(gains=jf.SMCGains(0, 0, 0), feedback=None, G=None)


def jaxflex_batch(loop: Loop) -> Callable:
    """jit(vmap(controllers -> final states)) of ``jaxflex.simulate`` over ``batch_controllers``."""
    return jax.jit(jax.vmap(jaxflex_final_state(loop), in_axes=(batch_axes(loop), None)))


def jaxflex_simulate_batch(loop: Loop) -> Callable:
    """jit(controllers -> final states) of ``jaxflex.simulate_batch`` (state-major) over
    ``batch_controllers``: the same results as ``jaxflex_batch``."""
    record = jf.Store(loop.n_steps)

    def run(controllers: Any, reference: Any) -> jax.Array:
        traj = jf.simulate_batch(
            loop.model,
            controllers,
            reference,
            axes=batch_axes(loop),
            t_final=loop.t_final,
            dt=loop.dt,
            u_limit=loop.u_limit,
            record=record,
        )
        return traj.x[:, -1]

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
    """Raise ValueError unless every gain set of the batch is inside RK4's limit at the loop's dt
    (``jf.max_stable_dt`` of the whole batch: the fastest controller sets the bound)."""
    n = lam.shape[0]
    ctrl = batch_controllers(loop, lam, k, eps)
    # batch=True wants a leading batch axis on every leaf of the controller.
    ctrl = ctrl.replace(
        feedback=jnp.broadcast_to(ctrl.feedback, (n, *ctrl.feedback.shape)),
        G=jnp.broadcast_to(ctrl.G, (n, *ctrl.G.shape)),
    )
    worst = jf.max_stable_dt(loop.model, ctrl, batch=True)
    if loop.dt > worst:
        raise ValueError(f"bench: the batch gains need dt <= {worst:.3g} s, the loop uses {loop.dt:g} s")


# --------------------------------------------------------------------------------------
# Rows


def _entry(name: str, timing: dict[str, Any], kind: str = "jaxflex", **extra: Any) -> dict[str, Any]:
    """One timed entry; ``kind`` is ``"jaxflex"`` (jaxflex / tuning code) or ``"baseline"`` (another library)."""
    return {"name": name, "kind": kind, **timing, **extra}


def diffrax_rk4_final(loop: Loop) -> Callable:
    """jit: controller -> final state by diffrax's classical RK4 at the loop's dt (``benchmarks.diffrax_loop``)."""
    return jax.jit(diffrax_loop.final_state(diffrax_loop.rk4(loop)))


def diffrax_tsit5_final(loop: Loop, scale: np.ndarray, rtol: float = DIFFRAX_TSIT5_RTOL) -> Callable:
    """jit: controller -> (final state, steps) by diffrax Tsit5, rtol and atol_i = rtol * scale_i."""
    solve = diffrax_loop.tsit5(loop)
    atol = jnp.asarray(rtol * np.asarray(scale))

    def run(controller):
        sol = solve(controller, rtol, atol)
        return sol.ys[-1], sol.stats["num_steps"]

    return jax.jit(run)


def diffrax_single_entries(loop: Loop, sizes: Sizes, x_ref: np.ndarray, scale: np.ndarray) -> list[dict[str, Any]]:
    """Row 1's diffrax entries: fixed-step RK4 at the loop's dt, and adaptive Tsit5."""
    ctrl = loop.controller
    rk4 = diffrax_rk4_final(loop)
    c, x = compile_time(lambda: rk4(ctrl))
    entries = [
        _entry(
            "diffrax RK4 (ConstantStepSize, same dt), final state",
            time_call(lambda: rk4(ctrl), sizes.repeats),
            "baseline",
            compile_s=c,
            disagreement=state_disagreement(x, x_ref, scale),
        )
    ]
    tsit = diffrax_tsit5_final(loop, scale)
    c, (x, steps) = compile_time(lambda: tsit(ctrl))
    entries.append(
        _entry(
            f"diffrax Tsit5 (PIDController rtol {DIFFRAX_TSIT5_RTOL:g}, atol scaled), final state",
            time_call(lambda: tsit(ctrl), sizes.repeats),
            "baseline",
            compile_s=c,
            disagreement=state_disagreement(x, x_ref, scale),
            adaptive_steps=int(steps),
        )
    )
    return entries


def row_single(loop: Loop, sizes: Sizes, baselines: bool) -> dict[str, Any]:
    """Row 1: one simulation; every implementation against the jaxflex reference final state."""
    ctrl, ref = loop.controller, loop.reference
    n = loop.n_steps
    out: dict[str, Any] = {"n_steps": n, "dt": loop.dt, "t_final": loop.t_final, "entries": []}

    full = jax.jit(jaxflex_final_state(loop, every=1))
    # The stored trajectory of the full run gives the reference final state and each state's scale.
    traj_fn = jax.jit(
        lambda c, r: jf.simulate(loop.model, c, r, t_final=loop.t_final, dt=loop.dt, u_limit=loop.u_limit).x
    )
    xs = np.asarray(traj_fn(ctrl, ref))
    x_ref = xs[-1]
    scale = np.max(np.abs(xs), axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    out["reference_final_state"] = x_ref.tolist()
    out["state_scale"] = scale.tolist()

    final = jax.jit(jaxflex_final_state(loop))
    c_final, x = compile_time(lambda: final(ctrl, ref))
    t = time_call(lambda: final(ctrl, ref), sizes.repeats)
    out["entries"].append(
        _entry("jaxflex jit, final state", t, compile_s=c_final, disagreement=state_disagreement(x, x_ref, scale))
    )
    c_full, x = compile_time(lambda: full(ctrl, ref))
    t = time_call(lambda: full(ctrl, ref), sizes.repeats)
    out["entries"].append(
        _entry("jaxflex jit, every step stored", t, compile_s=c_full, disagreement=state_disagreement(x, x_ref, scale))
    )

    def api_call():
        return jf.simulate(loop.model, ctrl, ref, t_final=loop.t_final, dt=loop.dt).x[-1]

    t = time_call(api_call, sizes.repeats)
    out["entries"].append(
        _entry(
            "jaxflex simulate() call (eager checks included)",
            t,
            disagreement=state_disagreement(api_call(), x_ref, scale),
        )
    )
    every = API_SAVE_EVERY if n % API_SAVE_EVERY == 0 else n

    def api_call_saved():
        return jf.simulate(loop.model, ctrl, ref, t_final=loop.t_final, dt=loop.dt, save_every=every).x[-1]

    t = time_call(api_call_saved, sizes.repeats)
    out["entries"].append(
        _entry(
            f"jaxflex simulate() call, save_every={every} (eager checks included)",
            t,
            disagreement=state_disagreement(api_call_saved(), x_ref, scale),
        )
    )
    if baselines:
        rk4 = numba_kernels(loop).rk4_final
        args = _numba_args(loop)
        c_nb, x = compile_time(lambda: rk4(*args, loop.dt, n))
        t = time_call(lambda: rk4(*args, loop.dt, n), sizes.repeats)
        out["entries"].append(
            _entry(
                "numba RK4 loop (allocation-free, scalar, no fastmath)",
                t,
                "baseline",
                compile_s=c_nb,
                disagreement=state_disagreement(x, x_ref, scale),
            )
        )
        why = diffrax_loop.missing()
        if why is None:
            out["entries"] += diffrax_single_entries(loop, sizes, x_ref, scale)
        else:
            out["diffrax_note"] = f"diffrax entries skipped: {why}"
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
                "baseline",
                disagreement=state_disagreement(run_ivp(), x_ref, scale),
                rhs_evaluations=ivp["nfev"],
                adaptive_steps=ivp["n_steps"],
            )
        )
        t = time_call(lambda: numpy_rk4(loop), sizes.slow_repeats)
        out["entries"].append(
            _entry("numpy RK4 loop", t, "baseline", disagreement=state_disagreement(numpy_rk4(loop), x_ref, scale))
        )
        system = control_system(loop)
        t = time_call(lambda: control_final(system, loop), sizes.slow_repeats)
        out["entries"].append(
            _entry(
                f"python-control nlsys + input_output_response (RK45, rtol {SOLVE_IVP_RTOL:g})",
                t,
                "baseline",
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


BATCH_NOTE = (
    "the earlier 'probe: state-major batched RK4, one device (not jaxflex API)' entry was a second JAX RK4 loop "
    "and is removed: every JAX entry runs jaxflex.simulate or jaxflex.simulate_batch (the same RK4 loop, "
    "state-major)"
)


def row_batch(loop: Loop, sizes: Sizes, baselines: bool) -> dict[str, Any]:
    """Row 2: batches with different gains; vmap of ``jf.simulate`` over controllers and
    ``jf.simulate_batch`` of them (one device / sharded) against numba prange."""
    out: dict[str, Any] = {"n_steps": loop.n_steps, "t_final": loop.t_final, "batches": [], "note": BATCH_NOTE}
    vmapped = jaxflex_batch(loop)
    state_major = jaxflex_simulate_batch(loop)
    ref = loop.reference
    rk4_batch = numba_kernels(loop).rk4_batch if baselines else None
    diffrax_batch = _diffrax_batch_fns(loop) if baselines else None
    diffrax_size = max([int(b) for b in sizes.batch_sizes if int(b) <= DIFFRAX_MAX_BATCH], default=None)
    if baselines and diffrax_batch is None:
        out["diffrax_note"] = f"diffrax entries skipped: {diffrax_loop.missing()}"
    for n_batch in sizes.batch_sizes:
        lam, k, eps = batch_gains(loop, int(n_batch))
        check_batch_stable(loop, lam, k, eps)
        ctrls = batch_controllers(loop, lam, k, eps)
        steps = int(n_batch) * loop.n_steps
        res: dict[str, Any] = {"batch": int(n_batch), "trajectory_steps": steps, "entries": []}
        c, x_ref = compile_time(lambda ctrls=ctrls: vmapped(ctrls, ref))
        x_ref = np.asarray(x_ref)
        scale = np.max(np.abs(x_ref), axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        t = time_call(lambda ctrls=ctrls: vmapped(ctrls, ref), sizes.slow_repeats, warmup=0)
        res["entries"].append(_entry("jaxflex vmap, one device", t, compile_s=c, disagreement=0.0))
        sharded, n_dev = _sharded_args([lam, k, eps])
        sharded_ctrls = loop.controller.replace(gains=jf.SMCGains(*sharded)) if sharded else None
        for label, fn in (("jaxflex vmap", vmapped), ("jaxflex simulate_batch (state-major)", state_major)):
            runs = [("one device", ctrls)] if fn is state_major else []
            if sharded:
                runs.append((f"sharded over {n_dev} CPU devices", sharded_ctrls))
            for where, cs in runs:
                c, x = compile_time(lambda cs=cs, fn=fn: fn(cs, ref))
                t = time_call(lambda cs=cs, fn=fn: fn(cs, ref), sizes.slow_repeats, warmup=0)
                res["entries"].append(
                    _entry(f"{label}, {where}", t, compile_s=c, disagreement=state_disagreement(x, x_ref, scale))
                )
        if not sharded:
            res["sharded_note"] = (
                f"JAX sees {n_dev} device(s): start with --cpu-devices N (N > 1 dividing the batch) to shard"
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
                    "baseline",
                    compile_s=c,
                    disagreement=state_disagreement(x, x_ref, scale),
                )
            )
            if n_batch == diffrax_size and diffrax_batch is not None:
                res["entries"] += diffrax_batch_entries(diffrax_batch, ctrls, sizes, x_ref, scale)
        for e in res["entries"]:
            e["ns_per_trajectory_step"] = e["median_s"] / steps * 1e9
        out["batches"].append(res)
    return out


def diffrax_batch_entries(fns: dict[str, Callable], ctrls: Any, sizes: Sizes, x_ref, scale) -> list[dict[str, Any]]:
    """Row 2's diffrax entries: ``vmap`` over the same batch of controllers, one device."""
    entries = []
    for name, fn in fns.items():
        c, x = compile_time(lambda fn=fn: fn(ctrls))
        t = time_call(lambda fn=fn: fn(ctrls), sizes.slow_repeats, warmup=0)
        entries.append(_entry(name, t, "baseline", compile_s=c, disagreement=state_disagreement(x, x_ref, scale)))
    return entries


def _diffrax_batch_fns(loop: Loop) -> dict[str, Callable] | None:
    """jit(vmap) of the diffrax RK4 and Tsit5 final states over a batch of controllers (gains batched)."""
    if diffrax_loop.missing() is not None:
        return None
    axes = batch_axes(loop)
    rk4 = jax.jit(jax.vmap(diffrax_loop.final_state(diffrax_loop.rk4(loop)), in_axes=(axes,)))
    xs = jax.jit(lambda c: jf.simulate(loop.model, c, loop.reference, t_final=loop.t_final, dt=loop.dt).x)(
        loop.controller
    )
    scale = np.max(np.abs(np.asarray(xs)), axis=0)
    atol = jnp.asarray(DIFFRAX_TSIT5_RTOL * np.where(scale > 0, scale, 1.0))
    tsit = diffrax_loop.final_state(diffrax_loop.tsit5(loop))
    tsit_batch = jax.jit(jax.vmap(lambda c: tsit(c, DIFFRAX_TSIT5_RTOL, atol), in_axes=(axes,)))
    return {
        "diffrax RK4 (ConstantStepSize) vmap, one device": rk4,
        f"diffrax Tsit5 (PIDController rtol {DIFFRAX_TSIT5_RTOL:g}) vmap, one device": tsit_batch,
    }


def _problem(t_final: float | None) -> Any:
    import tuning

    return tuning.default_problem() if t_final is None else tuning.default_problem(t_final=t_final)


SLEW_FD_STEP = 1e-6
"""Central-difference step of the default (slew) job: its slew-time term takes a running maximum over
the samples, so the cost is smooth only piecewise in log T; the FD_STEP of 1e-5 straddles a kink at
the job's start (FD 0.4457 against 0.4372, which FD reaches at steps of 1e-6 and 1e-7)."""

SLEW_LOG_T_SHIFT = 1e-4
"""The default job's gradients are taken 1e-4 off its start in log T. The start, T = 0.8 s, is a
multiple of the RK4 stage spacing dt/2: one stage samples the slew's end exactly, where r''(t; T) has
a kink in T, so the derivative there depends on the round-off of that stage's tau (jnp.clip's tie
rule gives the mean of the two sides; a tau one ulp inside gives the inner side: the two gradient
modes, compiled differently, differed by 9e-3 there and agree to 1e-13 1e-4 away). Kinks recur every
dt/2 = 2.5e-4 s (3.1e-4 in log T); 1e-4 is well inside one piece for the 1e-6 FD step."""


def _gradient_job(
    problem: Any, space: Any, sizes: Sizes, fd_step: float = FD_STEP, shift: dict[str, float] | None = None
) -> dict[str, Any]:
    """Row 3 for one tuning job: a forward simulation, the forward cost, ``value_and_grad`` of the cost
    the tuner's way (``tuning.gradient.value_and_grad(problem, space)``, ``"auto"``) and the other
    mode, and central differences of all parameters, at the tuner's start moved by ``shift``
    (parameter name -> added to that parameter)."""
    import tuning
    from tuning.cost import evaluate, simulate_response
    from tuning.gradient import resolve_gradient

    theta0 = jnp.asarray(space.initial())
    names = list(space.names())
    for name, delta in (shift or {}).items():
        theta0 = theta0.at[names.index(name)].add(delta)
    n_params = int(theta0.shape[0])
    tuner_mode = resolve_gradient("auto", n_params, robust=False, custom_cost=False)
    other_mode = "reverse" if tuner_mode == "forward" else "forward"

    def cost(theta):
        controller, reference = space.unflatten(theta)
        return evaluate(problem, controller, reference=reference).cost

    def response(theta):
        controller, reference = space.unflatten(theta)
        return simulate_response(problem, controller, reference=reference)

    forward_sim = jax.jit(response)
    forward_cost = jax.jit(cost)
    grads = {m: jax.jit(tuning.gradient.value_and_grad(problem, space, m)) for m in (tuner_mode, other_mode)}
    basis = np.eye(n_params) * fd_step
    probes = [theta0 + sign * basis[i] for i in range(n_params) for sign in (1.0, -1.0)]

    def central_differences():
        values = [forward_cost(p) for p in probes]
        return jnp.stack([(values[2 * i] - values[2 * i + 1]) / (2 * fd_step) for i in range(n_params)])

    out: dict[str, Any] = {
        "t_final": problem.t_final,
        "dt": problem.dt,
        "n_steps": problem.n_steps,
        "n_params": n_params,
        "params": list(space.names()),
        "tuner_gradient": tuner_mode,
        "fd_step": fd_step,
        "shift": dict(shift or {}),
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
    results = {}
    for mode in (tuner_mode, other_mode):
        f = grads[mode]
        c, ((vg_value, _), grad) = compile_time(lambda f=f: f(theta0))
        results[mode] = (vg_value, np.asarray(grad))
        label = "the tuner's" if mode == tuner_mode else "the other mode"
        name = f"value_and_grad of the cost, {mode} mode ({label})"
        out["entries"].append(_entry(name, time_call(lambda f=f: f(theta0), sizes.repeats), compile_s=c))
    fd_grad = np.asarray(central_differences())
    out["entries"].append(
        _entry(
            f"central differences, {2 * n_params} cost evaluations", time_call(central_differences, sizes.slow_repeats)
        )
    )
    vg_value, grad = results[tuner_mode]
    other = results[other_mode][1]
    scale = max(float(np.max(np.abs(grad))), 1e-300)
    out["cost"] = float(value)
    out["gradient"] = grad.tolist()
    out["other_mode_gradient"] = other.tolist()
    out["fd_gradient"] = fd_grad.tolist()
    out["value_disagreement"] = abs(float(vg_value) - float(value)) / max(abs(float(value)), 1e-300)
    out["gradient_disagreement"] = float(np.max(np.abs(grad - fd_grad)) / scale)
    out["mode_disagreement"] = float(np.max(np.abs(grad - other)) / scale)
    return out


def _slew_fitting(t_final: float) -> dict[str, float]:
    """The default job's horizon ``t_final`` [s] with a slew that ends within it: the job's duration, or
    0.8 of a shorter horizon (at least the tuner's lower bound on the duration)."""
    from tuning.structures import DURATION_BOUNDS, SLEW_DURATION

    return {"t_final": t_final, "duration_s": max(DURATION_BOUNDS[0], min(SLEW_DURATION, 0.8 * t_final))}


def row_gradient(sizes: Sizes, like_for_like: Loop | None = None, baselines: bool = False) -> dict[str, Any]:
    """Row 3: value_and_grad of the tuning cost against a forward simulation and FD, for the
    default tuning job (``jaxflex tune``'s: ``tuning.slew_problem()``, its 4 parameters of
    ``structure_space``) and, under ``paper_job``, the paper's job (``tuning.default_problem``,
    6 log-gains of ``tuning.gain_space``; horizon ``sizes.grad_t_final``).

    The parameters are the tuner's θ, mapped to (controller, reference) by ``space.unflatten``;
    the cost is ``tuning.cost.evaluate``'s, differentiated the tuner's way and the other way.
    ``like_for_like``: a loop (row 1's) for the like-for-like jaxflex / diffrax pair of
    ``final_state_gradients`` (diffrax with ``baselines`` only; ``GRADIENT_PAIR_T_FINAL``).
    """
    import tuning
    from tuning.structures import slew_problem, structure_space

    slew = slew_problem() if sizes.grad_slew_t_final is None else slew_problem(**_slew_fitting(sizes.grad_slew_t_final))
    out = _gradient_job(slew, structure_space(slew, tune_eps=True), sizes, SLEW_FD_STEP, {"log_T": SLEW_LOG_T_SHIFT})
    out["job"] = "default tuning job (collocated SMC on a quintic slew, jaxflex tune)"
    paper = _problem(sizes.grad_t_final)
    out["paper_job"] = _gradient_job(paper, tuning.gain_space(paper), sizes)
    out["paper_job"]["job"] = "the paper's job (decoupled SMC on a step: tune --controller decoupled --reference step)"
    if like_for_like is not None:
        out["like_for_like"] = final_state_gradients(like_for_like, sizes, baselines)
    return out


def final_state_quantity(loop: Loop, scale: np.ndarray, final_state: Callable) -> Callable:
    """gains -> sum_i x_i(T) / scale_i: a final-state quantity of the loop's controller with ``gains``.

    ``final_state``: controller -> x(T) (jaxflex's or diffrax's). Its gradient is the sum of the
    final state's sensitivities to the SMC gains (lam, k, eps), each state over its peak.
    """
    w = jnp.asarray(1.0 / np.asarray(scale))

    def quantity(gains):
        return final_state(loop.controller.replace(gains=gains)) @ w

    return quantity


def final_state_gradients(loop: Loop, sizes: Sizes, baselines: bool) -> dict[str, Any]:
    """Row 3's like-for-like pair: forward and ``value_and_grad`` w.r.t. the SMC gains of the same
    final-state quantity (``final_state_quantity``) by jaxflex and by diffrax's RK4 (default adjoint,
    ``RecursiveCheckpointAdjoint``), both under ``jit`` on ``loop`` (row 1's scenario over
    ``GRADIENT_PAIR_T_FINAL``)."""
    xs = jax.jit(lambda c: jf.simulate(loop.model, c, loop.reference, t_final=loop.t_final, dt=loop.dt).x)(
        loop.controller
    )
    scale = np.max(np.abs(np.asarray(xs)), axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    gains = loop.controller.gains
    jx_final = jaxflex_final_state(loop)
    impls = {"jaxflex": final_state_quantity(loop, scale, lambda c: jx_final(c, loop.reference))}
    out: dict[str, Any] = {
        "quantity": "sum_i x_i(T) / max_t |x_i(t)|, w.r.t. the SMC gains (lam, k, eps)",
        "t_final": loop.t_final,
        "dt": loop.dt,
        "n_steps": loop.n_steps,
        "entries": [],
    }
    if baselines:
        why = diffrax_loop.missing()
        if why is None:
            impls["diffrax RK4"] = final_state_quantity(loop, scale, diffrax_loop.final_state(diffrax_loop.rk4(loop)))
        else:
            out["diffrax_note"] = f"diffrax entries skipped: {why}"
    results = {}
    for name, quantity in impls.items():
        kind = "jaxflex" if name == "jaxflex" else "baseline"
        forward = jax.jit(quantity)
        vg = jax.jit(jax.value_and_grad(quantity))
        c, value = compile_time(lambda f=forward: f(gains))
        out["entries"].append(
            _entry(
                f"final-state quantity, {name}: forward",
                time_call(lambda f=forward: f(gains), sizes.repeats),
                kind,
                compile_s=c,
            )
        )
        c, (v, g) = compile_time(lambda f=vg: f(gains))
        adjoint = "" if name == "jaxflex" else " (RecursiveCheckpointAdjoint)"
        out["entries"].append(
            _entry(
                f"final-state quantity, {name}: value_and_grad{adjoint}",
                time_call(lambda f=vg: f(gains), sizes.repeats),
                kind,
                compile_s=c,
            )
        )
        flat = np.concatenate([np.ravel(np.asarray(a)) for a in jax.tree_util.tree_leaves(g)])
        results[name] = (float(value), float(v), flat)
    value, v, grad = results["jaxflex"]
    out["value"] = value
    out["gradient"] = grad.tolist()
    out["value_disagreement"] = abs(v - value) / max(abs(value), 1e-300)
    if "diffrax RK4" in results:
        d_value, _, d_grad = results["diffrax RK4"]
        out["diffrax_value_disagreement"] = abs(d_value - value) / max(abs(value), 1e-300)
        out["diffrax_gradient_disagreement"] = float(
            np.max(np.abs(d_grad - grad)) / max(float(np.max(np.abs(grad))), 1e-300)
        )
    return out


def row_monte_carlo(sizes: Sizes) -> dict[str, Any]:
    """Row 4: ``tuning.monte_carlo`` with per-sample model builds, checked against direct simulations."""
    import tuning

    problem = _problem(sizes.mc_t_final)
    controller = problem.controller
    samples = tuning.sample(jax.random.key(0), sizes.mc_samples)
    n_elements = int(problem.model.nodal.shape[0]) // 2 - 1  # nodal holds 2 dofs per node
    n_modes = problem.model.n_modes

    def study():
        # One device, the CLI's default: the row is the per-trajectory rate of one program. Sharded
        # over several CPU devices the study gives the same numbers to the bit
        # (tests/test_montecarlo_sharding.py); row 2 measures what sharding buys.
        return tuning.monte_carlo(controller, samples, problem, progress=False, devices=1)

    t_first = time.perf_counter()
    result = study()
    t_first = time.perf_counter() - t_first
    timing = time_call(study, sizes.mc_repeats, warmup=0)
    builds = jax.jit(jax.vmap(lambda p: jf.build_model(p, n_elements, n_modes)))
    c_build, _ = compile_time(lambda: builds(samples.params))
    t_build = time_call(lambda: builds(samples.params), sizes.repeats)

    # Three samples re-run through jaxflex.simulate on their own built plant.
    worst = 0.0
    checked = sorted({0, sizes.mc_samples // 2, sizes.mc_samples - 1})
    for i in checked:
        params_i = jax.tree_util.tree_map(lambda a, i=i: a[i], samples.params)
        plant = jf.build_model(params_i, n_elements, n_modes)
        traj = jf.simulate(
            plant,
            controller,
            problem.reference,
            t_final=problem.t_final,
            dt=problem.dt,
            u_limit=problem.limits if problem.saturate else None,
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
    """Row 5: ``jaxflex tune`` end to end, as a user runs it: a fresh process with an empty
    compile cache of its own (``JAXFLEX_CACHE_DIR``: the user's cache neither helps nor grows),
    then a second process of the same job that loads the compiled programs from it.

    The wall time includes the interpreter start, the imports, the compilations, the
    iterations, the re-simulation of the initial and tuned gains and the plots. Iterations,
    simulations and the costs come from the first run's ``summary.json`` and ``history.json``;
    where each run's time went, from their ``summary.json``'s ``timing_s`` (the rest of the
    wall time is the interpreter's start and the imports).
    """
    import json
    import tempfile

    work = pathlib.Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=work, prefix="tune-") as tmp:
        cmd = [sys.executable, "-m", "jaxflex.cli", "tune", "--out", tmp, "--quiet", "--overwrite"]  # run twice
        if sizes.tune_t_final is not None:
            config = pathlib.Path(tmp) / "bench.toml"
            fit = _slew_fitting(sizes.tune_t_final)
            config.write_text(f"[problem]\nt_final = {fit['t_final']!r}\nduration_s = {fit['duration_s']!r}\n")
            cmd += ["--config", str(config)]
        if sizes.tune_iterations is not None:
            cmd += ["--iterations", str(sizes.tune_iterations)]
        env = {**os.environ, "JAXFLEX_CACHE_DIR": str(pathlib.Path(tmp) / "xla-cache")}
        walls, timings = [], []
        for _ in range(2):  # the first run fills the cache, the second loads from it
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            walls.append(time.perf_counter() - t0)
            if proc.returncode != 0:
                raise RuntimeError(
                    f"bench: {' '.join(cmd[2:])} failed (exit {proc.returncode}): {proc.stderr.strip()[-2000:]}"
                )
            written = json.loads((pathlib.Path(tmp) / "summary.json").read_text())
            timings.append(written["timing_s"])
            if len(walls) == 1:
                summary = written
                history = json.loads((pathlib.Path(tmp) / "history.json").read_text())
        wall, wall_cached = walls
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
        "wall_cached_s": wall_cached,
        "tune_reported_wall_s": float(summary["wall_time_s"]),
        "iterations": iterations,
        "simulations": int(history["n_simulations"]),
        "rejected_steps": int(history["n_rejected"]),
        "compilations": int(history["compilations"]),
        "stopped": history["stopped"],
        "initial_cost": costs[0] if costs else None,
        "best_cost": min(costs) if costs else None,
        # The steps after the first (rejected ones and checkpoint writes included), in the run from
        # the cache (compilation is in the first step); None with fewer than two steps.
        "per_iteration_s": timings[1]["steps"] / (timings[1]["n_steps"] - 1) if timings[1]["n_steps"] > 1 else None,
        "timing_s": timings[0],
        "timing_cached_s": timings[1],
    }


# --------------------------------------------------------------------------------------
# The run, the table and the command line

ROWS = ("single", "batch", "gradient", "monte_carlo", "tune", "precision")


def _by_name(entries: list[dict], prefix: str) -> dict | None:
    return next((e for e in entries if e["name"].startswith(prefix)), None)


def _target(text: str, measured: float | None, met: bool) -> dict[str, Any]:
    return {"target": text, "measured": measured, "met": bool(met)}


def evaluate_targets(rows: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets (``TARGETS``) against the measured ratios: one record per target and entry.

    Row 1: jaxflex jit / the numba loop, and jaxflex / diffrax RK4 at the same dt. Row 2 (batches of
    at least ``TARGET_BATCH``): each jaxflex vmap entry / numba prange; every batch with diffrax entries:
    jaxflex vmap (one device) / diffrax RK4 vmap. Row 3: value_and_grad / forward of the tuning cost
    and of the final-state quantity, and jaxflex / diffrax value_and_grad. Precision: solve_ivp (RK45,
    DOP853) / jaxflex and diffrax Tsit5 / jaxflex at each stated accuracy (interpolated times).
    """
    out = []
    single = rows.get("single")
    if single:
        jx = _by_name(single["entries"], "jaxflex jit, final state")
        nb = _by_name(single["entries"], "numba RK4 loop")
        dfx = _by_name(single["entries"], "diffrax RK4")
        if jx and nb:
            r = jx["median_s"] / nb["median_s"]
            lim = TARGETS["single_vs_numba"]
            out.append(_target(f"row 1: jaxflex jit / numba loop time <= {lim:g}", r, r <= lim))
        if jx and dfx:
            r = jx["median_s"] / dfx["median_s"]
            lim = TARGETS["jaxflex_vs_diffrax"]
            out.append(_target(f"row 1: jaxflex jit / diffrax RK4 (same dt) time < {lim:g}", r, r < lim))
    for batch in (rows.get("batch") or {}).get("batches", []):
        nb = _by_name(batch["entries"], "numba RK4 loop, prange")
        lim = TARGETS["batch_vs_numba_prange"]
        if nb and batch["batch"] >= TARGET_BATCH:
            for prefix in (
                "jaxflex vmap, one device",
                "jaxflex vmap, sharded",
                "jaxflex simulate_batch (state-major), one device",
                "jaxflex simulate_batch (state-major), sharded",
            ):
                jx = _by_name(batch["entries"], prefix)
                if jx:
                    r = jx["median_s"] / nb["median_s"]
                    out.append(
                        _target(f"row 2 (batch {batch['batch']}): {jx['name']} / numba prange <= {lim:g}", r, r <= lim)
                    )
        dfx = _by_name(batch["entries"], "diffrax RK4")
        jx = _by_name(batch["entries"], "jaxflex vmap, one device")
        if dfx and jx:
            r = jx["median_s"] / dfx["median_s"]
            lim = TARGETS["jaxflex_vs_diffrax"]
            out.append(
                _target(
                    f"row 2 (batch {batch['batch']}): jaxflex vmap / diffrax RK4 vmap (one device) < {lim:g}",
                    r,
                    r < lim,
                )
            )
    grad = rows.get("gradient")
    if grad:
        lim = TARGETS["grad_vs_forward"]
        for job, label in ((grad, "default job"), (grad.get("paper_job"), "paper's job")):
            if not job:
                continue
            vg = _by_name(job["entries"], "value_and_grad")
            fwd = _by_name(job["entries"], "forward simulation")
            r = vg["median_s"] / fwd["median_s"]
            out.append(
                _target(
                    f"row 3 ({label}): value_and_grad ({job.get('tuner_gradient', 'reverse')} mode, the tuner's) / "
                    f"forward simulation <= {lim:g}",
                    r,
                    r <= lim,
                )
            )
        pair = grad.get("like_for_like")
        if pair:
            jx_g = _by_name(pair["entries"], "final-state quantity, jaxflex: value_and_grad")
            dfx_g = _by_name(pair["entries"], "final-state quantity, diffrax RK4: value_and_grad")
            if dfx_g:
                r = jx_g["median_s"] / dfx_g["median_s"]
                lim = TARGETS["jaxflex_vs_diffrax"]
                out.append(
                    _target(f"row 3 (final-state quantity): jaxflex / diffrax RK4 value_and_grad < {lim:g}", r, r < lim)
                )
    prec = rows.get("precision")
    if prec:
        from benchmarks import work_precision as wp

        for rec in prec["equal_accuracy"]:
            acc = rec["accuracy"]
            for name in (wp.RK45, wp.DOP853):
                if name in rec["ratio_to_jaxflex"]:
                    r = rec["ratio_to_jaxflex"][name]
                    lim = TARGETS["solve_ivp_equal_accuracy"]
                    out.append(
                        _target(
                            f"precision (max error {acc:g}): {name} / jaxflex time >= {lim:g} (goal)",
                            r,
                            r is not None and r >= lim,
                        )
                    )
            if wp.DIFFRAX_TSIT5 in rec["ratio_to_jaxflex"]:
                r = rec["ratio_to_jaxflex"][wp.DIFFRAX_TSIT5]
                lim = TARGETS["jaxflex_vs_diffrax"]
                out.append(
                    _target(
                        f"precision (max error {acc:g}): {wp.DIFFRAX_TSIT5} / jaxflex time > {lim:g}",
                        r,
                        r is not None and r > lim,
                    )
                )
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
        for job, label in ((grad, "default job"), (grad.get("paper_job"), "paper's job")):
            if not job:
                continue
            add(f"row 3 ({label}) cost value: value_and_grad vs forward", job["value_disagreement"], 1e-12)
            add(f"row 3 ({label}) gradient: AD vs central differences", job["gradient_disagreement"], GRADIENT_RTOL)
            if "mode_disagreement" in job:
                add(f"row 3 ({label}) gradient: forward vs reverse mode", job["mode_disagreement"], 1e-10)
        pair = grad.get("like_for_like")
        if pair:
            add("row 3 final-state quantity: value_and_grad vs forward", pair["value_disagreement"], 1e-12)
            if "diffrax_gradient_disagreement" in pair:
                add(
                    "row 3 final-state quantity: diffrax RK4 vs jaxflex value",
                    pair["diffrax_value_disagreement"],
                    DIFFRAX_GRADIENT_RTOL,
                )
                add(
                    "row 3 final-state quantity: diffrax RK4 vs jaxflex gradient",
                    pair["diffrax_gradient_disagreement"],
                    DIFFRAX_GRADIENT_RTOL,
                )
    mc = rows.get("monte_carlo")
    if mc:
        add(
            f"row 4 peak voltages and modal tips of samples {mc['checked_samples']} vs jaxflex.simulate",
            mc["disagreement"],
            AGREEMENT_RTOL,
        )
    prec = rows.get("precision")
    if prec and prec["reference"].get("check"):
        c = prec["reference"]["check"]
        add(f"precision reference vs {c['simulator']} (max relative error in y)", c["disagreement"], c["tolerance"])
    return checks


def row_precision(sizes: Sizes, baselines: bool, out_dir: str | os.PathLike | None, log: Callable) -> dict[str, Any]:
    """Row 6: the work-precision study (``benchmarks.work_precision``) and its plot in ``out_dir``."""
    from benchmarks import work_precision as wp

    settings = wp.Settings.quick() if sizes.precision_sweep == "quick" else wp.Settings.full()
    t_final = sizes.t_final if sizes.precision_t_final is None else sizes.precision_t_final
    result = wp.run(paper_loop(t_final, sizes.dt), settings, baselines=baselines, log=log)
    result["settings"] = dataclasses.asdict(settings)
    if out_dir is not None:
        result["plot"] = str(wp.plot(result, pathlib.Path(out_dir) / "work_precision.png"))
    return result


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
        "gradient": lambda: row_gradient(sizes, paper_loop(sizes.grad_pair_t_final, sizes.dt), baselines),
        "monte_carlo": lambda: row_monte_carlo(sizes),
        "tune": lambda: row_tune(sizes, out_dir if out_dir is not None else "."),
        "precision": lambda: row_precision(sizes, baselines, out_dir, log),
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


def _tune_lines(r: dict[str, Any]) -> list[str]:
    """Row 5's lines: the two runs' wall times and counts, then where each run's time went."""
    per = _fmt_time(r["per_iteration_s"]) if r.get("per_iteration_s") else "-"
    lines = [
        f"5    {r['command']}: {_fmt_time(r['wall_s'])} wall (empty compile cache; from the cache "
        f"{_fmt_time(r['wall_cached_s']) if 'wall_cached_s' in r else '-'}), {r['iterations']} iterations, "
        f"{r['simulations']} simulations ({per} per iteration after the first), "
        f"cost {r['initial_cost']:.4g} -> {r['best_cost']:.4g}"
    ]
    for label, key, wall in (
        ("empty cache", "timing_s", "wall_s"),
        ("from the cache", "timing_cached_s", "wall_cached_s"),
    ):
        if key in r:
            t = r[key]
            rest = r[wall] - sum(v for k, v in t.items() if k != "n_steps")
            lines.append(
                f"       {label}: start, imports and exit {_fmt_time(rest)}, setup {_fmt_time(t['setup'])}, "
                f"first step {_fmt_time(t['first_step'])}, {max(t['n_steps'] - 1, 0)} more "
                f"{_fmt_time(t['steps'])}, summaries {_fmt_time(t['summaries'])}, plots and files "
                f"{_fmt_time(t['outputs'])}"
            )
    return lines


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
        if r.get("diffrax_note"):
            lines.append(f"     note: {r['diffrax_note']}")
    for b in (rows.get("batch") or {}).get("batches", []):
        base = _by_name(b["entries"], "jaxflex vmap, one device")["median_s"]
        for e in b["entries"]:
            e = {**e, "name": f"[{b['batch']}] {e['name']}"}
            line("2", e, f"{e['ns_per_trajectory_step']:.1f} ns/tr", f"{e['median_s'] / base:.2f}x", e["disagreement"])
    for key in ("note", "diffrax_note"):
        if (rows.get("batch") or {}).get(key):
            lines.append(f"     note: {rows['batch'][key]}")
    if "gradient" in rows:
        r = rows["gradient"]
        for job, prefix in ((r, ""), (r.get("paper_job"), "paper's job: ")):
            if not job:
                continue
            base = _by_name(job["entries"], "forward simulation")["median_s"]
            for e in job["entries"]:
                e = {**e, "name": prefix + e["name"]}
                line("3", e, f"{e['median_s'] / job['n_steps'] * 1e9:.0f} ns", f"{e['median_s'] / base:.2f}x")
            mode = f", forward vs reverse {job['mode_disagreement']:.1e}" if "mode_disagreement" in job else ""
            lines.append(
                f"     {prefix or 'default job: '}gradient vs central differences: {job['gradient_disagreement']:.1e} "
                f"relative{mode} ({job['n_params']} parameters, {job['n_steps']} steps)"
            )
        pair = r.get("like_for_like")
        if pair:
            base = _by_name(pair["entries"], "final-state quantity, jaxflex: forward")["median_s"]
            for e in pair["entries"]:
                line("3", e, f"{e['median_s'] / pair['n_steps'] * 1e9:.0f} ns", f"{e['median_s'] / base:.2f}x")
            agree = (
                f"; diffrax RK4 vs jaxflex: value {pair['diffrax_value_disagreement']:.1e}, gradient "
                f"{pair['diffrax_gradient_disagreement']:.1e} relative"
                if "diffrax_gradient_disagreement" in pair
                else f"; {pair.get('diffrax_note', '')}"
            )
            lines.append(f"     final-state quantity: {pair['quantity']}, {pair['n_steps']} steps{agree}")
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
        lines.extend(_tune_lines(rows["tune"]))
    if "precision" in rows:
        from benchmarks import work_precision

        lines.extend(work_precision.format_lines(rows["precision"]))
    lines.append("")
    lines.append("ratio: time / the row's first jaxflex entry; per step: ns per (trajectory-)step; agree: relative")
    lines.append("disagreement of the final state with the row's jaxflex reference (per state, to its peak |x_i|).")
    for t in results["targets"]:
        measured = "not reached by the sweep" if t["measured"] is None else f"{t['measured']:.3g}"
        lines.append(f"target {'met   ' if t['met'] else 'MISSED'} {t['target']}: measured {measured}")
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
        if jax.device_count() == n:
            return None
        return f"could not set {n} CPU devices ({exc}); using {jax.device_count()}"
    if jax.device_count() != n:
        return f"asked for {n} CPU devices, JAX sees {jax.device_count()}"
    return None


# --------------------------------------------------------------------------------------
# Before / after


COMPARE_TOLERANCE = 0.10
"""A jaxflex entry whose median is more than this fraction slower than the old one is flagged."""


def _flat_entries(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Every timed entry of a results dict as (row, batch, name, kind, median_s); old files lack ``kind``."""
    rows = results.get("rows", {})
    out = []

    def add(row, e, batch=None):
        out.append(
            {
                "row": row,
                "batch": batch,
                "name": e["name"],
                "kind": e.get("kind"),
                "median_s": float(e["median_s"]),
                "min_s": float(e.get("min_s", e["median_s"])),
            }
        )

    for e in (rows.get("single") or {}).get("entries", []):
        add("single", e)
    for b in (rows.get("batch") or {}).get("batches", []):
        for e in b["entries"]:
            add("batch", e, int(b["batch"]))
    gradient = rows.get("gradient") or {}
    if gradient and "job" not in gradient:
        # A run from before row 3 timed two jobs: its row 3 is the paper's job in reverse mode.
        gradient = {"paper_job": {**gradient, "entries": [_legacy_paper_entry(e) for e in gradient["entries"]]}}
    for e in gradient.get("entries", []):
        add("gradient", e)
    for e in (rows.get("monte_carlo") or {}).get("entries", []):
        add("monte_carlo", e)
    paper = gradient.get("paper_job") or {}
    for e in paper.get("entries", []):
        add("gradient", {**e, "name": f"paper's job (T = {paper.get('t_final', 0):g} s): " + e["name"]})
    for e in ((rows.get("gradient") or {}).get("like_for_like") or {}).get("entries", []):
        add("gradient", e)
    tune = rows.get("tune")
    if tune:  # the horizon names the job: `jaxflex tune`'s default job has changed between versions
        name = f"{tune['command']} (T = {tune['t_final']:g} s, dt = {tune['dt']:g} s)"
        add("tune", {"name": name, "kind": "jaxflex", "median_s": tune["wall_s"]})
    return out


_LEGACY_PAPER_NAMES = {"value_and_grad of the cost": "value_and_grad of the cost, reverse mode (the tuner's)"}
"""Row 3 entry names of runs from before the row timed both tuning jobs and both gradient modes."""


def _legacy_paper_entry(e: dict[str, Any]) -> dict[str, Any]:
    return {**e, "name": _LEGACY_PAPER_NAMES.get(e["name"], e["name"])}


def _plain(value: Any) -> Any:
    """``value`` as it reads back from JSON (tuples become lists)."""
    import json

    return json.loads(json.dumps(value))


def _sizes_match(old: Any, new: Any) -> bool:
    """Whether two runs' sizes agree on every setting both record (a later bench records settings of
    rows an earlier one did not have)."""
    old, new = _plain(old) or {}, _plain(new) or {}
    shared = old.keys() & new.keys()
    return bool(shared) and all(old[key] == new[key] for key in shared)


def compare_results(old: dict[str, Any], new: dict[str, Any], tolerance: float = COMPARE_TOLERANCE) -> dict[str, Any]:
    """Match the entries of two runs by row, batch size and name; ratio = new median / old median
    (``min_ratio``: the same of the fastest runs, less sensitive to a load spike).

    Returns a JSON-ready dict: ``entries`` (matched, in the new run's order), ``only_old`` and
    ``only_new`` (unmatched entries), ``slower`` (the jaxflex entries more than ``tolerance``
    slower), ``max_jaxflex_ratio``, ``baseline_ratio_range`` (min and max new/old of the other
    libraries' entries: the noise of the pair where their code is the same in both runs),
    ``baseline_code_same`` (the benchmark code's fingerprints equal; ``None``: a run did not record
    one), ``baseline_versions_changed`` (``"numba 0.60.0 -> 0.61.0"``, ... for the baselines'
    libraries), ``sizes_match`` and the old run's date, machine load and wall.
    """
    old_entries = {(e["row"], e["batch"], e["name"]): e for e in _flat_entries(old)}
    matched, only_new = [], []
    for e in _flat_entries(new):
        key = (e["row"], e["batch"], e["name"])
        o = old_entries.pop(key, None)
        if o is None:
            only_new.append(e)
            continue
        new_median, new_min = e.pop("median_s"), e.pop("min_s")
        matched.append(
            {
                **e,
                "old_median_s": o["median_s"],
                "new_median_s": new_median,
                "ratio": new_median / o["median_s"] if o["median_s"] > 0 else math.inf,
                "old_min_s": o["min_s"],
                "new_min_s": new_min,
                "min_ratio": new_min / o["min_s"] if o["min_s"] > 0 else math.inf,
            }
        )
    jaxflex_ratios = [m["ratio"] for m in matched if m["kind"] == "jaxflex"]
    # Other libraries' loops run the same code before and after: their spread is the noise of the pair.
    control = [m["ratio"] for m in matched if m["kind"] == "baseline"]
    old_machine = old.get("machine", {})
    new_machine = new.get("machine", {})
    sha = (old_machine.get("benchmarks_sha256"), new_machine.get("benchmarks_sha256"))
    old_v, new_v = old_machine.get("versions") or {}, new_machine.get("versions") or {}
    changed = [
        f"{name} {old_v[name]} -> {new_v[name]}"
        for name in BASELINE_LIBRARIES
        if name in old_v and name in new_v and old_v[name] != new_v[name]
    ]
    return {
        "old_date": old.get("date"),
        "old_load_average": [old.get("load_average_start"), old.get("load_average_end")],
        "old_wall_s": old.get("wall_s"),
        "old_cpu": old_machine.get("cpu"),
        "sizes_match": _sizes_match(old.get("sizes"), new.get("sizes")),
        "tolerance": tolerance,
        "entries": matched,
        "only_old": list(old_entries.values()),
        "only_new": only_new,
        "max_jaxflex_ratio": max(jaxflex_ratios) if jaxflex_ratios else None,
        "baseline_ratio_range": [min(control), max(control)] if control else None,
        "baseline_code_same": None if None in sha else sha[0] == sha[1],
        "baseline_versions_changed": changed,
        "slower": [m for m in matched if m["kind"] == "jaxflex" and m["ratio"] > 1.0 + tolerance],
    }


def format_comparison(comparison: dict[str, Any]) -> str:
    """The matched entries with the old and new medians and new/old, then the verdict."""
    lines = []
    header = f"{'row':<12} {'implementation':<66} {'old':>10} {'new':>10} {'new/old':>8} {'min n/o':>8}"
    lines.append(header)
    lines.append("-" * len(header))
    for m in comparison["entries"]:
        row = m["row"] if m["batch"] is None else f"{m['row']} {m['batch']}"
        flag = " <-- slower" if m in comparison["slower"] else ""
        lines.append(
            f"{row:<12} {m['name'][:66]:<66} {_fmt_time(m['old_median_s']):>10} {_fmt_time(m['new_median_s']):>10} "
            f"{m['ratio']:>7.2f}x {m['min_ratio']:>7.2f}x{flag}"
        )
    for e in comparison["only_old"]:
        row = e["row"] if e["batch"] is None else f"{e['row']} {e['batch']}"
        lines.append(f"{row:<12} {e['name'][:66]:<66} {_fmt_time(e['median_s']):>10} {'(gone)':>10}")
    for e in comparison["only_new"]:
        row = e["row"] if e["batch"] is None else f"{e['row']} {e['batch']}"
        lines.append(f"{row:<12} {e['name'][:66]:<66} {'(new)':>10} {_fmt_time(e['median_s']):>10}")
    lines.append("")
    lines.append("old, new: medians; new/old: their ratio (judged); min n/o: the ratio of the fastest runs")
    load = comparison["old_load_average"]
    if all(v is not None for v in load):
        lines.append(f"old run: {comparison['old_date']}, load average {load[0][0]:.2f} -> {load[1][0]:.2f}")
    spread = comparison["baseline_ratio_range"]
    if spread:
        moved = f"the other libraries' loops moved by {spread[0]:.2f}x to {spread[1]:.2f}x"
        changes = list(comparison.get("baseline_versions_changed") or [])
        if comparison.get("baseline_code_same") is False:
            changes.insert(0, "the benchmark code (benchmarks/*.py)")
        if changes:
            lines.append(f"{moved}, but their code changed between the runs ({', '.join(changes)}): not only noise")
        elif comparison.get("baseline_code_same") is None:
            lines.append(f"{moved}: the noise of this pair if their code is the same (the old run has no fingerprint)")
        else:
            lines.append(f"{moved} (the same code in both runs): the noise of this pair")
    if not comparison["sizes_match"]:
        lines.append("warning: the two runs used different sizes (quick / full / custom): ratios are not comparable")
    tol = comparison["tolerance"]
    if comparison["slower"]:
        names = "; ".join(f"{m['name']} ({m['ratio']:.2f}x)" for m in comparison["slower"])
        lines.append(f"jaxflex entries more than {tol:.0%} slower than before: {names}")
    elif comparison["max_jaxflex_ratio"] is not None:
        worst = comparison["max_jaxflex_ratio"]
        lines.append(f"no jaxflex entry more than {tol:.0%} slower than before (largest new/old {worst:.2f}x)")
    return "\n".join(lines)


def comparison_markdown(comparison: dict[str, Any]) -> str:
    """The comparison as a Markdown table (for the README): before, after and after/before per entry."""
    lines = [
        "| Row | Implementation | Before (median) | After (median) | After/before | Fastest runs, after/before |",
        "|---|---|---:|---:|---:|---:|",
    ]
    number = {name: str(i + 1) for i, name in enumerate(ROWS)}
    for m in comparison["entries"]:
        row = number.get(m["row"], m["row"])
        name = m["name"] if m["batch"] is None else f"B = {m['batch']}: {m['name']}"
        lines.append(
            f"| {row} | {name} | {_fmt_time(m['old_median_s'])} | {_fmt_time(m['new_median_s'])} | "
            f"{m['ratio']:.2f}× | {m['min_ratio']:.2f}× |"
        )
    for e in comparison["only_old"]:
        name = e["name"] if e["batch"] is None else f"B = {e['batch']}: {e['name']}"
        lines.append(f"| {number.get(e['row'], e['row'])} | {name} | {_fmt_time(e['median_s'])} | removed | | |")
    for e in comparison["only_new"]:
        name = e["name"] if e["batch"] is None else f"B = {e['batch']}: {e['name']}"
        lines.append(f"| {number.get(e['row'], e['row'])} | {name} | new | {_fmt_time(e['median_s'])} | | |")
    return "\n".join(lines) + "\n"


def _load_results(path: str | os.PathLike) -> dict[str, Any]:
    import jaxflex as jf

    path = pathlib.Path(path)
    try:  # a regular file, bounded, no duplicate key
        data = jf.io.read_json(path, f"--compare {path}")
    except ValueError as exc:
        raise ValueError(f"bench: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("rows"), dict):
        raise ValueError(f"bench: --compare {path} is not a bench.json (no 'rows')")
    return data


def _run_cli(args: argparse.Namespace) -> int:
    old = _load_results(args.compare) if args.compare else None  # before the long run
    note = _configure_cpu_devices(args.cpu_devices)  # 0 is refused by the option's type
    if note:
        print(f"bench: {note}", file=sys.stderr)
    sizes = Sizes.quick() if args.quick else Sizes.full()
    rows = ROWS if args.rows is None else tuple(r.strip() for r in args.rows.split(","))
    results = run_benchmarks(sizes, args.out, baselines=not args.no_baselines, rows=rows)
    print(format_table(results))
    if old is not None:
        results["comparison"] = {"old_file": str(args.compare), **compare_results(old, results)}
        jf.io.atomic_write_json(pathlib.Path(args.out) / "bench.json", results)
        print()
        print(f"against {args.compare}:")
        print(format_comparison(results["comparison"]))
        jf.io.atomic_write_text(pathlib.Path(args.out) / "comparison.md", comparison_markdown(results["comparison"]))
        print(f"wrote {pathlib.Path(args.out) / 'comparison.md'}")
    print(f"wrote {pathlib.Path(args.out) / 'bench.json'}")
    if not results["all_agree"]:
        print("bench: error: the implementations disagree (see 'agreement' in bench.json)", file=sys.stderr)
        return 1
    return 0


def register(subparsers: Any) -> None:
    """Add the ``bench`` subcommand to the ``jaxflex`` command line."""
    p = subparsers.add_parser(
        "bench",
        help="time jaxflex against scipy, python-control, numba and diffrax, the gradient, tuning and "
        "work-precision rows",
    )
    p.add_argument("--quick", action="store_true", help="smaller batches and horizons (a few minutes at most)")
    p.add_argument("--out", default="bench", help="output folder for bench.json (default ./bench)")
    p.add_argument(
        "--no-baselines",
        action="store_true",
        help="jaxflex rows only (no scipy, numba, python-control or diffrax needed)",
    )
    p.add_argument(
        "--rows",
        default=None,
        help=f"comma-separated subset of {','.join(ROWS)} (default: all; precision = the work-precision study)",
    )
    p.add_argument(
        "--compare",
        default=None,
        metavar="OLD_BENCH_JSON",
        help="an earlier run's bench.json: add its medians and new/old per entry (matched by name) to the output",
    )
    p.add_argument(
        "--cpu-devices",
        type=positive_int,
        default=os.cpu_count() or 1,
        help="CPU devices JAX splits a batch over (default: the core count; 1 = one device)",
    )
    p.set_defaults(func=_run_cli)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m benchmarks.bench [options]``: the ``bench`` subcommand alone."""
    parser = argparse.ArgumentParser(prog="jaxflex")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bench", *(sys.argv[1:] if argv is None else argv)])
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"jaxflex bench: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
