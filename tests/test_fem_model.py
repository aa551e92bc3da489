"""Beam FEM and modal model (paper §2.1–2.3, README, Model notes 3–9)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxflex as jf
from jaxflex.plant import _fem

BETA_L = np.array([1.8751041, 4.6940911, 7.8547574, 10.9955407])


def analytic_omega(p, n):
    c = np.sqrt(float(p.E * p.I) / float(p.rho * p.S))
    return BETA_L[:n] ** 2 / float(p.L) ** 2 * c


@pytest.fixture(scope="module")
def params():
    return jf.LinkParams.paper()


@pytest.fixture(scope="module")
def model(params):
    return jf.build_model(params)


def test_frequencies_match_analytic_cantilever(params, model):
    rel = np.abs(np.asarray(model.omega) / analytic_omega(params, 2) - 1)
    assert np.all(rel < 5e-4), rel


def test_frequencies_converge_with_elements(params):
    errors = []
    for ne in (4, 8, 16, 40):
        m = jf.build_model(params, n_elements=ne)
        errors.append(np.abs(np.asarray(m.omega) / analytic_omega(params, 2) - 1))
    errors = np.array(errors)
    assert np.all(np.diff(errors, axis=0) < 0), errors  # every mode improves at every refinement
    # Hermite cubics: frequency error falls like h^4 (here at least 8x per halving).
    assert np.all(errors[0] / errors[1] > 8) and np.all(errors[1] / errors[2] > 8)


def test_eigenproblem_matches_scipy(params):
    m_red, k_red = _fem.assemble(40, params.rho * params.S, params.E * params.I, params.L)
    ref = np.sqrt(scipy.linalg.eigh(np.asarray(k_red), np.asarray(m_red), eigvals_only=True)[:4])
    omega, *_ = _fem.clamped_free_modes(40, 4, params.rho * params.S, params.E * params.I, params.L)
    # scipy's LAPACK reduction of the same matrices carries ~1e-9 relative round-off in omega_1.
    np.testing.assert_allclose(np.asarray(omega), ref, rtol=1e-8)


def test_mode_normalisation_and_sign(params, model):
    # int phi^2 = L  =>  |phi(L)| = 2 for every clamped-free mode; tip positive by convention.
    np.testing.assert_allclose(np.asarray(model.phi_tip), 2.0, rtol=1e-5)
    r = jnp.linspace(0.0, params.L, 2001)
    phi = np.asarray(model.mode_shape(r))
    integral = np.trapezoid(phi**2, np.asarray(r), axis=0)
    np.testing.assert_allclose(integral, float(params.L), rtol=1e-5)
    np.testing.assert_allclose(phi[0], 0.0, atol=1e-12)  # clamped at the hub


def test_mode_shape_derivatives_are_consistent(params, model):
    r = jnp.linspace(0.05, 1.05, 37)
    h = 1e-6
    d1 = np.asarray(model.mode_shape(r, 1))
    fd1 = (np.asarray(model.mode_shape(r + h)) - np.asarray(model.mode_shape(r - h))) / (2 * h)
    np.testing.assert_allclose(d1, fd1, rtol=1e-6, atol=1e-6)
    d2 = np.asarray(model.mode_shape(r, 2))
    fd2 = (np.asarray(model.mode_shape(r + h, 1)) - np.asarray(model.mode_shape(r - h, 1))) / (2 * h)
    # phi'' is piecewise linear and jumps at nodes: compare away from them.
    l = float(params.L) / 40
    frac = np.asarray(r) / l % 1
    away = (frac > 0.01) & (frac < 0.99)
    np.testing.assert_allclose(d2[away], fd2[away], rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="derivative must be 0, 1 or 2"):
        model.mode_shape(r, 3)


def test_mass_matrix_spd_and_modal_block_orthogonal(params, model):
    M = np.asarray(model.M)
    np.testing.assert_allclose(M, M.T, rtol=0, atol=1e-14 * np.abs(M).max())
    assert np.all(np.linalg.eigvalsh(M) > 0)
    block = M[1:, 1:]
    diag = np.diag(block)
    off = block - np.diag(diag)
    assert np.abs(off).max() < 1e-6 * diag.min()
    np.testing.assert_allclose(diag, float(params.rho * params.S * params.L), rtol=1e-5)
    J_total = float(params.J_m + params.rho * params.S * params.L**3 / 3)
    np.testing.assert_allclose(M[0, 0], J_total, rtol=1e-14)
    # Coupling rho S int(phi r): quadrature against a fine trapezoid.
    r = jnp.linspace(0.0, params.L, 20001)
    ref = float(params.rho * params.S) * np.trapezoid(
        np.asarray(model.mode_shape(r)) * np.asarray(r)[:, None], np.asarray(r), axis=0
    )
    np.testing.assert_allclose(M[0, 1:], ref, rtol=1e-6)


def test_beam_stiffness_is_omega_squared_times_modal_mass(model):
    K = np.asarray(model.K)[1:, 1:]
    M = np.asarray(model.M)[1:, 1:]
    expected = np.diag(np.asarray(model.omega) ** 2) @ M
    np.testing.assert_allclose(K, expected, rtol=0, atol=1e-6 * np.abs(expected).max())
    assert np.all(np.asarray(model.K)[0] == 0) and np.all(np.asarray(model.K)[:, 0] == 0)


def test_pzt_stiffness_full_and_diagonal(params, model):
    Kp = np.asarray(model.Kp)
    assert abs(Kp[1, 2]) > 0.1 * abs(Kp[1, 1])  # the patches' cross term is far from zero (item 6)
    np.testing.assert_allclose(Kp, Kp.T)
    diag_model = jf.build_model(params, pzt_cross_stiffness=False)
    Kd = np.asarray(diag_model.Kp)
    np.testing.assert_allclose(np.diag(Kd), np.diag(Kp))
    assert Kd[1, 2] == 0 and Kd[2, 1] == 0
    # Eq. (12) directly, by trapezoid on a fine grid over each patch.
    coef = float(params.E_c[0] * params.W_c[0] * params.t_c[0] * params.t_b**2 / 4)
    ref = np.zeros((2, 2))
    for rs, re in zip(np.asarray(params.r_s), np.asarray(params.r_e)):
        x = jnp.linspace(rs, re, 4001)
        d2 = np.asarray(model.mode_shape(x, 2))
        ref += coef * np.trapezoid(d2[:, :, None] * d2[:, None, :], np.asarray(x), axis=0)
    np.testing.assert_allclose(Kp[1:, 1:], ref, rtol=1e-5)


def test_force_matrix(params, model):
    f = np.asarray(model.f)
    assert f.shape == (3, 3)
    assert f[0, 0] == float(params.k_m) and np.all(f[0, 1:] == 0) and np.all(f[1:, 0] == 0)
    # Eq. (14): f_pi^n = -sgn d31 E_c W_c t_b / 2 (phi_i'(r_e) - phi_i'(r_s))
    for n in range(2):
        coef = -float(params.sgn_zc[n] * params.d31[n] * params.E_c[n] * params.W_c[n] * params.t_b) / 2
        dphi = np.asarray(model.mode_shape(params.r_e[n], 1) - model.mode_shape(params.r_s[n], 1))
        np.testing.assert_allclose(f[1:, 1 + n], coef * dphi, rtol=1e-9)
    flipped = jf.build_model(params.replace(sgn_zc=jnp.array([-1.0, 1.0])))
    np.testing.assert_allclose(np.asarray(flipped.f)[1:, 1], -f[1:, 1])


def test_state_space_structure(params, model):
    A, B, C = (np.asarray(a) for a in (model.A, model.B, model.C))
    n = 3
    np.testing.assert_array_equal(A[:n, :n], 0)
    np.testing.assert_array_equal(A[:n, n:], np.eye(n))
    M = np.asarray(model.M)
    np.testing.assert_allclose(A[n:, :n], -np.linalg.solve(M, np.asarray(model.K + model.Kp)), rtol=1e-12)
    np.testing.assert_allclose(A[n:, n:], -np.linalg.solve(M, np.asarray(model.H)), rtol=1e-12)
    np.testing.assert_allclose(B[n:], np.linalg.solve(M, np.asarray(model.f)), rtol=1e-12)
    np.testing.assert_array_equal(B[:n], 0)
    np.testing.assert_allclose(C[:, :n], np.diag([float(params.L), *np.asarray(model.phi_tip)]))
    # H = diag(B_m, 2 xi m_ii omega_i)
    expected_h = [float(params.B_m), *(2 * 0.01 * np.diag(M)[1:] * np.asarray(model.omega))]
    np.testing.assert_allclose(np.diag(np.asarray(model.H)), expected_h, rtol=1e-12)


@pytest.mark.parametrize("n_modes", [1, 2, 3, 4])
def test_any_number_of_modes(n_modes):
    p = jf.LinkParams.paper(n_modes)
    m = jf.build_model(p, n_modes=n_modes)
    assert m.omega.shape == (n_modes,)
    assert m.A.shape == (2 * (1 + n_modes),) * 2
    assert m.f.shape == (1 + n_modes, 1 + n_modes)
    np.testing.assert_allclose(np.asarray(m.omega), analytic_omega(p, n_modes), rtol=5e-4)


def test_build_model_jit_and_vmap(params, model):
    jitted = jax.jit(jf.build_model, static_argnums=(1, 2))(params, 40, 2)
    # jit and eager run different eigensolver code paths: equal to the solver's ~1e-10 round-off.
    for a, b in zip(jax.tree_util.tree_leaves(model), jax.tree_util.tree_leaves(jitted)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-8, atol=1e-8 * np.abs(np.asarray(a)).max())
    scale = jnp.array([0.95, 1.0, 1.05])
    batch = jax.vmap(lambda s: params.replace(E=params.E * s))(scale)
    batched = jax.vmap(jf.build_model)(batch)
    for i, s in enumerate(np.asarray(scale)):
        single = jf.build_model(params.replace(E=params.E * s))
        np.testing.assert_allclose(np.asarray(batched.omega[i]), np.asarray(single.omega), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(batched.A[i]), np.asarray(single.A), rtol=1e-9, atol=1e-9)
    # omega scales with sqrt(E)
    np.testing.assert_allclose(np.asarray(batched.omega[2] / batched.omega[1]), np.sqrt(1.05), rtol=1e-9)


def test_frequency_gradient_wrt_E(params):
    def omega1(E):
        return jf.build_model(params.replace(E=E)).omega[0]

    E = params.E
    g = jax.grad(omega1)(E)
    # omega ~ sqrt(E): d omega / dE = omega / (2 E)
    np.testing.assert_allclose(float(g), float(omega1(E)) / (2 * float(E)), rtol=1e-8)


def test_paper_as_printed_warns():
    with pytest.warns(UserWarning, match="physically inconsistent"):
        p = jf.LinkParams.paper_as_printed()
    assert float(p.S) == 8e-8
    np.testing.assert_allclose(float(p.t_b), 2.0, rtol=2e-3)


def test_default_thickness_is_derived():
    p = jf.LinkParams.paper()
    np.testing.assert_allclose(float(p.t_b), np.sqrt(12 * 2.67e-8 / 8e-4))
    assert abs(float(p.t_b) - 0.020) < 1e-4
