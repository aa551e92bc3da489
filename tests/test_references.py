"""Slew references: the quintic profile's boundary conditions and derivatives, the input
shaper's impulses and the residual vibration it removes, transformations, validation, and
a closed loop tracking a slew."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
from jaxflex.references import REFERENCE_KINDS, QuinticSlew, Setpoint, ShapedSlew, slew_reference

L = 1.1
STOP = jnp.array([L * jnp.pi / 4, 0.0, 0.0])  # 45 degrees of joint, no modal displacement
OMEGA, XI = 84.86, 0.01  # the paper link's first mode [rad/s], its damping ratio


def evaluate(ref, ts):
    """(r, r', r'') of ``ref`` on the times ``ts``, each of shape (len(ts), n_outputs)."""
    return jax.vmap(ref)(jnp.asarray(ts))


def general_slew():
    """A slew with a non-zero start on every output and a delayed start."""
    return QuinticSlew.create(jnp.array([0.9, -0.02, 0.01]), 0.2, start=jnp.array([0.1, 0.03, -0.01]), t0=0.05)


def test_quintic_boundary_conditions():
    ref = general_slew()
    t0, t1 = 0.05, 0.25
    assert float(ref.end_time) == pytest.approx(t1, rel=1e-15)
    for t, expected in ((t0, ref.start), (t1, ref.stop)):
        r, r_dot, r_ddot = ref(jnp.asarray(t))
        np.testing.assert_allclose(r, expected, rtol=0, atol=1e-15)
        np.testing.assert_allclose(r_dot, 0.0, atol=1e-15)
        np.testing.assert_allclose(r_ddot, 0.0, atol=1e-15)
    # At rest before and after the slew.
    for ts, expected in ((np.array([-1.0, 0.0, 0.02, t0]), ref.start), (np.array([t1, 0.3, 10.0]), ref.stop)):
        r, r_dot, r_ddot = evaluate(ref, ts)
        np.testing.assert_allclose(r, np.broadcast_to(expected, r.shape), atol=1e-15)
        np.testing.assert_array_equal(r_dot, 0.0)
        np.testing.assert_array_equal(r_ddot, 0.0)
    # r'' is continuous: on a fine grid across both ends, neighbouring samples differ by at
    # most the peak jerk 60 |delta| / T^3 times the spacing.
    ts = np.linspace(0.0, 0.3, 30001)
    _, _, r_ddot = evaluate(ref, ts)
    max_jerk = 60.0 * np.abs(np.asarray(ref.stop - ref.start)) / 0.2**3
    jumps = np.max(np.abs(np.diff(np.asarray(r_ddot), axis=0)), axis=0)
    assert np.all(jumps <= max_jerk * (ts[1] - ts[0]) * (1 + 1e-9))


def shaped(kind="zv"):
    return ShapedSlew.create(general_slew(), OMEGA, XI, kind)


@pytest.mark.parametrize("make", [general_slew, shaped, lambda: shaped("zvd")], ids=["quintic", "zv", "zvd"])
def test_analytic_derivatives_match_autodiff(make):
    ref = make()
    for t in (0.06, 0.1, 0.1537, 0.2, 0.24, 0.27, 0.31):
        t = jnp.asarray(t)
        _, r_dot, r_ddot = ref(t)
        np.testing.assert_allclose(jax.jacfwd(lambda s: ref(s)[0])(t), r_dot, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(jax.jacfwd(lambda s: ref(s)[1])(t), r_ddot, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(jax.grad(lambda s: ref(s)[0][0])(t), r_dot[0], rtol=1e-12, atol=1e-12)


def test_quintic_peak_acceleration():
    T = 0.2
    ref = QuinticSlew.create(STOP, T)
    delta = float(STOP[0])
    peak = 10.0 / np.sqrt(3.0) * delta / T**2  # 5.7735 delta / T^2
    tau_star = (3.0 - np.sqrt(3.0)) / 6.0  # where s''' = 0
    _, _, r_ddot = ref(jnp.asarray(tau_star * T))
    assert float(r_ddot[0]) == pytest.approx(peak, rel=1e-13)
    _, r_dot, r_ddot = evaluate(ref, np.linspace(0.0, T, 20001))
    assert float(jnp.max(jnp.abs(r_ddot[:, 0]))) == pytest.approx(peak, rel=1e-7)
    assert float(jnp.max(r_dot[:, 0])) == pytest.approx(15.0 / 8.0 * delta / T, rel=1e-12)  # s'(1/2) = 15/8


# Times away from every kink of r'' (t - t_j = t0 or t0 + T), so central differences hold.
GRAD_TIMES = np.linspace(0.0, 0.4, 97) + 1.234e-4


def objective(p, kind):
    """A scalar of r, r' and r'' on a time grid, as a function of (T, t0, omega, xi)."""
    T, t0, omega, xi = p
    base = QuinticSlew.create(STOP, T, t0=t0)
    ref = base if kind == "quintic" else ShapedSlew.create(base, omega, xi, kind)
    r, r_dot, r_ddot = evaluate(ref, GRAD_TIMES)
    return jnp.sum(r[:, 0]) + 0.1 * jnp.sum(r_dot[:, 0]) + 1e-3 * jnp.sum(r_ddot[:, 0])


@pytest.mark.parametrize("kind", ["quintic", "zv", "zvd"])
def test_gradients_match_central_differences(kind):
    p = jnp.array([0.1234567, 0.0113, OMEGA, 0.05])
    grad = np.asarray(jax.jit(jax.grad(objective), static_argnums=1)(p, kind))
    h = np.array([1e-6, 1e-6, 1e-4, 1e-5])
    f = jax.jit(objective, static_argnums=1)
    fd = np.array([(f(p.at[i].add(h[i]), kind) - f(p.at[i].add(-h[i]), kind)) / (2 * h[i]) for i in range(4)])
    assert np.all(np.isfinite(grad))
    if kind == "quintic":
        np.testing.assert_array_equal(grad[2:], 0.0)  # no shaper: omega and xi play no part
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9 * np.max(np.abs(fd)))


def test_gradients_finite_where_tau_is_clipped():
    def r_sum(T, t0, t):
        return sum(jnp.sum(v) for v in QuinticSlew.create(STOP, T, t0=t0)(t))

    g = jax.grad(r_sum, argnums=(0, 1))
    # At t0 and t0 + T (tau = 0 and 1 exactly: r'' has a kink there, either one-sided
    # derivative will do) and before and after the slew, where the outputs are held at rest.
    for t in (-0.1, 0.0, 0.1, 0.2, 1.0):
        grads = np.asarray(g(jnp.asarray(0.1), jnp.asarray(0.0), jnp.asarray(t)))
        assert np.all(np.isfinite(grads)), (t, grads)
        if t not in (0.0, 0.1):
            np.testing.assert_array_equal(grads, 0.0)
    # A duration of 0 (rejected by validate, possible under a trace) gives a step, not NaN.
    grads = np.asarray(g(jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.05)))
    assert np.all(np.isfinite(grads))
    shaped_sum = jax.grad(lambda w: jnp.sum(ShapedSlew.create(QuinticSlew.create(STOP, 0.1), w, XI)(0.0)[0]))
    assert np.isfinite(float(shaped_sum(jnp.asarray(OMEGA))))


@pytest.mark.parametrize("kind", ["zv", "zvd"])
@pytest.mark.parametrize("xi", [0.0, 0.01, 0.3])
def test_shaped_slew_impulses_and_end(kind, xi):
    base = QuinticSlew.create(STOP, 0.1, t0=0.02)
    ref = ShapedSlew.create(base, OMEGA, xi, kind)
    amplitudes, times = ref.impulses()
    n = 2 if kind == "zv" else 3
    assert amplitudes.shape == times.shape == (n,)
    assert float(jnp.sum(amplitudes)) == pytest.approx(1.0, rel=1e-15)
    K = np.exp(-xi * np.pi / np.sqrt(1 - xi**2))
    expected = [1.0, K] if kind == "zv" else [1.0, 2 * K, K**2]
    np.testing.assert_allclose(amplitudes, np.array(expected) / np.sum(expected), rtol=1e-14)
    dT = np.pi / (OMEGA * np.sqrt(1 - xi**2))
    np.testing.assert_allclose(times, dT * np.arange(n), rtol=1e-14)
    assert float(ref.shaper_duration) == pytest.approx((n - 1) * dT, rel=1e-14)
    end = float(ref.end_time)
    assert end == pytest.approx(0.12 + (n - 1) * dT, rel=1e-14)
    # At rest at stop from end_time on, still moving just before it.
    r, r_dot, r_ddot = evaluate(ref, np.array([end, end + 0.01, end + 1.0]))
    np.testing.assert_allclose(r, np.broadcast_to(STOP, r.shape), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(r_dot, 0.0, atol=1e-14)
    np.testing.assert_allclose(r_ddot, 0.0, atol=1e-12)
    assert float(ref(jnp.asarray(end - 1e-3))[1][0]) > 1e-4
    # Before the base starts, at rest at start.
    r, r_dot, _ = evaluate(ref, np.array([0.0, 0.02]))
    np.testing.assert_array_equal(r, 0.0)
    np.testing.assert_array_equal(r_dot, 0.0)


def residual_vibration(ref, omega, xi, *, t_final=0.35, dt=1e-4):
    """Free-vibration amplitude at t_final of x'' + 2 xi omega x' + omega^2 x = -r_1''(t), from
    rest (fixed-step RK4, numpy); the reference has ended well before t_final."""
    n = round(t_final / dt)
    acc = np.asarray(evaluate(ref, np.arange(2 * n + 1) * (dt / 2))[2][:, 0])

    def f(x, a):
        return np.array([x[1], -2 * xi * omega * x[1] - omega**2 * x[0] - a])

    x = np.zeros(2)
    for i in range(n):
        a0, a_half, a1 = acc[2 * i], acc[2 * i + 1], acc[2 * i + 2]
        k1 = f(x, a0)
        k2 = f(x + 0.5 * dt * k1, a_half)
        k3 = f(x + 0.5 * dt * k2, a_half)
        k4 = f(x + dt * k3, a1)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    omega_d = omega * np.sqrt(1 - xi**2)
    return float(np.hypot(x[0], (x[1] + xi * omega * x[0]) / omega_d))


def test_shaper_suppresses_residual_vibration():
    # T = 0.1 s against the mode's period 2 pi / omega = 0.074 s: the unshaped slew rings.
    base = QuinticSlew.create(STOP, 0.1)
    zv = ShapedSlew.create(base, OMEGA, XI, "zv")
    zvd = ShapedSlew.create(base, OMEGA, XI, "zvd")
    assert max(float(zv.end_time), float(zvd.end_time)) < 0.2  # every reference ends well before t_final
    unshaped = residual_vibration(base, OMEGA, XI)
    assert unshaped > 0.05 * float(STOP[0])  # a real ringing to suppress
    # Tuned to the mode: ZV cancels the residual vibration (up to the integration error).
    assert unshaped / residual_vibration(zv, OMEGA, XI) >= 1e3
    assert unshaped / residual_vibration(zvd, OMEGA, XI) >= 1e3
    # The true mode 5% stiffer than the shaper assumes: ZV degrades, ZVD stays much smaller.
    omega_true = 1.05 * OMEGA
    unshaped_off = residual_vibration(base, omega_true, XI)
    zv_off = residual_vibration(zv, omega_true, XI)
    zvd_off = residual_vibration(zvd, omega_true, XI)
    assert unshaped_off / zv_off >= 5.0
    assert zvd_off < zv_off / 5.0
    assert unshaped_off / zvd_off >= 20.0


BATCH_DURATIONS = jnp.array([0.05, 0.1, 0.2])
BATCH_OMEGAS = jnp.array([70.0, OMEGA, 100.0])
BATCH_TIMES = jnp.linspace(-0.05, 0.4, 41)


def evaluate_kind(T, omega, kind):
    base = QuinticSlew.create(STOP, T, t0=0.01)
    ref = base if kind == "quintic" else ShapedSlew.create(base, omega, XI, kind)
    return evaluate(ref, BATCH_TIMES)


@pytest.mark.parametrize("kind", ["quintic", "zv", "zvd"])
def test_jit_and_vmap_match_unbatched(kind):
    # Equal to rounding: XLA may fuse the batched and the unbatched programs differently.
    single = jax.jit(evaluate_kind, static_argnums=2)
    batched = jax.jit(jax.vmap(evaluate_kind, in_axes=(0, 0, None)), static_argnums=2)(
        BATCH_DURATIONS, BATCH_OMEGAS, kind
    )
    for i, (T, w) in enumerate(zip(BATCH_DURATIONS, BATCH_OMEGAS)):
        for got, want in zip(batched, single(T, w, kind)):
            np.testing.assert_allclose(got[i], want, rtol=1e-12, atol=1e-12)
    eager = evaluate_kind(BATCH_DURATIONS[1], BATCH_OMEGAS[1], kind)
    for got, want in zip(single(BATCH_DURATIONS[1], BATCH_OMEGAS[1], kind), eager):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_vmap_over_a_batch_built_eagerly():
    durations, omegas, ts = BATCH_DURATIONS, BATCH_OMEGAS, BATCH_TIMES
    # Leading axes on the leaves (create broadcasts the rest), then mapped over.
    refs = QuinticSlew.create(jnp.stack([STOP, 2 * STOP, -STOP]), durations)
    batched = jax.vmap(lambda ref: evaluate(ref, ts))(refs)
    shaped_batch = jax.vmap(lambda ref: evaluate(ref, ts))(ShapedSlew.create(refs, omegas, XI, "zvd"))
    for i, (stop, T, w) in enumerate(zip((STOP, 2 * STOP, -STOP), durations, omegas)):
        one = QuinticSlew.create(stop, T)
        for got, want in zip(batched, evaluate(one, ts)):
            np.testing.assert_allclose(got[i], want, rtol=1e-12, atol=1e-12)
        for got, want in zip(shaped_batch, evaluate(ShapedSlew.create(one, w, XI, "zvd"), ts)):
            np.testing.assert_allclose(got[i], want, rtol=1e-12, atol=1e-12)


def base_ok():
    return QuinticSlew.create(STOP, 0.1)


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: QuinticSlew.create(STOP, -1.0), r"duration must be > 0 \[s\], got -1"),
        (lambda: QuinticSlew.create(STOP, 0.0), r"duration must be > 0 \[s\], got 0"),
        (lambda: QuinticSlew.create(STOP, np.inf), r"duration must be finite \[s\], got inf"),
        (lambda: QuinticSlew.create(STOP, 0.1, t0=np.nan), r"t0 must be finite, got nan"),
        (lambda: QuinticSlew.create(STOP.at[0].set(np.inf), 0.1), r"stop must be finite, got \[inf, 0, 0\]"),
        (lambda: QuinticSlew.create(1.0, 0.1), r"stop must have shape \(n_outputs,\), got shape \(\)"),
        (
            lambda: QuinticSlew.create(STOP, 0.1, start=jnp.zeros(2)),
            r"start must broadcast to the shape of stop, \(3,\), got shape \(2,\)",
        ),
        (lambda: base_ok().validate(2), r"start must have shape \(2,\), got shape \(3,\)"),
        (
            lambda: QuinticSlew.create(STOP, jnp.array([0.1, 0.2])).validate(3),
            r"start must have shape \(3,\), got shape \(2, 3\)",
        ),
        (
            lambda: QuinticSlew(STOP, STOP, jnp.array([0.1, 0.2]), jnp.asarray(0.0)).validate(3),
            r"duration must have shape \(\)",
        ),
        (lambda: QuinticSlew.create(jnp.zeros((2, 3)), jnp.ones(3)), r"duration \(3,\) and t0 \(\) do not broadcast"),
        (lambda: ShapedSlew.create(base_ok(), 0.0, XI), r"omega must be > 0 \[rad/s\], got 0"),
        (lambda: ShapedSlew.create(base_ok(), -84.0, XI), r"omega must be > 0 \[rad/s\], got -84"),
        (lambda: ShapedSlew.create(base_ok(), OMEGA, 1.0), r"xi must lie in \[0, 1\), got 1"),
        (lambda: ShapedSlew.create(base_ok(), OMEGA, 1.5), r"xi must lie in \[0, 1\), got 1.5"),
        (lambda: ShapedSlew.create(base_ok(), OMEGA, -0.1), r"xi must lie in \[0, 1\), got -0.1"),
        (lambda: ShapedSlew.create(base_ok(), OMEGA, XI, "zvdd"), r"kind must be one of \('zv', 'zvd'\), got 'zvdd'"),
        (lambda: ShapedSlew(base_ok(), jnp.asarray(OMEGA), jnp.asarray(XI), "ei").validate(3), r"got 'ei'"),
        (lambda: ShapedSlew.create(QuinticSlew.create(STOP, -2.0), OMEGA, XI), r"duration must be > 0 \[s\], got -2"),
        (
            lambda: ShapedSlew(QuinticSlew(STOP, STOP, jnp.asarray(-2.0), jnp.asarray(0.0)), OMEGA, XI).validate(3),
            r"duration must be > 0 \[s\], got -2",
        ),
        (
            lambda: slew_reference("ramp", STOP, 0.1),
            r"kind must be one of \('step', 'quintic', 'zv', 'zvd'\), got 'ramp'",
        ),
        (lambda: slew_reference("quintic", STOP), r"duration \[s\] is required for kind 'quintic'"),
        (lambda: slew_reference("zvd", STOP, 0.1, xi=XI), r"omega is required for kind 'zvd'"),
    ],
)
def test_validation_errors(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_slew_reference_kinds():
    assert REFERENCE_KINDS == ("step", "quintic", "zv", "zvd")
    refs = {kind: slew_reference(kind, STOP, 0.1, OMEGA, XI) for kind in REFERENCE_KINDS}
    assert type(refs["step"]) is Setpoint
    np.testing.assert_array_equal(refs["step"].y, STOP)
    assert type(refs["quintic"]) is QuinticSlew and float(refs["quintic"].duration) == 0.1
    for kind in ("zv", "zvd"):
        ref = refs[kind]
        assert type(ref) is ShapedSlew and ref.kind == kind and type(ref.base) is QuinticSlew
        assert float(ref.omega) == OMEGA and float(ref.xi) == XI
    for kind, ref in refs.items():
        ref.validate(3)
        np.testing.assert_allclose(ref(jnp.asarray(1.0))[0], STOP, atol=1e-15, err_msg=kind)


@pytest.fixture(scope="module")
def closed_loop():
    model = jf.build_model(jf.LinkParams.paper())
    return model, jf.JointLinearisedSMC.build(model)


def test_simulate_tracks_slews(closed_loop):
    model, ctrl = closed_loop
    base = QuinticSlew.create(STOP, 0.1)
    zv = ShapedSlew.create(base, model.omega[0], XI, "zv")
    tip = {}
    for name, ref in (("quintic", base), ("zv", zv)):
        traj = jf.simulate(model, ctrl, ref, t_final=0.5, dt=1e-3)
        np.testing.assert_allclose(traj.r, evaluate(ref, traj.t)[0], rtol=1e-14, atol=1e-15)
        # The feedforward r'' makes the linearised joint follow the slew from rest (up to RK4's error).
        assert float(jnp.max(jnp.abs(traj.y[:, 0] - traj.r[:, 0]))) < 1e-5, name
        assert float(traj.y[-1, 0]) == pytest.approx(L * np.pi / 4, abs=1e-5)
        tip[name] = float(jnp.max(jnp.abs(traj.y[traj.t >= 0.3, 1])))  # the first mode's ringing after the slews
    # The modes run free under this law: the ZV slew leaves the first mode nearly at rest.
    assert tip["quintic"] > 0.05
    assert tip["quintic"] / tip["zv"] >= 20.0


def test_simulate_rejects_a_reference_of_the_wrong_size(closed_loop):
    model, ctrl = closed_loop
    with pytest.raises(ValueError, match=r"start must have shape \(3,\), got shape \(2,\)"):
        jf.simulate(model, ctrl, QuinticSlew.create(STOP[:2], 0.1), t_final=0.01, dt=1e-3)
