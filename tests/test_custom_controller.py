"""A control law written here, outside the library, runs through every part of jaxflex:
``simulate``, ``jit``, ``vmap``, ``grad``, the RK4 step-size check, the tuner, the sweep and
Monte Carlo.

``HubPD`` is a collocated PD law on the hub angle (what a potentiometer and a tachometer
measure) with the PZTs at 0 V: u_m = kp (r_1 - L theta) + kd (r_1' - L theta'). Nothing in
jaxflex or tuning knows about it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
import tuning
from tuning.montecarlo import monte_carlo
from tuning.sampling import Uncertainty, sample
from tuning.sweep import leaf_names, sweep

SLEW = 1.1 * np.pi / 4  # 45 degrees as metres of tip arc


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HubPD(jf.Controller):
    """u_m = kp e + kd e' on the joint output y_1 = L theta; PZTs at 0 V."""

    kp: jax.Array  # V per m of tip arc
    kd: jax.Array  # V s per m of tip arc
    c1: jax.Array  # the joint row of C
    c1a: jax.Array  # the joint row of C A
    n_inputs: int = dataclasses.field(default=3, metadata=dict(static=True))

    @classmethod
    def build(cls, model, kp=9.0, kd=4.0):
        dtype = model.A.dtype
        return cls(jnp.asarray(kp, dtype), jnp.asarray(kd, dtype), model.C[0], (model.C @ model.A)[0], model.n_inputs)

    def __call__(self, t, x, reference):
        r, r_dot, _ = reference(t)
        e, e_dot = r[0] - self.c1 @ x, r_dot[0] - self.c1a @ x
        u_m = self.kp * e + self.kd * e_dot
        return jnp.zeros(self.n_inputs, x.dtype).at[0].set(u_m), jnp.stack([e, e_dot])


@pytest.fixture(scope="module")
def model():
    return jf.build_model(jf.LinkParams.paper())


Y_REF = jnp.array([SLEW, 0.0, 0.0])
KW = dict(t_final=4.0, dt=1e-3)
# Monte Carlo: a motor inertia spread; 7 samples + the nominal plant = one batch of 8.
MILD = Uncertainty(relative={"J_m": 0.1}, patch_shift_m=0.0)
N, BATCH = 7, 8


@pytest.fixture(scope="module")
def pd_problem():
    """The tuner's short problem (0.5 s) with the PD law as its controller."""
    weights = tuning.CostWeights(effort=0.1, chatter=0.01, track=0.1)
    problem = tuning.default_problem(t_final=0.5, dt=1e-3, weights=weights)
    return problem.replace(controller=HubPD.build(problem.model))


@pytest.fixture(scope="module")
def sweep_problem():
    return tuning.default_problem(t_final=0.5, dt=1e-3)


@pytest.fixture(scope="module")
def mc_problem():
    return tuning.default_problem(t_final=2.0, dt=1e-3)


def test_simulate_runs_the_law(model):
    pd = HubPD.build(model)
    traj = jf.simulate(model, pd, Y_REF, **KW)
    # At rest the whole slew is the error: u_m(0) = kp * slew; the PZTs stay at 0 V.
    assert float(traj.u[0, 0]) == pytest.approx(9.0 * SLEW, rel=1e-12)
    assert np.all(np.asarray(traj.u[:, 1:]) == 0.0)
    np.testing.assert_allclose(np.asarray(traj.aux[0]), [SLEW, 0.0], atol=1e-15)
    # The collocated PD slews the link: inside 1 % of the slew by the horizon, within 10 V.
    assert float(jf.joint_settle_time(traj)) < 4.0
    assert float(jf.peak_voltage(traj)[0]) < 10.0
    metrics = jf.simulate(model, pd, Y_REF, record=jf.RunningMetrics(), **KW)
    np.testing.assert_allclose(np.asarray(metrics.peak_voltage_V), np.asarray(jf.peak_voltage(traj)), rtol=1e-12)
    assert float(metrics.settle_time_s) == pytest.approx(float(jf.joint_settle_time(traj)), abs=1e-12)


