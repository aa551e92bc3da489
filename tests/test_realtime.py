"""The real-time loop (``jaxflex.Sampled``): the sampled linear loop against its exact discretisation,
the discrete Riccati equation against SciPy, spillover on a truth plant, jit / vmap / grad through a
sampled run, the sensors, ``truncate``, the error messages and the unchanged continuous default."""

from __future__ import annotations

import math

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxflex as jf
from jaxflex.controllers import kalman_gain, solve_dare
from jaxflex.controllers._lqr import bryson_weights

FILMS = ((0.100, 0.125), (0.150, 0.175))  # one film on each PZT patch of the paper's rig


@pytest.fixture(scope="module")
def rig():
    params = jf.LinkParams.paper()
    return params, jf.build_model(params), jf.truth_model(params, 4)


@pytest.fixture(scope="module")
def lqr(rig):
    return _slow_lqr(rig[1])


# One compiled program each (their eager forms compile every operation on its own: ~7 s for a Kalman filter).
_dare = jax.jit(solve_dare)
_kalman_gain = jax.jit(kalman_gain)
_kalman = jax.jit(jf.Observer.kalman)
_loop_matrix = jax.jit(jf.sampled_loop_matrix, static_argnames="design_modes")
PROCESS_STD = (1.0, 10.0, 10.0)  # the Kalman filters' process noise [V per input], given explicitly


def _slow_lqr(model):
    """A linear, stateless law u = -K x (LQR with Bryson's Q / 100), slow enough to stay stable
    sampled at 1 ms with a delay of up to 2 samples. With a zero set-point it is exactly linear."""
    log_q, log_r = bryson_weights(model)
    return jf.LQR.build(model, log_q=log_q + np.log(0.01), log_r=log_r)


def _exact_sensors(films=()):
    """Sensors with neither quantisation nor noise: the measurement is exactly C_y x."""
    return jf.Sensors.create(encoder_counts=0, tach_std=0.0, films=films, film_std=0.0)


def _hub_feedback(model, period, *, gains=(5.0, 5.0, 1.0), cutoff=3000.0, delay=1):
    est = jf.HubEstimator.create(model, period, rate="tachometer", cutoff=cutoff)
    law = jf.CollocatedSMC.build(model, jf.SMCGains.create(*gains))
    return jf.OutputFeedback.build(law, est, delay=delay, n_inputs=model.n_inputs)


def _predicted(M, x_cl0, n_samples, n_x):
    """The plant's state at samples 0 .. n_samples - 1 from powers of the one-period matrix."""
    out, x = [], np.asarray(x_cl0, dtype=float)
    for _ in range(n_samples):
        out.append(x[:n_x])
        x = M @ x
    return np.array(out)


def _initial_loop_state(model, controller, sensors, x0, delay):
    """[x0, the controller's flattened initial state, the zero delay buffer]."""
    y0 = jnp.asarray(x0) if sensors is None else sensors.matrix(model) @ x0
    state0 = controller.init(y0) if getattr(controller, "stateful", False) else ()
    z0 = np.asarray(jax.flatten_util.ravel_pytree(state0)[0], dtype=float)
    return np.concatenate([np.asarray(x0, dtype=float), z0, np.zeros(delay * model.n_inputs)])


def _assert_close(actual, desired, rel, scale=None):
    """|actual - desired| <= rel * scale, entry by entry (scale: |desired|'s largest, per column)."""
    actual, desired = np.asarray(actual), np.asarray(desired)
    assert actual.shape == desired.shape, (actual.shape, desired.shape)
    scale = np.abs(desired).max(axis=0) if scale is None else scale
    err = np.abs(actual - desired)
    assert np.all(err <= rel * scale), (err / np.maximum(scale, 1e-300)).max()


def _close_trees(a, b, rtol):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape
        np.testing.assert_allclose(x, y, rtol=rtol, atol=rtol * max(float(np.abs(y).max(initial=0.0)), 1e-300))


X0 = jnp.array([0.02, 1e-4, -2e-5, 0.1, 0.0, 0.0])
ZERO = jf.Setpoint(jnp.zeros(3))


# ----------------------------------------------------------------------------------------------
# 1. The sampled linear loop is its exact discretisation


