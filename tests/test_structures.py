"""The controller structures beyond the paper's (collocated, partial, joint, LQR), the slew time,
the slew-time cost and its gradients, ``controller.json`` and the commands built on them.

Kept short on purpose (CI budget): one nominal model, horizons of 0.5-1 s, two compiled
gradients, one Monte Carlo study of 8 plants.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
import tuning
from jaxflex.cli import main
from tuning.cost import soft_slew_time
from tuning.export import law_matrices, read_controller, write_controller
from tuning.structures import (
    DURATION_BOUNDS,
    STRUCTURES,
    build_reference,
    build_structure,
    hub_inertia_ratio,
    hub_rate_limit,
    slew_problem,
    structure_space,
)

T_SHORT = 0.5  # horizon of the gradient checks [s]
D_SHORT = 0.4  # the slew duration on that horizon [s]: a slew must end within its horizon
T_SIM = 1.0  # horizon of the simulations and of the commands [s]
T_MID = 0.3  # an interior time of the 0.8 s quintic slew [s]
# XLA options for the compiled gradients below: about a third less compile time on a CPU, the
# same numbers (the gradients are checked against central differences, not against bits).
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _compiled(f, *args):
    """``jax.jit(f)`` compiled for ``args`` with ``FAST_COMPILE`` (default options where a backend refuses them)."""
    lowered = jax.jit(f).lower(*args)
    try:
        return lowered.compile(compiler_options=FAST_COMPILE)
    except Exception:  # an XLA without these debug options: only slower
        return lowered.compile()


@pytest.fixture(scope="module")
def problem():
    """The main job (collocated SMC, quintic slew) on a short horizon."""
    return slew_problem("collocated", "quintic", t_final=T_SHORT, duration_s=D_SHORT)


@pytest.fixture(scope="module")
def model(problem):
    return problem.model


@pytest.fixture(scope="module")
def sim(problem, tmp_path_factory):
    """The main job's starting controller on a 1 s horizon: its controller.json and its response."""
    p = problem.replace(t_final=T_SIM)
    path = tmp_path_factory.mktemp("controller") / "controller.json"
    write_controller(path, p)
    traj = jf.simulate(p.model, p.controller, p.reference, t_final=T_SIM, dt=float(p.dt))
    return p, path, traj


def _state(model, seed):
    """A random state of plausible size: [theta, a_i, theta', a_i']."""
    rng = np.random.default_rng(seed)
    n_m = model.n_modes
    q = np.r_[rng.uniform(-0.6, 0.6), 1e-4 * rng.standard_normal(n_m)]
    qd = np.r_[rng.uniform(-1.0, 1.0), 1e-2 * rng.standard_normal(n_m)]
    return jnp.asarray(np.r_[q, qd])


def _traj(t, y, r):
    """A hand-made Trajectory (only t, y and r matter to the metrics below)."""
    t, y, r = (jnp.asarray(a, dtype=jnp.float64) for a in (t, y, r))
    n = t.shape[0]
    zeros = jnp.zeros((n, 3))
    return jf.Trajectory(t=t, x=jnp.zeros((n, 6)), y=y, r=r, u=zeros, u_applied=zeros, aux=jnp.zeros((n, 1)))


