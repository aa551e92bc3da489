"""State-space export: the open loop and linearised closed loops, checked against python-control."""

import jax
import numpy as np
import pytest

import jaxflex as jf

control = pytest.importorskip("control")


@pytest.fixture(scope="module")
def model():
    return jf.build_model(jf.LinkParams.paper())


def test_open_loop_matches_the_model_and_python_control(model):
    ss = jf.to_statespace(model)
    np.testing.assert_array_equal(ss.A, np.asarray(model.A))
    np.testing.assert_array_equal(ss.B, np.asarray(model.B))
    np.testing.assert_array_equal(ss.C[:3], np.asarray(model.C))
    np.testing.assert_array_equal(ss.C[3], np.asarray(model.C)[1:].sum(axis=0))  # w(L) = sum of the modes
    assert ss.states[0] == "theta [rad]" and ss.inputs == ("u_m [V]", "u_p1 [V]", "u_p2 [V]")
    assert ss.outputs[-1].startswith("tip [m]") and ss.D.shape == (4, 3) and not ss.D.any()
    sys = jf.to_control(model)
    assert list(sys.input_labels) == list(ss.inputs) and list(sys.output_labels) == list(ss.outputs)
    # Poles: the rigid body and two lightly damped modes of the free hub, whose frequencies solve
    # (K + Kp) v = w^2 M v (higher than the clamped omega_i: the hub moves with the beam).
    poles = np.sort_complex(np.asarray(control.poles(sys)))
    np.testing.assert_allclose(poles, np.sort_complex(ss.poles), rtol=1e-9, atol=1e-9)
    import scipy.linalg

    stiff = np.asarray(model.K) + np.asarray(model.Kp)
    w2 = scipy.linalg.eigh(stiff, np.asarray(model.M), eigvals_only=True)
    wn = np.sort(np.abs(poles[np.abs(poles.imag) > 0]))[::2]
    np.testing.assert_allclose(wn, np.sqrt(w2[1:]), rtol=1e-3)  # the modal damping shifts them slightly
    assert np.all(wn > np.asarray(model.omega))
    omega = np.array([1.0, 10.0, 100.0])
    ours = jf.frequency_response(ss, omega)
    theirs = np.asarray(sys.frequency_response(omega).complex)
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-15)
    # The joint's response to the motor at 1 rad/s: the rigid body, about k_m / (J s (s + B/J)).
    j, b, k = (float(np.asarray(model.M)[0, 0]), float(np.asarray(model.H)[0, 0]), float(np.asarray(model.f)[0, 0]))
    rigid = 1.1 * k / (j * 1j * (1j + b / j))
    assert abs(ours[0, 0, 0] - rigid) / abs(rigid) < 0.01


def test_closed_loop_of_a_linear_law_is_exact(model):
    lqr = jf.LQR.build(model)
    cl = jf.closed_loop_statespace(model, lqr)
    K = np.asarray(lqr.K)
    np.testing.assert_allclose(cl.A, np.asarray(model.A) - np.asarray(model.B) @ K, rtol=1e-12, atol=1e-9)
    assert np.all(cl.poles.real < 0)
    # A set-point step of the joint: the steady state holds the joint at the set-point.
    dc = jf.frequency_response(cl, [1e-9])[:, :, 0].real
    np.testing.assert_allclose(dc[0, 0], 1.0, rtol=1e-6)
    sys = jf.to_control(cl)
    np.testing.assert_allclose(
        np.asarray(sys.frequency_response([1.0, 10.0, 100.0]).complex),
        jf.frequency_response(cl, [1.0, 10.0, 100.0]),
        rtol=1e-9,
        atol=1e-15,
    )


def test_closed_loop_of_the_collocated_law_feeds_back_the_hub_only(model):
    ctrl = jf.CollocatedSMC.build(model)
    cl = jf.closed_loop_statespace(model, ctrl)
    # One compiled program (the controller is its argument), equal to the op-by-op Jacobians to round-off.
    from jaxflex import _statespace

    with jax.disable_jit():
        A, B = _statespace._linearised(model, ctrl)
    np.testing.assert_allclose(cl.A, A, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(cl.B, B, rtol=1e-14, atol=1e-12)
    du = cl.A - np.asarray(model.A)  # B K_lin of the linearised law
    n_q = model.n_states // 2
    assert np.all(du[:, [i for i in range(model.n_states) if i not in (0, n_q)]] == 0.0)
    assert np.all(cl.poles.real < 0)
    with pytest.raises(ValueError, match="omega must be finite"):
        jf.frequency_response(cl, [np.nan])
