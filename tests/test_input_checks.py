"""Bad inputs that used to slip through (a NaN trajectory, a silent truthiness coercion, a raw
numpy or lax traceback) fail early with a message naming the parameter, its value and its range."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf

Y_REF = jnp.array([1.1 * np.pi / 4, 0.0, 0.0])
KW = dict(t_final=0.01, dt=1e-4)


@pytest.fixture(scope="module")
def setup():
    params = jf.LinkParams.paper()
    model = jf.build_model(params)
    return params, model, jf.DecoupledSMC.build(model, jf.SMCGains.paper())


# -- 1. disturbance and sensor noise ------------------------------------------------------------


@pytest.mark.parametrize("value", [jnp.nan, jnp.inf, -jnp.inf])
def test_a_non_finite_disturbance_is_refused(setup, value):
    _, model, ctrl = setup
    with pytest.raises(ValueError, match=r"disturbance must be finite \[N m on theta, N on each a_i\], shape \(3,\)"):
        jf.simulate(model, ctrl, Y_REF, disturbance=jnp.full(3, value), **KW)
    with pytest.raises(ValueError, match=r"disturbance must be finite"):
        jf.simulate_batch(
            model, jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), ctrl), Y_REF, disturbance=np.full(3, value), **KW
        )
    with pytest.raises(TypeError, match=r"disturbance must be a real number or an array of them"):
        jf.simulate(model, ctrl, Y_REF, disturbance="0.1", **KW)


def test_a_finite_disturbance_still_runs_and_under_vmap(setup):
    _, model, ctrl = setup
    w = jnp.array([1e-3, 0.0, 0.0])
    traj = jf.simulate(model, ctrl, Y_REF, disturbance=w, save_every=100, **KW)
    assert np.all(np.isfinite(np.asarray(traj.x)))
    batched = jax.vmap(lambda d: jf.simulate(model, ctrl, Y_REF, disturbance=d, save_every=100, **KW).x)(
        jnp.stack([w, 2 * w])
    )  # tracers: no value check
    assert batched.shape == (2, 2, 6)


@pytest.mark.parametrize(
    ("std", "shown"),
    [(jnp.full(6, jnp.nan), r"\[nan, nan"), (-jnp.ones(6), r"\[-1, -1"), (jnp.full(6, jnp.inf), r"\[inf, inf")],
)
def test_sensor_noise_refuses_a_non_finite_or_negative_std(setup, std, shown):
    _, model, ctrl = setup
    message = rf"noise.std must be finite and >= 0 per state \[rad, m, rad/s, m/s\], got {shown}"
    with pytest.raises(ValueError, match=message):
        jf.SensorNoise.create(jax.random.key(0), std)
    # built directly, the noise is checked by simulate
    direct = jf.SensorNoise(jax.random.key_data(jax.random.key(0)), std)
    with pytest.raises(ValueError, match=message):
        jf.simulate(model, ctrl, Y_REF, noise=direct, **KW)
    jf.SensorNoise.create(jax.random.key(0), jnp.zeros(6))  # zero: no noise, allowed
    jax.jit(lambda s: jf.SensorNoise.create(jax.random.key(0), s).std)(std)  # traced: not checked


# -- 2. recorders and the spec -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(tol=-1.0), r"RunningMetrics.tol \(a fraction of the slew\) must lie in \(0, 0.5\], got -1"),
        (dict(tol=0.0), r"RunningMetrics.tol .* must lie in \(0, 0.5\], got 0"),
        (dict(tol=math.nan), r"RunningMetrics.tol .* must be finite, got nan"),
        (dict(tip_tol_m=-1), r"RunningMetrics.tip_tol_m must be finite and > 0 \[m\], got -1"),
        (dict(tip_tol_m=math.inf), r"RunningMetrics.tip_tol_m must be finite and > 0 \[m\], got inf"),
        (dict(explode_m=0), r"RunningMetrics.explode_m must be > 0 \[m\] \(inf: no bound\), got 0"),
        (dict(explode_m=-1), r"RunningMetrics.explode_m must be > 0 \[m\] \(inf: no bound\), got -1"),
        (dict(explode_m=math.nan), r"RunningMetrics.explode_m must be > 0 \[m\] \(inf: no bound\), got nan"),
    ],
)
def test_running_metrics_refuses_bad_bands(kwargs, message):
    with pytest.raises(ValueError, match=message):
        jf.RunningMetrics(**kwargs)


def test_running_metrics_refuses_non_numbers_and_keeps_its_defaults():
    with pytest.raises(TypeError, match=r"RunningMetrics.tol must be a real number"):
        jf.RunningMetrics(tol="0.01")
    with pytest.raises(TypeError, match=r"RunningMetrics.explode_m must be a real number"):
        jf.RunningMetrics(explode_m=True)
    assert jf.RunningMetrics() == jf.RunningMetrics(0.01, math.inf, tip_tol_m=1e-4)
    jf.RunningMetrics(0.5, 10.0, tip_tol_m=1e-3)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(settle_tol=-1.0), r"Spec.settle_tol must lie in \(0, 0.5\] \(a fraction of the slew\), got -1.0"),
        (dict(settle_tol=math.nan), r"Spec.settle_tol must lie in \(0, 0.5\]"),
        (dict(settle_tol=0.7), r"Spec.settle_tol must lie in \(0, 0.5\]"),
        (dict(tip_tol_m=math.nan), r"Spec.tip_tol_m must be None or finite and > 0 \[m\], got nan"),
        (dict(tip_tol_m=-1e-4), r"Spec.tip_tol_m must be None or finite and > 0 \[m\]"),
        (dict(max_modal_tip_m=0.0), r"Spec.max_modal_tip_m must be finite and > 0 \[m\], got 0.0"),
        (dict(max_modal_tip_m=math.inf), r"Spec.max_modal_tip_m must be finite and > 0 \[m\]"),
        (dict(settle_time_s=-1.0), r"Spec.settle_time_s must be None or finite and > 0 \[s\], got -1.0"),
        (dict(settle_time_s=math.nan), r"Spec.settle_time_s must be None or finite and > 0 \[s\]"),
        (dict(u_limit_V=[10.0, -1.0, 200.0]), r"Spec.u_limit_V must be finite and > 0 per input \[V\], got \[10, -1"),
        (dict(u_limit_V=[10.0, math.nan, 200.0]), r"Spec.u_limit_V must be finite and > 0 per input \[V\]"),
    ],
)
def test_spec_refuses_bad_criteria_at_construction(kwargs, message):
    with pytest.raises(ValueError, match=message):
        jf.Spec(**kwargs)


def test_spec_refuses_non_numbers_and_accepts_good_criteria():
    with pytest.raises(TypeError, match=r"Spec.settle_tol must be a real number"):
        jf.Spec(settle_tol="0.01")
    with pytest.raises(TypeError, match=r"Spec.tip_tol_m must be a real number"):
        jf.Spec(tip_tol_m=False)
    spec = jf.Spec(u_limit_V=[10.0, 200.0, 200.0], settle_time_s=0.5, tip_tol_m=None)
    assert spec.resolved(np.array([10.0, 200.0, 200.0]), 1.0).u_limit_V == (10.0, 200.0, 200.0)
    with pytest.raises(ValueError, match=r"Spec.settle_time_s = 0.5 must lie in \(0, t_final = 0.2\] s"):
        spec.resolved(np.array([10.0, 200.0, 200.0]), 0.2)
    with pytest.raises(ValueError, match=r"Spec.u_limit_V must hold one limit per input \(3\) \[V\], got \[10, 200\]"):
        jf.Spec(u_limit_V=[10.0, 200.0]).resolved(np.array([10.0, 200.0, 200.0]), 1.0)


# -- 3. simulate_batch -------------------------------------------------------------------------


def _gain_batch(lam_second):
    g = jf.SMCGains.paper()
    return jf.SMCGains(jnp.stack([g.lam, jnp.full(3, lam_second)]), jnp.stack([g.k, g.k]), jnp.stack([g.eps, g.eps]))


@pytest.mark.parametrize(
    ("lam", "message"),
    [
        (-1.0, r"> 0 .*element 1 \(of 2\) has \[-1, -1, -1\]"),
        (jnp.nan, r"finite .*element 1 \(of 2\) has \[nan, nan, nan\]"),
    ],
)
def test_simulate_batch_checks_the_gains_of_every_element(setup, lam, message):
    _, model, ctrl = setup
    axes = ctrl.replace(gains=jf.SMCGains(0, 0, 0), feedback=None, G=None)
    with pytest.raises(ValueError, match=r"gains.lam must be " + message):
        jf.simulate_batch(model, ctrl.replace(gains=_gain_batch(lam)), Y_REF, axes=axes, **KW)
    with pytest.raises(ValueError, match=r"gains.lam must be > 0, got \[-1, -1, -1\]"):  # as simulate says it
        jf.simulate(model, ctrl.replace(gains=jf.SMCGains.create(-1.0, ctrl.gains.k, ctrl.gains.eps)), Y_REF, **KW)
    jf.simulate_batch(model, ctrl.replace(gains=_gain_batch(5.0)), Y_REF, axes=axes, save_every=100, **KW)


def test_simulate_batch_names_an_axes_leaf_that_is_not_an_axis(setup):
    _, model, ctrl = setup
    ctrls = ctrl.replace(gains=_gain_batch(5.0))
    with pytest.raises(
        ValueError,
        match=r"controllers: axes leaf \.feedback is an array of shape \(9, 6\), not a batch axis: every leaf of the "
        r"axes must be 0 \(an int: batched along its leading axis\) or None \(shared\), e\.g\. "
        r"ctrl\.replace\(gains=SMCGains\(0, 0, 0\), feedback=None, G=None\)",
    ):
        jf.simulate_batch(model, ctrls, Y_REF, axes=ctrl.replace(gains=jf.SMCGains(0, 0, 0)), **KW)
    with pytest.raises(ValueError, match=r"axes leaf \.gains\.lam is True \(bool\), not a batch axis"):
        jf.simulate_batch(
            model, ctrls, Y_REF, axes=ctrl.replace(gains=jf.SMCGains(True, 0, 0), feedback=None, G=None), **KW
        )
    with pytest.raises(ValueError, match=r"reference: axes leaf \.y is an array of shape \(3,\)"):
        jf.simulate_batch(model, ctrls, Y_REF, axes=ctrl.replace(gains=jf.SMCGains(0, 0, 0), feedback=None, G=None),
                          reference_axes=jf.Setpoint(Y_REF), **KW)  # fmt: skip


# -- 4. types, shapes and magnitudes -----------------------------------------------------------


def test_boolean_flags_must_be_bools(setup):
    params = setup[0]
    with pytest.raises(TypeError, match=r"pzt_cross_stiffness must be True or False, got 'no' \(str\)"):
        jf.build_model(params, pzt_cross_stiffness="no")
    with pytest.raises(TypeError, match=r"pzt_cross_stiffness must be True or False, got 0 \(int\)"):
        jf.build_model(params, pzt_cross_stiffness=0)
    with pytest.raises(TypeError, match=r"Rig.pzt_cross_stiffness must be True or False, got 'yes' \(str\)"):
        jf.Rig(params, 40, "yes")
    assert jf.Rig(params, 40, np.bool_(False)).pzt_cross_stiffness is False


def test_link_params_refuse_non_numeric_fields(setup):
    params = setup[0]
    fields = {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}
    with pytest.raises(TypeError, match=r"LinkParams.E must be a number or an array of numbers, got '69e9'"):
        jf.LinkParams(**{**fields, "E": "69e9"})
    with pytest.raises(TypeError, match=r"LinkParams.rho must be a real number or an array of them \(int or float\)"):
        jf.build_model(dataclasses.replace(params, rho=np.array(True)))
    with pytest.raises(TypeError, match=r"LinkParams.r_s must be a real number .*, got an array of strings"):
        jf.build_model(dataclasses.replace(params, r_s=np.array(["0.1", "0.15"])))
    with pytest.raises(TypeError, match=r"LinkParams.r_s must be a real number .*, got an array of bools"):
        jf.build_model(dataclasses.replace(params, r_s=np.array([True, False])))
    with pytest.raises(TypeError, match=r"LinkParams.xi must be a real number .*, got an array of objects"):
        jf.build_model(dataclasses.replace(params, xi=[0.01, None]))


def test_gains_of_different_shapes_are_named():
    with pytest.raises(
        ValueError,
        match=r"SMCGains.create: lam, k and eps must have the same shape, one entry per channel \(a scalar is used "
        r"for every channel\), got shapes lam \(2,\), k \(3,\), eps \(3,\)",
    ):
        jf.SMCGains.create([1.0, 10], [10, 0.1, 0.01], [1e-2, 1e-4, 1e-5])
    with pytest.raises(TypeError, match=r"gains.k must be a real number or an array of them"):
        jf.SMCGains.create(1.0, "10", 1e-2)
    assert jf.SMCGains.create(10.0, [10, 0.1, 0.01], 1e-3).lam.shape == (3,)


def test_a_link_too_light_for_the_fem_problem_is_named(setup):
    params = setup[0]
    with pytest.raises(
        ValueError,
        match=r"build_model: the model's M, .* hold non-finite values: .*rho S = 8e-304 kg/m.*rho = 1e-300",
    ):
        jf.build_model(dataclasses.replace(params, rho=1e-300))


def test_collocated_gains_of_the_wrong_number_of_channels_are_named(setup):
    _, model, _ = setup
    two = jf.SMCGains.create([5.0, 5.0], [5.0, 5.0], [1.0, 1.0])
    with pytest.raises(
        ValueError, match=r"gains.lam must have shape \(1,\), the joint's channel \(or \(3,\), one entry per output"
    ):
        jf.CollocatedSMC.build(model, two)  # was: cut to the joint's, then an RK4 step-size error
    ctrl = jf.CollocatedSMC.build(model)
    for bad in (two, jf.SMCGains.paper()):
        with pytest.raises(
            ValueError, match=r"gains.lam must have shape \(1,\), got shape \(\d,\): CollocatedSMC controls the joint"
        ):
            jf.simulate(model, ctrl.replace(gains=bad), Y_REF, t_final=0.01, dt=1e-3)
    # one channel, or a full set of which the joint's entry is taken, as before
    assert jf.CollocatedSMC.build(model, jf.SMCGains.paper()).gains.lam.shape == (1,)
    assert jf.CollocatedSMC.build(model, jf.SMCGains.create(4.0, 3.0, 0.6)).gains.lam.shape == (1,)
