"""Closed-loop RK4 integrator and SMC (paper §4–5; README, Model notes 11–12)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxflex as jf

L = 1.1


def sim(model, dec, gains, y_ref, *, switching="tanh", plant=None, **kw):
    """The paper's controller on ``plant`` (default: the model itself) through ``jf.simulate``."""
    ctrl = jf.DecoupledSMC.build(model, gains, switching, decoupling=dec)
    return jf.simulate(model if plant is None else plant, ctrl, y_ref, **kw)


@pytest.fixture(scope="module")
def setup():
    params = jf.LinkParams.paper()
    model = jf.build_model(params)
    return params, model, jf.decouple(model)


def test_sign_reaching_time_and_sliding(setup):
    _, model, dec = setup
    gains = jf.SMCGains.paper()
    y_ref = jnp.array([L * np.pi / 4, 1e-4, 1e-5])
    dt = 1e-4
    traj = sim(model, dec, gains, y_ref, t_final=1.5, dt=dt, switching="sign")
    s0 = np.asarray(gains.lam * (0.0 - y_ref))  # at rest: s(0) = lambda e(0)
    np.testing.assert_allclose(np.asarray(traj.aux[0]), s0, rtol=1e-12)
    k = np.asarray(gains.k)
    for i in range(3):
        band = k[i] * dt  # sign switching in discrete time holds s within one step's change
        t_reach = float(jf.reaching_time(traj.t, traj.aux[:, i], band))
        assert abs(t_reach - abs(s0[i]) / k[i]) <= 2 * dt, (i, t_reach, abs(s0[i]) / k[i])
        after = np.asarray(traj.t) >= t_reach
        assert np.all(np.abs(np.asarray(traj.aux[after, i])) <= band * (1 + 1e-9))
        e = np.asarray(traj.y[:, i] - y_ref[i])
        # on the surface e' = -lambda e (+ the band): e decays to within band / lambda
        assert abs(e[-1]) <= 1e-3 * abs(e[0]) + band / float(gains.lam[i])
        assert abs(e[-1]) < 5e-3 * abs(e[0])


def test_rk4_is_fourth_order_against_expm(setup):
    """With 'sat' inside its boundary layer the loop is linear: compare with expm."""
    _, model, dec = setup
    y_ref = jnp.array([0.01, 1e-6, 1e-7])
    gains = jf.SMCGains.create(
        jnp.array([10.0, 10.0, 10.0]), jnp.array([1.0, 1e-3, 1e-4]), jnp.array([1.0, 1e-3, 1e-4])
    )
    t_final = 0.5
    J = np.asarray(jf.closed_loop_jacobian(model, jf.DecoupledSMC.build(model, gains, "sat", decoupling=dec)))
    c = np.asarray(model.B @ dec.G @ (gains.k * gains.lam / gains.eps * y_ref))
    aug = np.zeros((7, 7))
    aug[:6, :6], aug[:6, 6] = J, c
    exact = (scipy.linalg.expm(aug * t_final) @ np.r_[np.zeros(6), 1.0])[:6]
    errors = []
    for dt in (0.02, 0.01, 0.005):
        traj = sim(model, dec, gains, y_ref, t_final=t_final, dt=dt, switching="sat")
        s = np.asarray(traj.aux)
        assert np.all(np.abs(s / np.asarray(gains.eps)) < 1)  # stayed linear
        errors.append(np.abs(np.asarray(traj.y[-1]) - np.asarray(model.C) @ exact)[0])
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 13) & (ratios < 19)), (errors, ratios)


def test_jit_equals_no_jit(setup):
    _, model, dec = setup
    gains = jf.SMCGains.paper()
    y_ref = jnp.array([L * np.pi / 4, 1e-4, 1e-5])
    kw = dict(t_final=0.02, dt=1e-4, switching="tanh")
    jitted = jax.jit(lambda g, y: sim(model, dec, g, y, **kw))(gains, y_ref)
    with jax.disable_jit():
        eager = sim(model, dec, gains, y_ref, **kw)
    for a, b in zip(jax.tree_util.tree_leaves(jitted), jax.tree_util.tree_leaves(eager)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12 * np.abs(np.asarray(b)).max())