@pytest.mark.parametrize("kind, delay", [("state feedback", 0), ("state feedback", 2), ("kalman observer", 1)])
def test_sampled_linear_loop_equals_powers_of_its_one_period_matrix(rig, lqr, kind, delay):
    _, model, _ = rig
    period, dt = 1e-3, 5e-4
    n_sub = round(period / dt)
    if kind == "state feedback":
        ctrl, sensors = lqr, None
    else:  # a stateful linear law: the LQR on a Kalman filter's estimate, through noise-free sensors
        obs = _kalman(model, jf.Sensors.create(films=FILMS), period, PROCESS_STD)  # (its noise makes R)
        ctrl = jf.OutputFeedback.build(lqr, obs, delay=delay)
        sensors = _exact_sensors(FILMS)
    impl = jf.Sampled(period=period, delay=delay, sensors=sensors, integrator="exact")
    M = np.asarray(_loop_matrix(model, ctrl, impl, design_modes=2))
    n_z = M.shape[0] - model.n_states - delay * model.n_inputs
    assert n_z == (0 if kind == "state feedback" else model.n_states + (delay + 1) * model.n_inputs)
    assert np.max(np.abs(np.linalg.eigvals(M))) < 1
    traj = jf.simulate(model, ctrl, ZERO, t_final=0.2, dt=dt, x0=X0, implementation=impl)
    xs = np.asarray(traj.x)[::n_sub]
    want = _predicted(M, _initial_loop_state(model, ctrl, sensors, X0, delay), xs.shape[0], model.n_states)
    _assert_close(xs, want, 1e-9)
    assert np.abs(xs - xs[0]).max() > 0.05  # and it did move
    # the command: computed at t_k, held over a period, applied `delay` samples later
    u = np.asarray(traj.u)
    assert np.all(u[: delay * n_sub] == 0.0)  # the delay's buffer starts empty
    for k in range(delay, 30):
        rows = u[k * n_sub : (k + 1) * n_sub]
        np.testing.assert_array_equal(rows, np.broadcast_to(rows[0], rows.shape))  # zero-order hold
        if kind == "state feedback":
            np.testing.assert_allclose(rows[0], -np.asarray(lqr.K) @ xs[k - delay], rtol=1e-12, atol=1e-12)


def test_rk4_between_samples_is_fourth_order(rig, lqr):
    _, model, _ = rig
    period, delay = 1e-3, 1
    impl = jf.Sampled(period=period, delay=delay, integrator="rk4")
    M = np.asarray(_loop_matrix(model, lqr, impl.replace(integrator="exact"), design_modes=2))
    errors = []
    for dt in (5e-4, 2.5e-4, 1.25e-4):
        xs = np.asarray(jf.simulate(model, lqr, ZERO, t_final=0.1, dt=dt, x0=X0, implementation=impl).x)
        xs = xs[:: round(period / dt)]
        exact = _predicted(M, _initial_loop_state(model, lqr, None, X0, delay), xs.shape[0], model.n_states)
        errors.append(np.abs(xs - exact).max() / np.abs(exact).max())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 13) & (ratios < 19)), (errors, ratios)
    assert errors[-1] < 1e-4, errors


# ----------------------------------------------------------------------------------------------
# 2. The discrete algebraic Riccati equation


