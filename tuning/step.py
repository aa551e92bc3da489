"""The tuner's state and its step, the optax way: ``TunerState``, ``Stepper`` (init and the
jitted step) and ``advance`` (accept or reject the step's result).

``Stepper.step`` is one jitted function of (θ, optimiser state, step scale, plants): the
cost and its gradient (``jax.value_and_grad``), the finiteness check, the optimiser update
and the clip into the space's bounds. Its inputs keep their shapes and dtypes, so it
compiles once; ``Stepper.traces`` counts how often JAX traced it (a Python counter
incremented inside the traced function), which is the number of compilations.

``advance`` is the host-side bookkeeping of one step: a step whose cost or gradient is not
finite is not applied (the state goes back to the previous point with half the step
scale, and the rejection is counted); an accepted one appends a history record (the old
``history.json`` format), doubles a reduced scale back towards 1 and keeps the best point
(feasible first, then lowest cost). The records live in a ``History``: an immutable sequence
shared between the states of a run, which appends a record or replaces its last one in constant
time, so that a step costs the same at iteration 10 and at iteration 100 000.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .cost import Evaluation, evaluate
from .gradient import forward_value_and_grad, resolve_gradient
from .problem import TuningProblem
from .space import Space, get_path, smc_gains

OPTIMIZERS = ("adam", "lbfgs")


def make_optimizer(name: str, learning_rate: float, lr_decay: float) -> optax.GradientTransformation:
    """The optax transformation of the tuner (``"adam"`` or ``"lbfgs"``)."""
    if name == "adam":
        # Per-step exponential decay: the schedule depends on the step count only, so a
        # resumed run continues it exactly, whatever the total number of iterations.
        # Gradients are clipped to unit norm first: far outside the voltage limits the penalty's
        # gradient is 10^2-10^3 times the settle term's, and Adam's momentum would otherwise
        # carry that memory well past the limit once the penalty switches off. b2 = 0.9 lets
        # the step normalisation follow the gradient's magnitude as it falls. b1 = 0.5 (less
        # momentum than Adam's usual 0.9): with 0.9 the first approach overshoots the voltage
        # boundary and spends ~35 iterations coming back (default job: 70 simulations to the
        # grid's best cost with b1 = 0.9, 44 with 0.7, 39 with 0.5; same final gains).
        schedule = optax.exponential_decay(learning_rate, 1, lr_decay, end_value=learning_rate * 1e-3)
        return optax.chain(optax.clip_by_global_norm(1.0), optax.adam(schedule, b1=0.5, b2=0.9))
    if name == "lbfgs":
        return optax.lbfgs()
    raise ValueError(f"tuner.optimizer must be one of {OPTIMIZERS}, got {name!r}")


def strong(tree: Any) -> Any:
    """Leaves as arrays of explicit dtype (no weakly typed Python scalars)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepOutput:
    """What one jitted step returns.

    Attributes:
        theta, opt_state: the updated point and optimiser state (the inputs if not ``ok``).
        ok: the cost and its gradient were finite at the input point.
        evaluation: the ``Evaluation`` at the input point.
        controller, reference: the pair of the input point.
        trials: extra cost evaluations of the update (L-BFGS line search), int32.
    """

    theta: jax.Array
    opt_state: Any
    ok: jax.Array
    evaluation: Evaluation
    controller: Any
    reference: Any
    trials: jax.Array


