"""float32 against float64 on the paper's scenario (README, Model notes 13).

What float32 gives (measured here, asserted below with some margin), for the 45° slew with
modal set-points 0.1 mm and 0.01 mm, tanh switching, 2 s at dt = 1e-4:
- frequencies: equal to 1e-6 relative (the FEM is solved in float64 and cast);
- joint output L*theta: within 3e-4 m of float64 (0.035% of the slew);
- modal tip contributions: within 1% of their set-points;
- commanded voltages: within 10% of their peak (F reaches 1e9 V/m: round-off in the state
  is amplified into the voltages).
"""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf


@pytest.fixture(scope="module")
def runs():
    out = {}
    y_ref = np.array([1.1 * np.pi / 4, 1e-4, 1e-5])
    for dtype in (jnp.float64, jnp.float32):
        model = jf.build_model(jf.LinkParams.paper().astype(dtype))
        dec = jf.decouple(model)
        gains = jf.SMCGains.paper(dtype=dtype)
        ctrl = jf.DecoupledSMC.build(model, gains, decoupling=dec)
        traj = jf.simulate(model, ctrl, jnp.asarray(y_ref, dtype), t_final=2.0, dt=1e-4, save_every=10)
        out[dtype] = (model, dec, traj)
    return y_ref, out


def test_float32_runs_in_float32(runs):
    _, out = runs
    model, dec, traj = out[jnp.float32]
    for leaf in (model.A, model.omega, dec.F, traj.x, traj.u, traj.aux):
        assert leaf.dtype == jnp.float32


def test_float32_accuracy_on_the_paper_scenario(runs):
    y_ref, out = runs
    m64, _, t64 = out[jnp.float64]
    m32, _, t32 = out[jnp.float32]
    np.testing.assert_allclose(np.asarray(m32.omega, float), np.asarray(m64.omega), rtol=1e-6)
    y64, y32 = np.asarray(t64.y), np.asarray(t32.y, dtype=float)
    assert np.abs(y32[:, 0] - y64[:, 0]).max() < 3e-4
    assert np.all(np.abs(y32[:, 1:] - y64[:, 1:]).max(0) < 0.01 * y_ref[1:])
    u64, u32 = np.asarray(t64.u), np.asarray(t32.u, dtype=float)
    assert np.all(np.abs(u32 - u64).max(0) < 0.10 * np.abs(u64).max(0))
    assert np.all(np.isfinite(u32))