def test_vmap_equals_loop(setup):
    params, model, dec = setup
    kw = dict(t_final=0.3, dt=1e-4, switching="tanh")
    lam = jnp.array([[10.0, 10.0, 10.0], [5.0, 20.0, 8.0], [15.0, 7.0, 12.0]])
    k = jnp.array([[10.0, 0.1, 0.01], [4.0, 0.2, 0.02], [12.0, 0.05, 0.005]])
    gains = jf.SMCGains(lam, k, k / 1000)
    y_refs = jnp.array([[0.8, 1e-4, 1e-5], [0.5, 0.0, 0.0], [-0.3, -1e-4, 2e-5]])
    x0s = jnp.zeros((3, 6)).at[:, 1].set(jnp.array([1e-4, -2e-4, 0.0]))
    plants = jax.vmap(jf.build_model)(jax.vmap(lambda s: params.replace(E=params.E * s))(jnp.array([0.98, 1.0, 1.03])))
    batched = jax.vmap(lambda g, y, x, p: sim(model, dec, g, y, x0=x, plant=p, **kw))(gains, y_refs, x0s, plants)
    for i in range(3):
        g = jf.SMCGains(lam[i], k[i], k[i] / 1000)
        plant = jax.tree_util.tree_map(lambda a, i=i: a[i], plants)
        single = sim(model, dec, g, y_refs[i], x0=x0s[i], plant=plant, **kw)
        for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batched)):
            np.testing.assert_allclose(
                np.asarray(b[i]), np.asarray(a), rtol=1e-9, atol=1e-9 * np.abs(np.asarray(a)).max()
            )


def _cost(model, dec, gains, y_ref, x0=None, plant=None):
    traj = sim(model, dec, gains, y_ref, t_final=0.4, dt=1e-3, switching="tanh", x0=x0, plant=plant)
    scale = jnp.array([L * np.pi / 4, 1e-4, 1e-5])
    err = jnp.mean(((traj.y - y_ref[None, :]) / scale[None, :]) ** 2)
    volts = jnp.mean((traj.u / jnp.array([10.0, 200.0, 200.0])[None, :]) ** 2)
    return err + 1e-6 * volts


def _central_difference(f, x, rel=1e-5):
    x = np.asarray(x, dtype=float)
    out = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        h = rel * max(abs(x[idx]), 1e-12)
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        out[idx] = (float(f(jnp.asarray(xp))) - float(f(jnp.asarray(xm)))) / (2 * h)
    return out


def test_gradient_wrt_gains_matches_finite_differences(setup):
    _, model, dec = setup
    gains = jf.SMCGains.paper()
    y_ref = jnp.array([L * np.pi / 4, 1e-4, 1e-5])
    grads = jax.grad(lambda g: _cost(model, dec, g, y_ref))(gains)
    for name in ("lam", "k", "eps"):
        base = getattr(gains, name)

        def f(v, name=name):
            return _cost(model, dec, jf.SMCGains(**{**gains.__dict__, name: v}), y_ref)

        fd = _central_difference(f, base)
        np.testing.assert_allclose(np.asarray(getattr(grads, name)), fd, rtol=1e-5, atol=1e-9 * np.abs(fd).max())


def test_gradient_wrt_reference_and_initial_state(setup):
    _, model, dec = setup
    gains = jf.SMCGains.paper()
    y_ref = jnp.array([L * np.pi / 4, 1e-4, 1e-5])
    g = jax.grad(lambda y: _cost(model, dec, gains, y))(y_ref)
    fd = _central_difference(lambda y: _cost(model, dec, gains, y), y_ref, rel=1e-6)
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5)
    x0 = jnp.array([0.0, 1e-4, -1e-5, 0.0, 0.0, 0.0])
    g0 = jax.grad(lambda x: _cost(model, dec, gains, y_ref, x0=x))(x0)
    fd0 = _central_difference(lambda x: _cost(model, dec, gains, y_ref, x0=x), x0, rel=1e-5)
    nz = x0 != 0
    np.testing.assert_allclose(np.asarray(g0)[np.asarray(nz)], fd0[np.asarray(nz)], rtol=1e-5)


