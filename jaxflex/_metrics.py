"""Performance measures of a ``Trajectory`` (pure JAX: jittable, vmappable).

These are the numbers every report of jaxflex quotes: peak commanded voltage per
input, settle time of the joint, reaching time of a sliding surface, peak modal tip
contribution and final error. They are measured on the stored samples, so their
resolution is ``dt * save_every``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._integrate import Trajectory


def peak_voltage(traj: Trajectory) -> jax.Array:
    """max_t |u_i(t)| of the commanded voltages [V], shape (n_inputs,)."""
    return jnp.max(jnp.abs(traj.u), axis=-2)


def max_modal_tip(traj: Trajectory) -> jax.Array:
    """max_t |phi_i(L) a_i(t)|, the peak modal contributions to the tip [m], shape (n_modes,)."""
    return jnp.max(jnp.abs(traj.y[..., 1:]), axis=-2)


def final_error(traj: Trajectory, y_ref: jax.Array) -> jax.Array:
    """y(t_final) - y_ref per output, in output units (m)."""
    return traj.y[..., -1, :] - y_ref


def settle_time(t: jax.Array, y: jax.Array, target: jax.Array, tol: float = 0.01) -> jax.Array:
    """Last time [s] at which ``y`` is outside ``tol * |target|`` of ``target``.

    0 if ``y`` never leaves the band; ``inf`` if it is still outside at the last sample
    (the response did not settle within the horizon). ``y`` has shape (n_samples,).
    """
    outside = jnp.abs(y - target) > tol * jnp.abs(target)
    idx = jnp.arange(y.shape[-1])
    last = jnp.max(jnp.where(outside, idx, -1))
    t_last = t[jnp.clip(last, 0, y.shape[-1] - 1)]
    return jnp.where(last < 0, 0.0, jnp.where(last == y.shape[-1] - 1, jnp.inf, t_last))


def joint_settle_time(traj: Trajectory, y_ref: jax.Array, tol: float = 0.01) -> jax.Array:
    """Settle time [s] of the joint output y_1 = L theta within ``tol`` of its set-point."""
    return settle_time(traj.t, traj.y[:, 0], y_ref[0], tol)


def reaching_time(t: jax.Array, s: jax.Array, band: jax.Array) -> jax.Array:
    """First time [s] at which |s| <= band (``inf`` if never), for s of shape (n_samples,).

    With ``sign`` switching in a discrete-time loop, s settles in a band of width about
    k * dt instead of crossing zero exactly; pass that band (or eps for smooth switches).
    """
    inside = jnp.abs(s) <= band
    first = jnp.argmax(inside)
    return jnp.where(jnp.any(inside), t[first], jnp.inf)
