"""The tuner's search space: a selection of the controller's and the reference's leaves.

A ``Space`` maps one flat vector θ to a (controller, reference) pair. It is built from the
pair of a ``TuningProblem`` and a selection of leaves by dotted path, e.g.
``"controller.gains.lam"``, ``"controller.kp"`` or ``"reference.y"``, each with an optional
boolean mask of its free entries (the others keep their base values). Positive leaves are
searched in log space (θ = ln x), the others linearly (θ = x); θ is clipped to box bounds
after every step. An optional *tie* maps the unflattened pair to the final one (a pure
function ``tie(controller, reference) -> (controller, reference)``), for example "ε
follows k by the problem's rule". A tie may itself be a pytree with leaves of its own
(paths ``"tie.<field>"``): ``SwitchingRate`` holds the switching rates k/ε of a SMC and
sets ε = k / rate, so the rates, not ε, are searched.

``gain_space`` builds the space of the SMC controllers (``jf.DecoupledSMC``,
``jf.JointLinearisedSMC``): log λ_i and log k_i of the free channels and, with
``tune_eps``, the log switching rates log(k_i / ε_i), with the bounds that keep RK4 stable
under tracing (λ and k/ε at most ``TuningProblem.rate_limit()``, half RK4's limit / dt).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from .problem import TuningProblem

ROOTS = ("controller", "reference", "tie")
"""The roots a leaf path starts from."""


def law_of(controller: Any) -> Any:
    """The state-feedback law of a controller: ``controller.law`` of a ``jf.OutputFeedback`` (the
    real-time loop's output feedback), else the controller itself."""
    return controller.law if isinstance(controller, jf.OutputFeedback) else controller


def with_law(controller: Any, law: Any) -> Any:
    """``controller`` with its law replaced (see ``law_of``)."""
    return dataclasses.replace(controller, law=law) if isinstance(controller, jf.OutputFeedback) else law


def law_path(controller: Any) -> str:
    """The dotted path of the law's fields in a space (``"controller.law"`` or ``"controller"``)."""
    return "controller.law" if isinstance(controller, jf.OutputFeedback) else "controller"


# ---------------------------------------------------------------------------------------
# Paths into pytrees of dataclasses, dicts and sequences.


def _split(path: str) -> tuple[str, ...]:
    parts = tuple(path.split("."))
    if not path or any(not p for p in parts):
        raise ValueError(f"space: a leaf path must be dotted names like 'controller.gains.lam', got {path!r}")
    return parts


def _child(node: Any, part: str, where: str) -> Any:
    if isinstance(node, dict):
        if part in node:
            return node[part]
        raise ValueError(f"space: {where} has no key {part!r} (keys: {', '.join(map(str, node))})")
    if isinstance(node, (list, tuple)) and not hasattr(node, "_fields") and part.isdigit():
        if int(part) < len(node):
            return node[int(part)]
        raise ValueError(f"space: {where} has {len(node)} entries, got index {part}")
    if dataclasses.is_dataclass(node) and part in {f.name for f in dataclasses.fields(node)}:
        return getattr(node, part)
    if hasattr(node, "_fields") and part in node._fields:
        return getattr(node, part)
    known = _field_names(node)
    hint = f" (fields of {type(node).__name__}: {', '.join(known)})" if known else ""
    raise ValueError(f"space: {where} has no field {part!r}{hint}")


def _field_names(node: Any) -> list[str]:
    if dataclasses.is_dataclass(node):
        return [f.name for f in dataclasses.fields(node)]
    if hasattr(node, "_fields"):
        return list(node._fields)
    return []


def get_path(root: Any, parts: Sequence[str], where: str = "") -> Any:
    """The node at ``parts`` below ``root`` (dataclass fields, dict keys, sequence indices)."""
    node = root
    for i, part in enumerate(parts):
        node = _child(node, part, where or ".".join(parts[:i]) or "the root")
        where = ""
    return node


def set_path(root: Any, parts: Sequence[str], value: Any) -> Any:
    """A copy of ``root`` with the node at ``parts`` replaced by ``value`` (pure; works on tracers)."""
    if not parts:
        return value
    head, rest = parts[0], parts[1:]
    if isinstance(root, dict):
        return {**root, head: set_path(root[head], rest, value)}
    if hasattr(root, "_fields"):
        return root._replace(**{head: set_path(getattr(root, head), rest, value)})
    if isinstance(root, (list, tuple)):
        items = list(root)
        items[int(head)] = set_path(items[int(head)], rest, value)
        return type(root)(items)
    return dataclasses.replace(root, **{head: set_path(getattr(root, head), rest, value)})


def _is_float_leaf(x: Any) -> bool:
    if isinstance(x, (jax.Array, np.ndarray, np.generic)):
        return bool(jnp.issubdtype(x.dtype, jnp.floating))
    return isinstance(x, float)


# ---------------------------------------------------------------------------------------
# Ties.


@dataclasses.dataclass(frozen=True)
class EpsFollowsK:
    """Tie of a SMC controller: ε = ``problem.eps_for(k)`` (the problem's ``eps_rule``)."""

    problem: TuningProblem = dataclasses.field(repr=False)

    def __call__(self, controller: Any, reference: Any) -> tuple[Any, Any]:
        law = law_of(controller)
        gains = dataclasses.replace(law.gains, eps=self.problem.eps_for(law.gains.k))
        return with_law(controller, dataclasses.replace(law, gains=gains)), reference


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SwitchingRate:
    """Tie of a SMC controller: ε = k / rate, so the switching rates k/ε [1/s] are searched
    (path ``"tie.rate"``), one per channel."""

    rate: jax.Array

    def __call__(self, controller: Any, reference: Any) -> tuple[Any, Any]:
        law = law_of(controller)
        gains = dataclasses.replace(law.gains, eps=law.gains.k / self.rate)
        return with_law(controller, dataclasses.replace(law, gains=gains)), reference


# ---------------------------------------------------------------------------------------
# The space.


@dataclasses.dataclass(frozen=True)
class Leaf:
    """One entry of a space's selection.

    Attributes:
        path: dotted path from a root (``controller``, ``reference`` or ``tie``), e.g.
            ``"controller.gains.k"``, ``"reference.y"``, ``"tie.rate"``.
        mask: which entries of the leaf are free: a bool or bools of the leaf's shape
            (``None``: every entry). Fixed entries keep their base values.
        log: search ln x (``None``: when every free base entry is > 0, else linear).
        bounds: ``(low, high)`` in the leaf's own units, scalars or arrays of the leaf's
            shape (``None``: unbounded). In log space a bound of 0 means no lower bound.
        label: stem of the parameter names (default: the last component of ``path``).
    """

    path: str
    mask: Any = None
    log: bool | None = None
    bounds: tuple[Any, Any] | None = None
    label: str | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class _Selected:
    """A resolved ``Leaf``: where its free entries sit in the leaf and in θ."""

    path: str
    parts: tuple[str, ...]
    shape: tuple[int, ...]
    index: np.ndarray  # flat indices of the free entries
    log: bool
    names: tuple[str, ...]
    lo: np.ndarray
    hi: np.ndarray

    @property
    def size(self) -> int:
        return int(self.index.size)


def _entry_suffixes(shape: tuple[int, ...], channels: Sequence[str]) -> list[str]:
    if not shape:
        return [""]
    if len(shape) == 1 and shape[0] <= len(channels):
        return [f"_{c}" for c in channels[: shape[0]]]
    return ["_" + "_".join(map(str, np.unravel_index(i, shape))) for i in range(int(np.prod(shape)))]


def _as_leaf(entry: Any) -> Leaf:
    if isinstance(entry, Leaf):
        return entry
    if isinstance(entry, str):
        return Leaf(entry)
    if isinstance(entry, tuple) and len(entry) == 2 and isinstance(entry[0], str):
        return Leaf(entry[0], mask=entry[1])
    raise ValueError(f"space: a selection entry must be a path, (path, mask) or tuning.space.Leaf, got {entry!r}")


def _resolve(leaf: Leaf, roots: dict[str, Any], channels: Sequence[str]) -> _Selected:
    parts = _split(leaf.path)
    if parts[0] not in roots:
        known = [r for r in ROOTS if r in roots]
        raise ValueError(f"space: leaf path {leaf.path!r} must start with one of {known}")
    value = get_path(roots, parts)
    if not _is_float_leaf(value):
        raise ValueError(
            f"space: {leaf.path} must be a floating-point array leaf, got {type(value).__name__}"
            + (f" (fields: {', '.join(_field_names(value))})" if _field_names(value) else "")
        )
    base = np.asarray(value, dtype=float)
    shape = base.shape
    if leaf.mask is None:
        mask = np.ones(shape, dtype=bool)
    else:
        m = np.asarray(leaf.mask)
        if m.dtype != bool or (m.shape != shape and m.ndim != 0):
            raise ValueError(
                f"space: the mask of {leaf.path} must be a bool or bools of shape {shape} (one per entry), "
                f"got {np.asarray(leaf.mask).tolist()!r}"
            )
        mask = np.broadcast_to(m, shape)
    index = np.flatnonzero(mask.ravel())
    free = base.ravel()[index]
    if not np.all(np.isfinite(free)):
        raise ValueError(f"space: the free entries of {leaf.path} must be finite, got {free.tolist()}")
    log = bool(np.all(free > 0)) if leaf.log is None else bool(leaf.log)
    if log and np.any(free <= 0):
        raise ValueError(f"space: {leaf.path} searched in log space must be > 0, got {free.tolist()}")
    lo, hi = ((0.0 if log else -math.inf), math.inf) if leaf.bounds is None else leaf.bounds
    try:
        lo = np.broadcast_to(np.asarray(lo, dtype=float), shape).ravel()[index]
        hi = np.broadcast_to(np.asarray(hi, dtype=float), shape).ravel()[index]
    except ValueError:
        raise ValueError(f"space: the bounds of {leaf.path} must be scalars or arrays of shape {shape}") from None
    if np.any(np.isnan(lo) | np.isnan(hi)) or np.any(lo >= hi) or (log and np.any(lo < 0)):
        valid = "0 <= low < high" if log else "low < high"
        raise ValueError(
            f"space: the bounds of {leaf.path} must satisfy {valid}, got low {lo.tolist()}, high {hi.tolist()}"
        )
    if log:
        with np.errstate(divide="ignore"):
            lo, hi = np.log(lo), np.log(hi)
    stem = ("log_" if log else "") + (leaf.label or parts[-1])
    suffixes = _entry_suffixes(shape, channels)
    names = tuple(stem + suffixes[i] for i in index)
    return _Selected(leaf.path, parts, shape, index, log, names, lo, hi)


@dataclasses.dataclass(frozen=True, eq=False)
class Space:
    """Map between a flat parameter vector θ and a (controller, reference) pair.

    Build it with ``Space.build(problem, select, tie=...)`` (or ``gain_space`` for the SMC
    controllers). θ lists the free entries of the selected leaves in selection order, ln x
    for the leaves searched in log space.

    Attributes:
        controller, reference: the base pair (fixed entries and the starting point).
        tie: ``tie(controller, reference) -> (controller, reference)`` applied after
            unflattening, or ``None``.
        selected: the resolved selection.
        lo, hi: box bounds on θ, shape (n_params,).
    """

    controller: Any
    reference: Any
    tie: Callable[[Any, Any], tuple[Any, Any]] | None
    selected: tuple[_Selected, ...]
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def build(
        cls,
        problem: TuningProblem,
        select: Sequence[Any],
        *,
        tie: Callable[[Any, Any], tuple[Any, Any]] | None = None,
    ) -> Space:
        """The space of ``select`` around ``problem.controller`` and ``problem.reference``.

        Args:
            problem: supplies the base pair and the channel names of the parameter names.
            select: leaf paths, ``(path, mask)`` pairs or ``Leaf`` entries, e.g.
                ``["controller.kp", ("reference.y", [False, True, True])]``.
            tie: an optional pure function (or callable pytree, whose leaves are then
                selectable as ``"tie.<field>"``) applied after unflattening.

        Raises:
            ValueError: naming the entry, for a path that does not exist or is not a
                floating-point leaf, a mask of the wrong shape, log space for a non-positive
                leaf, bounds with low >= high, or a leaf selected twice.
        """
        if isinstance(select, (str, Leaf)):
            select = [select]
        roots = {"controller": problem.controller, "reference": problem.reference}
        if tie is not None:
            if not callable(tie):
                raise ValueError(f"space: tie must be callable (controller, reference) -> pair, got {tie!r}")
            roots["tie"] = tie
        channels = problem.channel_names()
        selected = []
        for entry in select:
            sel = _resolve(_as_leaf(entry), roots, channels)
            if any(s.parts == sel.parts for s in selected):
                raise ValueError(f"space: {sel.path} is selected twice")
            selected.append(sel)
        names = [n for s in selected for n in s.names]
        if len(set(names)) != len(names):
            raise ValueError(f"space: parameter names must be unique, got {names} (give the leaves labels)")
        lo = np.concatenate([s.lo for s in selected]) if selected else np.zeros(0)
        hi = np.concatenate([s.hi for s in selected]) if selected else np.zeros(0)
        return cls(problem.controller, problem.reference, tie, tuple(selected), lo, hi)

    @property
    def n_params(self) -> int:
        return int(self.lo.shape[0])

    @property
    def paths(self) -> tuple[str, ...]:
        return tuple(s.path for s in self.selected)

    def names(self) -> list[str]:
        """Parameter names in θ order, e.g. ``log_lam_theta``, ``log_k_a1``, ``log_rate_a2``, ``y_a1``."""
        return [n for s in self.selected for n in s.names]

    def at_bounds(self, theta: Any, rtol: float = 1e-3) -> list[dict]:
        """The parameters of θ that sit on a bound of the space: within ``rtol`` of the span
        hi - lo (of max(1, |bound|) for a half-open range) from a finite bound. One dict each, in θ order:
        ``name``, ``side`` ("lower"/"upper"), ``value`` and ``bound`` (θ's own units: the log for
        a leaf searched in log space) and, for those, ``natural`` = (e^value, e^bound)."""
        theta = np.asarray(theta, dtype=float)
        if theta.shape != self.lo.shape:
            raise ValueError(f"at_bounds: theta must have shape {self.lo.shape}, got {theta.shape}")
        logs = np.concatenate([np.full(sel.size, sel.log) for sel in self.selected]) if self.selected else []
        found = []
        for name, v, lo, hi, log in zip(self.names(), theta, self.lo, self.hi, logs):
            for side, bound in (("lower", lo), ("upper", hi)):
                scale = hi - lo if np.isfinite(hi - lo) else max(1.0, abs(bound))
                if np.isfinite(bound) and abs(v - bound) <= rtol * scale:
                    entry = {"name": name, "side": side, "value": float(v), "bound": float(bound)}
                    if log:
                        entry["natural"] = (float(np.exp(v)), float(np.exp(bound)))
                    found.append(entry)
        return found

    def _roots(self) -> dict[str, Any]:
        roots = {"controller": self.controller, "reference": self.reference}
        if self.tie is not None:
            roots["tie"] = self.tie
        return roots

    def flatten(self) -> np.ndarray:
        """θ of the base values (not clipped)."""
        roots = self._roots()
        parts = []
        for s in self.selected:
            x = np.asarray(get_path(roots, s.parts), dtype=float).ravel()[s.index]
            parts.append(np.log(x) if s.log else x)
        return np.concatenate(parts) if parts else np.zeros(0)

    def initial(self) -> jax.Array:
        """θ of the base values, clipped into the bounds."""
        return jnp.asarray(np.clip(self.flatten(), self.lo, self.hi))

    def clip(self, theta: jax.Array) -> jax.Array:
        return jnp.clip(theta, jnp.asarray(self.lo), jnp.asarray(self.hi))

    def unflatten(self, theta: jax.Array) -> tuple[Any, Any]:
        """The (controller, reference) of θ (pure JAX: works under jit, grad and vmap over θ)."""
        roots = self._roots()
        i = 0
        for s in self.selected:
            base = jnp.asarray(get_path(roots, s.parts))
            x = theta[i : i + s.size]
            i += s.size
            x = jnp.exp(x) if s.log else x
            new = base.ravel().at[s.index].set(x.astype(base.dtype)).reshape(s.shape)
            roots = set_path(roots, s.parts, new)
        controller, reference = roots["controller"], roots["reference"]
        if self.tie is not None:
            controller, reference = roots["tie"](controller, reference)
        return controller, reference

    def values(self, theta: Any) -> dict[str, float]:
        """``{name: value}`` of θ in the leaves' own units: exp of the log entries, named
        without their ``log_`` prefix (``{"lam_theta": 10.0, ...}``)."""
        theta = np.asarray(theta, dtype=float)
        out, i = {}, 0
        for s in self.selected:
            x = theta[i : i + s.size]
            i += s.size
            names = [n.removeprefix("log_") for n in s.names] if s.log else s.names
            out.update(zip(names, (np.exp(x) if s.log else x).tolist()))
        return out


# ---------------------------------------------------------------------------------------
# The SMC convenience builder.


def as_controller(problem: TuningProblem, base: Any = None) -> Any:
    """``base`` as a controller: ``problem.controller`` (None), itself (a controller), or
    ``problem.controller`` with ``base`` as its gains (a ``jf.SMCGains``)."""
    if base is None:
        return problem.controller
    if isinstance(base, jf.SMCGains):
        law = law_of(problem.controller)
        if not isinstance(getattr(law, "gains", None), jf.SMCGains):
            raise ValueError(
                f"gains given, but problem.controller ({type(problem.controller).__name__}) has no SMC gains"
            )
        return with_law(problem.controller, dataclasses.replace(law, gains=base))
    if not callable(base):
        raise ValueError(f"expected a jf.Controller or jf.SMCGains, got {type(base).__name__}")
    return base


def smc_gains(controller: Any) -> jf.SMCGains | None:
    """The controller's ``jf.SMCGains`` (``controller.gains``, or its law's), or None if it has none."""
    gains = getattr(law_of(controller), "gains", None)
    return gains if isinstance(gains, jf.SMCGains) else None


def _mask(name: str, m: Any, n: int) -> np.ndarray:
    arr = np.asarray(m)
    if arr.dtype.kind in "iu" and np.all((arr == 0) | (arr == 1)):
        arr = arr.astype(bool)
    if arr.dtype != bool or arr.shape not in ((), (n,)):
        raise ValueError(f"tuner.{name} must be a bool or {n} bools (one per channel), got {m!r}")
    return np.broadcast_to(arr, (n,)).copy()


def gain_space(
    problem: TuningProblem,
    base: Any = None,
    *,
    free_lam: Any = True,
    free_k: Any = True,
    tune_eps: bool = False,
    lam_bounds: tuple[float, float] = (1e-3, math.inf),
    k_span: float = 1e6,
    rate_limit: Any = None,
    rate_floor: Any = 1.0,
    extra: Sequence[Any] = (),
) -> Space:
    """The search space of a SMC controller's gains around ``base``.

    θ is [log λ of the free channels, log k of the free channels] and, with ``tune_eps``,
    the log switching rate log(k_i / ε_i) of every channel (``SwitchingRate``, starting at
    the base gains' own ε). Otherwise ε follows k by the problem's ``eps_rule`` (a tie),
    or keeps its base values (``"fixed"``).

    Args:
        problem: the tuning problem (its dt bounds the rates, its ε rule gives ε).
        base: the starting controller or its ``jf.SMCGains`` (default ``problem.controller``);
            it must have ``jf.SMCGains`` as ``gains`` (``jf.DecoupledSMC``, ``jf.JointLinearisedSMC``).
        free_lam, free_k: a bool or one bool per channel (True: optimised).
        tune_eps: also optimise the switching rate k/ε per channel.
        lam_bounds: bounds on λ [1/s]; the upper one is capped at ``problem.rate_limit()``.
        k_span: k may move by this factor either way from its base value.
        rate_limit: largest λ and k/ε [1/s], a scalar or one per channel (default and cap:
            ``problem.rate_limit()``, half RK4's limit / dt), e.g. tighter for a channel whose
            loop gain the plant amplifies (``tuning.structures``: the collocated hub).
        rate_floor: smallest k/ε [1/s] searched with ``tune_eps``, a scalar or one per channel (1).
        extra: more leaves to search (``Leaf`` entries or paths, e.g. the reference's duration).

    Raises:
        ValueError: naming the setting, for masks of the wrong length, bad bounds, or base
            gains outside the region where RK4 is stable at ``problem.dt``.
    """
    controller = as_controller(problem, base)
    gains = smc_gains(controller)
    if gains is None:
        raise ValueError(
            f"gain_space needs a SMC controller (controller.gains a jf.SMCGains), got {type(controller).__name__}: "
            "build a tuning.space.Space of its leaves instead"
        )
    n = int(np.shape(gains.lam)[-1]) if np.ndim(gains.lam) else 1
    gains.validate(n)
    free = [_mask("free_lam", free_lam, n), _mask("free_k", free_k, n)]
    rate_max = problem.rate_limit()
    if rate_limit is not None:
        rate_max = np.minimum(rate_max, np.broadcast_to(np.asarray(rate_limit, dtype=float), (n,)))
    lam_lo, lam_hi = float(lam_bounds[0]), np.minimum(float(lam_bounds[1]), rate_max)
    if not (0.0 < lam_lo and np.all(lam_lo < lam_hi)):
        raise ValueError(
            f"tuner.lam_bounds must satisfy 0 < low < high <= {np.max(rate_max):.4g} 1/s, got {lam_bounds}"
        )
    if not (k_span > 1.0 and math.isfinite(k_span)):
        raise ValueError(f"tuner.k_span must be a finite factor > 1, got {k_span!r}")
    lam0 = np.asarray(gains.lam, dtype=float)
    k0 = np.asarray(gains.k, dtype=float)
    eps0 = np.asarray(gains.eps, dtype=float)
    fixed = problem.eps_rule == "fixed"
    # k/eps at the start: their own eps when eps is tuned (a run continued from tuned gains
    # starts where they are) or fixed, else the rule's.
    rates = k0 / (eps0 if (tune_eps or fixed) else np.asarray(problem.eps_for(k0)))
    switching = getattr(law_of(controller), "switching", None)
    # A relative 1e-9 of slack: gains tuned up to the bound come back with k/eps = bound up to round-off.
    slack = rate_max * (1.0 + 1e-9)
    if np.any(lam0 > slack) or (switching != "sign" and np.any(rates > slack)):
        raise ValueError(
            f"initial gains are too fast for dt = {problem.dt:g} s: lambda = {lam0.tolist()} and k/eps = "
            f"{rates.tolist()} 1/s must stay <= {np.asarray(rate_max).tolist()} 1/s "
            f"(half RK4's limit {jf.RK4_STABILITY_LIMIT} / dt, or the rate_limit given)"
        )
    k_hi = k0 * k_span
    if fixed and not tune_eps and switching != "sign":
        k_hi = np.minimum(k_hi, rate_max * eps0)  # a fixed eps bounds k through the switching rate k/eps
    at = law_path(controller)
    select = [
        Leaf(f"{at}.gains.lam", mask=free[0], log=True, bounds=(lam_lo, lam_hi)),
        Leaf(f"{at}.gains.k", mask=free[1], log=True, bounds=(k0 / k_span, np.maximum(k_hi, k0))),
    ]
    tie: Any = None
    if tune_eps:
        tie = SwitchingRate(jnp.asarray(rates, dtype=jnp.result_type(gains.k)))
        floor = np.broadcast_to(np.asarray(rate_floor, dtype=float), (n,)).copy()
        if np.any(rates < floor * (1 - 1e-9)) or np.any(floor >= rate_max):
            raise ValueError(f"the switching rates k/eps {rates.tolist()} 1/s must start within [rate_floor, "
                             f"rate_limit] = [{floor.tolist()}, {np.asarray(rate_max).tolist()}]")  # fmt: skip
        select.append(Leaf("tie.rate", log=True, bounds=(floor, rate_max)))  # floor <= k/eps <= rate_max
    elif not fixed:
        tie = EpsFollowsK(problem)
    select.extend(extra)
    return Space.build(problem.replace(controller=controller), select, tie=tie)
