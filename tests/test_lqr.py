"""The LQR baseline: the Riccati solver against scipy, its gradients against central
differences, and the closed loop on the paper's link."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxflex as jf
from jaxflex.controllers._lqr import LQR, bryson_weights
from jaxflex.controllers._riccati import lqr_gain, solve_care

U_LIMIT = jnp.array([10.0, 200.0, 200.0])
SLEW = jnp.pi / 4


@pytest.fixture(scope="module")
def model():
    return jf.build_model(jf.LinkParams.paper())


@pytest.fixture(scope="module")
def ctrl(model):
    return LQR.build(model)


def _rel(x, y):
    return float(np.linalg.norm(np.asarray(x) - np.asarray(y)) / np.linalg.norm(np.asarray(y)))


def _riccati_residual(A, B, Q, R, P):
    """||A^T P + P A - P B R^-1 B^T P + Q|| relative to its largest term."""
    A, B, Q, R, P = (np.asarray(m) for m in (A, B, Q, R, P))
    quad = P @ B @ np.linalg.solve(R, B.T @ P)
    res = A.T @ P + P @ A - quad + Q
    return np.linalg.norm(res) / max(np.linalg.norm(A.T @ P), np.linalg.norm(quad), np.linalg.norm(Q))


def _random_system(seed, n=4, m=2):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))  # generically unstable and controllable
    B = rng.normal(size=(n, m))
    F = rng.normal(size=(n, n))
    Q = F @ F.T / n + 0.1 * np.eye(n)
    E = rng.normal(size=(m, m))
    R = E @ E.T / m + 0.5 * np.eye(m)
    return A, B, Q, R


@dataclasses.dataclass(frozen=True)
class _Quintic(jf.Reference):
    """Joint rest-to-rest slew y(t) = y_f s(t/T), s = 10 u^3 - 15 u^4 + 6 u^5 (test-local)."""

    y_f: jax.Array
    duration: jax.Array

    def __call__(self, t):
        u = jnp.clip(t / self.duration, 0.0, 1.0)
        s = u**3 * (10 - 15 * u + 6 * u**2)
        ds = 30 * u**2 * (1 - u) ** 2 / self.duration
        dds = 60 * u * (1 - u) * (1 - 2 * u) / self.duration**2
        return self.y_f * s, self.y_f * ds, self.y_f * dds


jax.tree_util.register_dataclass(_Quintic, data_fields=["y_f", "duration"], meta_fields=[])


# ---------------------------------------------------------------------------------------
# solve_care against scipy


def test_solve_care_matches_scipy_on_a_random_system():
    A, B, Q, R = _random_system(0)
    assert np.max(np.linalg.eigvals(A).real) > 0  # an unstable plant: only the stabilising P fits
    P = solve_care(A, B, Q, R)
    P_ref = scipy.linalg.solve_continuous_are(A, B, Q, R)
    K = lqr_gain(A, B, Q, R)
    K_ref = np.linalg.solve(R, B.T @ P_ref)
    assert _rel(P, P_ref) <= 1e-10
    assert _rel(K, K_ref) <= 1e-10
    assert _riccati_residual(A, B, Q, R, P) <= 1e-13
    np.testing.assert_array_equal(np.asarray(P), np.asarray(P).T)


def test_solve_care_matches_scipy_on_the_plant(model):
    log_q, log_r = bryson_weights(model)
    A, B = np.asarray(model.A), np.asarray(model.B)
    Q, R = np.diag(np.exp(np.asarray(log_q))), np.diag(np.exp(np.asarray(log_r)))
    P = solve_care(A, B, Q, R)
    P_ref = scipy.linalg.solve_continuous_are(A, B, Q, R)
    K_ref = np.linalg.solve(R, B.T @ P_ref)
    # P spans ~7 orders of magnitude (0.03 to 2e5); measured ~5e-14 (P) and ~8e-13 (K) in
    # norm, ~2e-10 in the worst entry.
    assert _rel(P, P_ref) <= 1e-10
    assert _rel(lqr_gain(A, B, Q, R), K_ref) <= 1e-10
    np.testing.assert_allclose(P, P_ref, rtol=1e-8)
    np.testing.assert_allclose(lqr_gain(A, B, Q, R), K_ref, rtol=1e-8)
    assert _rel(LQR.build(model).K, K_ref) <= 1e-10
    assert _riccati_residual(A, B, Q, R, P) <= 1e-12


def test_closed_loop_is_hurwitz_and_fits_rk4_at_1ms(model, ctrl):
    poles = np.linalg.eigvals(np.asarray(model.A - model.B @ ctrl.K))
    assert np.max(poles.real) < -1.0
    assert ctrl.rates() == {}  # the integrator's Jacobian already holds -B K
    assert jf.max_stable_dt(model, ctrl, U_LIMIT) >= 1e-3


# ---------------------------------------------------------------------------------------
# Transformations and derivatives


def test_gain_gradient_matches_central_differences(model, ctrl):
    W = jax.random.normal(jax.random.key(0), ctrl.K.shape, dtype=ctrl.K.dtype)

    @jax.jit
    def f(log_q, log_r):
        return jnp.sum(LQR.from_weights(model, log_q, log_r).K * W)

    g_q, g_r = jax.jit(jax.grad(f, argnums=(0, 1)))(ctrl.log_q, ctrl.log_r)
    h = 1e-4
    fd_q = [
        (f(ctrl.log_q.at[i].add(h), ctrl.log_r) - f(ctrl.log_q.at[i].add(-h), ctrl.log_r)) / (2 * h) for i in range(6)
    ]
    fd_r = [
        (f(ctrl.log_q, ctrl.log_r.at[i].add(h)) - f(ctrl.log_q, ctrl.log_r.at[i].add(-h))) / (2 * h) for i in range(3)
    ]
    np.testing.assert_allclose(g_q, np.array(fd_q), rtol=1e-5)
    np.testing.assert_allclose(g_r, np.array(fd_r), rtol=1e-5)


def test_jvp_in_every_matrix_matches_central_differences():
    A, B, Q, R = (jnp.asarray(m) for m in _random_system(1))
    keys = jax.random.split(jax.random.key(1), 4)
    dA, dB, dQ, dR = (jax.random.normal(k, m.shape, m.dtype) for k, m in zip(keys, (A, B, Q, R)))
    dQ, dR = dQ + dQ.T, dR + dR.T

    def p(e):
        return solve_care(A + e * dA, B + e * dB, Q + e * dQ, R + e * dR)

    _, tangent = jax.jvp(p, (0.0,), (1.0,))
    h = 1e-5
    np.testing.assert_allclose(tangent, (p(h) - p(-h)) / (2 * h), rtol=1e-6, atol=1e-8 * float(jnp.abs(tangent).max()))


def test_jit_and_vmap_match_the_plain_call(model, ctrl):
    gain = jax.jit(lambda lq, lr: LQR.from_weights(model, lq, lr).K)
    np.testing.assert_allclose(
        gain(ctrl.log_q, ctrl.log_r), ctrl.K, rtol=1e-12, atol=1e-12 * float(jnp.abs(ctrl.K).max())
    )
    log_r = ctrl.log_r[None, :] + jnp.linspace(-1.0, 1.0, 3)[:, None]
    batched = jax.vmap(gain, in_axes=(None, 0))(ctrl.log_q, log_r)
    looped = jnp.stack([LQR.build(model, log_r=lr).K for lr in log_r])
    np.testing.assert_allclose(batched, looped, rtol=1e-10, atol=1e-10 * float(jnp.abs(looped).max()))
    np.testing.assert_allclose(ctrl.with_weights(log_r=log_r[0]).K, looped[0], rtol=1e-12, atol=1e-9)


# ---------------------------------------------------------------------------------------
# The law and the closed loop


def test_reference_state_and_computed_torque(model, ctrl):
    ref = _Quintic(jnp.array([1.1 * SLEW, 0.3, -0.2]), jnp.asarray(1.0))
    t = jnp.asarray(0.3)
    r, r_dot, r_ddot = ref(t)
    x = jnp.linspace(-0.1, 0.1, 6)
    u, e = ctrl(t, x, ref)
    L = 1.1
    x_ref = jnp.array([r[0] / L, 0.0, 0.0, r_dot[0] / L, 0.0, 0.0])  # modal references are 0
    np.testing.assert_allclose(e, x - x_ref, rtol=1e-14)
    u_m = (model.M[0, 0] * r_ddot[0] / L + model.H[0, 0] * r_dot[0] / L) / model.f[0, 0]
    np.testing.assert_allclose(u, jnp.array([u_m, 0.0, 0.0]) - ctrl.K @ (x - x_ref), rtol=1e-12)


def test_slew_to_45_degrees_settles(model, ctrl):
    ref = jf.Setpoint(jnp.array([1.1 * SLEW, 0.0, 0.0]))
    traj = jf.simulate(model, ctrl, ref, t_final=2.0, dt=1e-3, u_limit=U_LIMIT)
    theta = np.asarray(traj.x[:, 0])
    assert np.all(np.isfinite(theta))
    err = np.abs(theta - SLEW) / SLEW
    assert err[-1] <= 0.01
    assert np.all(err[-1000:] <= 0.01)  # inside the 1% band over the whole second half (measured from 0.61 s)
    assert theta.max() <= 1.02 * SLEW  # saturated motor, yet ~0.3% overshoot
    assert float(jnp.abs(traj.u_applied).max()) <= 200.0


def test_feedforward_tracks_a_smooth_slew(model, ctrl):
    ref = _Quintic(jnp.array([1.1 * SLEW, 0.0, 0.0]), jnp.asarray(1.0))
    traj = jf.simulate(model, ctrl, ref, t_final=1.5, dt=1e-3, u_limit=U_LIMIT)
    no_ff = jf.simulate(model, ctrl.replace(feedforward=jnp.zeros(2)), ref, t_final=1.5, dt=1e-3, u_limit=U_LIMIT)
    err = np.abs(np.asarray(traj.x[:, 0] - traj.r[:, 0] / 1.1))
    err_no_ff = np.abs(np.asarray(no_ff.x[:, 0] - no_ff.r[:, 0] / 1.1))
    # The motor stays below saturation (peak ~4.7 V). The rigid-body torque halves the lag; what
    # remains (~2.5% of the slew, at the end of the deceleration) is the modes' pull on the hub.
    assert err.max() < 0.03 * SLEW
    assert err.max() < 0.6 * err_no_ff.max()
    assert abs(float(traj.x[-1, 0]) - SLEW) <= 0.01 * SLEW


def test_gradient_of_a_simulated_cost_matches_central_differences(model, ctrl):
    ref = jf.Setpoint(jnp.array([0.1, 0.0, 0.0]))

    @jax.jit
    def cost(log_q):
        traj = jf.simulate(model, LQR.from_weights(model, log_q, ctrl.log_r), ref, t_final=0.3, dt=1e-3)
        tip = traj.y.sum(axis=-1)  # L theta + sum_i phi_i(L) a_i
        return jnp.mean((tip - traj.r[:, 0]) ** 2) * 1e4

    grad = jax.grad(cost)(ctrl.log_q)
    assert np.all(np.isfinite(np.asarray(grad)))
    v = jax.random.normal(jax.random.key(2), grad.shape, grad.dtype)
    h = 1e-4
    fd = (cost(ctrl.log_q + h * v) - cost(ctrl.log_q - h * v)) / (2 * h)
    np.testing.assert_allclose(grad @ v, fd, rtol=1e-3)


# ---------------------------------------------------------------------------------------
# Bad inputs


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(log_q=jnp.zeros(5)), r"log_q must have shape \(6,\), got shape \(5,\)"),
        (dict(log_r=jnp.zeros((3, 1))), r"log_r must have shape \(3,\), got shape \(3, 1\)"),
        (dict(log_q=jnp.array([0.0, jnp.nan, 0, 0, 0, 0])), r"log_q must be finite, got \[0, nan"),
        (dict(log_r=jnp.array([0.0, jnp.inf, 0.0])), r"log_r must be finite, got \[0, inf, 0\]"),
        (dict(log_r=jnp.array([0.0, 1e3, 0.0])), r"log_r must lie in \[-700, 700\], got \[0, 1000, 0\]"),
    ],
)
def test_bad_weights_name_the_parameter(model, kwargs, match):
    with pytest.raises(ValueError, match=match):
        LQR.build(model, **kwargs)


def test_bad_matrices_and_mismatched_plant(ctrl):
    A, B, Q, R = _random_system(3)
    with pytest.raises(ValueError, match=r"B must have shape \(4, m\)"):
        solve_care(A, B[:3], Q, R)
    with pytest.raises(ValueError, match=r"R must have shape \(2, 2\)"):
        solve_care(A, B, Q, R[:1, :1])
    with pytest.raises(ValueError, match="Q must be symmetric"):
        solve_care(A, B, Q + np.triu(np.ones((4, 4)), 1), R)
    with pytest.raises(ValueError, match="R must be positive definite"):
        solve_care(A, B, Q, -R)
    with pytest.raises(ValueError, match="A must be finite"):
        solve_care(np.where(np.eye(4) > 0, np.nan, A), B, Q, R)
    with pytest.raises(ValueError, match=r"controller.K must have shape \(2, 4\)"):
        ctrl.validate(jf.build_model(jf.LinkParams.paper(1), n_modes=1))


def test_unstabilisable_system_is_refused():
    # The first mode is unstable and the input does not reach it.
    A, B = np.diag([1.0, -1.0]), np.array([[0.0], [1.0]])
    Q, R = np.eye(2), np.eye(1)
    with pytest.raises(ValueError, match=r"no stabilising solution.*stabilisable"):
        solve_care(A, B, Q, R)
    # Under jit the values cannot be inspected: the result is NaN, never a wrong P.
    assert np.all(np.isnan(np.asarray(jax.jit(solve_care)(A, B, Q, R))))