def _cli(argv):
    """``main``'s exit code (argparse exits through SystemExit)."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:
        return exc.code


# ---------------------------------------------------------------------------------------
# The laws.


def test_collocated_laws_feed_back_the_hub_angle_and_rate_only(model, problem):
    ref = problem.reference
    n_q = model.n_states // 2
    hub = np.zeros(model.n_states, bool)
    hub[[0, n_q]] = True
    t = jnp.asarray(T_MID)
    x = _state(model, 0)

    def jac(ctrl):
        return np.asarray(jax.jit(jax.jacfwd(lambda x: ctrl(t, x, ref)[0]))(x))

    colloc = jac(jf.CollocatedSMC.build(model, jf.SMCGains.create(4.0, 3.0, 0.6)))
    assert colloc.shape == (model.n_inputs, model.n_states)
    assert np.all(colloc[:, ~hub] == 0.0)  # no modal coordinate or rate
    assert np.all(colloc[1:] == 0.0)  # PZTs at 0 V
    assert np.all(colloc[0, hub] != 0.0)

    gains = jf.SMCGains.create([4.0, 30.0, 60.0], [3.0, 2e-3, 1e-3], [0.6, 2e-5, 1e-5])
    partial = jac(jf.PartialSMC.build(model, gains))
    assert np.all(partial[0, ~hub] == 0.0)  # the motor row: hub angle and rate only
    assert np.all(partial[0, hub] != 0.0)
    np.testing.assert_allclose(partial[0], colloc[0], rtol=1e-12)  # the same joint gains, the same motor law
    # The PZT rows damp the modes: modal coordinates and rates, never the hub's.
    assert np.all(partial[1:, hub] == 0.0)
    assert np.any(partial[1:, ~hub] != 0.0)

    # The contrast: the joint-only linearisation does feed the modes back (C_1 A^2 x).
    joint = jac(jf.JointLinearisedSMC.build(model, jf.SMCGains.create(4.0, 3.0, 0.6)))
    assert np.any(joint[0, ~hub] != 0.0)


def test_joint_linearisation_makes_the_joint_a_double_integrator(model, problem):
    ref = problem.reference
    gains = jf.SMCGains.create(7.0, 3.0, 0.05)
    ctrl = jf.JointLinearisedSMC.build(model, gains)
    A, B, C1 = (np.asarray(a) for a in (model.A, model.B, model.C[0]))
    assert np.all(C1 @ B == 0.0)  # relative degree 2
    for seed, t in [(1, T_MID), (2, 0.55), (3, 0.11)]:
        x = _state(model, seed)
        u = np.asarray(ctrl(jnp.asarray(t), x, ref)[0])
        np.testing.assert_array_equal(u[1:], 0.0)
        y1_ddot = C1 @ A @ (A @ np.asarray(x) + B @ u)
        r, r_dot, r_ddot = ref(jnp.asarray(t))
        e = jnp.asarray(C1 @ np.asarray(x))[None] - r[:1]
        e_dot = jnp.asarray(C1 @ A @ np.asarray(x))[None] - r_dot[:1]
        v, _ = jf.control_law(ctrl.gains, e, e_dot, ctrl.switching, r_ddot[:1])
        np.testing.assert_allclose(y1_ddot, float(v[0]), rtol=1e-9)


def test_collocated_is_the_computed_torque_of_the_rigid_link(model, problem):
    params = jf.LinkParams.paper()
    ctrl = jf.CollocatedSMC.build(model, jf.SMCGains.create(4.0, 3.0, 0.6))
    # The nominal rigid-body constants of the law.
    L = float(params.L)
    j_r = float(params.J_m) + float(params.rho) * float(params.S) * L**3 / 3.0
    np.testing.assert_allclose(float(ctrl.inertia), j_r, rtol=1e-9)
    np.testing.assert_allclose(float(ctrl.friction), float(params.B_m), rtol=1e-12)
    np.testing.assert_allclose(float(ctrl.motor_constant), float(params.k_m), rtol=1e-12)
    np.testing.assert_allclose(float(ctrl.length), L, rtol=1e-12)
    ref = problem.reference
    n_q = model.n_states // 2
    for seed, t in [(4, T_MID), (5, 0.7)]:
        x = _state(model, seed)
        u, s = ctrl(jnp.asarray(t), x, ref)
        r, r_dot, r_ddot = ref(jnp.asarray(t))
        theta, theta_dot = x[0], x[n_q]
        v, s_ref = jf.control_law(ctrl.gains, L * theta - r[:1], L * theta_dot - r_dot[:1], "tanh", r_ddot[:1])
        u_m = (j_r * v[0] / L + float(params.B_m) * theta_dot) / float(params.k_m)
        np.testing.assert_allclose(float(u[0]), float(u_m), rtol=1e-9)
        np.testing.assert_allclose(np.asarray(s), np.asarray(s_ref), rtol=1e-12)
        # On the rigid link J_r theta'' + B_m theta' = k_m u_m, that command makes L theta'' = v.
        theta_ddot = (float(params.k_m) * float(u[0]) - float(params.B_m) * float(theta_dot)) / j_r
        np.testing.assert_allclose(L * theta_ddot, float(v[0]), rtol=1e-9)


def test_partial_pzt_command_is_d_pp_inverse_times_v_without_stiffness(model, problem):
    gains = jf.SMCGains.create([4.0, 40.0, 60.0], [3.0, 2e-2, 3e-2], [0.6, 2e-5, 1e-5])
    ctrl = jf.PartialSMC.build(model, gains)
    A, B, C = (np.asarray(a) for a in (model.A, model.B, model.C))
    d_pp = (C[1:] @ A @ B)[:, 1:]
    np.testing.assert_allclose(np.asarray(ctrl.G) @ d_pp, np.eye(model.n_modes), atol=1e-10)
    n_m = model.n_modes

    # Any state: u_p = D_pp^-1 v_p, v_p the modal channels' SMC command.
    ref = problem.reference
    x = _state(model, 6)
    t = jnp.asarray(T_MID)
    u = np.asarray(ctrl(t, x, ref)[0])
    r, r_dot, r_ddot = ref(t)
    modal_gains = jf.SMCGains(gains.lam[1:], gains.k[1:], gains.eps[1:])
    xn = np.asarray(x)
    v_p, _ = jf.control_law(
        modal_gains, jnp.asarray(C[1:] @ xn) - r[1:], jnp.asarray(C[1:] @ A @ xn) - r_dot[1:], "tanh", r_ddot[1:]
    )
    np.testing.assert_allclose(u[1:], np.linalg.solve(d_pp, np.asarray(v_p)), rtol=1e-9)
    np.testing.assert_allclose(u[0], float(ctrl.joint(t, x, ref)[0][0]), rtol=1e-12)

    # Only a_1 != 0, at rest, on a zero set-point: no C A^2 x (stiffness) term.
    phi1 = float(model.phi_tip[0])
    a1 = 0.7 * float(gains.eps[1]) / (float(gains.lam[1]) * abs(phi1))  # lambda e / eps = +-0.7
    x = jnp.zeros(model.n_states).at[1].set(a1)
    u = np.asarray(ctrl(jnp.asarray(0.1), x, jf.Setpoint(jnp.zeros(model.n_outputs)))[0])
    e = np.zeros(n_m)
    e[0] = phi1 * a1
    v = -np.asarray(gains.k[1:]) * np.tanh(np.asarray(gains.lam[1:]) * e / np.asarray(gains.eps[1:]))
    expected = np.asarray(ctrl.G) @ v
    assert u[0] == 0.0  # the motor ignores the modes
    np.testing.assert_allclose(u[1:], expected, rtol=1e-12)
    # The stiffness term a full decoupling would add is not small: the check above sees it.
    stiffness = np.asarray(ctrl.G) @ (C[1:] @ A @ A @ np.asarray(x))
    assert np.max(np.abs(stiffness)) > 1e-2 * np.max(np.abs(expected))


# ---------------------------------------------------------------------------------------
# The slew time.


def test_slew_time_counts_the_tip_until_its_last_excursion():
    t = np.arange(11) * 0.1
    r = np.zeros((11, 3))
    r[:, 0] = 1.0
    y = np.zeros((11, 3))
    y[:, 0] = [0.0, 0.5, 0.9, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    y[6, 1:] = [0.8e-4, 0.7e-4]  # each mode < 0.1 mm, the tip (their sum) > 0.1 mm
    y[8, 1:] = [2e-4, -2e-4]  # the modes cancel at the tip
    traj = _traj(t, y, r)
    assert float(jf.joint_settle_time(traj)) == pytest.approx(0.2)
    assert float(jf.slew_time(traj)) == pytest.approx(0.6)
    assert float(jf.slew_time(traj, tip_tol_m=2e-4)) == pytest.approx(0.2)  # the tip inside a wider band
    np.testing.assert_allclose(np.asarray(jf.tip_deflection(traj))[[6, 8]], [1.5e-4, 0.0], atol=1e-19)
    m = jf.trajectory_metrics(traj)
    assert float(m.slew_time_s) == pytest.approx(0.6)
    assert float(m.settle_time_s) == pytest.approx(0.2)
    assert float(m.max_tip_m) == pytest.approx(1.5e-4)
    np.testing.assert_allclose(np.asarray(m.max_modal_tip_m), [2e-4, 2e-4])

    # A slew is done when the link has arrived: a joint that tracks a moving reference exactly
    # is done when it reaches the final target (0.9 s here), while its tracking settle time is 0.
    moving = np.zeros((11, 3))
    moving[:, 0] = np.linspace(0.0, 1.0, 11)
    assert float(jf.slew_time(_traj(t, moving, moving))) == pytest.approx(0.9)
    assert float(jf.joint_settle_time(_traj(t, moving, moving))) == 0.0
    # Never outside: 0. Outside at the last sample: inf.
    at_rest = np.zeros((11, 3))
    at_rest[:, 0] = 1.0
    assert float(jf.slew_time(_traj(t, at_rest, r))) == 0.0
    y_end = y.copy()
    y_end[-1, 1] = 3e-4
    assert float(jf.slew_time(_traj(t, y_end, r))) == math.inf
    assert float(jf.joint_settle_time(_traj(t, y_end, r))) == pytest.approx(0.2)


def test_running_metrics_match_the_stored_trajectory(sim):
    p, _, traj = sim
    dt = float(p.dt)
    running = jf.simulate(p.model, p.controller, p.reference, t_final=T_SIM, dt=dt, record=jf.RunningMetrics())
    stored = jf.trajectory_metrics(traj)
    slew_run, slew_traj = float(running.slew_time_s), float(stored.slew_time_s)
    assert 0.0 < slew_traj < T_SIM  # the tip and the joint settle inside the horizon
    assert abs(slew_run - slew_traj) <= dt * (1 + 1e-9)
    assert abs(float(running.settle_time_s) - float(stored.settle_time_s)) <= dt * (1 + 1e-9)
    np.testing.assert_allclose(float(running.max_tip_m), float(stored.max_tip_m), rtol=1e-9)
    tip = np.asarray(jf.tip_deflection(traj))
    assert float(stored.max_tip_m) == pytest.approx(np.max(np.abs(tip)), rel=1e-12)
    assert float(stored.max_tip_m) > 1e-4  # the slew excites the tip beyond its band ...
    assert slew_traj >= float(stored.settle_time_s)  # ... so the slew ends no earlier than the joint settles
    # With a 1 m tip band only the joint's arrival counts: the last time it is outside 1 % of its
    # final target (the moving reference is tracked closely: the tracking settle time is 0).
    wide = jf.trajectory_metrics(traj, tip_tol_m=1.0)
    arrived = np.abs(np.asarray(traj.y[:, 0] - traj.r[-1, 0])) <= 0.01 * abs(float(jf.slew(traj)))
    assert float(wide.slew_time_s) == pytest.approx(float(np.asarray(traj.t)[np.flatnonzero(~arrived)[-1]]))
    assert float(wide.slew_time_s) > float(stored.settle_time_s)
    # The band is measured on the sum of the modes: the last sample above it is the slew time.
    joint_in = arrived
    outside = ~joint_in | (np.abs(tip) > 1e-4)
    assert slew_traj == pytest.approx(float(np.asarray(traj.t)[np.flatnonzero(outside)[-1]]))


def test_eager_metrics_are_one_compiled_program_with_the_op_by_op_numbers(sim):
    # Outside a trace trajectory_metrics runs compiled (its first call op by op took ~1.6 s); the
    # numbers equal the op-by-op ones to the bit, under jit and vmap it is the plain function.
    _, _, traj = sim
    for args in ((0.01, math.inf, 1, 1e-4), (0.02, 1e-3, 5, 2e-4)):
        compiled = jf.trajectory_metrics(traj, *args[:2], every=args[2], tip_tol_m=args[3])
        with jax.disable_jit():
            plain = jf.trajectory_metrics.__wrapped__(traj, *args)
        for name in compiled.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(compiled, name), getattr(plain, name), err_msg=name)
    size = jf.trajectory_metrics.jitted._cache_size()
    jf.trajectory_metrics(traj, 0.03)  # another tolerance: the same program
    assert jf.trajectory_metrics.jitted._cache_size() == size
    # Every public metric the same way.
    for fn, args in ((jf.joint_settle_time, (traj, 0.02)), (jf.slew_time, (traj,)), (jf.peak_voltage, (traj,)),
                     (jf.settle_time, (traj.t, traj.y[:, 0], traj.r[:, 0])), (jf.tip_deflection, (traj,))):  # fmt: skip
        with jax.disable_jit():
            plain = fn.__wrapped__(*args)
        np.testing.assert_array_equal(fn(*args), plain, err_msg=fn.__name__)
        assert fn.jitted._cache_size() >= 1
    # Samples given as lists are arrays.
    assert float(jf.settle_time([0.0, 0.1, 0.2, 0.3], [0.0, 0.5, 0.995, 1.0], 1.0)) == pytest.approx(0.1)
    assert float(jf.reaching_time([0.0, 0.1, 0.2], [1.0, 0.5, 0.0], 0.1)) == pytest.approx(0.2)
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), traj)
    vm = jax.vmap(jf.trajectory_metrics)(batch)
    np.testing.assert_array_equal(vm.slew_time_s, [jf.trajectory_metrics(traj).slew_time_s] * 2)


def test_spec_judges_the_tip_with_tip_tol_and_the_joint_without():
    t = np.arange(11) * 0.1
    r = np.zeros((11, 3))
    r[:, 0] = 1.0
    y = np.zeros((11, 3))
    y[:, 0] = [0.0, 0.5, 0.9] + [1.0] * 8  # the joint settles at 0.2 s
    y[5:, 1] = 2e-4  # the tip stays 0.2 mm off to the end
    m = jf.trajectory_metrics(_traj(t, y, r))
    assert float(m.settle_time_s) == pytest.approx(0.2)
    assert float(m.slew_time_s) == math.inf
    limits = np.array([10.0, 200.0, 200.0])
    with_tip = jf.Spec().resolved(limits, 1.0)
    assert with_tip.tip_tol_m == 1e-4
    assert not bool(with_tip.passed(m, 1.0))
    assert float(with_tip.margin(m, 1.0)) == pytest.approx(math.log(2.0))  # the tip at the horizon: 2x its band
    joint_only = jf.Spec(tip_tol_m=None).resolved(limits, 1.0)
    assert bool(joint_only.passed(m, 1.0))
    assert float(joint_only.margin(m, 1.0)) < 0.0
    assert jf.Spec(tip_tol_m=None).recorder_tip_tol_m == 1e-4
    for bad in (-1.0, 0.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="tip_tol_m"):
            jf.Spec(tip_tol_m=bad).resolved(limits, 1.0)


# ---------------------------------------------------------------------------------------
# The soft slew time of the cost.

_T = jnp.linspace(0.0, 2.0, 4001)  # dt = 0.5 ms


def _hard_slew(e_rel, tip):
    n = _T.shape[0]
    y = jnp.stack([1.0 - e_rel, tip, jnp.zeros(n)], axis=1).at[0, 0].set(0.0)  # from rest at 0
    r = jnp.stack([jnp.ones(n), jnp.zeros(n), jnp.zeros(n)], axis=1)
    return float(jf.slew_time(_traj(_T, y, r)))


@pytest.mark.parametrize(
    "e_rel, tip, hard",
    [
        (jnp.exp(-5.0 * _T), 1e-3 * jnp.exp(-3.0 * _T), math.log(100) / 5),  # the joint ends the slew
        (jnp.exp(-5.0 * _T), 1e-2 * jnp.exp(-3.0 * _T), math.log(100) / 3),  # the tip does
        (jnp.exp(-8.0 * _T), 1e-3 * jnp.exp(-2.0 * _T) * jnp.cos(40.0 * _T), None),  # an oscillating tip
    ],
)
def test_soft_slew_time_approaches_the_hard_one(e_rel, tip, hard):
    exact = _hard_slew(e_rel, tip)
    if hard is not None:
        assert exact == pytest.approx(hard, abs=1e-3)
    errors = [abs(float(soft_slew_time(_T, e_rel, tip, 0.01, 1e-4, width=w)) - exact) for w in (1.0, 0.1, 0.01)]
    assert errors[2] < 1e-3  # two samples
    assert errors[1] < 0.02 < errors[0]  # a soft indicator (width 1) is tens of ms off
    if hard is None:
        # The running maximum counts the tip until its last excursion, not only while it is out.
        outside = (jnp.abs(e_rel) > 0.01) | (jnp.abs(tip) > 1e-4)
        time_out = float(jnp.sum(outside)) * float(_T[1] - _T[0])
        assert time_out < exact - 0.1


def test_soft_slew_time_gradient_matches_central_differences():
    def joint(a):  # the joint's decay rate
        return soft_slew_time(_T, jnp.exp(-a * _T), 1e-3 * jnp.exp(-3.0 * _T), width=0.2)

    def tip(c):  # an oscillating tip's amplitude (the running maximum's plateaus)
        return soft_slew_time(_T, jnp.exp(-8.0 * _T), c * jnp.exp(-2.0 * _T) * jnp.cos(40.0 * _T), width=0.2)

    grads = {}
    for f, p0 in ((joint, 5.0), (tip, 1e-3)):
        p0 = jnp.asarray(p0)
        value_and_grad = _compiled(jax.value_and_grad(f), p0)
        g = grads[f] = float(value_and_grad(p0)[1])
        h = 1e-6 * p0
        fd = float(value_and_grad(p0 + h)[0] - value_and_grad(p0 - h)[0]) / float(2 * h)
        assert math.isfinite(g) and g != 0.0
        assert g == pytest.approx(fd, rel=1e-6)
    # Near the hard derivative d/da ln(100)/a = -ln(100)/a^2; a larger tip takes longer to settle.
    assert grads[joint] == pytest.approx(-math.log(100) / 25, rel=0.1)
    assert grads[tip] > 0.0


def test_unit_width_indicators_equal_the_logarithmic_form():
    # At width 1 (a Python number) the soft indicators are evaluated as 1 / (1 + 1/a); a width
    # given as an array takes the logarithm-and-exponential form. Values and gradients agree.
    e_rel = jnp.exp(-5.0 * _T) * jnp.cos(7.0 * _T)
    tip = 1e-3 * jnp.exp(-2.0 * _T) * jnp.cos(40.0 * _T)

    def both(a, width):
        e = a * e_rel
        return soft_slew_time(_T, e, tip, 0.01, 1e-4, width=width) + tuning.soft_settle_time(_T, e, 0.01, width)

    for a in (1.0, 1e-3, 1e3):
        fast = jax.value_and_grad(both)(a, 1.0)
        slow = jax.value_and_grad(both)(a, jnp.asarray(1.0))
        assert float(fast[0]) == pytest.approx(float(slow[0]), rel=1e-13)
        assert float(fast[1]) == pytest.approx(float(slow[1]), rel=1e-10)
    # The running maximum from the end is lax.cummax's.
    v = jnp.asarray(np.random.default_rng(0).random(257))
    np.testing.assert_array_equal(tuning.cost._reverse_cummax(v), jax.lax.cummax(v, axis=0, reverse=True))


def test_tune_without_a_space_searches_the_structure_space(problem):
    # The paper's gain_space (eps tied to k / 1000) puts the collocated hub beyond RK4's limit at the main
    # job's dt: a structure's job without space= searches structure_space, as jaxflex tune does.
    result = tuning.tune(problem, iterations=1, progress=False)
    assert result.space.names() == structure_space(problem).names()
    assert result.n_rejected == 0 and np.isfinite(result.history[0]["cost"])


def test_a_slew_of_fixed_duration_tunes_under_jit(problem):
    # Without log_T in the space the reference stays concrete inside the jitted step: the cost
    # reads its fixed joint move then, instead of tracing it.
    space = structure_space(problem, tune_duration=False)
    for gradient in ("forward", "reverse"):
        result = tuning.tune(problem, space, iterations=2, progress=False, gradient=gradient)
        assert result.n_simulations == 2 and result.n_rejected == 0
        assert float(result.reference.duration) == float(problem.reference.duration)
        assert result.history[1]["cost"] < result.history[0]["cost"]


# ---------------------------------------------------------------------------------------
# Gradients of the tuning cost with respect to the new parameters.


def _check_gradient(problem, names, *, h=1e-4, rtol=1e-4, flat=(), small=()):
    """jax.grad of the tuning cost in the structure's space against central differences."""
    space = structure_space(problem)
    all_names = space.names()
    theta = space.initial()

    def cost(th):
        controller, reference = space.unflatten(th)
        return tuning.evaluate(problem, controller, None, reference).cost

    value_and_grad = _compiled(jax.value_and_grad(cost), theta)
    c0, g = value_and_grad(theta)
    g = np.asarray(g)
    assert np.isfinite(float(c0)) and np.all(np.isfinite(g))
    scale = np.max(np.abs(g))
    for name in names:
        i = all_names.index(name)
        step = jnp.zeros_like(theta).at[i].set(h)
        fd = (float(value_and_grad(theta + step)[0]) - float(value_and_grad(theta - step)[0])) / (2 * h)
        if name in flat:  # the cost does not see it: both are (numerically) zero
            assert abs(fd) <= 1e-9 * scale and abs(g[i]) <= 1e-9 * scale, (name, g[i], fd)
        elif name in small:  # a weak dependence: it agrees to the differences' round-off
            assert g[i] == pytest.approx(fd, rel=rtol, abs=1e-8 * scale), name
        else:
            assert abs(g[i]) > 1e-8 * scale, name
            assert g[i] == pytest.approx(fd, rel=rtol), name
    return dict(zip(all_names, g))


