"""Work against precision: every simulator of the benchmarks at equal accuracy.

``jaxflex bench --rows precision`` sweeps each simulator's setting on the paper's closed loop
(2 s, the row-1 scenario) and measures its time and its error:

* fixed step (dt): jaxflex (``jf.simulate`` under ``jit``, ``save_every`` on the output grid), the
  numba RK4 loop, diffrax with the classical RK4 (``ConstantStepSize``);
* adaptive (rtol, with atol_i = rtol * max_t |x_ref,i(t)| per state): scipy ``solve_ivp`` RK45 and
  DOP853 (``t_eval`` on the output grid), python-control ``input_output_response`` (RK45), diffrax
  ``Tsit5`` with a ``PIDController`` (``SaveAt(ts=...)``).

Error: the outputs y = C x (every component) on a 2 ms grid against a reference, each component
relative to its peak over the run: max_{t, i} |y_i(t) - y_ref,i(t)| / max_t |y_ref,i(t)|. The
reference is jaxflex's RK4 at dt = 1e-6 (2 000 000 steps); DOP853 at rtol 1e-13 checks it.

A point's time is the fastest of its timed runs (the machine may be shared: the fastest run is the
least disturbed; the medians are in bench.json too). Each simulator's time at a stated accuracy is
interpolated in log-log between the two sweep points whose errors bracket it (capped at the cheapest
point that reaches it); the cheapest measured point that reaches the accuracy is reported too. A
fixed step dt is only swept where ``jf.max_stable_dt`` allows it: explicit RK4 is unstable beyond
dt * |mu| = 2.78, and the switching layer (k/eps = 1000 1/s) puts that limit at 2.78 ms, whatever
the accuracy asked. The adaptive solvers meet the same wall: their steps stay near their own
stability limit on the settled part of the run, whatever the tolerance.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import pathlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf
from benchmarks import bench, diffrax_loop, numba_rk4

GRID_DT = 2e-3
"""Spacing of the output grid [s] on which the errors are measured (every fixed dt divides it)."""

REFERENCE_DT = 1e-6
"""RK4 step of the reference run [s]."""

CHECK_RTOL = 1e-13
"""rtol of the DOP853 run that checks the reference."""

REFERENCE_TOLERANCE = 1e-10
"""Largest disagreement accepted between the reference and its DOP853 check."""

ACCURACIES = (1e-6, 1e-8)
"""The accuracies (max relative error in y) at which the simulators' times are compared."""

JAXFLEX = "jaxflex RK4 (jf.simulate, jit)"
NUMBA = "numba RK4 loop"
RK45 = "scipy solve_ivp RK45"
DOP853 = "scipy solve_ivp DOP853"
CONTROL = "python-control input_output_response (RK45)"
DIFFRAX_RK4 = "diffrax RK4 (ConstantStepSize)"
DIFFRAX_TSIT5 = "diffrax Tsit5 (PIDController)"


@dataclasses.dataclass(frozen=True)
class Settings:
    """The sweeps: fixed steps [s], tolerances, python-control's (slow) tolerances, and the timed runs
    per point of the compiled simulators (``repeats``: many, each takes milliseconds and the fastest
    counts) and of the Python ones (``slow_repeats``: scipy, python-control)."""

    dts: tuple[float, ...]
    rtols: tuple[float, ...]
    control_rtols: tuple[float, ...]
    repeats: int
    slow_repeats: int

    @classmethod
    def full(cls) -> Settings:
        return cls(
            dts=(4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4, 6.25e-5, 3.125e-5),
            rtols=(1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11, 1e-12),
            control_rtols=(1e-3, 1e-5, 1e-7, 1e-9, 1e-11),
            repeats=21,
            slow_repeats=3,
        )

    @classmethod
    def quick(cls) -> Settings:
        return cls(
            dts=(4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4),
            rtols=(1e-3, 1e-5, 1e-6, 1e-7, 1e-9, 1e-11),
            control_rtols=(1e-4, 1e-7, 1e-10),
            repeats=15,
            slow_repeats=2,
        )


# --------------------------------------------------------------------------------------
# Reference and error