class Stepper:
    """``init`` and the jitted ``step`` of one problem, space and optimiser.

    Args:
        problem: the tuning problem.
        space: the search space (``tuning.space.Space``).
        optimizer, learning_rate, lr_decay: see ``make_optimizer``.
        plants: optional batch of plants (robust cost through ``tuning.montecarlo.robust_evaluate``).
        risk, cvar_alpha, chunk_size: the robust cost's settings.
        evaluate_fn: ``(problem, controller, plant, reference) -> Evaluation`` for one plant
            (default ``tuning.cost.evaluate``).
        gradient: ``"auto"`` (default), ``"forward"`` or ``"reverse"``: how the step
            differentiates the cost (``tuning.gradient``; the same gradient to round-off).
    """

    def __init__(
        self,
        problem: TuningProblem,
        space: Space,
        *,
        optimizer: str = "adam",
        learning_rate: float = 0.3,
        lr_decay: float = 0.97,
        plants: Any = None,
        risk: str = "mean",
        cvar_alpha: float = 0.9,
        chunk_size: int = 8,
        evaluate_fn: Callable[..., Evaluation] | None = None,
        gradient: str = "auto",
    ):
        self.problem, self.space, self.plants = problem, space, plants
        self.optimizer = optimizer
        self.opt = make_optimizer(optimizer, learning_rate, lr_decay)
        self.risk, self.cvar_alpha, self.chunk_size = risk, cvar_alpha, int(chunk_size)
        self.evaluate_fn = evaluate if evaluate_fn is None else evaluate_fn
        self.gradient = resolve_gradient(
            gradient,
            space.n_params,
            robust=plants is not None,
            custom_cost=self.evaluate_fn is not evaluate,
            sampled=problem.sampled,
        )
        self.traces = 0
        self._jit = jax.jit(self._step)

    def value(self, theta: jax.Array, plants: Any) -> tuple[jax.Array, tuple[Evaluation, Any, Any]]:
        """(cost, (evaluation, controller, reference)) at θ."""
        controller, reference = self.space.unflatten(theta)
        if plants is None:
            ev = self.evaluate_fn(self.problem, controller, None, reference)
        else:
            from .montecarlo import robust_evaluate

            ev = robust_evaluate(
                self.problem, controller, plants, self.risk, self.cvar_alpha, reference=reference,
                chunk_size=self.chunk_size,
            )  # fmt: skip
        if not isinstance(ev, Evaluation):
            raise TypeError(f"the cost function must return a tuning.cost.Evaluation, got {type(ev).__name__}")
        return ev.cost, (ev, controller, reference)

    def init(self, theta: jax.Array) -> Any:
        """The optimiser state at θ."""
        return strong(self.opt.init(theta))

    def _step(self, theta, opt_state, scale, plants) -> StepOutput:
        self.traces += 1  # runs only while JAX traces: one trace per compilation
        if self.gradient == "forward":
            (value, (ev, controller, reference)), grad = forward_value_and_grad(self.problem, self.space, theta)
        else:
            (value, (ev, controller, reference)), grad = jax.value_and_grad(self.value, has_aux=True)(theta, plants)
        ok = jnp.isfinite(value) & jnp.all(jnp.isfinite(grad))
        safe_grad = jnp.where(ok, grad, 0.0)
        if self.optimizer == "lbfgs":
            updates, new_state = self.opt.update(
                safe_grad, opt_state, theta, value=jnp.where(ok, value, 0.0), grad=safe_grad,
                value_fn=lambda th: self.value(th, plants)[0],
            )  # fmt: skip
            trials = optax.tree_utils.tree_get(new_state, "num_linesearch_steps")
        else:
            updates, new_state = self.opt.update(safe_grad, opt_state, theta)
            trials = jnp.zeros((), jnp.int32)
        new_theta = jnp.where(ok, self.space.clip(theta + scale * updates), theta)
        # Same dtypes in as out (no weak types), so that the step never recompiles.
        new_state = jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o).astype(o.dtype), new_state, opt_state)
        return StepOutput(new_theta, new_state, ok, ev, controller, reference, jnp.asarray(trials, jnp.int32))

    def step(self, theta: jax.Array, opt_state: Any, scale: float) -> StepOutput:
        """One jitted step from θ with the update scaled by ``scale``."""
        return self._jit(theta, opt_state, np.float64(scale), self.plants)