def test_cost_gradient_wrt_duration_and_modal_gains_matches_central_differences():
    # One compiled gradient for both: the partial structure's space holds the slew's
    # duration T (the reference path every structure shares) and the PZT channels' gains.
    problem = slew_problem("partial", "quintic", t_final=T_SHORT, duration_s=D_SHORT)
    names = ["log_T", "log_lam_a1", "log_lam_a2", "log_k_a1", "log_k_a2", "log_rate_a1", "log_rate_a2"]
    # Mode 1's switching is saturated nearly all along (|s| / eps >> 1, tanh = +-1 to the bit):
    # its switching rate is flat to round-off.
    g = _check_gradient(problem, [*names, "log_lam_theta"], flat=("log_rate_a1",), small=("log_rate_a2",))
    assert g["log_T"] != 0.0


def test_lqr_cost_gradient_wrt_its_weights_matches_central_differences():
    problem = slew_problem("lqr", "quintic", t_final=T_SHORT, duration_s=D_SHORT)
    space = structure_space(problem)
    n_x, n_in = problem.model.n_states, problem.model.n_inputs
    assert space.names()[: n_x + n_in] == [f"log_q_{i}" for i in range(n_x)] + ["log_r_theta", "log_r_a1", "log_r_a2"]
    # The tie recomputes K from the weights: a changed weight changes the law.
    c0, _ = space.unflatten(space.initial())
    c1, _ = space.unflatten(space.initial().at[0].add(1.0))
    assert not np.allclose(np.asarray(c0.K), np.asarray(c1.K))
    np.testing.assert_allclose(np.asarray(c0.K), np.asarray(problem.controller.K), rtol=1e-9, atol=1e-12)
    # The weights whose gradient is well above the differences' round-off (|g| > 1e-4).
    _check_gradient(problem, ["log_q_0", "log_q_1", "log_q_3", "log_q_4", "log_r_theta", "log_T"], h=1e-4)