@dataclasses.dataclass(frozen=True)
class Reference:
    """The reference outputs on the grid and the scales of the error and of the tolerances."""

    t: np.ndarray
    y: np.ndarray
    y_peak: np.ndarray
    x_scale: np.ndarray
    C: np.ndarray
    info: dict[str, Any]


def grid(t_final: float) -> np.ndarray:
    n = round(t_final / GRID_DT)
    return np.linspace(0.0, n * GRID_DT, n + 1)


def output_error(y: Any, ref: Reference) -> float:
    """max over the grid and the outputs of |y - y_ref| / (the output's peak |y_ref|)."""
    y = np.asarray(y, dtype=float)
    if y.shape != ref.y.shape or not np.all(np.isfinite(y)):
        return math.inf
    return float(np.max(np.abs(y - ref.y) / ref.y_peak))


def _every(dt: float) -> int | None:
    every = round(GRID_DT / dt)
    return every if every >= 1 and abs(every * dt - GRID_DT) <= 1e-9 * GRID_DT else None


def jaxflex_outputs(loop: bench.Loop, dt: float, t_final: float) -> Callable:
    """jit: (controller, reference) -> y on the grid, by ``jf.simulate(..., save_every=GRID_DT / dt)``."""
    every = _every(dt)

    def run(controller, reference):
        return jf.simulate(
            loop.model, controller, reference, t_final=t_final, dt=dt, u_limit=loop.u_limit, save_every=every
        ).y

    return jax.jit(run)


def reference(loop: bench.Loop, *, check: bool = True) -> Reference:
    """jaxflex RK4 at ``REFERENCE_DT``, checked against DOP853 at rtol ``CHECK_RTOL`` (when scipy is there)."""
    t = grid(loop.t_final)
    every = round(GRID_DT / REFERENCE_DT)
    run = jax.jit(
        lambda c, r: jf.simulate(
            loop.model, c, r, t_final=loop.t_final, dt=REFERENCE_DT, u_limit=loop.u_limit, save_every=every
        )
    )
    t0 = time.perf_counter()
    traj = jax.block_until_ready(run(loop.controller, loop.reference))
    wall = time.perf_counter() - t0
    y, x = np.asarray(traj.y), np.asarray(traj.x)
    y_peak = np.max(np.abs(y), axis=0)
    x_scale = np.max(np.abs(x), axis=0)
    C = np.asarray(loop.model.C)
    info: dict[str, Any] = {
        "simulator": f"jaxflex RK4 at dt = {REFERENCE_DT:g} s",
        "n_steps": round(loop.t_final / REFERENCE_DT),
        "wall_s": wall,
        "grid_points": int(t.size),
    }
    ref = Reference(t, y, np.where(y_peak > 0, y_peak, 1.0), np.where(x_scale > 0, x_scale, 1.0), C, info)
    if check and not bench._missing("scipy"):
        y_check, stats = _solve_ivp_outputs(loop, ref, "DOP853", CHECK_RTOL)
        info["check"] = {
            "simulator": f"scipy solve_ivp DOP853 at rtol {CHECK_RTOL:g}",
            "disagreement": output_error(y_check, ref),
            "tolerance": REFERENCE_TOLERANCE,
            **stats,
        }
    elif check:
        info["check"] = None
        info["check_note"] = "scipy is not installed: the reference is not checked"
    return ref


# --------------------------------------------------------------------------------------
# The simulators' sweeps


def _point(setting: float, timing: dict[str, Any], y: Any, ref: Reference, **extra: Any) -> dict[str, Any]:
    """One sweep point; ``time_s`` (what the study compares) is the fastest of the timed runs."""
    return {"setting": setting, "time_s": timing["min_s"], **timing, "max_error": output_error(y, ref), **extra}


def _stable_dts(loop: bench.Loop, dts: Sequence[float]) -> tuple[list[float], list[dict[str, Any]], float]:
    limit = jf.max_stable_dt(loop.model, loop.controller, loop.u_limit)
    keep, refused = [], []
    for dt in dts:
        if dt > limit:
            refused.append(
                {"setting": dt, "reason": f"beyond RK4's stability limit (jf.max_stable_dt = {limit:.3g} s)"}
            )
        elif _every(dt) is None or abs(loop.t_final / dt - round(loop.t_final / dt)) > 1e-9 * loop.t_final / dt:
            refused.append({"setting": dt, "reason": f"does not divide the {GRID_DT:g} s output grid"})
        else:
            keep.append(dt)
    return keep, refused, limit


