"""Batched evaluation of many controllers in one call: grids over two leaves, or any batch.

``sweep`` simulates a grid of two controller leaves (every other leaf at its base value)
or any batch of controllers, in fixed-size chunks of one jitted call: ``jf.simulate_batch``
of the chunk on the nominal plant (state-major), then ``tuning.cost.evaluate_trajectory``
vmapped over the responses, what ``tuning.cost.evaluate`` computes for each (so a sweep
compiles once whatever its size), and returns the cost, the metrics (``jf.Metrics``) and
the feasibility of every point.

Leaf names are ``<field>_<channel>`` for the entries of a per-channel leaf and ``<field>``
for a scalar one, with the field's name alone (its last path component, or the dotted path
below the controller where two fields share a name): for the SMC controllers
``lam_theta``, ``k_theta``, ``eps_theta``, ``lam_a1``, ``k_a2``, ... (``controller.gains``);
for a PD law with scalar fields ``kp`` and ``kd``, ``kp`` and ``kd``. When a sweep sets k
of a SMC and the problem's ε rule is not ``"fixed"``, ε follows k by that rule, as in the
tuner. Only the swept leaves are batched: the rest of the controller is shared.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from .cost import evaluate_trajectory
from .problem import CHANNELS, TuningProblem
from .space import as_controller, get_path, set_path, smc_gains

GAIN_KINDS = ("lam", "k", "eps")
UNITS = {"lam": "1/s", "k": "m/s^2", "eps": "m/s"}
"""Units of the SMC gains, for axis labels."""


def leaf_names(controller: Any, channels: tuple[str, ...] = CHANNELS) -> dict[str, tuple[tuple[str, ...], int]]:
    """``{name: (path below the controller, flat index)}`` of every sweepable entry of ``controller``.

    Sweepable: floating-point leaves that are scalars (index 0) or 1-D with at most one
    entry per channel; matrices and longer vectors (feedback gains, model rows) are not.
    """
    found = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(controller)[0]:
        arr = np.asarray(leaf)
        if arr.dtype.kind != "f" or arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] > len(channels)):
            continue
        parts = tuple(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))) for k in path)
        found.append((parts, arr.shape))
    stems = [parts[-1] for parts, _ in found]
    out = {}
    for (parts, shape), stem in zip(found, stems):
        if stems.count(stem) > 1:
            stem = ".".join(parts)
        if not shape:
            out[stem] = (parts, 0)
        else:
            out.update({f"{stem}_{c}": (parts, i) for i, c in enumerate(channels[: shape[0]])})
    return out


def parse_name(name: str, controller: Any, channels: tuple[str, ...] = CHANNELS) -> tuple[tuple[str, ...], int]:
    """``"k_theta"`` -> (("gains", "k"), 0). Raises ValueError naming the valid names."""
    names = leaf_names(controller, channels)
    if name not in names:
        raise ValueError(f"sweep leaf name must be one of {list(names)}, got {name!r}")
    return names[name]


def axis_label(name: str | None) -> str:
    """Axis label with the unit of a SMC gain (``"k_theta [m/s^2]"``), else the name."""
    if name is None:
        return ""
    stem = name.rsplit("_", 1)[0] if name.rsplit("_", 1)[-1] in CHANNELS else name
    return f"{name} [{UNITS[stem]}]" if stem in UNITS else name


def _batched(controllers: Any, template: Any) -> tuple[Any, int]:
    """(in_axes tree: 0 where a leaf has a leading batch axis beyond ``template``'s, else None; batch size)."""
    c_leaves, c_def = jax.tree_util.tree_flatten(controllers)
    t_leaves, t_def = jax.tree_util.tree_flatten(template)
    if c_def != t_def:
        raise ValueError(
            f"the batch of controllers must have the structure of problem.controller ({type(template).__name__}), "
            f"got {type(controllers).__name__}"
        )
    axes, sizes = [], set()
    for c, t in zip(c_leaves, t_leaves):
        if np.ndim(c) == np.ndim(t) + 1:
            axes.append(0)
            sizes.add(int(np.shape(c)[0]))
        elif np.shape(c) == np.shape(t):
            axes.append(None)
        else:
            raise ValueError(f"a batched controller leaf has shape {np.shape(c)}, expected {np.shape(t)} or (n, ...)")
    if not sizes:
        raise ValueError("a batch of controllers needs leaves with a leading batch axis beyond problem.controller's")
    if len(sizes) != 1:
        raise ValueError(f"the batched controller leaves must share one leading batch size, got {sorted(sizes)}")
    return jax.tree_util.tree_unflatten(t_def, axes), sizes.pop()


def _same_shapes(a: Any, b: Any) -> bool:
    a_leaves, a_def = jax.tree_util.tree_flatten(a)
    b_leaves, b_def = jax.tree_util.tree_flatten(b)
    return a_def == b_def and all(np.shape(x) == np.shape(y) for x, y in zip(a_leaves, b_leaves))


def _take(controllers: Any, axes: Any, idx: Any) -> Any:
    return jax.tree_util.tree_map(lambda a, ax: a if ax is None else jnp.asarray(a)[idx], controllers, axes,
                                  is_leaf=lambda x: x is None)  # fmt: skip


def _check_batch(problem: TuningProblem, controllers: Any, axes: Any, n: int) -> None:
    gains = smc_gains(controllers)
    if gains is not None:
        for name in GAIN_KINDS:
            g = np.asarray(getattr(gains, name), dtype=float)
            if not (np.all(np.isfinite(g)) and np.all(g > 0)):
                bad = g[~(np.isfinite(g) & (g > 0))]
                raise ValueError(f"sweep gains.{name} must all be finite and > 0, got {bad.ravel()[:4].tolist()}")
    full = jax.tree_util.tree_map(
        lambda a, ax: jnp.broadcast_to(a, (n, *np.shape(a))) if ax is None else a, controllers, axes,
        is_leaf=lambda x: x is None,
    )  # fmt: skip
    if problem.sampled:  # the sampled loop's checks run on the batch's first element (jf.simulate_batch)
        return
    jf.check_step_size(problem.model, full, float(problem.dt), problem.limits if problem.saturate else None, batch=True)


@dataclasses.dataclass
class SweepResult:
    """Per-point results of a sweep (NumPy arrays; grids have shape (n_y, n_x)).

    Attributes:
        controllers: the evaluated controllers, batched (flattened, n_points) on the leaves
            of ``axes``.
        cost: total cost (-).
        metrics: ``jf.Metrics`` per point (peak voltages [V], settle time [s], ...).
        feasible: every commanded voltage within its limit.
        axes: the vmap axes of ``controllers`` (0: batched, None: shared).
        x_name, y_name, x_values, y_values: the grid axes (None for a plain batch).
    """

    controllers: Any
    cost: np.ndarray
    metrics: jf.Metrics
    feasible: np.ndarray
    axes: Any = dataclasses.field(default=None, repr=False)
    x_name: str | None = None
    y_name: str | None = None
    x_values: np.ndarray | None = None
    y_values: np.ndarray | None = None

    @property
    def gains(self) -> jf.SMCGains | None:
        """The batch's SMC gains (flattened, n_points), if the controllers have them."""
        return smc_gains(self.controllers)

    @property
    def peak_voltage_V(self) -> np.ndarray:
        return self.metrics.peak_voltage_V

    @property
    def settle_time_s(self) -> np.ndarray:
        return self.metrics.settle_time_s

    @property
    def max_modal_tip_m(self) -> np.ndarray:
        return self.metrics.max_modal_tip_m

    def best(self, by: str = "settle", feasible_only: bool = True) -> int | None:
        """Flat index of the best point by ``"settle"`` time or ``"cost"`` (None if none qualifies)."""
        if by not in ("settle", "cost"):
            raise ValueError(f"best(by=...) must be 'settle' or 'cost', got {by!r}")
        key = (self.settle_time_s if by == "settle" else self.cost).ravel().astype(float)
        ok = np.isfinite(key)
        if feasible_only:
            ok &= self.feasible.ravel()
        if not np.any(ok):
            return None
        return int(np.flatnonzero(ok)[np.argmin(key[ok])])

    def controller(self, index: int) -> Any:
        """The controller of the point with flat index ``index``."""
        return _take(self.controllers, self.axes, index)

    def point(self, index: int) -> dict[str, Any]:
        """Gains (or the swept leaves) and metrics of the point with flat index ``index``."""
        ctrl = self.controller(index)
        gains = smc_gains(ctrl)
        if gains is not None:
            head = {"gains": {n: np.asarray(getattr(gains, n), dtype=float).tolist() for n in GAIN_KINDS}}
        else:
            head = {"leaves": {name: float(np.asarray(get_path(ctrl, parts)).ravel()[i])
                               for name, (parts, i) in _swept(self).items()}}  # fmt: skip
        settle = float(self.settle_time_s.ravel()[index])
        pv, mt = self.peak_voltage_V, self.max_modal_tip_m
        return {
            **head,
            "cost": float(self.cost.ravel()[index]),
            "peak_voltage_V": pv.reshape(-1, pv.shape[-1])[index].tolist(),
            "settle_time_s": settle if np.isfinite(settle) else None,
            "max_modal_tip_m": mt.reshape(-1, mt.shape[-1])[index].tolist(),
            "feasible": bool(self.feasible.ravel()[index]),
        }


def _swept(res: SweepResult) -> dict[str, tuple[tuple[str, ...], int]]:
    names = leaf_names(res.controller(0))
    return {n: names[n] for n in (res.x_name, res.y_name) if n is not None and n in names}


def evaluate_batch(problem: TuningProblem, controllers: Any, *, chunk: int = 32) -> SweepResult:
    """Evaluate a batch of controllers in chunks of one vmap.

    ``controllers`` has the structure of ``problem.controller``; a leaf with one more
    (leading) axis than the problem's is batched, the others are shared. A ``jf.SMCGains``
    with a leading axis means the problem's controller with that batch of gains. Every
    point is checked against RK4's step-size limit first (``jf.check_step_size``, batched).
    """
    if isinstance(controllers, jf.SMCGains):
        controllers = as_controller(problem, controllers)
    axes, n = _batched(controllers, problem.controller)
    if not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    if n == 0:
        raise ValueError("the batch of controllers is empty")
    _check_batch(problem, controllers, axes, n)
    chunk = min(int(chunk), n)

    @jax.jit
    def run(c):
        # One plant: the batch runs state-major (jf.simulate_batch), each response then evaluated.
        trajs = jf.simulate_batch(
            problem.truth,
            c,
            problem.reference,
            axes=axes,
            t_final=float(problem.t_final),
            dt=float(problem.dt),
            u_limit=problem.limits if problem.saturate else None,
            implementation=problem.implementation,
        )
        ev = jax.vmap(lambda tr: evaluate_trajectory(problem, tr))(trajs)
        return ev.cost, ev.metrics, ev.feasible

    costs, metrics, feasible = [], [], []
    for start in range(0, n, chunk):
        idx = np.arange(start, start + chunk) % n  # the last chunk is padded with repeats
        cost, m, ok = jax.device_get(run(_take(controllers, axes, idx)))
        keep = min(chunk, n - start)
        costs.append(np.asarray(cost)[:keep])
        metrics.append(jax.tree_util.tree_map(lambda a, keep=keep: np.asarray(a)[:keep], m))
        feasible.append(np.asarray(ok)[:keep])
    metrics = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *metrics)
    return SweepResult(controllers, np.concatenate(costs), metrics, np.concatenate(feasible), axes=axes)