def test_structure_space_bounds_the_collocated_hub_and_searches_the_duration(problem):
    space = structure_space(problem)
    names = space.names()
    assert names == ["log_lam_theta", "log_k_theta", "log_rate_theta", "log_T"]
    m = np.asarray(problem.model.M)
    ratio = m[0, 0] * np.linalg.inv(m)[0, 0]  # M_00 / (its Schur complement)
    assert hub_inertia_ratio(problem.model) == pytest.approx(ratio, rel=1e-9)
    assert 100.0 < ratio < 140.0
    limit = hub_rate_limit(problem)
    assert limit == pytest.approx(0.25 * jf.RK4_STABILITY_LIMIT / problem.dt / ratio, rel=1e-12)
    assert limit < problem.rate_limit()
    for name in ("log_lam_theta", "log_rate_theta"):
        assert space.hi[names.index(name)] == pytest.approx(math.log(limit), rel=1e-12)
    i = names.index("log_T")
    # The slew must end within the horizon: the duration's upper bound is at most t_final.
    bounds = (DURATION_BOUNDS[0], min(DURATION_BOUNDS[1], problem.t_final))
    np.testing.assert_allclose([space.lo[i], space.hi[i]], np.log(bounds), rtol=1e-12)
    np.testing.assert_array_equal(space.initial(), space.flatten())  # the start is inside the box
    _, reference = space.unflatten(space.initial().at[i].set(math.log(0.5)))
    assert float(reference.duration) == pytest.approx(0.5)
    # The PZT channels of the partial structure keep the problem's own rate limit.
    partial = structure_space(problem.replace(controller=build_structure("partial", problem.model, dt=problem.dt)))
    pn = partial.names()
    assert partial.hi[pn.index("log_lam_theta")] == pytest.approx(math.log(limit), rel=1e-12)
    assert partial.hi[pn.index("log_lam_a1")] == pytest.approx(math.log(problem.rate_limit()), rel=1e-12)
    assert "log_T" not in structure_space(problem, tune_duration=False).names()


