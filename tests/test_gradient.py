"""Forward sensitivities (``jf.simulate_jvp``) and the tuner's two gradient modes.

``simulate_jvp`` carries dx/dθ through the same RK4 stages as x; its sensitivities must equal
``jax.jacfwd`` of ``jf.simulate``'s states, with the reference evaluated ahead of the loop
(built-in laws) and inside it (a law written here, which does not promise to read the
reference at its own t only), through saturation, a disturbance and sensor noise. The
tuner's forward-mode gradient must equal reverse mode's to 1e-10 relative.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
import tuning
from tuning.gradient import FORWARD_MAX_PARAMS, parameter_tangents, resolve_gradient
from tuning.step import Stepper
from tuning.structures import slew_problem, structure_space


@pytest.fixture(scope="module")
def model():
    return jf.build_model(jf.LinkParams.paper())


@pytest.fixture(scope="module")
def slew_job(model):
    problem = slew_problem(model=model, t_final=0.6, duration_s=0.5)
    return problem, structure_space(problem, tune_eps=True)


@pytest.fixture(scope="module")
def paper_job(model):
    # Modal set-points of 0.1 mm and 0.01 mm keep every channel moving (with zero set-points the
    # decoupled modal channels stay at round-off, and so do their sensitivities).
    problem = tuning.default_problem(model=model, t_final=2.0, modal_setpoints_m=[1e-4, 1e-5])
    return problem, tuning.gain_space(problem)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HubPDPreview(jf.Controller):
    """A PD law on the hub that reads the reference 5 ms ahead of its t (reference_at_t stays False)."""

    kp: jax.Array
    kd: jax.Array
    length: jax.Array

    def __call__(self, t, x, reference):
        r, r_dot, _ = reference(t + 5e-3)
        n_q = x.shape[0] // 2
        e, e_dot = r[0] - self.length * x[0], r_dot[0] - self.length * x[n_q]
        return jnp.zeros(3, x.dtype).at[0].set(self.kp * e + self.kd * e_dot), ()


def _sensitivities(space, problem, theta, **kw):
    (controller, reference), tangents = parameter_tangents(space, theta)
    limits = problem.limits if problem.saturate else None
    return jf.simulate_jvp(
        problem.model, controller, reference, tangents, t_final=problem.t_final, dt=problem.dt, u_limit=limits, **kw
    )


def _jacfwd_states(space, problem, theta, **kw):
    def states(th):
        controller, reference = space.unflatten(th)
        limits = problem.limits if problem.saturate else None
        return jf.simulate(
            problem.model, controller, reference, t_final=problem.t_final, dt=problem.dt, u_limit=limits, **kw
        ).x

    return states(theta), jnp.moveaxis(jax.jacfwd(states)(theta), -1, 0)


def _per_direction_error(dx, jac):
    """max over time and states of |dx_j - J_j|, relative to max |J_j|, for each direction j."""
    scale = np.max(np.abs(np.asarray(jac)), axis=(1, 2))
    return np.max(np.abs(np.asarray(dx) - np.asarray(jac)), axis=(1, 2)) / np.where(scale > 0, scale, 1.0)


@pytest.mark.parametrize("job", ["slew_job", "paper_job"])
def test_simulate_jvp_equals_jacfwd(job, request):
    """Tabulated quintic reference with its duration tuned (slew job); set-point and the
    decoupling's matrices in the controller (paper job)."""
    problem, space = request.getfixturevalue(job)
    theta = jnp.asarray(space.initial())
    traj, dx = jax.jit(lambda th: _sensitivities(space, problem, th))(theta)
    x_ref, jac = jax.jit(lambda th: _jacfwd_states(space, problem, th))(theta)
    assert dx.shape == (theta.shape[0], problem.n_steps + 1, problem.model.n_states)
    np.testing.assert_allclose(traj.x, x_ref, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(x_ref))))
    assert np.all(np.asarray(dx[:, 0]) == 0.0)  # x0 is not differentiated
    err = _per_direction_error(dx, jac)
    # Round-off: the single-trajectory sensitivity loop compiles as one kernel and jax.jacfwd's
    # batch of directions as dispatched ones (jaxflex._xla), whose sums differ in the last bits;
    # the switching layer's 1/eps amplifies that to ~1e-9 in the slew job's k direction.
    assert np.all(err < 1e-8), err
    # Every direction moves the response (none of them is a vacuous zero = zero comparison).
    assert np.all(np.max(np.abs(np.asarray(jac)), axis=(1, 2)) > 0)


