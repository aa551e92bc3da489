"""Falb–Wolovich decoupling (paper §3, README, Model note 10)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf

S_POINTS = [1.0, 10j, 30 + 40j, -5 + 120j, 700j, 600 + 800j]


def closed_loop_transfer(model, dec, s):
    A, B, C = (np.asarray(a) for a in (model.A, model.B, model.C))
    F, G = np.asarray(dec.F), np.asarray(dec.G)
    n = A.shape[0]
    return C @ np.linalg.solve(s * np.eye(n) - A - B @ F, B @ G)


@pytest.mark.parametrize("n_modes", [1, 2, 3])
def test_decoupled_loop_is_double_integrators(n_modes):
    model = jf.build_model(jf.LinkParams.paper(n_modes), n_modes=n_modes)
    dec = jf.decouple(model)
    assert dec.relative_degree == (1,) * (1 + n_modes)
    for s in S_POINTS:
        H = closed_loop_transfer(model, dec, s)
        target = np.eye(1 + n_modes) / s**2
        # every entry, relative to the diagonal value 1/s^2
        assert np.all(np.abs(H - target) <= 1e-6 * abs(1 / s**2)), (s, H * s**2)


def test_gains_are_the_formula():
    model = jf.build_model(jf.LinkParams.paper())
    dec = jf.decouple(model)
    A, B, C = (np.asarray(a) for a in (model.A, model.B, model.C))
    D = C @ A @ B
    np.testing.assert_allclose(np.asarray(dec.G), np.linalg.inv(D), rtol=1e-10)
    A_tilde = C @ A @ A
    # entrywise error scale of the product D^-1 Ã
    scale = np.abs(np.linalg.inv(D)) @ np.abs(A_tilde)
    assert np.all(np.abs(np.asarray(dec.F) + np.linalg.solve(D, A_tilde)) <= 1e-9 * scale + 1e-300)
    np.testing.assert_array_equal(C @ B, 0)  # so d_i = 1 for every output


def test_relative_degree_under_jit_and_grad():
    params = jf.LinkParams.paper()
    eager = jf.decouple(jf.build_model(params))

    @jax.jit
    def gains_of(E):
        return jf.decouple(jf.build_model(params.replace(E=E)), relative_degree=(1, 1, 1)).G

    np.testing.assert_allclose(np.asarray(gains_of(params.E)), np.asarray(eager.G), rtol=1e-7)
    g = jax.grad(lambda E: gains_of(E)[1, 1])(params.E)
    assert np.isfinite(float(g))

    with pytest.raises(ValueError, match="pass relative_degree"):
        jax.jit(lambda E: jf.decouple(jf.build_model(params.replace(E=E))).G)(params.E)
    with pytest.raises(ValueError, match="relative_degree must hold 3 integers"):
        jf.decouple(jf.build_model(params), relative_degree=(1, 1))


def test_patches_at_the_same_place_cannot_be_decoupled():
    # Two patches over the same stretch: on the same face they would overlap (refused by
    # LinkParams.validate); on opposite faces (a collocated pair) their forces are proportional.
    params = jf.LinkParams.paper().replace(
        r_s=jnp.array([0.10, 0.10]), r_e=jnp.array([0.125, 0.125]), sgn_zc=jnp.array([1.0, -1.0])
    )
    with pytest.raises(ValueError, match="PZT patches 1 and 2 overlap on the same face"):
        jf.build_model(params.replace(sgn_zc=jnp.array([1.0, 1.0])))
    model = jf.build_model(params)
    with pytest.raises(jf.DecouplingError, match=r"patches 1 and 2 produce the same modal forces"):
        jf.decouple(model)


def test_fewer_patches_than_modes_cannot_be_decoupled():
    params = jf.LinkParams.paper(1).replace(xi=jnp.array([0.01, 0.01]))
    model = jf.build_model(params, n_modes=2)
    assert model.f.shape == (3, 2)
    with pytest.raises(jf.DecouplingError, match="as many inputs as outputs"):
        jf.decouple(model)


def test_decoupling_error_is_a_value_error():
    assert issubclass(jf.DecouplingError, ValueError)