# ---------------------------------------------------------------------------------------
# controller.json.


def _structure_case(name, model, problem):
    """A controller of ``name`` away from its defaults, and a reference to write with it."""
    y = problem.reference.stop
    if name == "decoupled":
        gains = jf.SMCGains.create([9.0, 11.0, 12.0], [8.0, 0.2, 0.03], [0.01, 2e-4, 3e-5])
        return jf.DecoupledSMC.build(model, gains), build_reference("zvd", model, y, 0.6)
    if name == "joint":
        return jf.JointLinearisedSMC.build(model, jf.SMCGains.create(7.0, 3.0, 0.05), "sign"), jf.Setpoint(y)
    if name == "collocated":
        return jf.CollocatedSMC.build(model, jf.SMCGains.create(4.0, 3.0, 0.6)), build_reference(
            "quintic", model, y, 0.7
        )
    if name == "partial":
        gains = jf.SMCGains.create([4.0, 30.0, 60.0], [3.0, 2e-3, 1e-3], [0.6, 2e-5, 1e-5])
        return jf.PartialSMC.build(model, gains, "sat"), build_reference("zv", model, y, 0.9)
    base = jf.LQR.build(model)
    ctrl = base.with_weights(base.log_q + 0.5, base.log_r - 0.3)
    return ctrl, jf.QuinticSlew.create(y, 0.6, t0=0.05)