def _random_system(n, m, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 1.5 / np.max(np.abs(np.linalg.eigvals(A)))  # unstable: the stabilising solution is the one
    B = rng.normal(size=(n, m))
    W = rng.normal(size=(n, n))
    return A, B, W @ W.T / n + 0.1 * np.eye(n), np.diag(rng.uniform(0.5, 2.0, m))


@pytest.mark.parametrize("n, m, seed", [(2, 1, 0), (4, 2, 1), (6, 3, 2)])
def test_solve_dare_matches_scipy(n, m, seed):
    A, B, Q, R = _random_system(n, m, seed)
    X = np.asarray(_dare(A, B, Q, R))
    want = scipy.linalg.solve_discrete_are(A, B, Q, R)
    _assert_close(X, want, 1e-9, np.abs(want).max())
    np.testing.assert_array_equal(X, X.T)
    K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1


def _observer_noise(model, sensors, period):
    """Observer.kalman's Q and R (its docstring): white noise on each input held over a sample
    (PROCESS_STD), 1e-6 on every state; the sensors' noise, the encoder's as q^2 / 12."""
    Phi, Gamma = (np.asarray(a) for a in jf.discretise(model.A, model.B, period))
    Q = Gamma @ np.diag(np.square(PROCESS_STD)) @ Gamma.T + 1e-12 * np.eye(model.n_states)
    R = np.diag(np.maximum(np.asarray(sensors.noise_std()), 1e-12) ** 2)
    return Phi, Q, R


def _scipy_kalman(Phi, C, Q, R):
    P = scipy.linalg.solve_discrete_are(Phi.T, C.T, Q, R)
    return np.linalg.solve(C @ P @ C.T + R, C @ P).T, P


@pytest.mark.parametrize("case", ["encoder and tachometer", "films, diagonal Q"])
def test_kalman_gain_on_the_design_model_matches_scipy(rig, case):
    _, model, _ = rig
    period = 1e-3
    sensors = jf.Sensors.create() if case == "encoder and tachometer" else jf.Sensors.create(films=FILMS)
    Phi, Q, R = _observer_noise(model, sensors, period)
    if case == "films, diagonal Q":
        Q = np.diag([1e-8, 1e-8, 1e-8, 1e-4, 1e-4, 1e-4])
    C = np.asarray(sensors.matrix(model))
    L, P = (np.asarray(a) for a in _kalman_gain(Phi, C, Q, R))
    L_ref, P_ref = _scipy_kalman(Phi, C, Q, R)
    _assert_close(P, P_ref, 1e-9, np.abs(P_ref).max())
    _assert_close(L, L_ref, 1e-9, np.abs(L_ref).max())
    if case == "encoder and tachometer":  # Observer.kalman builds this very filter
        obs = _kalman(model, sensors, period, PROCESS_STD)
        _assert_close(obs.L, L_ref, 1e-9, np.abs(L_ref).max())
        np.testing.assert_array_equal(np.asarray(obs.C_y), C)


def test_kalman_gain_with_films_and_the_observer_noise_matches_scipy_to_its_accuracy(rig):
    """Films with Observer.kalman's Q make P ill-conditioned (cond ~5e9). A 40-digit Newton refinement
    (mpmath, when this test was written) put kalman_gain's L within 6e-10 of the true gain and SciPy's
    within 3.7e-8: here the comparison with SciPy is at SciPy's accuracy."""
    _, model, _ = rig
    sensors = jf.Sensors.create(films=FILMS)
    Phi, Q, R = _observer_noise(model, sensors, 1e-3)
    C = np.asarray(sensors.matrix(model))
    L, P = (np.asarray(a) for a in _kalman_gain(Phi, C, Q, R))
    L_ref, P_ref = _scipy_kalman(Phi, C, Q, R)
    _assert_close(P, P_ref, 1e-10, np.abs(P_ref).max())
    _assert_close(L, L_ref, 2e-7, np.abs(L_ref).max())


def test_solve_dare_derivatives_match_central_differences():
    A, B, Q, R = _random_system(4, 2, 7)
    rng = np.random.default_rng(8)
    W = jnp.asarray(rng.normal(size=(4, 4)))
    h = 1e-6
    # forward mode along a symmetric direction of Q
    dQ = rng.normal(size=(4, 4))
    dQ = dQ + dQ.T
    jvp = jax.jit(lambda q, dq: jax.jvp(lambda q: solve_dare(A, B, q, R), (q,), (dq,))[1])
    tangent = np.asarray(jvp(jnp.asarray(Q), jnp.asarray(dQ)))
    fd = (np.asarray(_dare(A, B, Q + h * dQ, R)) - np.asarray(_dare(A, B, Q - h * dQ, R))) / (2 * h)
    _assert_close(tangent, fd, 1e-6, np.abs(fd).max())
    # reverse mode with respect to A, entry by entry
    scalar = jax.jit(lambda a: jnp.sum(W * solve_dare(a, B, Q, R)))
    grad_A = np.asarray(jax.jit(jax.grad(lambda a: jnp.sum(W * solve_dare(a, B, Q, R))))(jnp.asarray(A)))
    fd_A = np.zeros_like(A)
    for idx in np.ndindex(A.shape):
        E = np.zeros_like(A)
        E[idx] = h
        fd_A[idx] = (float(scalar(A + E)) - float(scalar(A - E))) / (2 * h)
    _assert_close(grad_A, fd_A, 1e-6, np.abs(fd_A).max())
    assert np.abs(grad_A).max() > 0


# ----------------------------------------------------------------------------------------------
# 3. Spillover: stable on the design model, unstable on a truth plant

# Found by a search over the gains and the rate filter's cut-off: at T_s = 0.5 ms with one sample of
# delay this loop's spectral radius is 0.9977 on the 2-mode design model and 1.068 on the 4-mode plant.
SPILL_PERIOD = 5e-4
SPILL_GAINS = (5.0, 5.0, 1.0)  # lam [1/s], k [m/s^2], eps [m/s]
SPILL_CUTOFF = 3000.0  # the tachometer's low-pass [rad/s]


def test_truth_plant_spillover_is_refused_and_diverges(rig):
    _, model, truth = rig
    ctrl = _hub_feedback(model, SPILL_PERIOD, gains=SPILL_GAINS, cutoff=SPILL_CUTOFF, delay=1)
    impl = jf.Sampled(period=SPILL_PERIOD, delay=1, sensors=_exact_sensors(), integrator="exact")
    ref = jf.Setpoint(jnp.array([0.1, 0.0, 0.0]))
    r2 = jf.sampled_spectral_radius(model, ctrl, impl, reference=ref)
    r4 = jf.sampled_spectral_radius(truth, ctrl, impl, reference=ref)
    assert r2 < 0.999 and r4 > 1.03, (r2, r4)
    kw = dict(t_final=0.5, dt=SPILL_PERIOD, implementation=impl, record=jf.RunningMetrics(explode_m=0.15))
    # on the design model it heads for the set-point, its outputs within 0.15 m
    fine = jf.simulate(model, ctrl, ref, **kw)
    assert int(fine.diverged_step) == -1
    assert abs(float(fine.final_error_m[0])) < 0.04
    # on the truth plant simulate refuses it, naming the plant, the period and the delay
    with pytest.raises(ValueError, match=r"unstable on this 4-mode plant.*design model has 2.*0\.5 ms.*delay of 1"):
        jf.simulate(truth, ctrl, ref, **kw)
    # a traced run skips the check: the loop really does grow, in the modes (the motor's command
    # reaches thousands of volts where the design model's peaks at 1.3 V, the tip arc 0.15 m)
    bad = jax.jit(lambda c: jf.simulate(truth, c, ref, **kw))(ctrl)
    assert int(bad.diverged_step) > 0
    assert math.isinf(float(bad.slew_time_s))
    assert float(bad.peak_voltage_V[0]) > 100 * float(fine.peak_voltage_V[0])


def test_plain_collocated_law_equals_its_output_feedback_on_exact_sensors(rig):
    """Without sensors a law reads the plant's design-model coordinates; a CollocatedSMC on a
    HubEstimator with an unfiltered tachometer and exact sensors is the same loop, on the truth plant
    too (the extra modes never reach the law). At T_s = 1 ms without delay the default gains are
    stable on 2 modes (0.9953) and unstable on 4 (1.164)."""
    _, model, truth = rig
    period = 1e-3
    law = jf.CollocatedSMC.build(model)
    hub = jf.HubEstimator.create(model, period, rate="tachometer")
    fb = jf.OutputFeedback.build(law, hub, delay=0, n_inputs=model.n_inputs)
    plain = jf.Sampled(period=period, delay=0, integrator="exact")
    sensed = plain.replace(sensors=_exact_sensors())
    r_plain = jf.sampled_spectral_radius(truth, law, plain, design_modes=2)
    r_fb = jf.sampled_spectral_radius(truth, fb, sensed, design_modes=2)
    assert r_plain == pytest.approx(r_fb, rel=1e-9)
    assert r_plain > 1.1
    ref = jf.Setpoint(jnp.array([0.05, 0.0, 0.0]))
    kw = dict(t_final=0.1, dt=5e-4)  # (simulate checks that both loops are stable on the design model)
    a = jf.simulate(model, law, ref, implementation=plain, **kw)
    b = jf.simulate(model, fb, ref, implementation=sensed, **kw)
    _assert_close(b.x, a.x, 1e-12, np.abs(np.asarray(a.x)).max())
    _assert_close(b.u, a.u, 1e-12, np.abs(np.asarray(a.u)).max())
    assert np.abs(np.asarray(a.u)).max() > 0.1


# ----------------------------------------------------------------------------------------------
# 4. jit, vmap and grad through a sampled run


def _noisy_hub(model, period, seed):
    sensors = jf.Sensors.create(jax.random.key(seed), encoder_counts=4096, tach_std=0.02)
    impl = jf.Sampled(period=period, delay=1, sensors=sensors, integrator="exact")
    return _hub_feedback(model, period, cutoff=300.0, delay=1), impl


def test_jit_equals_no_jit(rig):
    """A run traced whole (controller, reference and sensors as tracers: no eager checks) equals the
    run from concrete values. (Under jax.disable_jit the loop takes ~17 s to dispatch op by op.)"""
    _, model, _ = rig
    ctrl, impl = _noisy_hub(model, 1e-3, 5)
    ref = jf.Setpoint(jnp.array([0.05, 0.0, 0.0]))
    kw = dict(t_final=0.01, dt=5e-4)
    eager = jf.simulate(model, ctrl, ref, implementation=impl, **kw)
    jitted = jax.jit(lambda c, r, i: jf.simulate(model, c, r, implementation=i, **kw))(ctrl, ref, impl)
    _close_trees(jitted, eager, 1e-12)
    # the sensors' noise entered: another key gives other commands
    other_key = impl.sensors.replace(key_data=jax.random.key_data(jax.random.key(6)))
    other = jf.simulate(model, ctrl, ref, implementation=impl.replace(sensors=other_key), **kw)
    assert np.abs(np.asarray(other.u) - np.asarray(eager.u)).max() > 1e-3


def test_vmap_over_gains_equals_a_loop(rig):
    _, model, _ = rig
    base, impl = _noisy_hub(model, 1e-3, 1)
    ref = jf.Setpoint(jnp.array([0.05, 0.0, 0.0]))
    lam = jnp.array([[4.0], [5.0], [8.0]])
    k = jnp.array([[3.0], [5.0], [2.0]])

    def run(lam, k):
        law = base.law.replace(gains=jf.SMCGains(lam, k, base.law.gains.eps))
        return jf.simulate(model, base.replace(law=law), ref, t_final=0.1, dt=5e-4, implementation=impl, save_every=4)

    batched = jax.vmap(run)(lam, k)
    for i in range(lam.shape[0]):
        _close_trees(jax.tree_util.tree_map(lambda a, i=i: a[i], batched), run(lam[i], k[i]), 1e-10)
    assert np.abs(np.asarray(batched.x[0] - batched.x[2])).max() > 1e-3  # the gains made a difference


def _scaled(params, s):
    return params.replace(E=params.E * s, J_m=params.J_m * s)


def test_vmap_over_plants_equals_a_loop(rig):
    """A batch of LinkParams -> vmapped build_model -> vmapped sampled run with sensors, against one
    run per plant. (Sensors.check(plant) reads the plant's length only when it is concrete: it once
    called float() on the tracer, so no run with sensors could be vmapped or jitted over the plant.)"""
    params, model, _ = rig
    ctrl = _hub_feedback(model, 1e-3, cutoff=100.0, delay=1)  # (stable on each plant)
    impl = jf.Sampled(period=1e-3, delay=1, sensors=_exact_sensors(), integrator="exact")
    ref = jf.Setpoint(jnp.array([0.05, 0.0, 0.0]))
    kw = dict(t_final=0.1, dt=5e-4, implementation=impl, save_every=4)
    scales = np.array([0.9, 1.0, 1.1])
    plants = jax.vmap(jf.build_model)(jax.vmap(lambda s: _scaled(params, s))(jnp.asarray(scales)))
    batched = jax.vmap(lambda p: jf.simulate(p, ctrl, ref, **kw))(plants)
    for i, s in enumerate(scales):
        single = jf.simulate(jf.build_model(_scaled(params, s)), ctrl, ref, **kw)
        for name in ("x", "u", "y", "aux"):  # (the batched model differs from one built alone in its last bits)
            _assert_close(getattr(batched, name)[i], getattr(single, name), 1e-8)
    assert np.abs(np.asarray(batched.x[0] - batched.x[2])).max() > 1e-4  # the plants differ


def test_grad_wrt_smc_gains_matches_central_differences(rig):
    _, model, _ = rig
    period = SPILL_PERIOD
    impl = jf.Sampled(period=period, delay=1, sensors=_exact_sensors(), integrator="exact")
    base = _hub_feedback(model, period, gains=SPILL_GAINS, cutoff=SPILL_CUTOFF, delay=1)
    eps = base.law.gains.eps
    ref = jf.QuinticSlew.create(jnp.array([0.1, 0.0, 0.0]), 0.15)  # the rate filter sees r' too

    @jax.jit
    def cost(lam_k):
        ctrl = base.replace(law=base.law.replace(gains=jf.SMCGains(lam_k[:1], lam_k[1:], eps)))
        traj = jf.simulate(model, ctrl, ref, t_final=0.2, dt=period, implementation=impl)
        return jnp.mean((traj.y[:, 0] - traj.r[:, 0]) ** 2)

    x = np.array([5.0, 5.0])
    grad = np.asarray(jax.jit(jax.grad(cost))(jnp.asarray(x)))
    fd = np.zeros(2)
    for i in range(2):
        e = np.zeros(2)
        e[i] = 1e-5 * x[i]
        fd[i] = (float(cost(jnp.asarray(x + e))) - float(cost(jnp.asarray(x - e)))) / (2 * e[i])
    np.testing.assert_allclose(grad, fd, rtol=1e-6)
    assert np.all(np.abs(grad) > 0)


# ----------------------------------------------------------------------------------------------
# 5. Sensors


@pytest.mark.parametrize("n_modes", [2, 4])
def test_film_on_a_patch_is_collocated_with_it(rig, n_modes):
    params, model, truth = rig
    plant = model if n_modes == 2 else truth
    sensors = jf.Sensors.create(films=np.stack([np.asarray(params.r_s), np.asarray(params.r_e)], axis=1))
    rows = np.asarray(sensors.film_matrix(plant))  # (n_patches, n_modes)
    f = np.asarray(plant.f)
    for n in range(params.n_patches):
        ratio = rows[n] / f[1:, 1 + n]  # over the patch's modal force per volt
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-9)  # proportional: reciprocity
        # the constant: g z / (r_e - r_s) of the film over -sgn(z_c) d31 E_c W_c t_b Xi_c / 2 of the patch
        film = float(sensors.film_gain[n] * sensors.film_z / (params.r_e[n] - params.r_s[n]))
        patch = float(-params.sgn_zc[n] * params.d31[n] * params.E_c[n] * params.W_c[n] * params.t_b * params.Xi_c[n])
        assert ratio[0] == pytest.approx(film / (patch / 2), rel=1e-9)
    C_y = np.asarray(sensors.matrix(plant))
    n_q = 1 + plant.n_modes
    np.testing.assert_array_equal(C_y[2:, 1:n_q], rows)  # films read the modal coordinates alone
    assert np.all(C_y[2:, 0] == 0) and np.all(C_y[2:, n_q:] == 0)