def test_jit_vmap_and_grad(model):
    pd = HubPD.build(model)

    def final(ctrl):
        return jf.simulate(model, ctrl, Y_REF, save_every=4000, **KW).y[-1]

    np.testing.assert_allclose(np.asarray(jax.jit(final)(pd)), np.asarray(final(pd)), rtol=1e-12, atol=1e-15)
    kps = jnp.array([5.0, 9.0, 14.0])
    batch = jax.vmap(lambda kp: dataclasses.replace(pd, kp=kp))(kps)
    batched = jax.vmap(final)(batch)
    for i, kp in enumerate(kps):
        np.testing.assert_allclose(
            np.asarray(batched[i]), np.asarray(final(dataclasses.replace(pd, kp=kp))), rtol=1e-10, atol=1e-14
        )

    def cost(kp, kd):
        traj = jf.simulate(model, dataclasses.replace(pd, kp=kp, kd=kd), Y_REF, **KW)
        return jnp.mean((traj.y[:, 0] - traj.r[:, 0]) ** 2) + 1e-4 * jnp.mean(traj.u[:, 0] ** 2)

    g = jax.grad(cost, argnums=(0, 1))(pd.kp, pd.kd)
    for i, (name, v) in enumerate((("kp", pd.kp), ("kd", pd.kd))):
        h = 1e-5 * float(v)
        args_p = [pd.kp, pd.kd]
        args_m = [pd.kp, pd.kd]
        args_p[i] = v + h
        args_m[i] = v - h
        fd = (float(cost(*args_p)) - float(cost(*args_m))) / (2 * h)
        assert float(g[i]) == pytest.approx(fd, rel=1e-6), name


def test_the_one_step_size_check_sees_the_law(model):
    """The RK4 check linearises any controller (jax.jacfwd): a stiff PD is refused, with the dt to use.

    kd = 50 V s/m acts on the light hub (the beam lags behind a hub torque), a rate of ~6500 1/s.
    """
    stiff = HubPD.build(model, kp=9.0, kd=50.0)
    limit = jf.max_stable_dt(model, stiff)
    assert 2e-4 < limit < 1e-3
    with pytest.raises(ValueError, match=r"the fastest rate of the linearised closed loop is .* Use dt <= 0.000426"):
        jf.simulate(model, stiff, Y_REF, **KW)
    ok = jf.simulate(model, stiff, Y_REF, t_final=0.2, dt=2e-4)  # inside the limit: accepted and finite
    assert np.all(np.isfinite(np.asarray(ok.x)))


def test_the_tuner_tunes_its_leaves(pd_problem):
    # A control law the library does not know: its leaves kp and kd, positive, in log space.
    res = tuning.tune(pd_problem, ["controller.kp", "controller.kd"], iterations=3, progress=False)
    assert res.space.names() == ["log_kp", "log_kd"]
    assert res.compilations == 1 and res.n_rejected == 0 and len(res.history) == 3
    costs = [h["cost"] for h in res.history]
    assert costs[-1] < costs[0]
    assert res.gains is None and "gains" not in res.history[0]
    assert res.history[0]["leaves"] == pytest.approx({"controller.kp": 9.0, "controller.kd": 4.0}, rel=1e-14)
    assert isinstance(res.controller, HubPD)
    best = min(res.history, key=lambda h: h["cost"])
    assert float(res.controller.kp) == pytest.approx(best["leaves"]["controller.kp"], rel=1e-12)
    assert res.summary["tuned"]["parameters"]["kp"] == pytest.approx(float(res.controller.kp))
    assert res.summary["tuned"]["cost"] == pytest.approx(best["cost"], rel=1e-9)
    # Without a space a controller that has no SMC gains is refused, naming what to pass.
    with pytest.raises(ValueError, match=r"HubPD\) has no SMC gains: pass space="):
        tuning.tune(pd_problem, iterations=1, progress=False)
    with pytest.raises(ValueError, match="free_k build the SMC gain space: give them or space="):
        tuning.tune(pd_problem, ["controller.kp"], free_k=False, iterations=1, progress=False)


def test_the_tuner_refuses_a_start_beyond_the_rk4_limit(pd_problem):
    # kd = 50 V s/m on the light hub is a rate of ~6500 1/s: the core's check names the dt to use.
    stiff = pd_problem.replace(controller=dataclasses.replace(pd_problem.controller, kd=jnp.asarray(50.0)))
    with pytest.raises(ValueError, match=r"beyond RK4's stability limit: .* Use dt <= 0\.000426"):
        tuning.tune(stiff, ["controller.kd"], iterations=1, progress=False)