def _law_command(law, record, t, x, reference):
    """u of the exported law matrices (the module docstring of tuning.export)."""
    x = np.asarray(x)
    r, r_dot, r_ddot = (np.asarray(a) for a in reference(jnp.asarray(t)))
    if record["structure"] == "lqr":
        K, ff, L = np.asarray(law["K"]), np.asarray(law["feedforward"]), law["length_m"]
        n_q = x.shape[0] // 2
        x_ref = np.zeros_like(x)
        x_ref[0], x_ref[n_q] = r[0] / L, r_dot[0] / L
        u_ff = np.zeros(K.shape[0])
        u_ff[0] = ff @ np.array([r_ddot[0], r_dot[0]])
        return u_ff - K @ (x - x_ref)
    C_e, C_r, F, G = (np.asarray(law[k]) for k in ("C_e", "C_r", "F", "G"))
    n = C_e.shape[0]
    gains = jf.SMCGains.create(*(record["gains"][k] for k in ("lam", "k", "eps")))
    e, e_dot = C_e @ x - r[:n], C_r @ x - r_dot[:n]
    v, _ = jf.control_law(gains, jnp.asarray(e), jnp.asarray(e_dot), record["switching"], jnp.asarray(r_ddot[:n]))
    return F @ x + G @ np.asarray(v)


