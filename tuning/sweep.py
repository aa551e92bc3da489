"""Batched evaluation of many gain sets in one ``vmap``: grids over two gains, or any batch.

``sweep`` simulates a grid of two gains (every other gain at its base value) or any batch
of gain sets, in fixed-size chunks of one jitted, vmapped ``tuning.cost.evaluate`` (so a
sweep compiles once whatever its size), and returns the cost, the peak commanded
voltages, the settle time and the feasibility of every point.

Gain names are ``<gain>_<channel>``: ``lam_theta``, ``k_theta``, ``eps_theta``, ``lam_a1``,
``k_a2``, ... When a sweep sets k and the problem's ε rule is not ``"fixed"``, ε follows
k by that rule, as in the tuner.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from .cost import evaluate
from .problem import TuningProblem

GAIN_KINDS = ("lam", "k", "eps")


def parse_gain_name(name: str, n_channels: int) -> tuple[str, int]:
    """``"k_theta"`` -> ("k", 0), ``"lam_a2"`` -> ("lam", 2). Raises ValueError naming the choices."""
    from .problem import CHANNELS

    channels = CHANNELS[:n_channels]
    kind, _, channel = name.partition("_")
    if kind not in GAIN_KINDS or channel not in channels:
        valid = [f"{g}_{c}" for g in GAIN_KINDS for c in channels]
        raise ValueError(f"gain name must be one of {valid}, got {name!r}")
    return kind, channels.index(channel)


@dataclasses.dataclass
class SweepResult:
    """Per-point results of a sweep (NumPy arrays; grids have shape (n_y, n_x)).

    Attributes:
        gains: the evaluated gains, a batched ``jf.SMCGains`` (flattened, n_points).
        cost: total cost (-).
        peak_voltage_V: peak commanded voltage per input [V], shape (..., n_inputs).
        settle_time_s: last time outside 1% of the slew [s] (inf: not settled).
        max_modal_tip_m: peak modal tip contribution per mode [m], shape (..., n_modes).
        feasible: every commanded voltage within its limit.
        x_name, y_name, x_values, y_values: the grid axes (None for a plain batch).
    """

    gains: jf.SMCGains
    cost: np.ndarray
    peak_voltage_V: np.ndarray
    settle_time_s: np.ndarray
    max_modal_tip_m: np.ndarray
    feasible: np.ndarray
    x_name: str | None = None
    y_name: str | None = None
    x_values: np.ndarray | None = None
    y_values: np.ndarray | None = None

    def best(self, by: str = "settle", feasible_only: bool = True) -> int | None:
        """Flat index of the best point by ``"settle"`` time or ``"cost"`` (None if none qualifies)."""
        key = {"settle": self.settle_time_s, "cost": self.cost}[by].ravel().astype(float)
        ok = np.isfinite(key)
        if feasible_only:
            ok &= self.feasible.ravel()
        if not np.any(ok):
            return None
        return int(np.flatnonzero(ok)[np.argmin(key[ok])])

    def point(self, index: int) -> dict[str, Any]:
        """Gains and metrics of the point with flat index ``index``."""
        g = {n: np.asarray(getattr(self.gains, n))[index].tolist() for n in GAIN_KINDS}
        settle = float(self.settle_time_s.ravel()[index])
        return {
            "gains": g,
            "cost": float(self.cost.ravel()[index]),
            "peak_voltage_V": self.peak_voltage_V.reshape(-1, self.peak_voltage_V.shape[-1])[index].tolist(),
            "settle_time_s": settle if np.isfinite(settle) else None,
            "max_modal_tip_m": self.max_modal_tip_m.reshape(-1, self.max_modal_tip_m.shape[-1])[index].tolist(),
            "feasible": bool(self.feasible.ravel()[index]),
        }


def _check_batch_stable(problem: TuningProblem, gains: jf.SMCGains) -> None:
    lam = np.asarray(gains.lam, dtype=float)
    k, eps = np.asarray(gains.k, dtype=float), np.asarray(gains.eps, dtype=float)
    if not (np.all(np.isfinite(lam)) and np.all(lam > 0) and np.all(k > 0) and np.all(eps > 0)):
        raise ValueError("sweep gains must all be finite and > 0")
    rate = lam.max()
    if problem.switching != "sign":
        rate = max(rate, float(np.max(k / eps)))
    limit = jf.RK4_STABILITY_LIMIT / problem.dt
    if rate > limit:
        raise ValueError(
            f"a sweep point has lambda or k/eps = {rate:.4g} 1/s, beyond RK4's limit {limit:.4g} 1/s at "
            f"dt = {problem.dt:g} s: narrow the ranges or use a smaller dt"
        )
    plant_dt = jf.RK4_STABILITY_LIMIT / float(np.max(np.abs(np.linalg.eigvals(np.asarray(problem.model.A, float)))))
    if problem.dt > plant_dt:
        raise ValueError(f"problem.dt = {problem.dt:g} s exceeds the plant's RK4 limit {plant_dt:.4g} s")


def evaluate_batch(problem: TuningProblem, gains: jf.SMCGains, *, chunk: int = 32) -> SweepResult:
    """Evaluate a batch of gain sets (leading axis on lam, k and eps) in chunks of one vmap."""
    n = int(np.shape(gains.lam)[0])
    if n == 0:
        raise ValueError("the gain batch is empty")
    if not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    _check_batch_stable(problem, gains)
    chunk = min(chunk, n)

    @jax.jit
    def run(g):
        out = jax.vmap(lambda gi: evaluate(problem, gi))(g)
        return {k: out[k] for k in ("cost", "peak_voltage_V", "settle_time_s", "max_modal_tip_m", "feasible")}

    parts = []
    for start in range(0, n, chunk):
        idx = np.arange(start, start + chunk) % n  # the last chunk is padded with repeats
        g = jax.tree_util.tree_map(lambda a, idx=idx: jnp.asarray(a)[idx], gains)
        out = jax.device_get(run(g))
        keep = min(chunk, n - start)
        parts.append({k: np.asarray(v)[:keep] for k, v in out.items()})
    res = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return SweepResult(gains=gains, **res)


def grid_gains(
    problem: TuningProblem, base: jf.SMCGains, x: tuple[str, Any], y: tuple[str, Any]
) -> tuple[jf.SMCGains, tuple[int, int]]:
    """A batch of gains on the grid x × y (y slow, x fast) around ``base``."""
    n = problem.n_channels
    (xn, xv), (yn, yv) = x, y
    xk, xi = parse_gain_name(xn, n)
    yk, yi = parse_gain_name(yn, n)
    if (xk, xi) == (yk, yi):
        raise ValueError(f"the two sweep axes must be different gains, got {xn!r} twice")
    xv = np.asarray(xv, dtype=float)
    yv = np.asarray(yv, dtype=float)
    for name, v in ((xn, xv), (yn, yv)):
        if v.ndim != 1 or v.size < 1 or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"sweep values of {name} must be a non-empty 1-D list of positive numbers")
    Y, X = np.meshgrid(yv, xv, indexing="ij")
    m = X.size
    g = {kind: np.tile(np.asarray(getattr(base, kind), dtype=float), (m, 1)) for kind in GAIN_KINDS}
    g[xk][:, xi] = X.ravel()
    g[yk][:, yi] = Y.ravel()
    if problem.eps_rule != "fixed" and "eps" not in (xk, yk):
        g["eps"] = np.asarray(problem.eps_for(g["k"]))
    batch = jf.SMCGains(**{kind: jnp.asarray(g[kind]) for kind in GAIN_KINDS})
    return batch, (yv.size, xv.size)


def sweep(
    problem: TuningProblem,
    gains: jf.SMCGains,
    x: tuple[str, Any] | None = None,
    y: tuple[str, Any] | None = None,
    *,
    chunk: int = 32,
) -> SweepResult:
    """Simulate a grid of two gains, or a batch of gain sets, in one vmapped evaluation.

    Args:
        problem: the tuning problem (same cost and metrics as the tuner).
        gains: base gains for a grid (one value per channel), or a batch (leading axis)
            when ``x`` and ``y`` are None.
        x, y: ``(name, values)`` of the two swept gains, e.g. ``("lam_theta", np.geomspace(0.05, 5, 40))``
            (λ in 1/s, k in m/s², ε in m/s).
        chunk: points per vmapped call (memory: about 6 MB per point at 40 000 steps).

    Returns:
        ``SweepResult``; for a grid its arrays have shape (len(y values), len(x values)).

    Example:
        >>> res = sweep(problem, jf.SMCGains.paper(), ("lam_theta", [0.2, 0.3]), ("k_theta", [0.01, 0.02]))
        >>> res.settle_time_s.shape  # (2, 2)
    """
    if (x is None) != (y is None):
        raise ValueError("give both sweep axes x and y, or neither (a batch of gains)")
    if x is None:
        if np.ndim(gains.lam) != 2:
            raise ValueError("without x and y, gains must be a batch with a leading axis")
        return evaluate_batch(problem, gains, chunk=chunk)
    if np.ndim(gains.lam) != 1:
        raise ValueError("for a grid sweep, gains must be one gain set (the base values)")
    batch, shape = grid_gains(problem, gains, x, y)
    res = evaluate_batch(problem, batch, chunk=chunk)

    def grid(a):
        return a.reshape(shape + a.shape[1:])

    return SweepResult(
        gains=batch,
        cost=grid(res.cost),
        peak_voltage_V=grid(res.peak_voltage_V),
        settle_time_s=grid(res.settle_time_s),
        max_modal_tip_m=grid(res.max_modal_tip_m),
        feasible=grid(res.feasible),
        x_name=x[0],
        y_name=y[0],
        x_values=np.asarray(x[1], dtype=float),
        y_values=np.asarray(y[1], dtype=float),
    )