def test_encoder_quantises_with_a_straight_through_gradient(rig):
    _, model, _ = rig
    counts = 1000
    sensors = jf.Sensors.create(encoder_counts=counts, tach_std=0.0)
    q = 2 * np.pi / counts
    assert sensors.quantum == pytest.approx(q, rel=1e-15)
    measure = jax.jit(lambda x, k: sensors.measure(model, x, k))

    def state(theta):
        return jnp.zeros(model.n_states).at[0].set(theta).at[3].set(0.7)

    for theta in (0.0, 1e-4, 0.01234, -0.3, 1.0 + 0.4 * q, 2.0 - 0.6 * q):
        y = np.asarray(measure(state(theta), 3))
        steps = y[0] / q
        assert abs(steps - round(steps)) < 1e-9, (theta, steps)
        assert abs(y[0] - theta) <= 0.5 * q * (1 + 1e-12)
        assert y[1] == 0.7  # a noise-free tachometer
    assert float(measure(state(0.4 * q), 0)[0]) == 0.0
    assert float(measure(state(0.6 * q), 0)[0]) == pytest.approx(q, rel=1e-15)
    d_theta = jax.vmap(jax.grad(lambda t: sensors.measure(model, state(t), jnp.asarray(3))[0]))(
        jnp.array([0.0, 1e-4, 0.4 * q, -0.3])
    )
    np.testing.assert_array_equal(np.asarray(d_theta), 1.0)
    jac = jax.jacfwd(lambda x: sensors.measure(model, x, jnp.asarray(0)))(jnp.full(model.n_states, 0.01))
    np.testing.assert_array_equal(np.asarray(jac), np.asarray(sensors.matrix(model)))  # d y / d x = C_y