def test_gradient_wrt_physical_parameter(setup):
    """d cost / d E through build_model, for the true plant and for the controller's model."""
    params, model, dec = setup
    gains = jf.SMCGains.paper()
    y_ref = jnp.array([L * np.pi / 4, 1e-4, 1e-5])

    def plant_cost(E):
        plant = jf.build_model(params.replace(E=E))
        return _cost(model, dec, gains, y_ref, plant=plant)

    def nominal_cost(E):
        nominal = jf.build_model(params.replace(E=E))
        return _cost(nominal, jf.decouple(nominal, relative_degree=(1, 1, 1)), gains, y_ref)

    E = float(params.E)
    for f in (plant_cost, nominal_cost):
        g = float(jax.grad(f)(jnp.asarray(E)))

        def c(x, f=f):
            return float(f(jnp.asarray(x)))

        # fourth-order central difference: the plant cost is strongly curved in E
        h = 1e-4 * E
        fd = (8 * (c(E + h) - c(E - h)) - (c(E + 2 * h) - c(E - 2 * h))) / (12 * h)
        assert g != 0
        np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_saturation_records_commanded_and_applied(setup):
    _, model, dec = setup
    y_ref = jnp.array([L * np.pi / 4, 0.0, 0.0])
    limit = jnp.array([10.0, 200.0, 200.0])
    traj = sim(model, dec, jf.SMCGains.paper(), y_ref, t_final=0.5, dt=1e-4, u_limit=limit)
    u, ua = np.asarray(traj.u), np.asarray(traj.u_applied)
    assert np.abs(u[:, 1:]).max() > 1e3  # the decoupling asks for kilovolts...
    np.testing.assert_array_equal(ua, np.clip(u, -np.asarray(limit), np.asarray(limit)))  # ...the PZTs get 200 V
    free = sim(model, dec, jf.SMCGains.paper(), y_ref, t_final=0.5, dt=1e-4)
    assert np.abs(np.asarray(free.y[:, 1:] - traj.y[:, 1:])).max() > 1e-6  # saturation changes the response
    scalar = sim(model, dec, jf.SMCGains.paper(), y_ref, t_final=0.5, dt=1e-4, u_limit=200.0)
    assert np.abs(np.asarray(scalar.u_applied)).max() <= 200.0


def test_save_every_thins_the_same_trajectory(setup):
    _, model, dec = setup
    y_ref = jnp.array([L * np.pi / 4, 1e-4, 1e-5])
    full = sim(model, dec, jf.SMCGains.paper(), y_ref, t_final=0.2, dt=1e-4)
    thin = sim(model, dec, jf.SMCGains.paper(), y_ref, t_final=0.2, dt=1e-4, save_every=50)
    assert full.t.shape == (2001,) and thin.t.shape == (41,)
    np.testing.assert_allclose(np.asarray(thin.x), np.asarray(full.x[::50]), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(thin.t), np.asarray(full.t[::50]))
    unrolled = sim(model, dec, jf.SMCGains.paper(), y_ref, t_final=0.2, dt=1e-4, save_every=50, unroll=5)
    np.testing.assert_allclose(np.asarray(unrolled.x), np.asarray(thin.x), rtol=1e-12, atol=1e-15)


def test_mismatched_plant_output_is_the_plants(setup):
    params, model, dec = setup
    plant = jf.build_model(params.replace(E=params.E * 1.05, J_m=params.J_m * 1.1))
    y_ref = jnp.array([L * np.pi / 4, 0.0, 0.0])
    traj = sim(model, dec, jf.SMCGains.paper(), y_ref, t_final=1.5, dt=1e-4, plant=plant)
    np.testing.assert_allclose(np.asarray(traj.y), np.asarray(traj.x) @ np.asarray(plant.C).T, rtol=1e-12)
    # the cancellation is no longer exact: the modes are excited, unlike on the nominal plant
    nominal = sim(model, dec, jf.SMCGains.paper(), y_ref, t_final=1.5, dt=1e-4)
    assert float(jf.max_modal_tip(nominal).max()) < 1e-9
    assert float(jf.max_modal_tip(traj).max()) > 1e-7
    assert abs(float(traj.y[-1, 0] - y_ref[0])) < 1e-2 * float(y_ref[0])  # the slew still completes