@pytest.mark.parametrize("name", STRUCTURES)
def test_controller_json_round_trip(name, model, problem, tmp_path):
    ctrl, ref = _structure_case(name, model, problem)
    p = problem.replace(controller=ctrl, reference=ref)
    path = tmp_path / "controller.json"
    write_controller(path, p)
    record = json.loads(path.read_text())
    assert record["structure"] == name
    assert record["state_order"] == ["theta", "a_1", "a_2", "theta_dot", "a_1_dot", "a_2_dot"]
    loaded = read_controller(path)
    assert type(loaded.controller) is type(ctrl)
    assert loaded.structure == name
    assert (loaded.dt, loaded.t_final) == (float(p.dt), float(p.t_final))
    assert loaded.u_limit_V == tuple(p.limits.tolist())
    np.testing.assert_allclose(np.asarray(loaded.model.A), np.asarray(model.A), rtol=1e-12)
    for a, b in zip(jax.tree_util.tree_leaves(loaded.controller), jax.tree_util.tree_leaves(ctrl)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert getattr(loaded.controller, "switching", None) == getattr(ctrl, "switching", None)
    # The reference: the same r, r', r'' before, during and after the slew.
    assert type(loaded.reference) is type(ref)
    for t in (0.0, 0.04, 0.3, 0.61, 0.9, 1.4):
        for a, b in zip(loaded.reference(jnp.asarray(t)), ref(jnp.asarray(t))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)
    # The rebuilt controller, and the exported law matrices, give the same command.
    law = {k: np.asarray(v) if isinstance(v, list) else v for k, v in record["law"].items()}
    for k, v in law_matrices(ctrl, model).items():
        np.testing.assert_allclose(law[k], v, rtol=1e-15)
    for seed, t in [(10, 0.02), (11, T_MID), (12, 0.65), (13, 1.2)]:
        x = _state(model, seed)
        u, aux = ctrl(jnp.asarray(t), x, ref)
        u_back, aux_back = loaded.controller(jnp.asarray(t), x, loaded.reference)
        np.testing.assert_allclose(np.asarray(u_back), np.asarray(u), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(np.asarray(aux_back), np.asarray(aux), rtol=1e-12, atol=1e-14)
        u_law = _law_command(law, record, t, x, ref)
        np.testing.assert_allclose(u_law, np.asarray(u), rtol=1e-9, atol=1e-12 * np.max(np.abs(np.asarray(u))))
    if name in ("collocated", "partial"):  # the joint's law reads the hub angle and rate only
        n_q = model.n_states // 2
        hub = np.zeros(model.n_states, bool)
        hub[[0, n_q]] = True
        assert np.all(law["C_e"][0, ~hub] == 0.0) and np.all(law["C_r"][0, ~hub] == 0.0)
        assert np.all(law["F"][0, ~hub] == 0.0) and np.all(law["F"][1:] == 0.0)


# ---------------------------------------------------------------------------------------
# The commands.


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["tune", "--controller", "nope"], "nope"),
        (["tune", "--reference", "ramp"], "ramp"),
        (["simulate", "--controller", "{missing}"], "{missing}"),
        (["simulate", "--controller", "{wrong}"], "expected format"),
        (["compare", "--rows", "collocated:ramp"], "'ramp'"),
        (["compare", "--rows", "pid:quintic"], "'pid'"),
        (["montecarlo", "--controller", "{wrong}", "--gains", "{missing}"], "not both"),
    ],
)
def test_commands_refuse_bad_input_before_writing(argv, needle, tmp_path, capsys):
    missing = tmp_path / "no_such_controller.json"
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"format": "something/else"}))
    out = tmp_path / "out"
    fill = {"{missing}": str(missing), "{wrong}": str(wrong)}
    argv = [fill.get(a, a) for a in argv]
    assert _cli([*argv, "--out", out]) == 2
    err = capsys.readouterr().err
    assert fill.get(needle, needle) in err
    assert not out.exists()