def test_sensor_noise_is_reproducible_from_the_key(rig):
    _, model, _ = rig

    def make(seed):
        return jf.Sensors.create(jax.random.key(seed), encoder_counts=0, tach_std=0.05, films=FILMS)

    sensors = make(11)
    x = jnp.linspace(-0.01, 0.01, model.n_states)
    exact = np.asarray(sensors.matrix(model) @ x)
    measure = jax.jit(lambda s, k: s.measure(model, x, k))
    a = np.asarray(measure(sensors, 7))
    np.testing.assert_array_equal(a, np.asarray(measure(make(11), 7)))  # same key, same sample: same noise
    np.testing.assert_allclose(a, np.asarray(sensors.measure(model, x, jnp.asarray(7))), rtol=1e-14)  # eager
    assert a[0] == exact[0]  # the encoder has no white noise
    assert np.all(a[1:] != exact[1:])
    assert np.all(np.asarray(measure(sensors, 8))[1:] != a[1:])  # another sample
    assert np.all(np.asarray(measure(make(12), 7))[1:] != a[1:])  # another key
    # sample k's noise depends on (key, k) alone: a batch of samples holds each one drawn alone
    batch = np.asarray(jax.vmap(lambda k: measure(sensors, k))(jnp.arange(400)))
    np.testing.assert_allclose(batch[7], a, rtol=1e-14)
    std = (batch - exact[None, :]).std(axis=0)
    np.testing.assert_allclose(std[1:], [0.05, 1e-3, 1e-3], rtol=0.15)


