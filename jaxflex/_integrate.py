"""Closed-loop simulation: fixed-step RK4 in ``lax.scan`` (paper §5, DESIGN.md item 12).

The controller (decoupling + SMC) is continuous-time and is evaluated at every RK4
stage. The controller sees the state through the nominal model it was built on; the
state itself evolves with the plant's matrices, which may differ (Monte Carlo):

    u = F x + G v(x),   u_applied = clip(u, -u_limit, u_limit),   x' = A_p x + B_p u_applied

Explicit RK4 is stable while dt * |mu| stays below about 2.78 for every eigenvalue mu of
the linearised closed loop; a smoothed switch adds a rate k/eps per channel. Outside of
tracing, ``simulate`` refuses a step size beyond that limit and says which one to use.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._controller import SWITCHING, SMCGains, control_law
from ._decoupling import Decoupling
from ._model import Model
from ._validation import check_positive, check_shape, fmt, is_concrete

RK4_STABILITY_LIMIT = 2.78
"""Largest dt * |mu| jaxflex accepts (RK4's real-axis stability boundary is 2.785)."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A simulated closed-loop response, stored every ``save_every`` steps.

    Attributes:
        t: times [s], shape (n_saved,).
        x: plant states [theta, a, theta', a'], shape (n_saved, n_states).
        y: plant outputs [L theta (m), phi_i(L) a_i (m)], shape (n_saved, n_outputs).
        u: commanded voltages [u_m, u_p^1, ...] [V], shape (n_saved, n_inputs).
        u_applied: voltages after the ``u_limit`` saturation [V].
        s: sliding surfaces [output unit / s], shape (n_saved, n_outputs).
    """

    t: jax.Array
    x: jax.Array
    y: jax.Array
    u: jax.Array
    u_applied: jax.Array
    s: jax.Array


def _matvec(m, x):
    # A plain dot: under vmap it becomes one (n, k) x (k, B) matrix product per stage, which
    # is 5-9x faster per trajectory-step at B >= 128 than a multiply-and-reduce (that one is
    # ~20% faster for a single unbatched trajectory, but batches are what sweeps and Monte
    # Carlo run).
    return m @ x


def _controller(ctrl, gains, y_ref, switching, x):
    """(u, s) of the decoupled SMC at state x, seen through the nominal model."""
    P, G = ctrl  # P = [C; C A; F] of the nominal model, G = D^-1
    n = G.shape[0]
    z = _matvec(P, x)
    e, e_dot, fx = z[:n] - y_ref, z[n : 2 * n], z[2 * n :]
    v, s = control_law(gains, e, e_dot, switching)
    return fx + _matvec(G, v), s


def _run(ctrl, plant_ab, plant_c, gains, y_ref, x0, u_limit, dt, *, n_steps, save_every, switching, unroll):
    A_p, B_p = plant_ab

    def rhs(x):
        u, _ = _controller(ctrl, gains, y_ref, switching, x)
        return _matvec(A_p, x) + _matvec(B_p, jnp.clip(u, -u_limit, u_limit))

    def rk4(x):
        k1 = rhs(x)
        k2 = rhs(x + 0.5 * dt * k1)
        k3 = rhs(x + 0.5 * dt * k2)
        k4 = rhs(x + dt * k3)
        return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def step(x, _):
        x = rk4(x)
        return x, x

    if save_every == 1:  # one flat loop: a nested scan of length 1 costs ~2x per step
        _, xs = jax.lax.scan(step, x0, None, length=n_steps, unroll=unroll)
    else:

        def block(x, _):
            x, _ = jax.lax.scan(lambda x, _: (rk4(x), None), x, None, length=save_every, unroll=unroll)
            return x, x

        _, xs = jax.lax.scan(block, x0, None, length=n_steps // save_every)
    xs = jnp.concatenate([x0[None, :], xs], axis=0)
    u, s = jax.vmap(lambda x: _controller(ctrl, gains, y_ref, switching, x))(xs)
    t = jnp.arange(xs.shape[0], dtype=xs.dtype) * (dt * save_every)
    y = xs @ plant_c.T
    return Trajectory(t=t, x=xs, y=y, u=u, u_applied=jnp.clip(u, -u_limit[None, :], u_limit[None, :]), s=s)


_run_jit = jax.jit(_run, static_argnames=("n_steps", "save_every", "switching", "unroll"))


def closed_loop_jacobian(
    model: Model, decoupling: Decoupling, gains: SMCGains, switching: str = "tanh", plant: Model | None = None
) -> jax.Array:
    """Jacobian of the closed-loop right-hand side at s = 0 (without saturation).

    sigma'(0) = 1 for ``tanh``, ``sat`` and ``smooth``, so each channel adds the rate k/eps;
    for ``sign`` the switching term is left out (it has no finite slope).
    """
    plant = model if plant is None else plant
    C, CA = model.C, model.C @ model.A
    lam = gains.lam[:, None]
    dv_dx = -lam * CA
    if switching != "sign":
        dv_dx = dv_dx - (gains.k / gains.eps)[:, None] * (lam * C + CA)
    return plant.A + plant.B @ (decoupling.F + decoupling.G @ dv_dx)


def max_stable_dt(
    model: Model,
    decoupling: Decoupling,
    gains: SMCGains,
    switching: str = "tanh",
    plant: Model | None = None,
    u_limit: Any = None,
) -> float:
    """Largest RK4 step [s] that ``simulate`` accepts for these gains (concrete values only).

    The bound is RK4_STABILITY_LIMIT / max|mu| over the eigenvalues mu of the linearised
    closed loop, the rates lambda_i and k_i/eps_i, and, when a finite ``u_limit`` can
    saturate the inputs, the eigenvalues of the open-loop plant (which then take over).
    """
    plant = model if plant is None else plant
    jac = np.asarray(closed_loop_jacobian(model, decoupling, gains, switching, plant), dtype=float)
    rates = [np.max(np.abs(np.linalg.eigvals(jac)))]
    if u_limit is not None and np.any(np.isfinite(np.asarray(u_limit, dtype=float))):
        rates.append(np.max(np.abs(np.linalg.eigvals(np.asarray(plant.A, dtype=float)))))
    lam = np.asarray(gains.lam, dtype=float)
    rates.append(lam.max())
    if switching != "sign":
        rates.append(np.max(np.asarray(gains.k, dtype=float) / np.asarray(gains.eps, dtype=float)))
    return float(RK4_STABILITY_LIMIT / max(rates))


def _check_step_size(model, decoupling, gains, switching, plant, dt, u_limit):
    limit = max_stable_dt(model, decoupling, gains, switching, plant, u_limit)
    if dt <= limit * (1 + 1e-12):
        return
    fastest = RK4_STABILITY_LIMIT / limit
    reason = f"the fastest closed-loop rate is {fastest:.4g} 1/s"
    remedy = "a larger gains.eps or smaller gains"
    if u_limit is not None and np.any(np.isfinite(np.asarray(u_limit, dtype=float))):
        open_loop = np.max(np.abs(np.linalg.eigvals(np.asarray(plant.A, dtype=float))))
        if open_loop >= 0.999 * fastest:
            reason = (
                f"the open-loop plant's fastest mode is {open_loop:.4g} rad/s, which governs while u_limit "
                "saturates the inputs"
            )
            remedy = "no u_limit"
    if switching != "sign":
        rate = np.asarray(gains.k, dtype=float) / np.asarray(gains.eps, dtype=float)
        i = int(np.argmax(rate))
        if rate[i] >= 0.999 * fastest:
            reason = (
                f"channel {i} switches at the rate k/eps = {fmt(gains.k[i])}/{fmt(gains.eps[i])} = {rate[i]:.4g} 1/s, "
                f"so k*dt/eps = {rate[i] * dt:.3g}"
            )
            remedy = "a larger gains.eps"
    raise ValueError(
        f"dt = {dt:g} s is beyond RK4's stability limit: {reason}, and dt times that rate must stay "
        f"below {RK4_STABILITY_LIMIT}. Use dt <= {limit:.4g} s (or {remedy})."
    )


def simulate(
    model: Model,
    decoupling: Decoupling,
    gains: SMCGains,
    y_ref: Any,
    *,
    t_final: float,
    dt: float,
    switching: str = "tanh",
    x0: Any = None,
    plant: Model | None = None,
    u_limit: Any = None,
    save_every: int = 1,
    unroll: int = 1,
) -> Trajectory:
    """Simulate the decoupled SMC closed loop with fixed-step RK4.

    Args:
        model: the nominal model the controller is built on.
        decoupling: ``decouple(model)``.
        gains: ``SMCGains`` with one entry per channel.
        y_ref: constant set-point in output units, shape (n_outputs,): [L * theta_d (m of tip
            arc), modal tip displacements (m)] (DESIGN.md item 10).
        t_final: horizon [s], a multiple of ``dt`` (static: it sets the number of steps).
        dt: RK4 step [s].
        switching: ``"sign"`` (the paper), ``"tanh"`` (default), ``"sat"`` or ``"smooth"``.
        x0: initial state [theta, a, theta', a'] (default: at rest, zero).
        plant: the true plant, when it differs from ``model`` (same sizes).
        u_limit: saturation of the applied voltages [V], scalar or per input (default: none).
        save_every: store every n-th step; must divide the number of steps.
        unroll: steps per scan iteration handed to ``lax.scan`` (a performance knob).

    Returns:
        A ``Trajectory`` with ``1 + t_final / (dt * save_every)`` samples, t = 0 first.

    Works under ``jit``, ``vmap`` (over gains, y_ref, x0, plant, u_limit) and ``grad``
    (with respect to them and, through ``build_model``, to the physical parameters).

    Example:
        >>> model = build_model(LinkParams.paper())
        >>> traj = simulate(model, decouple(model), SMCGains.paper(),
        ...                 jnp.array([1.1 * jnp.pi / 4, 0.0, 0.0]), t_final=2.0, dt=1e-4)
    """
    if switching not in SWITCHING:
        raise ValueError(f"switching must be one of {SWITCHING}, got {switching!r}")
    if any(d != 1 for d in decoupling.relative_degree):
        raise ValueError(
            f"the sliding surfaces s = lambda e + e' need relative degree 1 on every output, "
            f"got {decoupling.relative_degree}"
        )
    for name, value in (("t_final", t_final), ("dt", dt)):
        if isinstance(value, jax.core.Tracer):
            raise ValueError(f"{name} must be a concrete float (it fixes the number of steps), not a traced value")
        check_positive(name, value)
    t_final, dt = float(t_final), float(dt)
    ratio = t_final / dt
    n_steps = round(ratio)
    if n_steps < 1 or abs(ratio - n_steps) > 1e-6 * max(1.0, ratio):
        raise ValueError(f"t_final = {t_final:g} s must be a positive multiple of dt = {dt:g} s (ratio {ratio:.6g})")
    if not isinstance(save_every, (int, np.integer)) or save_every < 1 or n_steps % save_every:
        raise ValueError(f"save_every must be a positive integer dividing the {n_steps} steps, got {save_every!r}")
    if not isinstance(unroll, (int, np.integer)) or unroll < 1:
        raise ValueError(f"unroll must be a positive integer, got {unroll!r}")

    plant = model if plant is None else plant
    n_out, n_in, n_x = model.n_outputs, model.n_inputs, model.n_states
    for name, other in (("plant.A", plant.A.shape), ("plant.B", plant.B.shape)):
        ref = model.A.shape if name == "plant.A" else model.B.shape
        if other != ref:
            raise ValueError(f"{name} must have the nominal model's shape {ref}, got {other}")
    check_shape("decoupling.F", decoupling.F, (n_in, n_x))
    gains.validate(n_out)
    dtype = jnp.result_type(model.A)
    y_ref = jnp.asarray(y_ref, dtype=dtype)
    check_shape("y_ref", y_ref, (n_out,))
    x0 = jnp.zeros(n_x, dtype) if x0 is None else jnp.asarray(x0, dtype=dtype)
    check_shape("x0", x0, (n_x,))
    if u_limit is None:
        u_limit = jnp.full(n_in, jnp.inf, dtype)
    else:
        u_limit = jnp.broadcast_to(jnp.asarray(u_limit, dtype=dtype), (n_in,)) if np.ndim(u_limit) == 0 else u_limit
        u_limit = jnp.asarray(u_limit, dtype=dtype)
        check_shape("u_limit", u_limit, (n_in,))
    if is_concrete(y_ref, x0, u_limit):
        for name, value in (("y_ref", y_ref), ("x0", x0)):
            if not np.all(np.isfinite(np.asarray(value))):
                raise ValueError(f"{name} must be finite, got {fmt(value)}")
        check_positive("u_limit", np.where(np.isinf(np.asarray(u_limit)), 1.0, np.asarray(u_limit)))
    if is_concrete(model, decoupling, gains, plant):
        if not np.all(np.isfinite(np.asarray(plant.A))) or not np.all(np.isfinite(np.asarray(decoupling.F))):
            raise ValueError("the model or the decoupling holds non-finite values: check the parameters")
        _check_step_size(model, decoupling, gains, switching, plant, dt, u_limit)

    gains = jax.tree_util.tree_map(lambda g: jnp.asarray(g, dtype=dtype), gains)
    ctrl = (jnp.concatenate([model.C, model.C @ model.A, decoupling.F], axis=0), decoupling.G)
    return _run_jit(
        ctrl,
        (plant.A, plant.B),
        plant.C,
        gains,
        y_ref,
        x0,
        u_limit,
        jnp.asarray(dt, dtype=dtype),
        n_steps=n_steps,
        save_every=int(save_every),
        switching=switching,
        unroll=int(unroll),
    )