def sweep_jaxflex(loop: bench.Loop, ref: Reference, s: Settings, dts: Sequence[float]) -> list[dict[str, Any]]:
    points = []
    for dt in dts:
        run = jaxflex_outputs(loop, dt, loop.t_final)
        c, y = bench.compile_time(lambda run=run: run(loop.controller, loop.reference))
        timing = bench.time_call(lambda run=run: run(loop.controller, loop.reference), s.repeats, warmup=0)
        points.append(_point(dt, timing, y, ref, compile_s=c, n_steps=round(loop.t_final / dt)))
    return points


def sweep_numba(loop: bench.Loop, ref: Reference, s: Settings, dts: Sequence[float]) -> list[dict[str, Any]]:
    nx, nu, ny = loop.A.shape[0], loop.B.shape[1], loop.C.shape[0]
    kern = numba_rk4.kernels(nx, nu, ny)
    args = bench._numba_args(loop)
    C_T = np.ascontiguousarray(ref.C.T)
    points = []
    for dt in dts:
        n, every = round(loop.t_final / dt), _every(dt)

        def run(dt=dt, n=n, every=every):
            return kern.rk4_store(*args, dt, n, every) @ C_T

        c, y = bench.compile_time(run)
        timing = bench.time_call(run, s.repeats, warmup=0)
        points.append(_point(dt, timing, y, ref, compile_s=c, n_steps=n))
    return points


def _solve_ivp_outputs(loop: bench.Loop, ref: Reference, method: str, rtol: float) -> tuple[np.ndarray, dict]:
    from scipy.integrate import solve_ivp

    rhs = bench.numpy_rhs(loop)
    sol = solve_ivp(
        lambda t, x: rhs(x),
        (0.0, loop.t_final),
        loop.x0,
        method=method,
        rtol=rtol,
        atol=rtol * ref.x_scale,
        t_eval=ref.t,
    )
    if not sol.success:
        raise RuntimeError(f"solve_ivp {method} failed at rtol {rtol:g}: {sol.message}")
    return (ref.C @ sol.y).T, {"nfev": int(sol.nfev)}


def _timed(fn: Callable[[], Any], repeats: int) -> tuple[Any, dict[str, Any]]:
    """The result of the first of ``repeats`` timed runs (no warm-up: nothing to compile)."""
    runs, out = [], None
    for i in range(repeats):
        t0 = time.perf_counter()
        value = fn()
        runs.append(time.perf_counter() - t0)
        out = value if i == 0 else out
    return out, {"median_s": float(np.median(runs)), "min_s": min(runs), "runs_s": runs}


def sweep_solve_ivp(loop: bench.Loop, ref: Reference, s: Settings, method: str) -> list[dict[str, Any]]:
    points = []
    for rtol in s.rtols:
        (y, stats), timing = _timed(lambda rtol=rtol: _solve_ivp_outputs(loop, ref, method, rtol), s.slow_repeats)
        points.append(_point(rtol, timing, y, ref, **stats))
    return points


def sweep_control(loop: bench.Loop, ref: Reference, s: Settings) -> list[dict[str, Any]]:
    import control as ct

    system = bench.control_system(loop)
    points = []
    for rtol in s.control_rtols:

        def run(rtol=rtol):
            resp = ct.input_output_response(
                system,
                ref.t,
                0.0,
                loop.x0,
                solve_ivp_method="RK45",
                solve_ivp_kwargs={"rtol": rtol, "atol": rtol * ref.x_scale},
            )
            return ref.C @ np.asarray(resp.states)

        y, timing = _timed(run, s.slow_repeats)
        points.append(_point(rtol, timing, y.T, ref))
    return points