class History(Sequence):
    """The history records of a run: an immutable sequence whose ``append`` and ``replace_last``
    return a new ``History`` in constant time (a linked list: a state and the states after it share
    their common records), so that a step's bookkeeping does not grow with the run.

    ``History(records)`` holds a copy of any sequence of records; it equals any sequence with the
    same records (a tuple or a list). ``tail(n)`` gives the last ``n`` records in O(n); indexing
    the last record is O(1), other indices and iteration are O(len) (a cached tuple).
    """

    __slots__ = ("_cache", "_len", "_node")

    def __init__(self, records: Sequence = ()):
        node = None
        for rec in records:
            node = (rec, node)
        self._node, self._len, self._cache = node, len(records), None

    @classmethod
    def _make(cls, node: tuple | None, n: int) -> History:
        h = cls.__new__(cls)
        h._node, h._len, h._cache = node, n, None
        return h

    def append(self, rec: dict) -> History:
        """This history with ``rec`` after its last record."""
        return History._make((rec, self._node), self._len + 1)

    def replace_last(self, rec: dict) -> History:
        """This history with its last record replaced by ``rec``."""
        if self._node is None:
            raise IndexError("replace_last of an empty history")
        return History._make((rec, self._node[1]), self._len)

    def tail(self, n: int) -> list:
        """The last ``n`` records (all of them if fewer), oldest first."""
        out, node = [], self._node
        for _ in range(min(n, self._len)):
            out.append(node[0])
            node = node[1]
        out.reverse()
        return out

    def _tuple(self) -> tuple:
        if self._cache is None:
            self._cache = tuple(self.tail(self._len))
        return self._cache

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, i: Any) -> Any:
        if isinstance(i, (int, np.integer)) and self._node is not None and int(i) in (-1, self._len - 1):
            return self._node[0]
        return self._tuple()[i]

    def __iter__(self) -> Iterator:
        return iter(self._tuple())

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sequence) or isinstance(other, (str, bytes)):
            return NotImplemented
        return len(other) == self._len and tuple(other) == self._tuple()

    __hash__ = None

    def __repr__(self) -> str:
        return f"History({list(self._tuple())!r})"


@dataclasses.dataclass(frozen=True)
class TunerState:
    """Everything a tuning run carries from one step to the next (and a checkpoint holds).

    Attributes:
        theta, opt_state: the current point and optimiser state.
        prev: (θ, optimiser state) of the last accepted point, where a rejected step returns.
        iteration: accepted iterations so far.
        n_simulations: closed-loop simulations run (rejected steps and line-search trials included).
        n_rejected: steps rejected for a non-finite cost or gradient.
        step_scale: factor on the optimiser's update (halved by a rejection, doubled back).
        retries: consecutive rejections.
        redo: the next accepted step re-evaluates the last recorded point (after a rejection).
        best, best_theta: the history record and θ of the best point so far.
        history: one record per iteration (``history.json``'s format), a ``History`` (any
            sequence given is copied into one).
        wall_time_s: wall time of earlier sessions of a resumed run [s].
    """

    theta: jax.Array
    opt_state: Any
    prev: tuple[jax.Array, Any] | None = None
    iteration: int = 0
    n_simulations: int = 0
    n_rejected: int = 0
    step_scale: float = 1.0
    retries: int = 0
    redo: bool = False
    best: dict | None = None
    best_theta: jax.Array | None = None
    history: History = dataclasses.field(default_factory=History)
    wall_time_s: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.history, History):
            object.__setattr__(self, "history", History(self.history))

    def replace(self, **changes: Any) -> TunerState:
        return dataclasses.replace(self, **changes)


def init_state(stepper: Stepper, theta: jax.Array | None = None) -> TunerState:
    """A fresh state at θ (default: the space's initial point)."""
    theta = stepper.space.initial() if theta is None else jnp.asarray(theta)
    return TunerState(theta=theta, opt_state=stepper.init(theta))


def _floats(x: Any) -> Any:
    arr = np.asarray(x, dtype=float)
    return arr.item() if arr.ndim == 0 else arr.tolist()