# ----------------------------------------------------------------------------------------------
# 6. Truth plants


def test_truncated_truth_model_equals_the_design_model(rig):
    _, model, truth = rig
    assert truth.n_modes == 4 and jf.plant.MAX_MODES >= 4
    cut = jf.truncate(truth, 2)
    for name in ("omega", "phi_tip", "M", "K", "Kp", "H", "f", "A", "B", "C", "nodal", "length"):
        a, b = np.asarray(getattr(cut, name)), np.asarray(getattr(model, name))
        assert a.shape == b.shape, name
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * max(np.abs(b).max(), 1e-300), err_msg=name)
    assert jf.truncate(truth, 4) is truth
    with pytest.raises(ValueError, match=r"n_modes must lie in \[1, 4\]"):
        jf.truncate(truth, 5)


# ----------------------------------------------------------------------------------------------
# 7. Errors


def test_period_not_a_multiple_of_dt_is_refused(rig):
    _, model, _ = rig
    impl = jf.Sampled(period=1e-3)
    with pytest.raises(ValueError, match=r"Sampled.period = 0.001 s must be a positive multiple of dt = 0.0003 s"):
        jf.simulate(model, jf.CollocatedSMC.build(model), ZERO, t_final=0.003, dt=3e-4, implementation=impl)