def test_a_sweep_grids_its_leaves(sweep_problem):
    problem = sweep_problem
    pd = HubPD.build(problem.model)
    pd_problem = problem.replace(controller=pd)
    # Scalar leaves are named by their field; the model rows (6 entries) are not sweepable.
    assert list(leaf_names(pd)) == ["kp", "kd"]
    res = sweep(pd_problem, pd, ("kp", [5.0, 9.0]), ("kd", [2.0, 4.0]))
    assert res.cost.shape == (2, 2) and res.gains is None
    one = tuning.evaluate(pd_problem, dataclasses.replace(pd, kp=jnp.asarray(5.0), kd=jnp.asarray(4.0)))
    np.testing.assert_allclose(res.cost[1, 0], float(one.cost), rtol=1e-10)
    assert res.point(2)["leaves"] == {"kp": 5.0, "kd": 4.0}
    # The motor's command starts at kp times the slew, and the peak grows with kp.
    peak = res.peak_voltage_V[:, :, 0]
    assert np.all(peak >= np.array([5.0, 9.0]) * problem.slew * (1 - 1e-12)) and np.all(peak[:, 1] > peak[:, 0])
    assert np.all(res.peak_voltage_V[..., 1:] == 0.0)


def test_monte_carlo_runs_a_study(mc_problem):
    problem = mc_problem
    # No input-gain error (NaN: the law has no decoupling), PZTs exactly at 0 V.
    pd = HubPD.build(problem.model, kp=30.0, kd=12.0)
    s = sample(jax.random.key(6), N, MILD)
    spec = jf.Spec(u_limit_V=[40.0, 1.0, 1.0], max_modal_tip_m=1e-2)
    res = monte_carlo(pd, s, problem, progress=False, batch_size=BATCH, spec=spec)
    ps = res.per_sample
    assert not ps["diverged"].any()
    assert np.all(ps["peak_voltage_V"][:, 1:] == 0.0)
    assert np.all(np.isnan(ps["input_gain_error"])) and np.isnan(res.nominal["input_gain_error"])
    st = res.summary["stats"]["input_gain_error"]
    assert st["n"] == 0 and st["p50"] is None
    assert res.summary["gains"] is None and res.summary["controller"] == "HubPD"
    # At rest the whole slew is the error: the motor's peak is at least kp * slew.
    assert np.all(ps["peak_voltage_V"][:, 0] >= 30.0 * problem.slew * (1 - 1e-12))
    # Its metrics are jf.simulate's on the sampled plant.
    plant = jf.build_model(jax.tree_util.tree_map(lambda a: a[2], s.params))
    traj = jf.simulate(plant, pd, problem.reference, t_final=problem.t_final, dt=problem.dt)
    m = jf.trajectory_metrics(traj)
    np.testing.assert_allclose(ps["peak_voltage_V"][2], np.asarray(m.peak_voltage_V), rtol=1e-12)
    np.testing.assert_allclose(ps["max_modal_tip_m"][2], np.asarray(m.max_modal_tip_m), rtol=1e-9)
    assert ps["settle_time_s"][2] == pytest.approx(float(m.settle_time_s), abs=1e-12)
    # Within 40 V on the motor (the PZTs' 1 V limits are met at 0 V), settled, modes below 1 cm: every sample
    # passes; the default 5 mm modal limit or a 20 V motor limit fails every one.
    assert np.all(ps["settle_time_s"] < problem.t_final) and res.pass_rate == 1.0
    assert np.all(ps["max_modal_tip_m"][:, 0] > 5e-3) and np.all(ps["peak_voltage_V"][:, 0] > 20.0)
    for tight in (dataclasses.replace(spec, max_modal_tip_m=5e-3), dataclasses.replace(spec, u_limit_V=[20.0, 1, 1])):
        assert monte_carlo(pd, s, problem, progress=False, batch_size=BATCH, spec=tight).pass_rate == 0.0
    # The same law screens too (the rows report no input-gain error).
    table = tuning.screen(pd, jax.random.key(6), N, problem, MILD, progress=False, batch_size=BATCH)
    assert table["all"]["input_gain_error_p50"] is None
    assert table["all"]["pass_rate"] == monte_carlo(pd, s, problem, progress=False, batch_size=BATCH).pass_rate
