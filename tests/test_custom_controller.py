"""A control law written here, outside the library, runs through every part of jaxflex.

``HubPD`` is a collocated PD law on the hub angle (what a potentiometer and a tachometer
measure) with the PZTs at 0 V: u_m = kp (r_1 - L theta) + kd (r_1' - L theta'). Nothing in
jaxflex or tuning knows about it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf

SLEW = 1.1 * np.pi / 4  # 45 degrees as metres of tip arc


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HubPD(jf.Controller):
    """u_m = kp e + kd e' on the joint output y_1 = L theta; PZTs at 0 V."""

    kp: jax.Array  # V per m of tip arc
    kd: jax.Array  # V s per m of tip arc
    c1: jax.Array  # the joint row of C
    c1a: jax.Array  # the joint row of C A
    n_inputs: int = dataclasses.field(default=3, metadata=dict(static=True))

    @classmethod
    def build(cls, model, kp=9.0, kd=4.0):
        dtype = model.A.dtype
        return cls(
            jnp.asarray(kp, dtype), jnp.asarray(kd, dtype), model.C[0], (model.C @ model.A)[0], model.n_inputs
        )

    def __call__(self, t, x, reference):
        r, r_dot, _ = reference(t)
        e, e_dot = r[0] - self.c1 @ x, r_dot[0] - self.c1a @ x
        u_m = self.kp * e + self.kd * e_dot
        return jnp.zeros(self.n_inputs, x.dtype).at[0].set(u_m), jnp.stack([e, e_dot])


@pytest.fixture(scope="module")
def model():
    return jf.build_model(jf.LinkParams.paper())


Y_REF = jnp.array([SLEW, 0.0, 0.0])
KW = dict(t_final=4.0, dt=1e-3)


def test_simulate_runs_the_law(model):
    pd = HubPD.build(model)
    traj = jf.simulate(model, pd, Y_REF, **KW)
    # At rest the whole slew is the error: u_m(0) = kp * slew; the PZTs stay at 0 V.
    assert float(traj.u[0, 0]) == pytest.approx(9.0 * SLEW, rel=1e-12)
    assert np.all(np.asarray(traj.u[:, 1:]) == 0.0)
    np.testing.assert_allclose(np.asarray(traj.aux[0]), [SLEW, 0.0], atol=1e-15)
    # The collocated PD slews the link: inside 1 % of the slew by the horizon, within 10 V.
    assert float(jf.joint_settle_time(traj)) < 4.0
    assert float(jf.peak_voltage(traj)[0]) < 10.0
    metrics = jf.simulate(model, pd, Y_REF, record=jf.RunningMetrics(), **KW)
    np.testing.assert_allclose(np.asarray(metrics.peak_voltage_V), np.asarray(jf.peak_voltage(traj)), rtol=1e-12)
    assert float(metrics.settle_time_s) == pytest.approx(float(jf.joint_settle_time(traj)), abs=1e-12)


def test_jit_vmap_and_grad(model):
    pd = HubPD.build(model)

    def final(ctrl):
        return jf.simulate(model, ctrl, Y_REF, save_every=4000, **KW).y[-1]

    np.testing.assert_allclose(np.asarray(jax.jit(final)(pd)), np.asarray(final(pd)), rtol=1e-12, atol=1e-15)
    kps = jnp.array([5.0, 9.0, 14.0])
    batch = jax.vmap(lambda kp: dataclasses.replace(pd, kp=kp))(kps)
    batched = jax.vmap(final)(batch)
    for i, kp in enumerate(kps):
        np.testing.assert_allclose(
            np.asarray(batched[i]), np.asarray(final(dataclasses.replace(pd, kp=kp))), rtol=1e-10, atol=1e-14
        )

    def cost(kp, kd):
        traj = jf.simulate(model, dataclasses.replace(pd, kp=kp, kd=kd), Y_REF, **KW)
        return jnp.mean((traj.y[:, 0] - traj.r[:, 0]) ** 2) + 1e-4 * jnp.mean(traj.u[:, 0] ** 2)

    g = jax.grad(cost, argnums=(0, 1))(pd.kp, pd.kd)
    for i, (name, v) in enumerate((("kp", pd.kp), ("kd", pd.kd))):
        h = 1e-5 * float(v)
        args_p = [pd.kp, pd.kd]
        args_m = [pd.kp, pd.kd]
        args_p[i] = v + h
        args_m[i] = v - h
        fd = (float(cost(*args_p)) - float(cost(*args_m))) / (2 * h)
        assert float(g[i]) == pytest.approx(fd, rel=1e-6), name


def test_the_one_step_size_check_sees_the_law(model):
    """The RK4 check linearises any controller (jax.jacfwd): a stiff PD is refused, with the dt to use.

    kd = 50 V s/m acts on the light hub (the beam lags behind a hub torque), a rate of ~6500 1/s.
    """
    stiff = HubPD.build(model, kp=9.0, kd=50.0)
    limit = jf.max_stable_dt(model, stiff)
    assert 2e-4 < limit < 1e-3
    with pytest.raises(ValueError, match=r"the fastest rate of the linearised closed loop is .* Use dt <= 0.000426"):
        jf.simulate(model, stiff, Y_REF, **KW)
    ok = jf.simulate(model, stiff, Y_REF, t_final=0.2, dt=2e-4)  # inside the limit: accepted and finite
    assert np.all(np.isfinite(np.asarray(ok.x)))