@pytest.mark.parametrize("delay", [-1, 1.5, True, "1"])
def test_bad_delay_is_refused(delay):
    with pytest.raises(ValueError, match=r"Sampled.delay must be an integer number of samples from 0 to 1000"):
        jf.Sampled(period=1e-3, delay=delay)


def test_output_feedback_refuses_a_bad_delay(rig):
    _, model, _ = rig
    hub = jf.HubEstimator.create(model, 1e-3, rate="tachometer")
    with pytest.raises(ValueError, match=r"delay must be an integer >= 0 \[samples\]"):
        jf.OutputFeedback.build(jf.CollocatedSMC.build(model), hub, delay=-1, n_inputs=3)


@pytest.mark.parametrize("implementation", [None, jf.Continuous()])
def test_stateful_controller_needs_a_sampled_loop(rig, implementation):
    _, model, _ = rig
    kw = {} if implementation is None else {"implementation": implementation}
    with pytest.raises(
        ValueError, match=r"OutputFeedback carries a state .* run it with implementation=jaxflex.Sampled"
    ):
        jf.simulate(model, _hub_feedback(model, 1e-3), ZERO, t_final=0.01, dt=1e-3, **kw)


def test_state_feedback_law_given_sensors_must_be_wrapped(rig):
    _, model, _ = rig
    impl = jf.Sampled(period=1e-3, sensors=jf.Sensors.create())
    with pytest.raises(ValueError, match=r"CollocatedSMC is a state-feedback law .* wrap it in jaxflex.OutputFeedback"):
        jf.simulate(model, jf.CollocatedSMC.build(model), ZERO, t_final=0.01, dt=1e-3, implementation=impl)


def test_output_feedback_without_sensors_is_refused(rig):
    _, model, _ = rig
    impl = jf.Sampled(period=1e-3)
    with pytest.raises(ValueError, match=r"OutputFeedback reads sensors: give them"):
        jf.simulate(model, _hub_feedback(model, 1e-3), ZERO, t_final=0.01, dt=1e-3, implementation=impl)


def test_noise_together_with_sensors_is_refused(rig):
    _, model, _ = rig
    impl = jf.Sampled(period=1e-3, sensors=jf.Sensors.create())
    noise = jf.SensorNoise.create(jax.random.key(0), jnp.full(6, 1e-3))
    with pytest.raises(ValueError, match=r"give the sensors' own noise \(jaxflex.Sensors\) .* not both"):
        jf.simulate(model, _hub_feedback(model, 1e-3), ZERO, t_final=0.01, dt=1e-3, noise=noise, implementation=impl)


def test_unknown_implementation_is_refused(rig):
    _, model, _ = rig
    with pytest.raises(TypeError, match=r"implementation must be jaxflex.Continuous\(\) or jaxflex.Sampled"):
        jf.simulate(model, jf.CollocatedSMC.build(model), ZERO, t_final=0.01, dt=1e-3, implementation="sampled")


def test_sampled_takes_period_and_delay_positionally():
    """As documented, Sampled(period, delay, sensors) (sensors was once the first field)."""
    impl = jf.Sampled(2e-3, 1)
    assert (impl.period, impl.delay, impl.sensors) == (2e-3, 1, None)
    sensors = jf.Sensors.create()
    assert jf.Sampled(1e-3, 0, sensors).sensors is sensors


def test_sampled_run_stores_the_saturated_command_under_the_suites_rank_rule(rig, lqr):
    """u_applied is the stored command clipped to u_limit, without rank promotion (the suite runs with
    jax_numpy_rank_promotion='raise'; the sampled Store once broadcast u_limit (n_inputs,) against the
    commands (n_saved, n_inputs), so that no sampled run could store a Trajectory here)."""
    _, model, _ = rig
    lim = np.array([0.05, 1.0, 1.0])
    with jax.numpy_rank_promotion("raise"):
        traj = jf.simulate(model, lqr, ZERO, t_final=0.05, dt=1e-3, x0=X0, u_limit=lim, implementation=jf.Sampled())
    u, applied = np.asarray(traj.u), np.asarray(traj.u_applied)
    assert applied.shape == (51, model.n_inputs)
    np.testing.assert_array_equal(applied, np.clip(u, -lim, lim))
    assert np.any(np.abs(u[:, 0]) > lim[0])  # the motor did saturate


# ----------------------------------------------------------------------------------------------
# 8. The continuous default is unchanged


