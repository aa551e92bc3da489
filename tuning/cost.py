"""Differentiable tuning cost of a closed-loop response (pure JAX).

Every term is dimensionless, so that the weights of ``CostWeights`` compare like with like.
With e(t) = (y_1(t) - r_1(t)) / slew the joint tracking error relative to the slew, T the
horizon, u_i the commanded voltages and U_i their limits:

    settle    = (1/T) ∫ σ( ln(|e| / tol) / width ) dt          soft settle time / horizon
    slew      = (1/T) ∫ max_{s >= t} σ( m(s) / width ) dt      soft slew time / horizon
    track     = (1/T) ∫ e² dt
    vibration = (1/T) ∫ Σ_i ((y_i - r_i) / vib_scale)² dt      modal tip contributions
    voltage   = Σ_i h_i²,   h_i = max(0, ln( max_t |u_i| / ((1 - margin) U_i) ))
    effort    = (1/T) ∫ mean_i (u_i / U_i)² dt
    chatter   = mean_i TV(u_i) / (2 U_i)                          full-limit swings

tol is the problem's ``spec.settle_tol``; m = width · logaddexp(ln(|e_T| / tol) / width, ln(|w| / tip_tol) / width)
is a smooth maximum of the log-ratios to their bands of the joint's distance to its final
target, e_T = (y_1 - r_1(T)) / slew, and of the tip deflection
(w = Σ_i φ_i(L) a_i, tip_tol the spec's ``tip_tol_m``), and the running maximum from the end
makes the integral the last time the slew is not done (for hard indicators exactly).
For robust tuning the per-plant costs are aggregated by a risk measure (``aggregate``); the
``"pass"`` risk instead uses each plant's pass margin (``jf.Spec.margin``: the largest of
ln(max_t |u_i| / U_i), ln(|e(T)| / tol) and ln(max_t |y_i| / max_modal_tip), negative when
the plant passes), and minimises the soft failure rate mean σ(margin / pass_temperature).

σ is the logistic function. For an exponentially settling error the soft indicator is
symmetric about the crossing of the band, so its integral equals the settle time (last
time outside the band) whatever the width; unlike the hard settle time it has a gradient.
The voltage penalty is zero while every commanded voltage is inside its limit less the
margin, and grows quadratically in the log of the excess outside; it is C¹ (its square
hinge has no kink).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf
from jaxflex._validation import tracing as _tracing

from .problem import TuningProblem

RISKS = ("mean", "cvar", "pass")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CostTerms:
    """The dimensionless cost terms of one response (see the module docstring)."""

    settle: jax.Array
    slew: jax.Array
    track: jax.Array
    vibration: jax.Array
    voltage: jax.Array
    effort: jax.Array
    chatter: jax.Array

    def as_dict(self) -> dict[str, jax.Array]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Evaluation:
    """Cost and measures of a controller on one plant, or aggregated over a batch of plants.

    Attributes:
        cost: total cost [-] (for a batch: the risk measure over the plants).
        terms: ``CostTerms`` (for a batch: their means over the plants).
        metrics: ``jf.Metrics`` of the response (for a batch: worst cases over the plants;
            ``final_error_m`` as the largest |error|).
        pass_margin: ``jf.Spec.margin`` [-] (< 0: passes; batch: the worst).
        soft_fail: σ(pass_margin / pass_temperature) [-] (batch: the mean).
        soft_settle_s: the soft settle time [s] (batch: the worst).
        feasible: every commanded voltage within its limit (batch: on every plant).
        plant_costs: the per-plant costs of a batch (``None`` for one plant).
    """

    cost: jax.Array
    terms: CostTerms
    metrics: jf.Metrics
    pass_margin: jax.Array
    soft_fail: jax.Array
    soft_settle_s: jax.Array
    feasible: jax.Array
    plant_costs: jax.Array | None = None


def voltage_penalty(u: jax.Array, u_limit: jax.Array, margin: float = 0.0) -> jax.Array:
    """Smooth limit penalty of commanded voltages u [V], shape (n_samples, n_inputs).

    Zero while |u_i| <= (1 - margin) * u_limit_i at every sample; outside it is the
    squared log-excess of the peak, summed over inputs (dimensionless). Only the peak
    counts: a time average would reward a brief excursion, and the limit is on the peak.
    The excess is measured in log units so that its gradient with respect to log-gains
    stays of order one from 10^5 V down to the limit (a relative excess would make it
    span ten decades, which stalls Adam's step normalisation).
    """
    peak = jnp.max(jnp.abs(u), axis=-2)
    excess = jax.nn.relu(jnp.log(peak / ((1.0 - margin) * u_limit)))
    return jnp.sum(excess**2, axis=-1)


def _unit(width: Any) -> bool:
    """Whether ``width`` is a concrete 1 (the default): then the soft indicators σ(ln a) are
    evaluated as 1 / (1 + 1/a), equal to round-off and ~3x cheaper than a logarithm and an
    exponential per sample (README, "Speed on the CPU")."""
    return isinstance(width, (int, float)) and float(width) == 1.0


def _reverse_cummax(v: jax.Array) -> jax.Array:
    """``lax.cummax(v, axis=0, reverse=True)`` as a sequential scan from the end: on the CPU one
    pass over the samples is ~5x cheaper than the log-depth tree ``lax.cummax`` compiles to; the
    values are the same (a maximum does not round) and so is the derivative, but where two samples
    tie exactly (each then gets half: ``jnp.maximum``'s rule, met in a different order)."""
    _, out = jax.lax.scan(lambda m, x: (jnp.maximum(m, x),) * 2, v[-1], v, reverse=True)
    return out


def soft_settle_time(t: jax.Array, e_rel: jax.Array, tol: float = 0.01, width: float = 1.0) -> jax.Array:
    """Smooth settle time [s]: time spent outside the band |e_rel| <= tol, softly counted.

    ``e_rel`` is the error relative to the move, shape (n_samples,); ``width`` is the
    softness in e-folds of |e_rel| / tol (the indicator is σ(ln(|e_rel| / tol) / width)).
    """
    if _unit(width):  # σ(ln a) = 1 / (1 + 1/a): the same indicator without a logarithm or an exponential
        inside = 1.0 / (1.0 + tol / jnp.sqrt(e_rel**2 + (1e-9 * tol) ** 2))
    else:
        log_ratio = 0.5 * jnp.log(e_rel**2 + (1e-9 * tol) ** 2) - jnp.log(tol)
        inside = jax.nn.sigmoid(log_ratio / width)
    dt = t[1] - t[0]
    # Trapezoid weights: each sample covers dt, the end samples half of it.
    return dt * (jnp.sum(inside) - 0.5 * (inside[0] + inside[-1]))


def soft_slew_time(
    t: jax.Array, e_rel: jax.Array, tip: jax.Array, tol: float = 0.01, tip_tol: float = 1e-4, width: float = 1.0
) -> jax.Array:
    """Smooth slew time [s]: the last time the joint (``e_rel``: its distance to the final
    target, relative to the move) is outside ``tol`` or the tip deflection ``tip`` [m]
    outside ``tip_tol``, softly counted.

    The indicator σ(m / width) of the smooth maximum m of the two log-ratios is replaced by
    its running maximum from the end (a cumulative maximum), so an oscillating tip counts until
    its last excursion, not only while it is out.
    """
    if _unit(width):  # e^m = a_e + a_w, σ(m) = 1 / (1 + 1/e^m): no logarithm or exponential
        ratio = jnp.sqrt(e_rel**2 + (1e-9 * tol) ** 2) / tol + jnp.sqrt(tip**2 + (1e-9 * tip_tol) ** 2) / tip_tol
        indicator = 1.0 / (1.0 + 1.0 / ratio)
    else:
        log_e = 0.5 * jnp.log(e_rel**2 + (1e-9 * tol) ** 2) - jnp.log(tol)
        log_w = 0.5 * jnp.log(tip**2 + (1e-9 * tip_tol) ** 2) - jnp.log(tip_tol)
        m = width * jnp.logaddexp(log_e / width, log_w / width)
        indicator = jax.nn.sigmoid(m / width)
    outside = _reverse_cummax(indicator)
    dt = t[1] - t[0]
    return dt * (jnp.sum(outside) - 0.5 * (outside[0] + outside[-1]))


def _time_mean(x: jax.Array) -> jax.Array:
    """(1/T) ∫ x dt by the trapezoid rule over the sample axis (axis 0)."""
    return (jnp.sum(x, axis=0) - 0.5 * (x[0] + x[-1])) / (x.shape[0] - 1)


def fixed_slew(problem: TuningProblem, reference: Any = None) -> float | None:
    """The joint move r_1(T) [m] of a reference whose leaves are concrete (not being tuned), else None.

    The cost then divides by this constant (as ``problem.slew``), which keeps the compiled
    cost, and the tuner's path, to the bit of a cost written for a fixed set-point; a traced
    reference gets the traced ``jf.slew`` of its trajectory.
    """
    ref = jf.as_reference(problem.reference if reference is None else reference)
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(ref)):
        return None
    dtype = jnp.result_type(problem.model.A)
    if _tracing():
        with jax.ensure_compile_time_eval():  # concrete leaves under a jit: evaluate now, not in the trace
            r = ref(jnp.asarray(problem.t_final, dtype=dtype))[0]
    else:  # compiled: one program per reference type, where op by op each operation compiles on its own
        r = _position_at(ref, np.asarray(problem.t_final, dtype=dtype))
    return float(np.asarray(r)[0])  # from rest at zero: y_1(0) = 0


@jax.jit
def _position_at(reference: Any, t: jax.Array) -> jax.Array:
    return reference(t)[0]


def cost_terms(problem: TuningProblem, traj: jf.Trajectory, slew: Any = None) -> CostTerms:
    """The dimensionless cost terms of a trajectory (see the module docstring).

    ``slew``: the joint move [m] (default ``jf.slew(traj)``, traced; see ``fixed_slew``).
    """
    w = problem.weights
    limits = jnp.asarray(problem.limits, dtype=traj.u.dtype)
    slew = jf.slew(traj) if slew is None else slew
    e_rel = (traj.y[:, 0] - traj.r[:, 0]) / slew
    modal = (traj.y[:, 1:] - traj.r[:, 1:]) / w.vib_scale_m
    u_rel = traj.u / limits[None, :]
    du = jnp.diff(traj.u, axis=0) / limits[None, :]
    return CostTerms(
        settle=soft_settle_time(traj.t, e_rel, problem.spec.settle_tol, w.settle_width) / problem.t_final,
        slew=soft_slew_time(
            traj.t,
            (traj.y[:, 0] - jf.slew_target(traj)[0]) / slew,  # the joint against its final target r_1(inf)
            jf.tip_deflection(traj),
            problem.spec.settle_tol,
            problem.spec.recorder_tip_tol_m,
            w.settle_width,
        )
        / problem.t_final,
        track=_time_mean(e_rel**2),
        vibration=_time_mean(jnp.sum(modal**2, axis=-1)),
        voltage=voltage_penalty(traj.u, limits, w.voltage_margin),
        effort=_time_mean(jnp.mean(u_rel**2, axis=-1)),
        chatter=jnp.mean(jnp.sum(jnp.sqrt(du**2 + 1e-24), axis=0)) / 2.0,
    )


def total_cost(problem: TuningProblem, terms: CostTerms) -> jax.Array:
    """Σ weight · term over the terms of ``cost_terms``."""
    w = problem.weights
    return sum(getattr(w, name) * value for name, value in terms.as_dict().items())


def simulate_response(
    problem: TuningProblem, controller: Any = None, plant: jf.Model | None = None, reference: Any = None
) -> jf.Trajectory:
    """The closed-loop response of ``controller`` (default: the problem's) on ``plant``
    (default: ``problem.truth``, the nominal model unless a truth plant is set), tracking
    ``reference`` (default: the problem's), in the problem's implementation."""
    return jf.simulate(
        problem.truth if plant is None else plant,
        problem.controller if controller is None else controller,
        problem.reference if reference is None else reference,
        t_final=float(problem.t_final),
        dt=float(problem.dt),
        u_limit=problem.limits if problem.saturate else None,
        implementation=problem.implementation,
    )


def evaluate(
    problem: TuningProblem, controller: Any = None, plant: jf.Model | None = None, reference: Any = None
) -> Evaluation:
    """Cost, its terms and the metrics of a controller on one plant (pure JAX).

    ``controller``, ``plant`` and ``reference`` default to the problem's. The settle time
    of ``metrics`` is the last time outside ``spec.settle_tol`` of the slew (``inf`` if it
    never settled); ``feasible`` means every commanded voltage within its limit. Called outside
    a trace, the simulation keeps ``jf.simulate``'s eager checks and the cost and metrics run as one
    compiled program (``compiled_evaluation``).
    """
    traj = simulate_response(problem, controller, plant, reference)  # outside a trace: eager checks, the jitted loop
    if _tracing():
        return evaluate_trajectory(problem, traj, reference)
    slew = fixed_slew(problem, reference)  # None for a traced reference (jax.grad op by op): its traced slew
    return compiled_evaluation(problem)(traj, jf.slew(traj) if slew is None else slew)


_COMPILED: list[tuple[TuningProblem, Any, Any]] = []


def _compiled(problem: TuningProblem, key: Any, make: Any) -> Any:
    """The compiled function ``make()`` of ``problem`` (by identity: a problem holds arrays and is not
    hashable) and ``key``; the last few are kept."""
    for known, k, fn in _COMPILED:
        if known is problem and k == key:
            return fn
    fn = make()
    _COMPILED.append((problem, key, fn))
    del _COMPILED[:-16]
    return fn


def compiled_evaluation(problem: TuningProblem) -> Any:
    """(trajectory, slew [m]) -> its ``Evaluation`` (``evaluate_trajectory``), compiled once per
    problem: the cost and metrics as one program. Op by op each of their ~200 operations is
    dispatched on its own (and compiled on its own the first time: seconds on a 2-core CPU);
    ``evaluate`` and ``evaluate_batch_plants`` called outside a trace, and the tuner's summaries,
    go through it. The slew, the only thing the reference gives the cost, is an argument."""
    return _compiled(
        problem, "evaluation", lambda: jax.jit(lambda traj, slew: evaluate_trajectory(problem, traj, slew=slew))
    )


def evaluate_trajectory(
    problem: TuningProblem, traj: jf.Trajectory, reference: Any = None, slew: float | None = None
) -> Evaluation:
    """``evaluate`` of a response already simulated (``traj``: ``simulate_response``'s, or
    ``jf.trajectory_from_states`` of its states); ``reference`` is the one it tracked.

    ``slew``: the joint move [m] (default ``fixed_slew(problem, reference)``, or the traced
    ``jf.slew(traj)`` where the reference is traced); pass it to evaluate under a ``jit`` whose
    reference is a closed-over constant (which the trace turns into tracers)."""
    slew = fixed_slew(problem, reference) if slew is None else slew
    slew = jf.slew(traj) if slew is None else slew
    terms = cost_terms(problem, traj, slew)
    metrics = jf.trajectory_metrics(traj, problem.spec.settle_tol, tip_tol_m=problem.spec.recorder_tip_tol_m)
    spec = problem.resolved_spec
    margin = spec.margin(metrics, slew)
    limits = jnp.asarray(problem.limits, dtype=metrics.peak_voltage_V.dtype)
    return Evaluation(
        cost=total_cost(problem, terms),
        terms=terms,
        metrics=metrics,
        pass_margin=margin,
        soft_fail=jax.nn.sigmoid(margin / problem.weights.pass_temperature),
        soft_settle_s=terms.settle * problem.t_final,
        feasible=jnp.all(metrics.peak_voltage_V <= limits),
    )


def aggregate(costs: jax.Array, risk: str = "mean", cvar_alpha: float = 0.9) -> jax.Array:
    """Risk measure of a batch of costs: their mean, or CVaR_alpha (mean of the worst 1 - alpha).

    CVaR takes the mean of the ceil((1 - alpha) n) largest costs (at least one), so
    ``cvar_alpha = 0`` is the mean and ``cvar_alpha -> 1`` the worst case. (``"pass"``, the
    soft failure rate, needs the plants' pass margins: ``aggregate_plants``.)
    """
    if risk == "mean":
        return jnp.mean(costs)
    if risk == "pass":
        raise ValueError('risk="pass" aggregates pass margins, not costs: use aggregate_plants')
    if risk == "cvar":
        n = costs.shape[0]
        m = max(1, min(n, int(-(-(1.0 - cvar_alpha) * n // 1))))
        return jnp.mean(jnp.sort(costs)[n - m :])
    raise ValueError(f"risk must be one of {RISKS}, got {risk!r}")


def evaluate_plant(problem: TuningProblem, risk: str = "mean"):
    """``evaluate`` as a function of (controller, reference, plant), guarded for ``risk="pass"``.

    For ``risk="pass"`` a plant whose cost or soft failure is not finite (a loop that
    diverged) counts as one failure with a derivative of zero: its tangents are masked
    before they enter the simulation (a custom JVP, so forward and reverse mode both see
    the mask), where masking the output alone would leave 0 * inf = NaN in the gradient.
    It costs one more forward simulation per plant. The mean and CVaR keep such a plant's
    NaN, which the tuner treats as a step to reject.
    """

    def plain(controller, reference, plant):
        return evaluate(problem, controller, plant, reference)

    if risk != "pass":
        return plain

    @jax.custom_jvp
    def guarded(controller, reference, plant):
        return plain(controller, reference, plant)

    @guarded.defjvp
    def _guarded_jvp(primals, tangents):
        out = plain(*primals)
        ok = jnp.isfinite(out.cost) & jnp.isfinite(out.soft_fail)

        def mask(t):
            return jnp.where(ok, t, jnp.zeros_like(t)) if jnp.issubdtype(t.dtype, jnp.inexact) else t

        _, out_dot = jax.jvp(plain, primals, jax.tree_util.tree_map(mask, tangents))
        return out, out_dot

    return guarded


def evaluate_batch_plants(
    problem: TuningProblem,
    controller: Any,
    plants: jf.Model,
    risk: str = "mean",
    cvar_alpha: float = 0.9,
    reference: Any = None,
) -> Evaluation:
    """``evaluate`` over a batch of plants (a ``jf.Model`` with a leading batch axis), aggregated
    by ``aggregate_plants`` (one ``vmap``; ``tuning.robust_evaluate`` bounds the memory). Called
    outside a trace it runs as one compiled program per (problem, risk, cvar_alpha)."""
    controller = problem.controller if controller is None else controller
    reference = problem.reference if reference is None else reference
    if not _tracing():  # one program, not ~200 operations dispatched (and first compiled) one by one
        fn = _compiled(
            problem,
            ("batch", risk, float(cvar_alpha)),
            lambda: jax.jit(lambda c, p, r: evaluate_batch_plants(problem, c, p, risk, cvar_alpha, r)),
        )
        return fn(controller, plants, reference)
    one = evaluate_plant(problem, risk)
    per_plant = jax.vmap(lambda p: one(controller, reference, p))(plants)
    return aggregate_plants(per_plant, risk, cvar_alpha)


def aggregate_plants(per_plant: Evaluation, risk: str = "mean", cvar_alpha: float = 0.9) -> Evaluation:
    """Combine per-plant ``Evaluation``s (leading plant axis) into one batch ``Evaluation``.

    ``cost`` is the risk measure of the plants' costs (``aggregate``) or, for ``risk="pass"``,
    the mean of their ``soft_fail`` indicators (a non-finite one counts as failed);
    ``plant_costs`` keeps the costs, ``terms`` are means, and the metrics worst cases.
    """
    if risk == "pass":
        cost = jnp.mean(jnp.where(jnp.isfinite(per_plant.soft_fail), per_plant.soft_fail, 1.0))
    else:
        cost = aggregate(per_plant.cost, risk, cvar_alpha)
    m = per_plant.metrics
    worst = jf.Metrics(
        peak_voltage_V=jnp.max(m.peak_voltage_V, axis=0),
        settle_time_s=jnp.max(m.settle_time_s),
        max_modal_tip_m=jnp.max(m.max_modal_tip_m, axis=0),
        slew_time_s=jnp.max(m.slew_time_s),
        max_tip_m=jnp.max(m.max_tip_m),
        final_error_m=jnp.max(jnp.abs(m.final_error_m), axis=0),
        diverged_step=jnp.max(m.diverged_step),
    )
    return Evaluation(
        cost=cost,
        terms=jax.tree_util.tree_map(jnp.mean, per_plant.terms),
        metrics=worst,
        pass_margin=jnp.max(per_plant.pass_margin),
        soft_fail=jnp.mean(per_plant.soft_fail),
        soft_settle_s=jnp.max(per_plant.soft_settle_s),
        feasible=jnp.all(per_plant.feasible),
        plant_costs=per_plant.cost,
    )