def test_simulate_jvp_through_saturation_disturbance_noise_and_a_previewing_law(model):
    """A user's law that previews the reference (no tabulation), a motor limit that saturates,
    a constant disturbance and sensor noise: dx still equals jacfwd."""
    ref = jf.QuinticSlew.create(jnp.array([1.1 * np.pi / 4, 0.0, 0.0]), 0.5)
    ctrl = HubPDPreview(jnp.asarray(40.0), jnp.asarray(6.0), jnp.asarray(model.length))
    kw = dict(
        t_final=0.8,
        dt=1e-3,
        u_limit=jnp.array([2.0, 200.0, 200.0]),
        disturbance=jnp.array([0.01, 0.0, 0.0]),
        noise=jf.SensorNoise.create(jax.random.key(3), jnp.full(model.n_states, 1e-5)),
    )

    def unflatten(th):
        c = dataclasses.replace(ctrl, kp=jnp.exp(th[0]), kd=jnp.exp(th[1]))
        return c, dataclasses.replace(ref, duration=jnp.exp(th[2]))

    theta = jnp.log(jnp.array([40.0, 6.0, 0.5]))

    def states(th):
        c, r = unflatten(th)
        return jf.simulate(model, c, r, **kw).x

    basis = jnp.eye(3)
    (c0, r0), tangents = jax.vmap(lambda e: jax.jvp(unflatten, (theta,), (e,)), out_axes=((None, None), 0))(basis)
    traj, dx = jax.jit(lambda c, r, t: jf.simulate_jvp(model, c, r, t, **kw))(c0, r0, tangents)
    jac = jnp.moveaxis(jax.jit(jax.jacfwd(states))(theta), -1, 0)
    u = np.asarray(traj.u[:, 0])
    assert np.mean(np.abs(u) > 2.0) > 0.05  # the motor limit is active for part of the run
    np.testing.assert_allclose(traj.x, states(theta), rtol=0, atol=1e-12)
    err = _per_direction_error(dx, jac)
    assert np.all(err < 1e-9), err


@pytest.mark.parametrize("job", ["slew_job", "paper_job"])
def test_forward_gradient_equals_reverse(job, request):
    problem, space = request.getfixturevalue(job)
    theta = jnp.asarray(space.initial()) + 0.05  # off the starting point, where nothing is at a bound
    (v_f, (ev_f, _, _)), g_f = jax.jit(tuning.gradient.value_and_grad(problem, space, "forward"))(theta)
    (v_r, (ev_r, _, _)), g_r = jax.jit(tuning.gradient.value_and_grad(problem, space, "reverse"))(theta)
    assert abs(float(v_f) - float(v_r)) <= 1e-12 * abs(float(v_r))
    assert float(jnp.max(jnp.abs(g_f - g_r))) <= 1e-10 * float(jnp.max(jnp.abs(g_r)))
    assert float(jnp.max(jnp.abs(g_r))) > 0
    np.testing.assert_allclose(ev_f.metrics.peak_voltage_V, ev_r.metrics.peak_voltage_V, rtol=1e-12)


def test_auto_mode_and_refusals(slew_job, paper_job):
    assert Stepper(*slew_job).gradient == "reverse"  # 4 parameters
    two = tuning.gain_space(slew_job[0], free_k=False, tune_eps=True)  # lambda and k/eps
    assert len(two.names()) == FORWARD_MAX_PARAMS == 2 and Stepper(slew_job[0], two).gradient == "forward"
    assert Stepper(*paper_job).gradient == "reverse"  # 6 parameters
    assert resolve_gradient("auto", FORWARD_MAX_PARAMS, robust=False, custom_cost=False) == "forward"
    assert resolve_gradient("auto", FORWARD_MAX_PARAMS + 1, robust=False, custom_cost=False) == "reverse"
    assert resolve_gradient("auto", 2, robust=True, custom_cost=False) == "reverse"
    assert resolve_gradient("auto", 2, robust=False, custom_cost=True) == "reverse"
    with pytest.raises(ValueError, match=r"gradient='forward' needs one plant.*robust"):
        resolve_gradient("forward", 2, robust=True, custom_cost=False)
    with pytest.raises(ValueError, match=r"gradient must be one of \('auto', 'forward', 'reverse'\), got 'fwd'"):
        resolve_gradient("fwd", 2, robust=False, custom_cost=False)
    with pytest.raises(ValueError, match="gradient must be one of"):
        tuning.tune(slew_job[0], structure_space(slew_job[0]), iterations=1, progress=False, gradient="adjoint")


def test_simulate_jvp_refuses_bad_tangents(slew_job):
    problem, space = slew_job
    theta = jnp.asarray(space.initial())
    (controller, reference), (d_c, d_r) = parameter_tangents(space, theta)
    kw = dict(t_final=problem.t_final, dt=problem.dt)
    with pytest.raises(ValueError, match=r"tangents must be a pair \(d_controller, d_reference\)"):
        jf.simulate_jvp(problem.model, controller, reference, d_c, **kw)
    bad = jax.tree_util.tree_map(lambda a: a[:, None], d_c)
    with pytest.raises(ValueError, match=r"every controller leaf needs shape \(n_tangents, \*leaf.shape\)"):
        jf.simulate_jvp(problem.model, controller, reference, (bad, d_r), **kw)
    with pytest.raises(ValueError, match="structure of the reference"):
        jf.simulate_jvp(problem.model, controller, reference, (d_c, d_c), **kw)
    with pytest.raises(ValueError, match=r"dt = 0.05 s is beyond RK4's stability limit"):
        jf.simulate_jvp(problem.model, controller, reference, (d_c, d_r), t_final=1.0, dt=0.05)