def test_continuous_default_is_unchanged_and_the_sampled_loop_converges_to_it(rig):
    _, model, _ = rig
    law = jf.CollocatedSMC.build(model)  # smooth (tanh) and stateless
    ref = jf.Setpoint(jnp.array([0.1, 0.0, 0.0]))
    t_final = 0.2
    default = jf.simulate(model, law, ref, t_final=t_final, dt=1e-3)
    explicit = jf.simulate(model, law, ref, t_final=t_final, dt=1e-3, implementation=jf.Continuous())
    for a, b in zip(jax.tree_util.tree_leaves(default), jax.tree_util.tree_leaves(explicit), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    diffs = []
    for dt in (1e-3, 5e-4):
        every = round(1e-3 / dt)
        cont = default if dt == 1e-3 else jf.simulate(model, law, ref, t_final=t_final, dt=dt, save_every=every)
        impl = jf.Sampled(period=dt, delay=0)
        samp = jf.simulate(model, law, ref, t_final=t_final, dt=dt, save_every=every, implementation=impl)
        diffs.append(np.abs(np.asarray(samp.y[:, 0]) - np.asarray(cont.y[:, 0])).max())
    scale = np.abs(np.asarray(default.y[:, 0])).max()
    assert 0 < diffs[1] < diffs[0] < 0.05 * scale, (diffs, scale)
    assert 1.6 < diffs[0] / diffs[1] < 2.5, diffs  # the hold's first-order error


# ----------------------------------------------------------------------------------------------
# 9. Observers


@pytest.mark.parametrize("films, tachometer", [((), True), (FILMS, True), ((), False)])
def test_kalman_observer_error_dynamics_are_stable(rig, films, tachometer):
    _, model, _ = rig
    period = 1e-3
    sensors = jf.Sensors.create(films=films, tachometer=tachometer)
    obs = _kalman(model, sensors, period, PROCESS_STD)
    Phi = np.asarray(jf.discretise(model.A, model.B, period)[0])
    np.testing.assert_allclose(np.asarray(obs.Phi), Phi, rtol=1e-12, atol=1e-15)
    E = (np.eye(model.n_states) - np.asarray(obs.L) @ np.asarray(sensors.matrix(model))) @ Phi
    rho = np.max(np.abs(np.linalg.eigvals(E)))
    assert rho < 1, rho
    assert obs.error_radius() == pytest.approx(rho, rel=1e-9)
    assert np.max(np.abs(np.linalg.eigvals(Phi))) >= 1 - 1e-12  # the open loop's rigid mode does not decay


def test_observer_error_in_a_sampled_run_is_its_error_dynamics(rig, lqr):
    """With exact sensors and the delay told right, the estimate's error is e_k = ((I - L C) Phi)^k e_0,
    e_0 = (I - L C) x_0 (the estimate starts at 0): the OutputFeedback tells its observer the input
    actually applied through the delay's buffer."""
    _, model, _ = rig
    period, delay = 1e-3, 1
    obs = _kalman(model, jf.Sensors.create(films=FILMS), period, PROCESS_STD)
    fb = jf.OutputFeedback.build(lqr, obs, delay=delay)
    impl = jf.Sampled(period=period, delay=delay, sensors=_exact_sensors(FILMS), integrator="exact")
    traj = jf.simulate(model, fb, ZERO, t_final=0.2, dt=period, x0=X0, implementation=impl)
    error = np.asarray(traj.x) - np.asarray(traj.aux)  # aux: the law's x_hat - x_ref, x_ref = 0
    I_LC = np.eye(model.n_states) - np.asarray(obs.L) @ np.asarray(obs.C_y)
    E = I_LC @ np.asarray(obs.Phi)
    want = _predicted(E, I_LC @ np.asarray(X0), error.shape[0], model.n_states)
    _assert_close(error, want, 1e-9, np.abs(want).max(axis=0))
    assert np.abs(error[-1]).max() < 0.5 * np.abs(error[0]).max()


def test_luenberger_refuses_an_unstable_gain(rig):
    _, model, _ = rig
    period = 1e-3
    sensors = jf.Sensors.create()
    L = np.asarray(_kalman(model, sensors, period, PROCESS_STD).L)
    obs = jf.Observer.luenberger(model, sensors, period, L)
    np.testing.assert_array_equal(np.asarray(obs.L), L)
    assert obs.error_radius() < 1
    for bad in (-L, 3.0 * L):
        with pytest.raises(ValueError, match=r"the Luenberger gain makes the estimation error unstable: spectral"):
            jf.Observer.luenberger(model, sensors, period, bad)
    with pytest.raises(ValueError, match=r"gain must have shape \(n_states, n_measurements\) = \(6, 2\)"):
        jf.Observer.luenberger(model, sensors, period, L[:, :1])