def grid_controllers(
    problem: TuningProblem, base: Any, x: tuple[str, Any], y: tuple[str, Any]
) -> tuple[Any, tuple[int, int]]:
    """A batch of controllers on the grid x × y (y slow, x fast) around ``base``."""
    base = as_controller(problem, base)
    (xn, xv), (yn, yv) = x, y
    xp, xi = parse_name(xn, base)
    yp, yi = parse_name(yn, base)
    if (xp, xi) == (yp, yi):
        raise ValueError(f"the two sweep axes must be different leaves, got {xn!r} twice")
    xv, yv = np.asarray(xv, dtype=float), np.asarray(yv, dtype=float)
    for name, v in ((xn, xv), (yn, yv)):
        if v.ndim != 1 or v.size < 1 or not np.all(np.isfinite(v)):
            raise ValueError(f"sweep values of {name} must be a non-empty 1-D list of finite numbers, got {v.tolist()}")
    Y, X = np.meshgrid(yv, xv, indexing="ij")
    m = X.size
    leaves: dict[tuple[str, ...], np.ndarray] = {}
    for parts, i, values in ((xp, xi, X.ravel()), (yp, yi, Y.ravel())):
        if parts not in leaves:
            a = np.asarray(get_path(base, parts), dtype=float)
            leaves[parts] = np.tile(a.ravel(), (m, 1))
        leaves[parts][:, i] = values
    gains = smc_gains(base)
    eps_path = ("gains", "eps")
    if gains is not None and problem.eps_rule != "fixed" and eps_path not in leaves:
        k = leaves.get(("gains", "k"), np.tile(np.asarray(gains.k, dtype=float), (m, 1)))
        leaves[eps_path] = np.asarray(problem.eps_for(k))
    batch = base
    for parts, a in leaves.items():
        shape = np.shape(get_path(base, parts))
        dtype = jnp.result_type(get_path(base, parts))
        batch = set_path(batch, parts, jnp.asarray(a.reshape((m, *shape)), dtype=dtype))
    return batch, (yv.size, xv.size)


