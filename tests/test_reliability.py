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