def sweep_diffrax_rk4(loop: bench.Loop, ref: Reference, s: Settings, dts: Sequence[float]) -> list[dict[str, Any]]:
    C = jnp.asarray(ref.C)
    points = []
    for dt in dts:
        solve = diffrax_loop.rk4(loop, dt=dt, ts=ref.t)
        run = jax.jit(lambda c, solve=solve: (lambda sol: (sol.ys @ C.T, sol.stats["num_steps"]))(solve(c)))
        c, (y, n) = bench.compile_time(lambda run=run: run(loop.controller))
        timing = bench.time_call(lambda run=run: run(loop.controller), s.repeats, warmup=0)
        points.append(_point(dt, timing, y, ref, compile_s=c, n_steps=int(n)))
    return points


def sweep_diffrax_tsit5(loop: bench.Loop, ref: Reference, s: Settings) -> list[dict[str, Any]]:
    C = jnp.asarray(ref.C)
    solve = diffrax_loop.tsit5(loop, ts=ref.t)

    def outputs(c, rtol, atol):
        sol = solve(c, rtol, atol)
        return sol.ys @ C.T, sol.stats["num_steps"], sol.stats["num_accepted_steps"]

    run = jax.jit(outputs)  # one compilation: the tolerances are arguments
    points = []
    for i, rtol in enumerate(s.rtols):
        atol = jnp.asarray(rtol * ref.x_scale)
        rt = jnp.asarray(rtol)
        c, (y, n, n_acc) = bench.compile_time(lambda rt=rt, atol=atol: run(loop.controller, rt, atol))
        timing = bench.time_call(lambda rt=rt, atol=atol: run(loop.controller, rt, atol), s.repeats, warmup=0)
        extra = {"steps": int(n), "accepted_steps": int(n_acc), "nfev_approx": 6 * int(n)}
        if i == 0:
            extra["compile_s"] = c
        points.append(_point(rtol, timing, y, ref, **extra))
    return points


# --------------------------------------------------------------------------------------
# Equal accuracy


def cost_at(points: Sequence[dict[str, Any]], accuracy: float) -> dict[str, Any] | None:
    """A simulator's time to reach ``accuracy`` (max relative error), from its sweep.

    ``cheapest``: the fastest measured point with error <= accuracy. ``interpolated_s``: the time
    interpolated in log-log (log time against log error) between the two points whose errors
    bracket the accuracy (the largest error <= accuracy and the smallest above it), capped at the
    cheapest point's time; without a point above the accuracy, the cheapest point's time
    (``bounded``: the sweep resolves no cheaper setting). ``None``: no point reaches the accuracy.
    """
    finite = [p for p in points if math.isfinite(p["max_error"])]
    ok = [p for p in finite if p["max_error"] <= accuracy]
    if not ok:
        return None
    cheapest = min(ok, key=lambda p: p["time_s"])
    out = {
        "cheapest_setting": cheapest["setting"],
        "cheapest_s": cheapest["time_s"],
        "cheapest_error": cheapest["max_error"],
    }
    above = [p for p in finite if p["max_error"] > accuracy]
    if not above:
        return {**out, "interpolated_s": cheapest["time_s"], "bounded": True}
    hi = max(ok, key=lambda p: p["max_error"])  # just reaches the accuracy
    lo = min(above, key=lambda p: p["max_error"])  # just misses it
    le_lo, le_hi = math.log(lo["max_error"]), math.log(max(hi["max_error"], 1e-300))
    w = 1.0 if le_lo == le_hi else (le_lo - math.log(accuracy)) / (le_lo - le_hi)
    t = math.exp(math.log(lo["time_s"]) + w * (math.log(hi["time_s"]) - math.log(lo["time_s"])))
    return {
        **out,
        "interpolated_s": min(t, cheapest["time_s"]),
        "bounded": False,
        "between": [lo["setting"], hi["setting"]],
    }


def equal_accuracy(simulators: dict[str, dict[str, Any]], accuracies: Sequence[float] = ACCURACIES) -> list[dict]:
    """Per accuracy: every simulator's time to reach it and its ratio to jaxflex's (interpolated times)."""
    out = []
    for acc in accuracies:
        costs = {name: cost_at(sim["points"], acc) for name, sim in simulators.items()}
        base = costs.get(JAXFLEX)
        rec: dict[str, Any] = {"accuracy": acc, "costs": costs, "ratio_to_jaxflex": {}, "cheapest_ratio_to_jaxflex": {}}
        for name, cost in costs.items():
            if base is None or cost is None:
                rec["ratio_to_jaxflex"][name] = None
                rec["cheapest_ratio_to_jaxflex"][name] = None
            else:
                rec["ratio_to_jaxflex"][name] = cost["interpolated_s"] / base["interpolated_s"]
                rec["cheapest_ratio_to_jaxflex"][name] = cost["cheapest_s"] / base["cheapest_s"]
        out.append(rec)
    return out


