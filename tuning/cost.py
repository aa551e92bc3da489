"""Differentiable tuning cost of a closed-loop response (pure JAX).

Every term is dimensionless, so that the weights of ``CostWeights`` compare like with like.
With e(t) = (y_1(t) - y_ref,1) / slew the joint error relative to the slew, T the horizon,
u_i the commanded voltages and U_i their limits:

    settle    = (1/T) ∫ σ( ln(|e| / tol) / width ) dt          soft settle time / horizon
    track     = (1/T) ∫ e² dt
    vibration = (1/T) ∫ Σ_i ((y_i - y_ref,i) / vib_scale)² dt    modal tip contributions
    voltage   = Σ_i h_i²,   h_i = max(0, ln( max_t |u_i| / ((1 - margin) U_i) ))
    effort    = (1/T) ∫ mean_i (u_i / U_i)² dt
    chatter   = mean_i TV(u_i) / (2 U_i)                          full-limit swings

For robust tuning the per-plant costs are aggregated by a risk measure (``aggregate``); the
``"pass"`` risk instead uses each plant's pass margin (``pass_margin``), the largest of

    ln(max_t |u_i| / U_i)            every commanded voltage within its limit
    ln(|e(T)| / tol)                 the joint inside the settling band at the horizon
    ln(max_t |y_i| / pass_modal_tip) every modal tip contribution below the threshold

(negative: the plant passes, with that much margin in log units), and minimises the soft
failure rate mean σ(margin / pass_temperature).

σ is the logistic function. For an exponentially settling error the soft indicator is
symmetric about the crossing of the band, so its integral equals the settle time (last
time outside the band) whatever the width; unlike the hard settle time it has a gradient.
The voltage penalty is zero while every commanded voltage is inside its limit less the
margin, and grows quadratically in the log of the excess outside; it is C¹ (its square
hinge has no kink).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

import jaxflex as jf

from .problem import TuningProblem

RISKS = ("mean", "cvar", "pass")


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


def soft_settle_time(t: jax.Array, e_rel: jax.Array, tol: float = 0.01, width: float = 1.0) -> jax.Array:
    """Smooth settle time [s]: time spent outside the band |e_rel| <= tol, softly counted.

    ``e_rel`` is the error relative to the move, shape (n_samples,); ``width`` is the
    softness in e-folds of |e_rel| / tol (the indicator is σ(ln(|e_rel| / tol) / width)).
    """
    log_ratio = 0.5 * jnp.log(e_rel**2 + (1e-9 * tol) ** 2) - jnp.log(tol)
    inside = jax.nn.sigmoid(log_ratio / width)
    dt = t[1] - t[0]
    # Trapezoid weights: each sample covers dt, the end samples half of it.
    return dt * (jnp.sum(inside) - 0.5 * (inside[0] + inside[-1]))


def _time_mean(x: jax.Array) -> jax.Array:
    """(1/T) ∫ x dt by the trapezoid rule over the sample axis (axis 0)."""
    return (jnp.sum(x, axis=0) - 0.5 * (x[0] + x[-1])) / (x.shape[0] - 1)


def cost_terms(problem: TuningProblem, traj: jf.Trajectory) -> dict[str, jax.Array]:
    """The dimensionless cost terms of a trajectory (see the module docstring)."""
    w = problem.weights
    y_ref = jnp.asarray(problem.y_ref, dtype=traj.y.dtype)
    limits = jnp.asarray(problem.limits, dtype=traj.u.dtype)
    e_rel = (traj.y[:, 0] - y_ref[0]) / problem.slew
    modal = (traj.y[:, 1:] - y_ref[None, 1:]) / w.vib_scale_m
    u_rel = traj.u / limits[None, :]
    du = jnp.diff(traj.u, axis=0) / limits[None, :]
    return {
        "settle": soft_settle_time(traj.t, e_rel, w.settle_tol, w.settle_width) / problem.t_final,
        "track": _time_mean(e_rel**2),
        "vibration": _time_mean(jnp.sum(modal**2, axis=-1)),
        "voltage": voltage_penalty(traj.u, limits, w.voltage_margin),
        "effort": _time_mean(jnp.mean(u_rel**2, axis=-1)),
        "chatter": jnp.mean(jnp.sum(jnp.sqrt(du**2 + 1e-24), axis=0)) / 2.0,
    }


def total_cost(problem: TuningProblem, terms: dict[str, jax.Array]) -> jax.Array:
    """Σ weight · term over the terms of ``cost_terms``."""
    w = problem.weights
    return sum(getattr(w, name) * value for name, value in terms.items())


def simulate_gains(problem: TuningProblem, gains: jf.SMCGains, plant: jf.Model | None = None) -> jf.Trajectory:
    """The closed-loop response of ``gains`` on ``plant`` (default: the nominal model)."""
    return jf.simulate(
        problem.model,
        problem.decoupling,
        gains,
        problem.y_ref,
        t_final=float(problem.t_final),
        dt=float(problem.dt),
        switching=problem.switching,
        plant=plant,
        u_limit=problem.limits if problem.saturate else None,
    )


def pass_margin(problem: TuningProblem, peak_v: jax.Array, final_error: jax.Array, modal_tip: jax.Array) -> jax.Array:
    """Largest log-ratio of a pass criterion to its threshold (< 0: the plant passes) [-].

    The criteria are those of ``tuning.Spec()``: every peak commanded voltage within its
    limit, the joint inside the settling band at the horizon, and every peak modal tip
    contribution below ``weights.pass_modal_tip_m`` (5 mm). The band is
    ``weights.settle_tol`` of the slew (1 %, the band ``tuning.monte_carlo`` judges by;
    change both together).
    """
    w = problem.weights
    limits = jnp.asarray(problem.limits, dtype=peak_v.dtype)
    tiny = jnp.finfo(peak_v.dtype).tiny
    margins = jnp.concatenate(
        [
            jnp.log(jnp.maximum(peak_v, tiny) / limits),
            jnp.log(jnp.maximum(jnp.abs(final_error[:1]), tiny) / (w.settle_tol * abs(problem.slew))),
            jnp.log(jnp.maximum(modal_tip, tiny) / w.pass_modal_tip_m),
        ]
    )
    return jnp.max(margins)


def evaluate(problem: TuningProblem, gains: jf.SMCGains, plant: jf.Model | None = None) -> dict[str, jax.Array]:
    """Cost, its terms and the report metrics of one gain set on one plant (pure JAX).

    Returns a dict with ``cost`` (-), ``terms`` (dict), ``pass_margin`` and ``soft_fail``
    (``pass_margin``; σ(margin / pass_temperature)), ``peak_voltage_V`` (n_inputs,),
    ``settle_time_s`` (last time outside 1% of the slew, ``inf`` if never settled),
    ``soft_settle_s``, ``max_modal_tip_m`` (n_modes,), ``final_error`` (n_outputs, m) and
    ``feasible`` (every commanded voltage within its limit).
    """
    traj = simulate_gains(problem, gains, plant)
    terms = cost_terms(problem, traj)
    y_ref = jnp.asarray(problem.y_ref, dtype=traj.y.dtype)
    peak = jf.peak_voltage(traj)
    final = jf.final_error(traj, y_ref)
    modal = jf.max_modal_tip(traj)
    margin = pass_margin(problem, peak, final, modal)
    return {
        "pass_margin": margin,
        "soft_fail": jax.nn.sigmoid(margin / problem.weights.pass_temperature),
        "cost": total_cost(problem, terms),
        "terms": terms,
        "peak_voltage_V": peak,
        "settle_time_s": jf.settle_time(traj.t, traj.y[:, 0], y_ref[0], problem.weights.settle_tol),
        "soft_settle_s": terms["settle"] * problem.t_final,
        "max_modal_tip_m": modal,
        "final_error": final,
        "feasible": jnp.all(peak <= jnp.asarray(problem.limits, dtype=peak.dtype)),
    }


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
    """``evaluate`` as a function of (gains, plant), guarded for the ``"pass"`` risk.

    For ``risk="pass"`` a plant whose cost or soft failure is not finite (a loop that
    diverged) counts as one failure with a derivative of zero: its tangents are masked
    before they enter the simulation (a custom JVP, so forward and reverse mode both see
    the mask), where masking the output alone would leave 0 * inf = NaN in the gradient.
    It costs one more forward simulation per plant. The mean and CVaR keep such a plant's
    NaN, which the tuner treats as a step to reject.
    """

    def plain(gains, plant):
        return evaluate(problem, gains, plant)

    if risk != "pass":
        return plain

    @jax.custom_jvp
    def guarded(gains, plant):
        return plain(gains, plant)

    @guarded.defjvp
    def _guarded_jvp(primals, tangents):
        out = plain(*primals)
        ok = jnp.isfinite(out["cost"]) & jnp.isfinite(out["soft_fail"])

        def mask(t):
            return jnp.where(ok, t, jnp.zeros_like(t)) if jnp.issubdtype(t.dtype, jnp.inexact) else t

        _, out_dot = jax.jvp(plain, primals, jax.tree_util.tree_map(mask, tangents))
        return out, out_dot

    return guarded


def evaluate_batch_plants(
    problem: TuningProblem, gains: jf.SMCGains, plants: jf.Model, risk: str = "mean", cvar_alpha: float = 0.9
) -> dict[str, Any]:
    """``evaluate`` over a batch of plants (a ``jf.Model`` with a leading batch axis).

    ``cost`` is the risk measure of the per-plant costs (``"mean"``, ``"cvar"``) or their
    soft failure rate (``"pass"``, see ``aggregate_plants``); every other entry keeps the
    plant axis first, except ``peak_voltage_V`` and ``settle_time_s``, which are the
    worst case over the batch, and ``feasible`` (all plants feasible).
    """
    one = evaluate_plant(problem, risk)
    per_plant = jax.vmap(lambda p: one(gains, p))(plants)
    return aggregate_plants(per_plant, risk, cvar_alpha)


def aggregate_plants(per_plant: dict[str, Any], risk: str = "mean", cvar_alpha: float = 0.9) -> dict[str, Any]:
    """Combine per-plant ``evaluate`` results (leading plant axis) into one batch result.

    ``cost`` is the risk measure of the plants' costs (``aggregate``) or, for ``risk="pass"``,
    the mean of their ``soft_fail`` indicators; ``plant_costs`` keeps the costs, ``terms``
    are means, and the metrics are worst cases over the batch.
    """
    out = dict(per_plant)
    out["plant_costs"] = per_plant["cost"]
    if risk == "pass":
        # The soft failure rate; a non-finite indicator (a diverged plant) counts as failed.
        out["cost"] = jnp.mean(jnp.where(jnp.isfinite(per_plant["soft_fail"]), per_plant["soft_fail"], 1.0))
    else:
        out["cost"] = aggregate(per_plant["cost"], risk, cvar_alpha)
    out["terms"] = {k: jnp.mean(v) for k, v in per_plant["terms"].items()}
    out["peak_voltage_V"] = jnp.max(per_plant["peak_voltage_V"], axis=0)
    out["settle_time_s"] = jnp.max(per_plant["settle_time_s"])
    out["soft_settle_s"] = jnp.max(per_plant["soft_settle_s"])
    out["max_modal_tip_m"] = jnp.max(per_plant["max_modal_tip_m"], axis=0)
    out["final_error"] = jnp.max(jnp.abs(per_plant["final_error"]), axis=0)
    out["feasible"] = jnp.all(per_plant["feasible"])
    return out