def _finite_or_none(x: Any) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def record(out: StepOutput, space: Space, iteration: int, scale: float, n_simulations: int) -> dict:
    """The history record of a step's input point (the keys of ``history.json``)."""
    ev = jax.device_get(out.evaluation)
    m = ev.metrics
    rec = {
        "iteration": iteration,
        "cost": float(ev.cost),
        "terms": {k: float(v) for k, v in ev.terms.as_dict().items()},
        "peak_voltage_V": _floats(m.peak_voltage_V),
        "settle_time_s": _finite_or_none(m.settle_time_s),
        "soft_settle_s": float(ev.soft_settle_s),
        "slew_time_s": _finite_or_none(m.slew_time_s),
        "max_modal_tip_m": _floats(m.max_modal_tip_m),
        "feasible": bool(ev.feasible),
    }
    gains = smc_gains(out.controller)
    if gains is not None:
        rec["gains"] = {name: _floats(getattr(gains, name)) for name in ("lam", "k", "eps")}
    roots = {"controller": out.controller, "reference": out.reference}
    leaves = {}
    for s in space.selected:
        if s.parts[0] != "tie" and (gains is None or s.parts[:2] != ("controller", "gains")):
            leaves[s.path] = _floats(get_path(roots, s.parts))
    if leaves:
        rec["leaves"] = leaves
    rec["step_scale"] = scale
    rec["simulations"] = n_simulations
    return rec


def better(rec: dict, best: dict | None) -> bool:
    """Feasible beats infeasible, then the lower cost."""
    if best is None:
        return True
    if rec["feasible"] != best["feasible"]:
        return rec["feasible"]
    return rec["cost"] < best["cost"]


class NonFiniteStart(ValueError):
    """The cost or its gradient is not finite at the first point: nothing to go back to."""


def advance(
    state: TunerState, out: StepOutput, space: Space, *, max_retries: int
) -> tuple[TunerState, dict | None, str | None]:
    """Account for one step: (new state, its history record or None, why to stop or None).

    A non-finite step returns to ``state.prev`` with half the scale (no record); after
    ``max_retries`` consecutive rejections the run stops (``"rejections"``). An accepted
    step after a rejection re-records the same point, marked ``"retried"``.

    Raises:
        NonFiniteStart: a non-finite step at the first point.
    """
    n_sims = state.n_simulations + 1 + int(out.trials)
    if not bool(out.ok):
        if state.prev is None:
            raise NonFiniteStart(
                f"the cost or its gradient is not finite at the initial point {space.values(state.theta)}: "
                "check the problem"
            )
        state = state.replace(n_simulations=n_sims, n_rejected=state.n_rejected + 1, retries=state.retries + 1)
        if state.retries > max_retries:
            return state, None, "rejections"
        theta, opt_state = state.prev
        return state.replace(theta=theta, opt_state=opt_state, step_scale=0.5 * state.step_scale, redo=True), None, None
    rec = record(out, space, state.iteration, state.step_scale, n_sims)
    history, iteration, scale, retries = state.history, state.iteration, state.step_scale, state.retries
    if state.redo:
        # Same point as the last record, now stepped with a smaller scale; the rejection
        # count and the reduced scale stand until a new point passes.
        rec["iteration"] = history[-1]["iteration"]
        rec["retried"] = True
        history = history.replace_last(rec)
        iteration -= 1
    else:
        history = history.append(rec)
        retries = 0
        if len(history) > 1:
            scale = min(1.0, 2.0 * scale)
            rec["step_scale"] = scale
    best, best_theta = (rec, state.theta) if better(rec, state.best) else (state.best, state.best_theta)
    new = state.replace(
        theta=out.theta,
        opt_state=out.opt_state,
        prev=(state.theta, state.opt_state),
        iteration=iteration + 1,
        n_simulations=n_sims,
        step_scale=scale,
        retries=retries,
        redo=False,
        best=best,
        best_theta=best_theta,
        history=history,
    )
    return new, rec, None