def order_of_accuracy(points: Sequence[dict[str, Any]], floor: float = 1e-11) -> list[float]:
    """log2 of the error ratio between successive halvings of dt (≈ 4 for RK4), above ``floor``."""
    pts = sorted((p for p in points if floor < p["max_error"] < math.inf), key=lambda p: -p["setting"])
    out = []
    for a, b in itertools.pairwise(pts):
        ratio = a["setting"] / b["setting"]
        out.append(math.log(a["max_error"] / b["max_error"]) / math.log(ratio))
    return out


def _evaluations(name: str, point: dict[str, Any]) -> float | None:
    """Right-hand-side evaluations of one sweep point (RK4: 4 per step; Tsit5 about 6 per step)."""
    if "nfev" in point:
        return float(point["nfev"])
    if "n_steps" in point:
        return 4.0 * point["n_steps"]
    if "nfev_approx" in point:
        return float(point["nfev_approx"])
    return None


def explain(simulators: dict[str, dict[str, Any]], records: Sequence[dict[str, Any]]) -> list[str]:
    """What the work-precision data says about the solve_ivp / jaxflex ratio, in numbers."""
    lines = []
    jx = simulators.get(JAXFLEX)
    for rec in records:
        base = rec["costs"].get(JAXFLEX)
        if base is None or jx is None:
            continue
        p_jx = next(p for p in jx["points"] if p["setting"] == base["cheapest_setting"])
        n_jx = _evaluations(JAXFLEX, p_jx)
        for name in (RK45, DOP853):
            cost = rec["costs"].get(name)
            if cost is None or name not in simulators:
                continue
            p = next(q for q in simulators[name]["points"] if q["setting"] == cost["cheapest_setting"])
            n_ivp = _evaluations(name, p)
            nfevs = [q["nfev"] for q in simulators[name]["points"]]
            lines.append(
                f"at {rec['accuracy']:g}: {name} needs {n_ivp:.0f} rhs evaluations at rtol {p['setting']:g} "
                f"({p['time_s'] / n_ivp * 1e6:.1f} us each, numpy in Python; {min(nfevs)}-{max(nfevs)} over the "
                f"whole sweep), jaxflex {n_jx:.0f} at dt = {p_jx['setting']:g} s ({p_jx['time_s'] / n_jx * 1e9:.0f} "
                f"ns each): time ratio {p['time_s'] / p_jx['time_s']:.1f} = per-evaluation ratio "
                f"{(p['time_s'] / n_ivp) / (p_jx['time_s'] / n_jx):.0f} / evaluation ratio {n_jx / n_ivp:.2f}"
            )
    if RK45 in simulators:
        lines.append(
            "solve_ivp's evaluations barely fall with the tolerance: its step is held near RK45's stability "
            "limit by the 1000 1/s switching layer (k/eps), so the ratio is set by the per-evaluation cost"
        )
    goal = bench.TARGETS["solve_ivp_equal_accuracy"]
    order = (jx or {}).get("order") or []
    p_order = order[-1] if order else 4.0
    for rec in records:
        base = rec["costs"].get(JAXFLEX)
        below = [n for n, r in rec["ratio_to_jaxflex"].items() if n in (RK45, DOP853) and r is not None and r < goal]
        if base is None or not below:
            continue
        times = [p["time_s"] for n in (RK45, DOP853) if n in simulators for p in simulators[n]["points"]]
        n_steps = next(p["n_steps"] for p in jx["points"] if p["setting"] == base["cheapest_setting"])
        lines.append(
            f"{' and '.join(below)} below the {goal:g}x goal at {rec['accuracy']:g}: jaxflex's fixed step must "
            f"resolve the fast initial transient over the whole run and its error falls as dt^{p_order:.1f}, so "
            f"{rec['accuracy']:g} takes dt = {base['cheapest_setting']:g} s ({n_steps} steps), while solve_ivp's "
            f"time stays {bench._fmt_time(min(times))}-{bench._fmt_time(max(times))} over its whole sweep (small "
            "steps in the transient only): each 100x in accuracy costs jaxflex 100^(1/4) = 3.2x more steps"
        )
    tsit = simulators.get(DIFFRAX_TSIT5)
    for rec in records:
        base, cost = rec["costs"].get(JAXFLEX), rec["costs"].get(DIFFRAX_TSIT5)
        if tsit is None or base is None or cost is None:
            continue
        p = next(q for q in tsit["points"] if q["setting"] == cost["cheapest_setting"])
        n_steps = next(q["n_steps"] for q in jx["points"] if q["setting"] == base["cheapest_setting"])
        lines.append(
            f"at {rec['accuracy']:g}: {DIFFRAX_TSIT5} takes {p['steps']} adaptive steps (7 stages, FSAL: ~6 "
            f"evaluations each) at rtol {p['setting']:g}, jaxflex {n_steps} fixed RK4 steps (4 each) at dt = "
            f"{base['cheapest_setting']:g} s: time ratio Tsit5 / jaxflex {rec['ratio_to_jaxflex'][DIFFRAX_TSIT5]:.2f}"
        )
    return lines