def test_simulate_and_montecarlo_run_a_controller_json(sim, tmp_path, capsys):
    p, path, traj = sim
    out = tmp_path / "sim"
    assert _cli(["simulate", "--controller", path, "--out", out]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "response.png").stat().st_size > 0
    assert (out / "trajectory.npz").exists()
    m = jf.trajectory_metrics(traj)
    assert summary["structure"] == "collocated"
    assert summary["t_final"] == T_SIM and summary["dt"] == float(p.dt)
    assert summary["slew_time_s"] == pytest.approx(float(m.slew_time_s), rel=1e-9)
    assert summary["max_tip_m"] == pytest.approx(float(m.max_tip_m), rel=1e-9)
    passed = jf.Spec().resolved(p.limits, T_SIM).passed(m, T_SIM)
    assert summary["passed"] is bool(passed)

    out2 = tmp_path / "mc"
    argv = ["montecarlo", "--controller", path, "--samples", "8", "--out", out2, "--no-progress"]
    assert _cli(argv) == 0
    mc = json.loads((out2 / "summary.json").read_text())
    assert {"pass_rate", "slew_time_p50_s", "slew_time_p95_s"} <= set(mc)
    assert mc["n_samples"] == 8 and 0.0 <= mc["pass_rate"] <= 1.0
    assert (mc["t_final"], mc["dt"]) == (T_SIM, float(p.dt))  # the file's horizon and step
    assert mc["controller"] == "CollocatedSMC"
    # Its nominal plant runs the file's controller and reference (RunningMetrics: within a step).
    assert abs(mc["nominal"]["slew_time_s"] - summary["slew_time_s"]) <= float(p.dt) * (1 + 1e-9)
    assert mc["nominal"]["max_tip_m"] == pytest.approx(summary["max_tip_m"], rel=1e-9)
    p50, p95 = mc["slew_time_p50_s"], mc["slew_time_p95_s"]
    if p50 is not None and p95 is not None:
        assert 0.0 < p50 <= p95 <= T_SIM
    capsys.readouterr()


def test_a_job_reuses_a_built_model_and_monte_carlo_takes_the_tuned_reference(problem, model):
    from tuning.montecarlo import monte_carlo
    from tuning.sampling import sample

    again = slew_problem("partial", "zv", model=model, t_final=T_SHORT, duration_s=D_SHORT)
    assert again.model is model
    with pytest.raises(ValueError, match="give params or model, not both"):
        slew_problem("collocated", "quintic", model=model, params=jf.LinkParams.paper())
    p = problem.replace(t_final=1.0)
    samples = sample(jax.random.key(3), 2)
    slower = jf.QuinticSlew.create(p.reference.stop, 0.9)
    base = monte_carlo(p.controller, samples, p, progress=False)
    moved = monte_carlo(p.controller, samples, p, reference=slower, progress=False)
    # The reference given is the one simulated: a 0.9 s slew ends later than the 0.8 s one.
    assert moved.nominal["slew_time_s"] > base.nominal["slew_time_s"] + 0.05