def sweep(
    problem: TuningProblem,
    base: Any = None,
    x: tuple[str, Any] | None = None,
    y: tuple[str, Any] | None = None,
    *,
    chunk: int = 32,
) -> SweepResult:
    """Simulate a grid of two controller leaves, or a batch of controllers, in one vmapped evaluation.

    Args:
        problem: the tuning problem (same cost and metrics as the tuner).
        base: for a grid, the base controller or its ``jf.SMCGains`` (default
            ``problem.controller``); without ``x`` and ``y``, a batch (see ``evaluate_batch``).
        x, y: ``(name, values)`` of the two swept leaves, e.g. ``("lam_theta", np.geomspace(0.05, 5, 40))``
            (λ in 1/s, k in m/s², ε in m/s; names as in ``leaf_names``).
        chunk: points per vmapped call (memory: about 6 MB per point at 40 000 steps).

    Returns:
        ``SweepResult``; for a grid its arrays have shape (len(y values), len(x values)).

    Example:
        >>> res = sweep(problem, jf.SMCGains.paper(), ("lam_theta", [0.2, 0.3]), ("k_theta", [0.01, 0.02]))
        >>> res.settle_time_s.shape  # (2, 2)
    """
    if (x is None) != (y is None):
        raise ValueError("give both sweep axes x and y, or neither (a batch of controllers)")
    if x is None:
        if base is None:
            raise ValueError("without x and y, give a batch of controllers (leaves with a leading axis)")
        return evaluate_batch(problem, base, chunk=chunk)
    ctrl = as_controller(problem, base)
    if not _same_shapes(ctrl, problem.controller):
        raise ValueError("for a grid sweep, base must be one controller (or gain set) shaped like problem.controller, "
                         "not a batch")  # fmt: skip
    batch, shape = grid_controllers(problem, ctrl, x, y)
    res = evaluate_batch(problem, batch, chunk=chunk)

    def grid(a):
        return np.asarray(a).reshape(shape + np.shape(a)[1:])

    return dataclasses.replace(
        res,
        cost=grid(res.cost),
        metrics=jax.tree_util.tree_map(grid, res.metrics),
        feasible=grid(res.feasible),
        x_name=x[0],
        y_name=y[0],
        x_values=np.asarray(x[1], dtype=float),
        y_values=np.asarray(y[1], dtype=float),
    )
