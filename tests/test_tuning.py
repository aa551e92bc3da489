"""The tuning cost, the search space, the gradient tuner, its checkpoints and the ``jaxflex tune`` command."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
import tuning
from jaxflex.cli import main
from tuning.checkpoint import Checkpointer, fingerprint
from tuning.cost import CostTerms, Evaluation, aggregate, voltage_penalty
from tuning.space import Leaf, Space
from tuning.step import NonFiniteStart, StepOutput, TunerState, advance

# Short horizons keep each compiled simulation small (500 RK4 steps).
T_SHORT = 0.5


@pytest.fixture(scope="module")
def problem():
    weights = tuning.CostWeights(effort=0.1, chatter=0.01, track=0.1)
    return tuning.default_problem(t_final=T_SHORT, dt=1e-3, weights=weights)


def _with_gains(problem, gains):
    return problem.replace(controller=problem.controller.replace(gains=gains))


def test_penalty_zero_inside_limits_and_growing_outside():
    limits = jnp.array([10.0, 200.0, 200.0])
    t = jnp.linspace(0.0, 1.0, 101)[:, None]
    shape = jnp.sin(2 * jnp.pi * t)
    inside = shape * (limits * jnp.array([0.999, 0.5, 1.0]))[None, :]
    assert float(voltage_penalty(inside, limits)) == 0.0
    # The margin reserves 1% of each limit: 99.9% of the motor limit is then outside.
    assert float(voltage_penalty(inside, limits, margin=0.01)) > 0.0
    values = [float(voltage_penalty(shape * limits[None, :] * f, limits)) for f in (1.01, 1.1, 2.0, 10.0, 1e3)]
    assert values[0] > 0.0
    assert all(b > a for a, b in itertools.pairwise(values))
    # Quadratic in the log of the peak excess, summed over inputs.
    np.testing.assert_allclose(values[2], 3 * math.log(2.0) ** 2, rtol=1e-3)
    # C1 at the limit: the gradient vanishes as the peak approaches it from outside.
    g = jax.grad(lambda f: voltage_penalty(shape * limits[None, :] * f, limits))(1.0 + 1e-6)
    assert 0.0 < float(g) < 1e-4


def test_soft_settle_time_matches_settle_time_for_exponential_decay():
    t = jnp.linspace(0.0, 20.0, 20001)
    e = -jnp.exp(-0.5 * t)
    hard = float(jf.settle_time(t, 1.0 + e, jnp.asarray(1.0), 0.01))
    soft = float(tuning.soft_settle_time(t, e, tol=0.01, width=1.0))
    assert hard == pytest.approx(math.log(100) / 0.5, abs=2e-3)
    assert soft == pytest.approx(hard, rel=2e-3)


def test_cvar_is_mean_of_worst_tail():
    c = jnp.array([1.0, 5.0, 2.0, 4.0, 3.0])
    assert float(aggregate(c, "mean")) == pytest.approx(3.0)
    assert float(aggregate(c, "cvar", 0.6)) == pytest.approx(4.5)
    assert float(aggregate(c, "cvar", 0.0)) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="risk"):
        aggregate(c, "worst")


def test_gain_space_keeps_the_log_gain_parametrisation(problem):
    # theta, bounds and names of the SMC space are those of the hard-coded space it replaces.
    space = tuning.gain_space(problem)
    ch = ("theta", "a1", "a2")
    assert space.names() == [f"log_lam_{c}" for c in ch] + [f"log_k_{c}" for c in ch]
    k0 = np.asarray(problem.controller.gains.k)
    np.testing.assert_array_equal(space.initial(), np.log(np.r_[[10.0] * 3, k0]))
    # The previous tuner's bounds, to the last bit: lambda in [1e-3, 1390] 1/s, k within 1e6 of the start.
    lo = [-6.907755278982137] * 3 + [-11.512925464970229, -16.11809565095832, -18.420680743952364]
    hi = [7.237059026124737] * 3 + [16.11809565095832, 11.512925464970229, 9.210340371976184]
    np.testing.assert_array_equal(space.lo, lo)
    np.testing.assert_array_equal(space.hi, hi)
    # eps follows k by the problem's rule (a tie), whatever theta says about k.
    theta = space.initial().at[3].set(math.log(0.02))
    ctrl, ref = jax.jit(space.unflatten)(theta)
    np.testing.assert_allclose(ctrl.gains.k, [0.02, 0.1, 0.01], rtol=1e-15)
    np.testing.assert_allclose(ctrl.gains.eps, np.asarray(ctrl.gains.k) / problem.eps_rate, rtol=1e-15)
    assert isinstance(ctrl, jf.DecoupledSMC) and isinstance(ref, jf.Setpoint)
    np.testing.assert_array_equal(ref.y, problem.reference.y)
    assert space.values(theta)["k_theta"] == pytest.approx(0.02)
    # tune_eps searches the switching rates log(k/eps), from the base gains' own eps, in [1, rate_limit].
    k = np.array([2.0, 0.1, 0.01])
    rates = np.array([700.0, 300.0, 500.0])
    base = jf.SMCGains.create([10.0, 10.0, 10.0], k, k / rates)
    free = tuning.gain_space(problem, base, free_lam=[True, False, False], tune_eps=True)
    assert free.names() == ["log_lam_theta", *[f"log_k_{c}" for c in ch], *[f"log_rate_{c}" for c in ch]]
    np.testing.assert_allclose(free.initial()[-3:], np.log(rates), rtol=1e-14)
    np.testing.assert_array_equal(free.lo[-3:], 0.0)
    np.testing.assert_array_equal(free.hi[-3:], math.log(problem.rate_limit()))
    np.testing.assert_allclose(free.unflatten(free.initial())[0].gains.eps, k / rates, rtol=1e-14)
    # A fixed eps bounds k through the rate k/eps; the joint-only controller has one channel.
    fixed = tuning.gain_space(problem.replace(eps_rule="fixed"), base, free_lam=False)
    np.testing.assert_allclose(fixed.hi, np.log(problem.rate_limit() * k / rates), rtol=1e-14)
    joint = problem.replace(controller=jf.JointLinearisedSMC.build(problem.model))
    assert tuning.gain_space(joint).names() == ["log_lam_theta", "log_k_theta"]


def test_space_selects_any_leaf_with_masks_ties_and_bounds(problem):
    double_k = lambda c, r: (c.replace(gains=dataclasses.replace(c.gains, eps=2 * c.gains.k)), r)  # noqa: E731
    space = Space.build(
        problem,
        [
            Leaf("controller.gains.lam", mask=[True, False, True], bounds=(1.0, 20.0)),
            ("reference.y", [False, True, True]),
        ],
        tie=double_k,
    )
    # Positive leaves in log space, the others (zero modal set-points) linearly; channel names.
    assert space.names() == ["log_lam_theta", "log_lam_a2", "y_a1", "y_a2"]
    assert space.n_params == 4 and space.paths == ("controller.gains.lam", "reference.y")
    np.testing.assert_allclose(space.lo, [0.0, 0.0, -np.inf, -np.inf])
    np.testing.assert_allclose(space.hi, [math.log(20.0)] * 2 + [np.inf] * 2)
    theta = jnp.array([math.log(2.0), math.log(50.0), 1e-3, -2e-3])
    clipped = space.clip(theta)
    assert float(clipped[1]) == pytest.approx(math.log(20.0))
    ctrl, ref = space.unflatten(clipped)
    np.testing.assert_allclose(ctrl.gains.lam, [2.0, 10.0, 20.0], rtol=1e-14)
    np.testing.assert_allclose(ref.y, [float(problem.reference.y[0]), 1e-3, -2e-3], rtol=1e-15)
    np.testing.assert_allclose(ctrl.gains.eps, 2 * np.asarray(ctrl.gains.k), rtol=1e-15)
    # The initial point is the base pair (within the bounds).
    ctrl0, ref0 = space.unflatten(space.initial())
    np.testing.assert_allclose(ctrl0.gains.lam, problem.controller.gains.lam, rtol=1e-15)
    np.testing.assert_array_equal(ref0.y, problem.reference.y)
    # Which parameters sit on a bound: within rtol of the span (of 1 where the range is half-open).
    span = math.log(20.0)
    on = space.at_bounds(jnp.array([0.0, span * (1 - 5e-4), 1e-3, -2e-3]))
    assert [(e["name"], e["side"]) for e in on] == [("log_lam_theta", "lower"), ("log_lam_a2", "upper")]
    assert on[1]["value"] == pytest.approx(span * (1 - 5e-4)) and on[1]["bound"] == pytest.approx(span)
    np.testing.assert_allclose(on[1]["natural"], [20.0 ** (1 - 5e-4), 20.0], rtol=1e-14)
    assert space.at_bounds(jnp.array([1e-2, span * (1 - 2e-3), 1e-3, -2e-3])) == []
    assert space.at_bounds(jnp.array([1e-2, 1.0, 1e9, -1e9])) == []  # infinite bounds are never reached
    with pytest.raises(ValueError, match=r"at_bounds: theta must have shape \(4,\), got \(3,\)"):
        space.at_bounds(jnp.zeros(3))
    # A half-open range: within rtol of max(1, |bound|) of its one bound.
    half = Space.build(problem, [Leaf("reference.y", mask=[False, True, True], bounds=(-50.0, np.inf))])
    assert [e["name"] for e in half.at_bounds(jnp.array([-50.0 + 0.04, -49.9]))] == ["y_a1"]
    assert half.at_bounds(jnp.array([5e-4, 1e3])) == []
    # A tuned reference is differentiated through the whole cost (its slew traced).
    refs = Space.build(problem, ["reference.y"])
    assert refs.names() == ["y_theta", "y_a1", "y_a2"]

    def cost(theta):
        ctrl, ref = refs.unflatten(theta)
        return tuning.evaluate(problem, ctrl, None, ref).cost

    value, grad = jax.jit(jax.value_and_grad(cost))(refs.initial())
    assert float(value) == pytest.approx(float(tuning.evaluate(problem).cost), rel=1e-12)
    assert np.all(np.isfinite(grad)) and np.all(np.asarray(grad) != 0.0)


@pytest.mark.parametrize(
    ("select", "needle"),
    [
        (["controller.gains.mu"], r"controller\.gains has no field 'mu' \(fields of SMCGains: lam, k, eps\)"),
        (["plant.A"], r"must start with one of \['controller', 'reference'\]"),
        (["controller.gains"], r"controller\.gains must be a floating-point array leaf"),
        ([("controller.gains.k", [True, False])], r"mask of controller\.gains\.k must be .* shape \(3,\)"),
        ([Leaf("reference.y", log=True)], r"reference\.y searched in log space must be > 0, got \[0\.8"),
        ([Leaf("controller.gains.k", bounds=(1.0, 0.5))], r"bounds of controller\.gains\.k must satisfy 0 <= low"),
        (["controller.gains.k", "controller.gains.k"], r"controller\.gains\.k is selected twice"),
    ],
)
def test_space_errors_name_the_leaf(problem, select, needle):
    with pytest.raises(ValueError, match=needle):
        Space.build(problem, select)


def test_cost_gradient_matches_central_differences(problem):
    space = tuning.gain_space(problem, tune_eps=True)

    def evaluation(theta):
        ctrl, ref = space.unflatten(theta)
        return tuning.evaluate(problem, ctrl, None, ref)

    cost = jax.jit(lambda theta: evaluation(theta).cost)
    # A point where the penalty, settle, track, effort and chatter terms are all active.
    theta = space.initial() + jnp.asarray(np.linspace(-0.3, 0.2, space.n_params))
    terms = evaluation(theta).terms
    for name in ("settle", "track", "voltage", "effort", "chatter"):
        assert float(getattr(terms, name)) > 0.0, name
    grad = np.asarray(jax.jit(jax.grad(cost))(theta))
    h = 1e-5
    fd = np.array(
        [(float(cost(theta.at[i].add(h))) - float(cost(theta.at[i].add(-h)))) / (2 * h) for i in range(theta.size)]
    )
    assert np.all(np.isfinite(grad))
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6 * scale)


def test_tune_compiles_once_and_reduces_cost(problem, monkeypatch):
    checked = []
    check = jf.check_step_size

    def spy(plant, controller, dt, u_limit=None, *, batch=False):
        checked.append((type(controller).__name__, dt, batch))
        return check(plant, controller, dt, u_limit, batch=batch)

    monkeypatch.setattr(jf, "check_step_size", spy)
    res = tuning.tune(problem, iterations=6, progress=False)
    # The tuner's RK4 check is the core's, on the starting controller.
    assert checked[0] == ("DecoupledSMC", 1e-3, False)
    costs = [h["cost"] for h in res.history]
    assert len(costs) == 6
    assert res.compilations == 1
    assert res.n_simulations == 6 and res.n_rejected == 0 and res.stopped == "iterations"
    assert costs[-1] < 0.7 * costs[0]
    # The optimisation path of the hard-coded lam/k tuner it replaces, to round-off.
    previous = [8546.70348106858, 7081.600466951535, 6132.930088205123, 5412.265744735516, 4808.794284651726,
                4278.8647547982055]  # fmt: skip
    np.testing.assert_allclose(costs, previous, rtol=1e-10)
    lam = res.history[-1]["gains"]["lam"]
    np.testing.assert_allclose(lam[0], 28.430960851835774, rtol=1e-9)
    # The modal channels' λ-gradients are at round-off level on this job: Adam's normalised step
    # moves them by ~1e-6 in whichever direction the round-off points, and a 1e-11 change in the
    # FEM model's round-off (the stiffness-normalised eigenproblem) flips that direction.
    np.testing.assert_allclose(lam[1:], [10.000002971466575, 9.999994277749048], rtol=2e-6)
    # The summary is re-simulated with jf.simulate at the problem's dt.
    assert res.summary["tuned"]["cost"] == pytest.approx(min(costs), rel=1e-9)
    assert res.summary["initial"]["peak_voltage_V"] == pytest.approx(res.history[0]["peak_voltage_V"], rel=1e-9)
    np.testing.assert_allclose(res.gains.k, res.history[-1]["gains"]["k"], rtol=1e-12)
    assert isinstance(res.state, TunerState) and res.state.iteration == 6 and len(res.state.history) == 6


def test_tuned_eps_starts_from_the_initial_gains_own_eps(problem):
    # With tune_eps the rate k/eps is a free parameter: a run continued from tuned gains
    # starts at their eps; without it eps follows the problem's rule (k / eps_rate).
    k = np.array([2.0, 0.1, 0.01])
    g = jf.SMCGains.create([10.0, 10.0, 10.0], k, k / np.array([700.0, 300.0, 500.0]))
    free = tuning.tune(_with_gains(problem, g), iterations=1, tune_eps=True, progress=False)
    np.testing.assert_allclose(free.initial_gains.eps, g.eps, rtol=1e-12)
    rule = tuning.tune(_with_gains(problem, g), iterations=1, progress=False)
    np.testing.assert_allclose(rule.initial_gains.eps, k / problem.eps_rate, rtol=1e-12)
    # Gains at the rate bound up to round-off (as a tuned result comes back) are accepted.
    edge = jf.SMCGains.create(g.lam, k, k / (problem.rate_limit() * (1 + 1e-13)) * (1 - 1e-13))
    assert float(np.max(np.asarray(edge.k) / np.asarray(edge.eps))) > problem.rate_limit()
    tuning.tune(_with_gains(problem, edge), iterations=1, tune_eps=True, progress=False)


def test_mask_fixes_gains(problem):
    res = tuning.tune(problem, iterations=2, free_lam=False, free_k=[True, False, False], progress=False)
    assert res.space.names() == ["log_k_theta"]
    g = res.history[-1]["gains"]
    assert g["lam"] == pytest.approx([10.0, 10.0, 10.0])
    assert g["k"][1:] == pytest.approx([0.1, 0.01])
    assert g["k"][0] != pytest.approx(10.0)


def test_non_finite_step_is_rejected_and_retried(problem):
    def fragile(prob, controller, plant=None, reference=None):
        ev = tuning.evaluate(prob, controller, plant, reference)
        # A cost that is NaN once k_theta has dropped below 9 m/s^2 (a first full step gets there).
        return dataclasses.replace(ev, cost=jnp.where(controller.gains.k[0] < 9.0, jnp.nan, ev.cost))

    res = tuning.tune(problem, iterations=3, evaluate_fn=fragile, progress=False, max_retries=3)
    assert res.n_rejected >= 1
    assert res.compilations == 1
    assert all(math.isfinite(h["cost"]) for h in res.history)
    assert any(h.get("retried") for h in res.history)
    assert all(h["gains"]["k"][0] >= 9.0 for h in res.history)
    # The retry path of the hard-coded tuner it replaces: the same rejections, scales and counts.
    assert (res.n_simulations, res.n_rejected) == (13, 5) and res.stopped == "iterations"
    assert [(h["iteration"], h.get("retried"), h["step_scale"], h["simulations"]) for h in res.history] == [
        (0, True, 0.25, 5), (1, True, 0.0625, 12), (2, None, 0.125, 13)]  # fmt: skip
    np.testing.assert_allclose([h["cost"] for h in res.history], [8546.70348106858, 8108.988796860816,
                                                                  8011.663493639481], rtol=1e-10)  # fmt: skip


def _fake_output(controller, theta, cost, ok, feasible=True):
    z = jnp.zeros(())
    ev = Evaluation(
        cost=jnp.asarray(cost),
        terms=CostTerms(z, z, z, z, z, z, z),
        metrics=jf.Metrics(
            peak_voltage_V=jnp.ones(3),
            settle_time_s=jnp.asarray(1.0),
            max_modal_tip_m=jnp.zeros(2),
            slew_time_s=jnp.asarray(1.0),
            max_tip_m=jnp.asarray(0.0),
            final_error_m=jnp.zeros(3),
            diverged_step=jnp.asarray(-1, jnp.int32),
        ),
        pass_margin=z,
        soft_fail=z,
        soft_settle_s=z,
        feasible=jnp.asarray(feasible),
    )
    return StepOutput(theta + 1.0, (), jnp.asarray(ok), ev, controller, None, jnp.zeros((), jnp.int32))


def test_advance_rejects_non_finite_steps_and_keeps_the_best(problem):
    space = tuning.gain_space(problem)
    theta0, ctrl = space.initial(), problem.controller
    state = TunerState(theta=theta0, opt_state=())
    with pytest.raises(NonFiniteStart, match=r"not finite at the initial point \{'lam_theta': 10\.0"):
        advance(state, _fake_output(ctrl, theta0, jnp.nan, False), space, max_retries=2)
    state, rec, stop = advance(state, _fake_output(ctrl, theta0, 5.0, True), space, max_retries=2)
    assert stop is None and rec["iteration"] == 0 and rec["cost"] == 5.0 and state.iteration == 1
    assert state.prev[0] is theta0 and float(state.theta[0]) == float(theta0[0]) + 1.0
    # A rejected step goes back to the previous point with half the scale, without a record.
    bad, rec, stop = advance(state, _fake_output(ctrl, state.theta, jnp.nan, False), space, max_retries=2)
    assert rec is None and stop is None and bad.redo and bad.step_scale == 0.5 and bad.n_rejected == 1
    assert bad.theta is theta0 and bad.iteration == 1 and bad.n_simulations == 2
    # The retried step re-records the same point; a better one becomes the best.
    again, rec, _ = advance(bad, _fake_output(ctrl, bad.theta, 4.0, True), space, max_retries=2)
    assert rec["retried"] and rec["iteration"] == 0 and len(again.history) == 1 and again.iteration == 1
    assert again.best["cost"] == 4.0 and again.best_theta is theta0
    # Feasible beats a lower infeasible cost; too many rejections stop the run.
    after, _, _ = advance(again, _fake_output(ctrl, again.theta, 1.0, True, feasible=False), space, max_retries=2)
    assert after.best["cost"] == 4.0 and after.step_scale == 1.0 and after.iteration == 2
    st = after
    for _ in range(3):
        st, _, stop = advance(st, _fake_output(ctrl, st.theta, jnp.nan, False), space, max_retries=2)
    assert stop == "rejections" and st.n_rejected == 4


def test_resume_continues_from_checkpoint(problem, tmp_path):
    full = tuning.tune(problem, iterations=5, progress=False)
    ckpt = tmp_path / "checkpoint.json"

    def interrupt(rec):
        if rec["iteration"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tuning.tune(problem, iterations=5, checkpoint_path=ckpt, checkpoint_every=100, callback=interrupt,
                    progress=False)  # fmt: skip
    saved = json.loads(ckpt.read_text())
    assert saved["iteration"] == 3 and saved["history"]["records"] == 3
    assert {"format", "fingerprint", "best", "theta", "opt_state", "prev", "step_scale", "n_simulations",
            "n_rejected", "wall_time_s", "history"} <= set(saved)  # fmt: skip
    # The history is appended beside it, one JSON line per record.
    lines = (tmp_path / "checkpoint.history.jsonl").read_text().splitlines()
    assert [json.loads(line)["index"] for line in lines] == [0, 1, 2]
    resumed = tuning.tune(problem, iterations=5, checkpoint_path=ckpt, resume=True, progress=False)
    assert [h["iteration"] for h in resumed.history] == list(range(5))
    np.testing.assert_allclose([h["cost"] for h in resumed.history], [h["cost"] for h in full.history], rtol=1e-10)
    assert resumed.summary["iterations"] == 5
    np.testing.assert_allclose(resumed.gains.k, full.gains.k, rtol=1e-10)
    # A checkpoint of another problem or of other starting gains is refused.
    with pytest.raises(ValueError, match="different problem"):
        tuning.tune(problem.replace(u_limit=(10.0, 150.0, 150.0)), iterations=6, checkpoint_path=ckpt, resume=True,
                    progress=False)  # fmt: skip
    other = _with_gains(problem, jf.SMCGains.create(5.0, [10.0, 0.1, 0.01], [0.01, 1e-4, 1e-5]))
    with pytest.raises(ValueError, match="different problem"):
        tuning.tune(other, iterations=6, checkpoint_path=ckpt, resume=True, progress=False)
    with pytest.raises(ValueError, match="no checkpoint at"):
        tuning.tune(problem, iterations=6, checkpoint_path=tmp_path / "none.json", resume=True, progress=False)


def test_checkpoint_round_trip_and_fingerprint(problem, tmp_path):
    space = tuning.gain_space(problem)
    opt = tuning.Stepper(problem, space).init(space.initial())
    state = TunerState(theta=space.initial(), opt_state=opt, prev=(space.initial() - 1.0, opt), iteration=4,
                       n_simulations=7, n_rejected=1, step_scale=0.25, retries=1, best={"cost": 1.5, "feasible": True},
                       best_theta=space.initial() + 0.5, history=({"cost": 2.0},), wall_time_s=3.0)  # fmt: skip
    fp = fingerprint(problem, space, {"optimizer": "adam"})
    ck = Checkpointer(tmp_path / "c.json", fp)
    ck.write(state, session_s=2.0)
    back = ck.read(TunerState(theta=space.initial(), opt_state=opt))
    for name in ("iteration", "n_simulations", "n_rejected", "step_scale", "retries", "best", "history"):
        assert getattr(back, name) == getattr(state, name), name
    assert back.wall_time_s == 5.0
    np.testing.assert_array_equal(back.best_theta, state.best_theta)
    np.testing.assert_array_equal(back.prev[0], state.prev[0])
    assert jax.tree_util.tree_structure(back.opt_state) == jax.tree_util.tree_structure(opt)
    # The fingerprint follows the settings, the space and its base values.
    assert fingerprint(problem, space, {"optimizer": "lbfgs"}) != fp
    assert fingerprint(problem, tuning.gain_space(problem, free_lam=False), {"optimizer": "adam"}) != fp
    assert fingerprint(problem, tuning.gain_space(problem, tune_eps=True), {"optimizer": "adam"}) != fp
    assert fingerprint(problem, tuning.gain_space(problem), {"optimizer": "adam"}) == fp
    with pytest.raises(ValueError, match="different problem"):
        Checkpointer(tmp_path / "c.json", "0" * 16).read(state)


def _short(problem):
    return problem.replace(reference=jf.Setpoint(problem.reference.y * 1e-4))


def test_pass_risk_is_the_soft_failure_rate(problem):
    params = jf.LinkParams.paper()
    batch = [params.replace(E=params.E * f) for f in (0.97, 1.0, 1.03)]
    plants = jax.vmap(lambda p: jf.build_model(p))(jax.tree_util.tree_map(lambda *a: jnp.stack(a), *batch))
    # Gains that settle a short slew well inside the limits on the nominal plant.
    # An 86 um move with k_theta = 0.01 m/s^2 (PZT 2 at ~108 V) settles within the 0.5 s.
    g = jf.SMCGains.create([20.0, 10.0, 10.0], [0.01, 0.1, 0.01], [0.01 / 1000, 1e-4, 1e-5])
    short = _short(problem)
    ctrl = short.controller.replace(gains=g)
    # Under jit: called op by op, the vmapped cost and its gradient compile each operation on its own (4x slower).
    res = jax.jit(lambda c: tuning.evaluate_batch_plants(short, c, plants, "pass"))(ctrl)
    spec = short.spec
    per = jax.jit(jax.vmap(lambda p: tuning.evaluate(short, ctrl, p)))(plants)
    m = per.metrics
    margin = np.maximum.reduce(
        [
            np.max(np.log(np.asarray(m.peak_voltage_V) / short.limits[None, :]), axis=1),
            np.log(np.abs(np.asarray(m.final_error_m)[:, 0]) / (spec.settle_tol * short.slew)),
            np.max(np.log(np.asarray(m.max_modal_tip_m) / spec.max_modal_tip_m), axis=1),
        ]
    )
    np.testing.assert_allclose(per.pass_margin, margin, rtol=1e-12)
    soft = 1.0 / (1.0 + np.exp(-margin / short.weights.pass_temperature))
    np.testing.assert_allclose(res.cost, soft.mean(), rtol=1e-12)
    # The nominal plant passes, its voltage 0.62 in log units inside the limit (108 V of
    # 200 V): its soft failure is ~0.2 %.
    assert per.pass_margin[1] == pytest.approx(np.log(107.56 / 200.0), abs=1e-3) and soft[1] < 3e-3

    # It has a gradient.
    def pass_risk(gg):
        return tuning.evaluate_batch_plants(short, ctrl.replace(gains=gg), plants, "pass").cost

    grad = jax.jit(jax.grad(pass_risk))(g)
    # The binding criterion is PZT 2's peak, set by k_theta at the start: a larger k_theta
    # fails more often, and lambda does not enter.
    assert float(grad.k[0]) > 0 and np.all(np.asarray(grad.lam) == 0)
    with pytest.raises(ValueError, match="aggregates pass margins"):
        aggregate(jnp.ones(3), "pass")


def test_pass_risk_counts_a_diverged_plant_as_a_failure_with_zero_gradient(problem):
    from tuning.montecarlo import robust_evaluate

    params = jf.LinkParams.paper()
    # Plant 0: a beam 10^4 times stiffer, far outside RK4's stability region: it diverges.
    batch = [params.replace(E=params.E * f) for f in (1e4, 1.0, 1.03)]
    plants = jax.vmap(lambda p: jf.build_model(p))(jax.tree_util.tree_map(lambda *a: jnp.stack(a), *batch))
    healthy = jax.tree_util.tree_map(lambda a: a[1:], plants)
    g = jf.SMCGains.create([20.0, 10.0, 10.0], [0.01, 0.1, 0.01], [0.01 / 1000, 1e-4, 1e-5])
    short = _with_gains(_short(problem), g)

    def cost(gg, pl, chunked=False):
        ctrl = short.controller.replace(gains=gg)
        if chunked:
            return robust_evaluate(short, ctrl, pl, "pass", chunk_size=2).cost
        return tuning.evaluate_batch_plants(short, ctrl, pl, "pass").cost

    # Under jit: called op by op, the vmapped cost and its gradient compile each operation on its own (4x slower).
    per = jax.jit(lambda c, pl: tuning.evaluate_batch_plants(short, c, pl, "mean"))(short.controller, plants)
    assert not np.isfinite(per.plant_costs[0]) and np.all(np.isfinite(per.plant_costs[1:]))
    value_and_grad = jax.jit(jax.value_and_grad(cost), static_argnums=2)
    value, grad = value_and_grad(g, plants)
    ok_value, ok_grad = value_and_grad(g, healthy)
    # One failure out of three; the diverged plant adds nothing to the gradient.
    np.testing.assert_allclose(value, (1.0 + 2.0 * ok_value) / 3.0, rtol=1e-12)
    np.testing.assert_allclose(grad.k, 2.0 / 3.0 * np.asarray(ok_grad.k), rtol=1e-9)
    assert float(grad.k[0]) > 0
    # The chunked, checkpointed cost of the tuner agrees, in reverse and in forward mode.
    c_value, c_grad = value_and_grad(g, plants, True)
    np.testing.assert_allclose(c_value, value, rtol=1e-12)
    np.testing.assert_allclose(c_grad.k, grad.k, rtol=1e-9)
    fwd = jax.jit(jax.jacfwd(lambda gg: cost(gg, plants, True)))(g)
    np.testing.assert_allclose(fwd.k, grad.k, rtol=1e-9)
    res = tuning.tune(short, iterations=2, plants=plants, risk="pass", chunk_size=2, progress=False)
    assert res.n_rejected == 0 and len(res.history) == 2
    assert res.history[0]["cost"] == pytest.approx(float(value), rel=1e-12)


def test_robust_tuning_over_a_batch_of_plants(problem):
    params = jf.LinkParams.paper()
    batch = [params.replace(E=params.E * f) for f in (0.98, 1.0, 1.02)]
    plants = jax.vmap(lambda p: jf.build_model(p))(jax.tree_util.tree_map(lambda *a: jnp.stack(a), *batch))
    mean = tuning.evaluate_batch_plants(problem, problem.controller, plants, "mean")
    cvar = tuning.evaluate_batch_plants(problem, problem.controller, plants, "cvar", 0.6)
    assert mean.plant_costs.shape == (3,)
    assert float(cvar.cost) >= float(mean.cost)
    # A mismatched plant excites the modes that the nominal one leaves at rest.
    assert float(jnp.max(mean.metrics.max_modal_tip_m)) > 1e-12
    res = tuning.tune(problem, iterations=2, plants=plants, risk="cvar", cvar_alpha=0.5, progress=False)
    assert res.compilations == 1 and len(res.history) == 2
    # The first point is the start: its training cost is the CVaR at the tuner's level.
    start = tuning.evaluate_batch_plants(problem, problem.controller, plants, "cvar", 0.5)
    assert res.history[0]["cost"] == pytest.approx(float(start.cost), rel=1e-10)


def test_eager_evaluation_is_one_compiled_program_with_the_traced_numbers(problem):
    from tuning.cost import compiled_evaluation, evaluate_trajectory, simulate_response

    gains = problem.controller.gains
    other = problem.controller.replace(gains=jf.SMCGains(gains.lam, gains.k * 1.5, gains.eps * 1.5))
    compiled = compiled_evaluation(problem)
    before = compiled._cache_size()
    for ctrl in (problem.controller, other):
        ev = tuning.evaluate(problem, ctrl)
        # The same numbers as the operation-by-operation evaluation of the same response.
        want = evaluate_trajectory(problem, simulate_response(problem, ctrl))
        assert float(ev.cost) == pytest.approx(float(want.cost), rel=1e-12)
        np.testing.assert_allclose(ev.metrics.peak_voltage_V, want.metrics.peak_voltage_V, rtol=1e-12)
        assert float(ev.metrics.settle_time_s) == pytest.approx(float(want.metrics.settle_time_s), rel=1e-12)
    assert compiled_evaluation(problem) is compiled
    assert compiled._cache_size() - before <= 1  # two controllers, one program
    # Differentiated op by op (jax.grad, no jit), a tuned reference keeps its traced slew.
    refs = Space.build(problem, ["reference.y"])

    def cost(theta):
        ctrl, ref = refs.unflatten(theta)
        return tuning.evaluate(problem, ctrl, None, ref).cost

    np.testing.assert_allclose(jax.grad(cost)(refs.initial()), jax.jit(jax.grad(cost))(refs.initial()), rtol=1e-10)
    # Over a batch of plants: the eager call equals the one traced under the caller's jit.
    params = jf.LinkParams.paper()
    plants = jax.vmap(jf.build_model)(
        jax.tree_util.tree_map(lambda *a: jnp.stack(a), params, params.replace(E=params.E * 1.02))
    )
    eager = tuning.evaluate_batch_plants(problem, other, plants, "cvar", 0.5)
    traced = jax.jit(lambda c: tuning.evaluate_batch_plants(problem, c, plants, "cvar", 0.5))(other)
    np.testing.assert_allclose(eager.plant_costs, traced.plant_costs, rtol=1e-12)
    assert float(eager.cost) == pytest.approx(float(traced.cost), rel=1e-12)
    with pytest.raises(ValueError, match="risk must be one of"):
        tuning.evaluate_batch_plants(problem, other, plants, "worst")


def test_lbfgs_option_counts_line_search_simulations(problem):
    res = tuning.tune(problem, iterations=3, optimizer="lbfgs", progress=False)
    assert res.history[-1]["cost"] < res.history[0]["cost"]
    assert res.n_simulations >= 3
    assert res.compilations == 1


def test_bad_settings_name_the_parameter(problem):
    with pytest.raises(ValueError, match=r"tuner\.optimizer must be one of \('adam', 'lbfgs'\), got 'sgd'"):
        tuning.tune(problem, iterations=1, optimizer="sgd", progress=False)
    with pytest.raises(ValueError, match=r"tuner\.free_lam must be a bool or 3 bools .*, got \[True, False\]"):
        tuning.tune(problem, iterations=1, free_lam=[True, False], progress=False)
    with pytest.raises(ValueError, match=r"tuner\.iterations must be a non-negative integer, got -1"):
        tuning.tune(problem, iterations=-1, progress=False)
    with pytest.raises(ValueError, match=r"tuner\.learning_rate must lie in \(0, 10\], got 20"):
        tuning.tune(problem, iterations=1, learning_rate=20.0, progress=False)
    with pytest.raises(ValueError, match=r"tuner\.lam_bounds must satisfy 0 < low < high <= 1390 1/s"):
        tuning.tune(problem, iterations=1, lam_bounds=(2000.0, 3000.0), progress=False)
    with pytest.raises(ValueError, match=r"tuner\.k_span must be a finite factor > 1, got 0\.5"):
        tuning.gain_space(problem, k_span=0.5)
    with pytest.raises(ValueError, match=r"initial gains are too fast for dt = 0\.001 s: lambda = \[2000"):
        tuning.gain_space(problem, jf.SMCGains.create([2000.0, 10.0, 10.0], [10.0, 0.1, 0.01], [0.01, 1e-4, 1e-5]))
    with pytest.raises(ValueError, match=r"problem\.eps_rate"):
        problem.replace(eps_rate=5000.0).validate()
    with pytest.raises(ValueError, match="risk='pass' aggregates over a batch of plants"):
        tuning.tune(problem, iterations=1, risk="pass", progress=False)
    with pytest.raises(ValueError, match=r"cvar_alpha must lie in \[0, 1\), got 1\.0"):
        tuning.tune(problem, iterations=1, cvar_alpha=1.0, progress=False)
    with pytest.raises(ValueError, match=r"got a SMCGains as the space; the start is problem\.controller"):
        tuning.tune(problem, problem.controller.gains, iterations=1, progress=False)
    with pytest.raises(ValueError, match="nothing to tune"):
        tuning.tune(problem, iterations=1, free_lam=False, free_k=False, progress=False)
    with pytest.raises(ValueError, match=r"cost\.pass_temperature must lie in \(0, 10\]"):
        tuning.CostWeights(pass_temperature=0.0).validate()


#: The [problem] head of a config of the paper's job (the main job is a collocated slew).
PAPER_JOB = "[problem]\ncontroller = 'decoupled'\nreference = 'step'\n"


def _write(tmp_path, text):
    path = tmp_path / "job.toml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[cost]\nw_settle = 1.0\nw_bogus = 2.0\n", "cost.w_bogus"),
        ("[limits]\nmotor_V = -10.0\n", "limits.motor_V"),
        ("[limits]\npzt_V = [200.0, -1.0]\n", "limits.pzt_V[1]"),
        ("[tuner]\niterations = 'many'\n", "tuner.iterations"),
        ("[nonsense]\nx = 1\n", "[nonsense]"),
        ("[problem]\ndt = 0.3\n", "problem.dt"),
        ("[initial]\nk = [10.0, -0.1, 0.01]\n", "initial.k[1]"),
        ("[cost]\nsettle_tol = 0.9\n", "cost.settle_tol"),
    ],
)
def test_config_errors_exit_2_naming_the_key(tmp_path, capsys, text, needle):
    out = tmp_path / "out"
    assert main(["tune", "--config", _write(tmp_path, text), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()  # refused before any computation


def test_config_builds_the_problem_and_its_starting_controller(tmp_path):
    from tuning.config import load_config, problem_from_config

    text = PAPER_JOB + "t_final = 0.5\neps_rule = 'fixed'\n[cost]\nsettle_tol = 0.02\n"
    text += "[initial]\nlam = [1.0, 2.0, 3.0]\nk = [0.5, 0.1, 0.01]\neps = [1e-3, 1e-4, 1e-5]\n"
    problem = problem_from_config(load_config(_write(tmp_path, text)))
    assert problem.spec.settle_tol == 0.02 and problem.t_final == 0.5
    np.testing.assert_array_equal(problem.controller.gains.lam, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(problem.controller.gains.eps, [1e-3, 1e-4, 1e-5])


def test_cli_tune_writes_summary_and_resumes(tmp_path, capsys):
    cfg = _write(tmp_path, PAPER_JOB + "t_final = 0.5\n[tuner]\niterations = 3\ncheckpoint_every = 1\n")
    out = tmp_path / "run"
    assert main(["tune", "--config", cfg, "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "paper gains" in text and "tuned" in text and "peak PZT 2" in text and "compilations of the step: 1" in text
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"initial", "tuned", "dt", "t_final", "switching", "u_limit_V", "iterations", "wall_time_s",
                            "structure", "reference", "paper_job", "reference_tuned", "timing_s",
                            "at_bounds", "loop"}  # fmt: skip
    assert summary["loop"].startswith("loop: continuous")  # the paper's job: the idealised loop
    # Where the wall time went: three steps (no rejection), parts that add up to no more than the whole.
    timing = summary["timing_s"]
    assert set(timing) == {"setup", "first_step", "steps", "n_steps", "summaries", "outputs"}
    assert timing["n_steps"] == 3 and all(timing[k] > 0 for k in timing)
    parts = sum(v for k, v in timing.items() if k != "n_steps")
    assert parts <= summary["wall_time_s"] <= parts + 0.05
    assert isinstance(summary["at_bounds"], list)  # which entries: tests/test_reliability_cli.py
    assert (summary["structure"], summary["reference"], summary["paper_job"]) == ("decoupled", "step", True)
    for key in ("initial", "tuned"):
        assert set(summary[key]) == {"gains", "peak_voltage_V", "settle_time_s", "slew_time_s", "max_tip_m",
                                     "max_modal_tip_m", "final_error", "cost"}  # fmt: skip
        assert set(summary[key]["gains"]) == {"lam", "k", "eps"}
        assert len(summary[key]["peak_voltage_V"]) == 3
    assert summary["u_limit_V"] == [10.0, 200.0, 200.0] and summary["switching"] == "tanh"
    assert summary["iterations"] == 3 and summary["dt"] == 1e-3 and summary["t_final"] == 0.5
    assert summary["tuned"]["cost"] < summary["initial"]["cost"]
    history = json.loads((out / "history.json").read_text())
    keys = {"parameters", "lower_bounds", "upper_bounds", "n_simulations", "n_rejected", "compilations", "stopped",
            "tuned_feasible", "history", "tuned_max_rate_times_dt", "tuned_max_stable_dt_s"}  # fmt: skip
    assert keys <= set(history)
    assert history["parameters"][0] == "log_lam_theta" and history["compilations"] == 1
    assert set(history["history"][0]) == {"iteration", "cost", "terms", "peak_voltage_V", "settle_time_s",
                                          "soft_settle_s", "slew_time_s", "max_modal_tip_m", "feasible", "gains",
                                          "step_scale", "simulations"}  # fmt: skip
    for name in ("history.json", "response.png", "cost_history.png", "checkpoint.json", "controller.json"):
        assert (out / name).stat().st_size > 0
    assert main(["tune", "--config", cfg, "--out", str(out), "--quiet", "--resume", "--iterations", "5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    history = json.loads((out / "history.json").read_text())["history"]
    assert summary["iterations"] == 5 and len(history) == 5


def test_cli_tune_robust_reports_held_out_pass_rates(tmp_path, capsys):
    cfg = _write(tmp_path, PAPER_JOB + "t_final = 0.3\n[tuner]\niterations = 2\n")
    out = tmp_path / "robust"
    args = ["tune", "--config", cfg, "--out", str(out), "--quiet", "--robust", "4", "--seed", "3"]
    args += ["--uncertainty", "structural", "--spread", "d31=0.02"]
    assert main([*args, "--holdout", "6", "--risk", "cvar", "--cvar-alpha", "0.5", "--chunk-size", "2"]) == 0
    text = capsys.readouterr().out
    assert "held-out plants (seed 4)" in text and "robust-tuned" in text and "nominal-tuned" in text
    summary = json.loads((out / "summary.json").read_text())
    # The plain run's keys stay; the robust ones are added.
    assert {"initial", "tuned", "dt", "t_final", "iterations", "wall_time_s"} <= set(summary)
    assert summary["robust"]["n_train"] == 4 and summary["robust"]["seed"] == 3
    assert summary["robust"]["risk"] == "cvar" and summary["robust"]["cvar_alpha"] == 0.5
    assert summary["robust"]["saturate"] is True
    for run in ("tune", "nominal_tune"):  # each tuner run's split, within its wall time
        timing = summary["robust"][f"{run}_timing_s"]
        assert timing["n_steps"] == 2 and timing["first_step"] > 0 and timing["steps"] > 0
        assert timing["total"] <= summary["robust"][f"{run}_wall_time_s"]
    unc = summary["robust"]["uncertainty"]
    assert unc["preset"] == "structural" and unc["patch_shift_m"] == 0.0
    assert set(unc["relative"]) == {"E", "rho", "J_m", "B_m", "xi", "d31"} and unc["relative"]["d31"] == 0.02
    hold = summary["holdout"]
    assert hold["n_samples"] == 6 and hold["seed"] == 4 and hold["saturate"] is True
    for name in ("start gains", "nominal-tuned", "robust-tuned"):
        rate = summary["holdout_pass_rate"][name]
        assert rate == hold[name]["pass_rate"] and 0.0 <= rate <= 1.0
        assert hold[name]["n_pass"] == round(rate * 6)
    # The paper gains ask the PZTs for 10^4 V and more: no held-out plant passes.
    assert hold["start gains"]["pass_rate"] == 0.0 and hold["start gains"]["over_voltage"]["input2"] == 6
    assert hold["start gains"]["over_any_voltage"] == 6
    assert set(summary["nominal_tuned"]) == set(summary["tuned"])
    # The robust job starts from the nominal-tuned gains and returns the best gains it has
    # seen on the training plants: those of the lowest-cost iterate, the start included.
    robust_history = json.loads((out / "history.json").read_text())["history"]
    assert robust_history[0]["gains"] == summary["nominal_tuned"]["gains"]
    best = min(robust_history, key=lambda h: h["cost"])
    assert summary["tuned"]["gains"] == best["gains"]
    for name in ("history.json", "response.png", "cost_history.png", "checkpoint.json", "checkpoint_nominal.json"):
        assert (out / name).stat().st_size > 0


def test_cli_tune_robust_default_risk_is_the_soft_failure_rate(tmp_path, capsys):
    cfg = _write(tmp_path, PAPER_JOB + "t_final = 0.3\n[tuner]\niterations = 1\n")
    out = tmp_path / "robust"
    args = ["tune", "--config", cfg, "--out", str(out), "--quiet", "--robust", "2", "--holdout", "2"]
    assert main(args) == 0
    assert "risk pass" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robust"]["risk"] == "pass" and summary["robust"]["cvar_alpha"] is None
    # Its training cost is a failure rate: between 0 and 1.
    assert 0.0 <= summary["robust"]["final_training_cost"] <= 1.0


def test_cli_tune_robust_options_are_checked(tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["tune", "--out", str(out), "--risk", "cvar"]) == 2
    assert "--risk applies only with --robust N" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--seed", "3", "--holdout", "8"]) == 2  # a seed of no plants
    assert "--seed, --holdout apply only with --robust N" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--robust", "2", "--cvar-alpha", "0.5"]) == 2
    assert "--cvar-alpha needs --risk cvar" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--robust", "2", "--risk", "cvar", "--cvar-alpha", "1.5"]) == 2
    assert "--cvar-alpha must lie in [0, 1)" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--robust", "2", "--holdout-seed", "0"]) == 2
    assert "--holdout-seed must differ" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--uncertainty", "structural"]) == 2
    assert "--uncertainty applies only with --robust" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--robust", "2", "--spread", "d31"]) == 2
    assert "--spread expects NAME=VALUE" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--robust", "2", "--spread", "Young=0.1"]) == 2
    assert "unknown or fixed field 'Young'" in capsys.readouterr().err
    assert not out.exists()