def test_metrics(setup):
    _, model, dec = setup
    y_ref = jnp.array([L * np.pi / 4, 1e-4, 1e-5])
    traj = sim(model, dec, jf.SMCGains.paper(), y_ref, t_final=2.0, dt=1e-3, switching="tanh")
    np.testing.assert_allclose(np.asarray(jf.peak_voltage(traj)), np.abs(np.asarray(traj.u)).max(0))
    np.testing.assert_allclose(np.asarray(jf.final_error(traj)), np.asarray(traj.y[-1] - y_ref))
    ts = float(jf.joint_settle_time(traj))
    e = np.abs(np.asarray(traj.y[:, 0] - y_ref[0]))
    t = np.asarray(traj.t)
    assert e[t > ts].max() <= 0.01 * float(y_ref[0]) < e[t == ts][0]
    short = sim(model, dec, jf.SMCGains.paper(), y_ref, t_final=0.5, dt=1e-3)
    assert float(jf.joint_settle_time(short)) == np.inf  # not settled within the horizon
    assert float(jf.settle_time(t, jnp.full(t.shape, 1.0), 1.0)) == 0.0


def test_gains_create_broadcasts_batches():
    single = jf.SMCGains.create(10.0, [10.0, 0.1, 0.01], 1e-3)
    assert single.lam.shape == single.k.shape == single.eps.shape == (3,)
    batch = jf.SMCGains.create(jnp.array([[5.0], [10.0]]), jnp.array([10.0, 0.1, 0.01]), 1e-3)
    assert batch.lam.shape == batch.k.shape == batch.eps.shape == (2, 3)
    np.testing.assert_array_equal(np.asarray(batch.lam[1]), 10.0)


def test_the_step_size_check_is_the_same_compiled_outside_a_trace_and_eager_inside_one(setup):
    from jaxflex._validation import tracing

    model = setup[1]
    seen = {"top": tracing()}
    jax.jit(lambda x: seen.__setitem__("jit", tracing()) or x)(1.0)
    jax.vmap(lambda x: seen.__setitem__("vmap", tracing()) or x)(jnp.ones(2))
    jax.grad(lambda x: seen.__setitem__("grad", tracing()) or x)(1.0)
    # Staged only under jit; vmap and grad at the top level evaluate concrete values as they go.
    assert seen == {"top": False, "jit": True, "vmap": False, "grad": False}
    ctrl = jf.LQR.build(model)  # no named rates: the bound comes from the Jacobian's eigenvalues
    inside = {}

    def traced(r):
        inside["dt"] = jf.max_stable_dt(model, ctrl, 10.0)  # concrete plant and controller in a trace
        return r

    jax.jit(traced)(1.0)
    np.testing.assert_allclose(inside["dt"], jf.max_stable_dt(model, ctrl, 10.0), rtol=1e-12)
    np.testing.assert_allclose(
        np.asarray(jax.jit(lambda: jf.closed_loop_jacobian(model, ctrl))()),
        np.asarray(jf.closed_loop_jacobian(model, ctrl)),
        rtol=1e-12,
        atol=1e-9,
    )


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_limits_x0_and_dt_given_any_way_give_the_same_run(dtype):
    """simulate keeps concrete limits, a default x0 and dt as numpy arrays until its jit places them
    (an eager jnp op is a program of its own): a scalar, a list, a numpy or a JAX array of limits,
    x0 left out or given as zeros, give the same trajectory to the bit, in float64 and float32."""
    model = jf.build_model(jf.LinkParams.paper().astype(dtype), n_elements=10)
    ctrl = jf.DecoupledSMC.build(model, jf.SMCGains.paper(dtype=dtype))
    y_ref = jnp.asarray([1.1 * np.pi / 4, 0.0, 0.0], dtype)
    run = functools.partial(jf.simulate, model, ctrl, y_ref, t_final=0.05, dt=1e-4)
    base = run(u_limit=jnp.asarray([2.3, 2.3, 2.3], dtype), x0=jnp.zeros(6, dtype))
    assert base.x.dtype == dtype and bool(jnp.any(jnp.abs(base.u[:, 0]) >= 2.3 * (1 - 1e-6)))  # it saturates
    for u_limit in (2.3, [2.3, 2.3, 2.3], np.full(3, 2.3), np.float64(2.3), jnp.asarray(2.3, dtype)):
        traj = run(u_limit=u_limit)
        assert traj.x.dtype == dtype
        np.testing.assert_array_equal(np.asarray(traj.x), np.asarray(base.x), err_msg=repr(u_limit))
    free = run()
    np.testing.assert_array_equal(np.asarray(free.x), np.asarray(run(u_limit=np.inf, x0=np.zeros(6)).x))
