"""Every bad input of the public API fails early with a message naming it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf

Y_REF = jnp.array([1.1 * np.pi / 4, 0.0, 0.0])


@pytest.fixture(scope="module")
def setup():
    params = jf.LinkParams.paper()
    model = jf.build_model(params)
    return params, model, jf.decouple(model), jf.SMCGains.paper()


def sim(setup, **kw):
    _, model, dec, gains = setup
    args = dict(t_final=0.01, dt=1e-4)
    args.update(kw)
    g = args.pop("gains", gains)
    y = args.pop("y_ref", Y_REF)
    plant = args.pop("plant", model)
    ctrl = jf.DecoupledSMC.build(model, g, args.pop("switching", "tanh"), decoupling=dec)
    return jf.simulate(plant, ctrl, y, **args)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(dt=0.0), r"dt must be > 0, got 0"),
        (dict(dt=-1e-4), r"dt must be > 0, got -0.0001"),
        (dict(dt=float("nan")), r"dt must be finite"),
        (dict(t_final=0.0), r"t_final must be > 0, got 0"),
        (dict(t_final=-1.0), r"t_final must be > 0"),
        (dict(t_final=0.01, dt=3e-4), r"t_final = 0.01 s must be a positive multiple of dt = 0.0003 s"),
        (dict(save_every=3), r"save_every must be a positive integer dividing the 100 steps, got 3"),
        (dict(save_every=0), r"save_every must be a positive integer"),
        (dict(switching="bang"), r"switching must be one of \('sign', 'tanh', 'sat', 'smooth'\), got 'bang'"),
        (dict(y_ref=jnp.zeros(2)), r"y_ref must have shape \(3,\), got shape \(2,\)"),
        (dict(y_ref=jnp.array([jnp.nan, 0.0, 0.0])), r"y_ref must be finite"),
        (dict(x0=jnp.zeros(5)), r"x0 must have shape \(6,\), got shape \(5,\)"),
        (dict(x0=jnp.full(6, jnp.inf)), r"x0 must be finite"),
        (dict(u_limit=jnp.array([10.0, 200.0])), r"u_limit must have shape \(3,\)"),
        (dict(u_limit=-5.0), r"u_limit must be > 0 per input \[V\] \(\+inf: no limit\), got"),
        (dict(gains=jf.SMCGains.create([10.0, 10.0], [10.0, 0.1], [0.01, 1e-4])), r"gains.lam must have shape \(3,\)"),
        (dict(gains=jf.SMCGains.create(-1.0, [10.0, 0.1, 0.01], 1e-3)), r"gains.lam must be > 0, got \[-1, -1, -1\]"),
        (dict(gains=jf.SMCGains.create(10.0, [10.0, 0.1, 0.01], 0.0)), r"gains.eps must be > 0"),
        (dict(gains=jf.SMCGains.create(10.0, [10.0, jnp.nan, 0.01], 1e-3)), r"gains.k must be finite"),
    ],
)
def test_simulate_rejects(setup, kwargs, message):
    with pytest.raises(ValueError, match=message):
        sim(setup, **kwargs)


def test_step_size_beyond_rk4_stability(setup):
    # k/eps = 1000 1/s on every channel: dt = 3e-3 gives k dt/eps = 3 > 2.78
    with pytest.raises(
        ValueError, match=r"dt = 0.003 s is beyond RK4's stability limit: channel \d switches at the rate k/eps"
    ) as info:
        sim(setup, t_final=0.3, dt=3e-3)
    assert "dt times that rate is 3" in str(info.value)
    assert "Use dt <= 0.00278 s" in str(info.value)
    # the suggested dt is accepted
    _, model, dec, gains = setup
    ok = jf.max_stable_dt(model, jf.DecoupledSMC.build(model, gains, decoupling=dec))
    assert 2.7e-3 < ok <= 2.78e-3
    sim(setup, t_final=100 * ok, dt=ok)


def test_step_size_with_saturation_includes_plant_rates(setup):
    _, model, dec, _ = setup
    slow = jf.SMCGains.create(1.0, [1.0, 1e-3, 1e-4], [1.0, 1e-3, 1e-4])
    ctrl = jf.DecoupledSMC.build(model, slow, decoupling=dec)
    limit = jf.max_stable_dt(model, ctrl, u_limit=jnp.array([10.0, 200.0, 200.0]))
    assert limit < jf.max_stable_dt(model, ctrl)
    with pytest.raises(
        ValueError, match=r"the open-loop plant's fastest mode is 13\d\d rad/s, which governs while u_limit"
    ):
        sim(setup, gains=slow, t_final=1.0, dt=4e-3, u_limit=jnp.array([10.0, 200.0, 200.0]))


def test_traced_step_size_is_refused(setup):
    with pytest.raises(ValueError, match="dt must be a concrete float"):
        jax.jit(lambda dt: sim(setup, dt=dt).x)(1e-4)


def test_plant_of_another_size(setup):
    other = jf.build_model(jf.LinkParams.paper(3), n_modes=3)
    with pytest.raises(ValueError, match=r"controller was built for 6 states, 3 inputs and 3 outputs; the plant has 8"):
        sim(setup, plant=other)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (dict(L=-1.1), r"LinkParams.L must be > 0, got -1.1"),
        (dict(L=0.0), r"LinkParams.L must be > 0, got 0"),
        (dict(rho=float("nan")), r"LinkParams.rho must be finite, got nan"),
        (dict(E=float("inf")), r"LinkParams.E must be finite"),
        (dict(S=-8e-4), r"LinkParams.S must be > 0"),
        (dict(I=0.0), r"LinkParams.I must be > 0"),
        (dict(J_m=-4e-3), r"LinkParams.J_m must be > 0"),
        (dict(B_m=-0.1), r"LinkParams.B_m must be >= 0"),
        (dict(k_m=0.0), r"LinkParams.k_m must be non-zero"),
        (dict(xi=[0.01, 1.5]), r"LinkParams.xi must lie in \[0, 1\), got \[0.01, 1.5\]"),
        (dict(xi=[0.01, -0.01]), r"LinkParams.xi must lie in \[0, 1\)"),
        (dict(d31=[0.0, 175e-12]), r"LinkParams.d31 must be non-zero"),
        (dict(sgn_zc=[1.0, 0.5]), r"LinkParams.sgn_zc must be \+1 or -1 per patch"),
        (dict(r_s=[-0.1, 0.15]), r"every PZT patch must lie on the beam, 0 <= r_s < r_e <= L = 1.1 m"),
        (dict(r_e=[0.125, 1.2]), r"every PZT patch must lie on the beam"),
        (dict(r_s=[0.125, 0.15], r_e=[0.1, 0.175]), r"every PZT patch needs r_e > r_s"),
        (dict(r_s=[0.1, 0.15], r_e=[0.1, 0.175]), r"every PZT patch needs r_e > r_s"),
        (dict(W_c=[0.025]), r"LinkParams.W_c must have one entry per patch \(2, like r_s\)"),
    ],
)
def test_build_model_rejects(setup, changes, message):
    params = setup[0].replace(**changes)
    with pytest.raises(ValueError, match=message):
        jf.build_model(params)


def test_build_model_rejects_sizes(setup):
    params = setup[0]
    with pytest.raises(ValueError, match=r"n_modes must be an integer from 1 to 12, got 13"):
        jf.build_model(params, n_modes=13)
    with pytest.raises(ValueError, match=r"n_elements must be an integer from 32 to 400 \(for n_modes=8\), got 31"):
        jf.truth_model(params, n_modes=8, n_elements=31)
    with pytest.raises(ValueError, match=r"n_elements must be an integer from 4 to 400 \(for n_modes=2\), got 2"):
        jf.build_model(params, n_elements=2)
    with pytest.raises(ValueError, match=r"n_elements must be an integer from 4 to 400 \(for n_modes=2\), got 401"):
        jf.build_model(params, n_elements=401)
    with pytest.raises(ValueError, match=r"n_elements must be an integer from 8 to 400 \(for n_modes=4\), got 7"):
        jf.build_model(jf.LinkParams.paper(4), n_elements=7, n_modes=4)
    with pytest.raises(ValueError, match=r"LinkParams.xi must have shape \(3,\), got shape \(2,\)"):
        jf.build_model(params, n_modes=3)
    with pytest.raises(TypeError, match="params must be a LinkParams"):
        jf.build_model({"L": 1.1})
    with pytest.raises(ValueError, match="n_modes must be 1, 2, 3 or 4"):
        jf.LinkParams.paper(7)


def test_validate_checks_batches(setup):
    params = setup[0]
    batch = jax.vmap(lambda s: params.replace(L=params.L * s))(jnp.array([1.0, -1.0]))
    with pytest.raises(ValueError, match=r"LinkParams.L must be > 0"):
        batch.validate()
