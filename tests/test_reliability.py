"""No silent wrong result: limits follow one rule, a non-finite plant is refused, and a metric of a
non-finite response never reads as success."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf


@pytest.fixture(scope="module")
def setup():
    model = jf.build_model(jf.LinkParams.paper())
    ctrl = jf.CollocatedSMC.build(model)
    y_ref = jnp.array([1.1 * jnp.pi / 4, 0.0, 0.0])
    return model, ctrl, y_ref


@pytest.mark.parametrize("u_limit", [-np.inf, [10.0, -np.inf, 200.0], [10.0, np.nan, 200.0], 0.0, [10.0, 200.0, -1.0]])
def test_a_limit_is_finite_and_positive_or_plus_infinity(setup, u_limit):
    model, ctrl, y_ref = setup
    with pytest.raises(ValueError, match=r"u_limit must be > 0 per input \[V\] \(\+inf: no limit\), got"):
        jf.simulate(model, ctrl, y_ref, t_final=0.01, dt=1e-3, u_limit=u_limit)


def test_plus_infinity_means_no_limit(setup):
    model, ctrl, y_ref = setup
    a = jf.simulate(model, ctrl, y_ref, t_final=0.05, dt=1e-3, u_limit=[np.inf, np.inf, np.inf])
    b = jf.simulate(model, ctrl, y_ref, t_final=0.05, dt=1e-3)
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))


def test_a_plant_with_non_finite_outputs_is_refused(setup):
    model, ctrl, y_ref = setup
    bad = dataclasses.replace(model, C=model.C.at[1, 1].set(jnp.nan))
    with pytest.raises(ValueError, match=r"the plant's C hold non-finite values"):
        jf.simulate(bad, ctrl, y_ref, t_final=0.01, dt=1e-3)


def test_metrics_of_a_non_finite_response_do_not_read_as_settled():
    t = jnp.arange(5) * 0.1
    y = jnp.full((5, 3), jnp.nan)
    r = jnp.zeros((5, 3)).at[:, 0].set(1.0)
    x = jnp.full((5, 6), jnp.nan)
    traj = jf.Trajectory(t=t, x=x, y=y, r=r, u=jnp.full((5, 3), jnp.nan), u_applied=jnp.zeros((5, 3)), aux=())
    assert float(jf.joint_settle_time(traj)) == np.inf
    assert float(jf.slew_time(traj)) == np.inf
    m = jf.trajectory_metrics(traj)
    assert bool(m.diverged) and float(m.settle_time_s) == np.inf
    assert not bool(jf.Spec().resolved([10.0, 200.0, 200.0], 0.4).passed(m, 0.4))


# --- messages that name the cause (issue 14, item 5) -------------------------------------------


@pytest.mark.parametrize(("field", "where"), [("B", (4, 1)), ("B", (3, 0)), ("A", (3, 0))])
def test_a_non_finite_model_is_named_by_every_builder(setup, field, where):
    model = setup[0]
    bad = dataclasses.replace(model, **{field: getattr(model, field).at[where].set(jnp.nan)})
    message = rf"the model's {field} hold non-finite values: check the parameters"
    for build in (jf.decouple, jf.DecoupledSMC.build, jf.JointLinearisedSMC.build, jf.PartialSMC.build):
        with pytest.raises(ValueError, match=message):
            build(bad)  # was: "output 0 is not affected by any input", numpy's LinAlgError (PartialSMC)


def test_a_non_finite_decoupling_is_named(setup):
    model = setup[0]
    dec = jf.decouple(model)
    for name in ("F", "G"):
        bad = dataclasses.replace(dec, **{name: getattr(dec, name).at[0, 0].set(jnp.nan)})
        with pytest.raises(ValueError, match=rf"decoupling\.{name} holds non-finite values: recompute it"):
            jf.DecoupledSMC.build(model, decoupling=bad)


@pytest.mark.parametrize("cls", [jf.DecoupledSMC, jf.JointLinearisedSMC, jf.CollocatedSMC, jf.PartialSMC])
def test_step_size_helpers_check_the_controller_like_simulate(setup, cls):
    model = setup[0]
    ctrl = cls.build(model)
    n = 1 if cls in (jf.JointLinearisedSMC, jf.CollocatedSMC) else 3
    for size in (2, 4):
        wrong = ctrl.replace(gains=jf.SMCGains.create(np.ones(size), np.ones(size), np.ones(size)))
        for helper in (jf.max_stable_dt, jf.closed_loop_jacobian, lambda p, c: jf.check_step_size(p, c, 1e-3)):
            with pytest.raises(ValueError, match=rf"gains.lam must have shape \({n},\), got shape \({size},\)"):
                helper(model, wrong)  # was: a broadcasting TypeError, or (PartialSMC) a number
    with pytest.raises(ValueError, match=r"switching must be one of \('sign', 'tanh', 'sat', 'smooth'\), got 'bogus'"):
        jf.max_stable_dt(model, dataclasses.replace(ctrl, switching="bogus"))


@pytest.mark.parametrize(("dt", "message"), [(None, "got None"), ("1e-3", "got '1e-3'"), (True, "got True")])
def test_a_step_that_is_not_a_number_is_named(setup, dt, message):
    model, ctrl, y_ref = setup
    with pytest.raises(ValueError, match=rf"dt must be a positive number of seconds, {message}"):
        jf.check_step_size(model, ctrl, dt)
    with pytest.raises(ValueError, match=rf"dt must be a positive number of seconds, {message}"):
        jf.simulate(model, ctrl, y_ref, t_final=0.01, dt=dt)


def test_n_elements_is_bounded_and_omega_is_resolved_to_round_off_up_to_the_bound():
    params = jf.LinkParams.paper()
    with pytest.raises(ValueError, match=r"n_elements must be an integer from 4 to 400 \(for n_modes=2\), got 1500"):
        jf.build_model(params, n_elements=1500)
    # omega_1 converges like h^4 and carries no growing round-off. The converged value (2000
    # elements, agreeing with an extended-precision solve to 1e-15): 40 elements are 3.4e-9 off
    # (discretisation), 400 are 3.3e-13 off (the old Cholesky-reduced solve: 6.2e-7).
    converged = 84.8630590172338
    w = {n: float(jf.build_model(params, n_elements=n).omega[0]) for n in (40, 400)}
    assert 3e-9 < w[40] / converged - 1 < 4e-9
    assert abs(w[400] / converged - 1) < 1e-12