# --------------------------------------------------------------------------------------
# Run, table, plot


SIMULATORS = (JAXFLEX, NUMBA, RK45, DOP853, CONTROL, DIFFRAX_RK4, DIFFRAX_TSIT5)


def run(
    loop: bench.Loop,
    settings: Settings,
    *,
    baselines: bool = True,
    simulators: Sequence[str] = SIMULATORS,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The whole study: reference, every simulator's sweep, the equal-accuracy comparison.

    ``baselines``: the other libraries' simulators too (else jaxflex alone, and no DOP853 check of
    the reference); ``simulators``: a subset of ``SIMULATORS``.
    """
    log = log or (lambda line: None)
    t0 = time.perf_counter()
    ref = reference(loop, check=baselines)
    dts, refused, limit = _stable_dts(loop, settings.dts)
    sims: dict[str, dict[str, Any]] = {}
    notes = []

    def add(name, kind, setting, fn):
        if name not in simulators:
            return
        log(f"bench: precision: {name} ...")
        sims[name] = {"kind": kind, "setting": setting, "points": fn()}

    add(JAXFLEX, "jaxflex", "dt", lambda: sweep_jaxflex(loop, ref, settings, dts))
    if baselines:
        add(NUMBA, "baseline", "dt", lambda: sweep_numba(loop, ref, settings, dts))
        add(RK45, "baseline", "rtol", lambda: sweep_solve_ivp(loop, ref, settings, "RK45"))
        add(DOP853, "baseline", "rtol", lambda: sweep_solve_ivp(loop, ref, settings, "DOP853"))
        add(CONTROL, "baseline", "rtol", lambda: sweep_control(loop, ref, settings))
        why = diffrax_loop.missing()
        if why is None or not {DIFFRAX_RK4, DIFFRAX_TSIT5} & set(simulators):
            add(DIFFRAX_RK4, "baseline", "dt", lambda: sweep_diffrax_rk4(loop, ref, settings, dts))
            add(DIFFRAX_TSIT5, "baseline", "rtol", lambda: sweep_diffrax_tsit5(loop, ref, settings))
        else:
            notes.append(f"diffrax entries skipped: {why}")
    for name in (JAXFLEX, NUMBA, DIFFRAX_RK4):
        if name in sims:
            sims[name]["order"] = order_of_accuracy(sims[name]["points"])
    records = equal_accuracy(sims)
    return {
        "t_final": loop.t_final,
        "grid_dt": GRID_DT,
        "error": "max over the 2 ms grid and the outputs y = C x of |y - y_ref| / max_t |y_ref|",
        "tolerances": "adaptive: atol_i = rtol * max_t |x_ref,i(t)| per state",
        "time": "the fastest of each point's timed runs (time_s; median_s and every run also given)",
        "interpolation": (
            "time at an accuracy: log-log between the sweep points whose errors bracket it, capped at the "
            "cheapest point reaching it (which is also given)"
        ),
        "reference": ref.info,
        "max_stable_dt": limit,
        "refused_dts": refused,
        "simulators": sims,
        "equal_accuracy": records,
        "explanation": explain(sims, records),
        "notes": notes,
        "wall_s": time.perf_counter() - t0,
    }


def _fmt_setting(kind: str, value: float) -> str:
    return f"dt {value:.3g}" if kind == "dt" else f"rtol {value:.0e}"


def format_lines(result: dict[str, Any]) -> list[str]:
    """The sweep as a table (setting, max error, time per simulator) and the equal-accuracy lines."""
    lines = []
    ref = result["reference"]
    check = ref.get("check")
    lines.append(
        f"6    work-precision, {result['t_final']:g} s: error = max relative error in y on a "
        f"{result['grid_dt'] * 1e3:g} ms grid / fastest-run time; reference {ref['simulator']} ({ref['wall_s']:.2f} s)"
        + (f", agrees with {check['simulator']} to {check['disagreement']:.1e}" if check else "")
    )
    for name, sim in result["simulators"].items():
        cells = [
            f"{_fmt_setting(sim['setting'], p['setting'])}: {p['max_error']:.1e} / {bench._fmt_time(p['time_s'])}"
            for p in sim["points"]
        ]
        lines.append(f"6    {name}")
        for i in range(0, len(cells), 4):
            lines.append("       " + "; ".join(cells[i : i + 4]))
        if sim.get("order"):
            lines.append(
                "       order (log2 error ratio per halving of dt): " + ", ".join(f"{o:.2f}" for o in sim["order"])
            )
    if result["refused_dts"]:
        lines.append(
            "     not swept: " + "; ".join(f"dt {r['setting']:g} ({r['reason']})" for r in result["refused_dts"])
        )
    for rec in result["equal_accuracy"]:
        lines.append(f"6    at max relative error {rec['accuracy']:g} (time interpolated; cheapest point reaching it):")
        for name, cost in rec["costs"].items():
            if cost is None:
                lines.append(f"       {name:<48} not reached by the sweep")
                continue
            ratio = rec["ratio_to_jaxflex"][name]
            cheap = rec["cheapest_ratio_to_jaxflex"][name]
            bound = " (<=, sweep's coarsest)" if cost["bounded"] else ""
            lines.append(
                f"       {name:<48} {bench._fmt_time(cost['interpolated_s']):>10}{bound}  "
                f"{'' if ratio is None else f'{ratio:.2f}x jaxflex'}; cheapest "
                f"{_fmt_setting(result['simulators'][name]['setting'], cost['cheapest_setting'])} "
                f"{bench._fmt_time(cost['cheapest_s'])}{'' if cheap is None else f' ({cheap:.2f}x)'}"
            )
    for line in result["explanation"]:
        lines.append(f"     {line}")
    for note in result["notes"]:
        lines.append(f"     note: {note}")
    return lines


def plot(result: dict[str, Any], path: str | pathlib.Path) -> pathlib.Path:
    """The work-precision diagram: time against max error, log-log, one line per simulator."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10.5, 5.5))
    for name, sim in result["simulators"].items():
        pts = [p for p in sim["points"] if math.isfinite(p["max_error"]) and p["max_error"] > 0]
        if not pts:
            continue
        style = "-o" if sim["kind"] == "jaxflex" else ("--s" if sim["setting"] == "dt" else ":^")
        ax.loglog([p["max_error"] for p in pts], [p["time_s"] for p in pts], style, label=name, ms=4)
    for acc in ACCURACIES:
        ax.axvline(acc, color="grey", lw=0.6, ls="--")
    ax.set_xlabel("max relative error in y (per output, to its peak)")
    ax.set_ylabel("time per simulation [s] (fastest run)")
    ax.set_title(f"Work-precision, paper closed loop, {result['t_final']:g} s")
    ax.grid(True, which="both", lw=0.3)
    ax.invert_xaxis()
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    jf.io.atomic_savefig(fig, path, dpi=120)
    plt.close(fig)
    return path
