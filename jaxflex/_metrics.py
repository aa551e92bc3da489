"""Performance measures of a closed-loop response and the pass criteria (pure JAX).

``Metrics`` is the one record every report of jaxflex quotes: peak commanded voltage per
input, joint settle time, slew time (joint settled and tip deflection inside its band),
peak modal tip contribution, peak tip deflection, final error and the step at which the
loop diverged. ``trajectory_metrics`` measures it on a stored ``Trajectory``
(resolution ``dt * every``); ``jaxflex.RunningMetrics`` measures the same quantities in
the integrator's carry at every step, without storing the response. ``Spec`` holds the
pass criteria, shared by the tuning cost (its smooth pass margin) and Monte Carlo (its
pass/fail count).

The joint error is measured against the reference, e(t) = y_1(t) - r_1(t), and the
settling band is ``tol`` times the slew |r_1(inf) - y_1(0)| (the joint move asked for).
The tip deflection is w(L, t) = sum_i phi_i(L) a_i(t), the sum of the modal outputs; the
slew is done once the joint is inside the band about its final target r_1(inf) (not the
moving reference: a slew is done when the link has arrived) and |w(L)| <= ``tip_tol_m``
(0.1 mm by default) from then on; the slew time is the last time either condition fails.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._trajectory import Trajectory
from ._validation import check_numeric, check_shape, fmt, is_concrete, tracing


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Metrics:
    """Scalar measures of one closed-loop response (a batch has a leading axis on every field).

    Attributes:
        peak_voltage_V: max_t |u_i(t)| of the commanded voltages [V], shape (n_inputs,).
        settle_time_s: last time [s] the joint is outside the settling band (0: never;
            ``inf``: still outside at the horizon).
        max_modal_tip_m: max_t |phi_i(L) a_i(t)|, the peak modal contributions to the tip
            [m], shape (n_modes,).
        slew_time_s: last time [s] the joint is outside the settling band about its final
            target r_1(inf) (``jaxflex.references.final_value``) or the tip
            deflection |w(L)| = |sum_i phi_i(L) a_i| exceeds the tip band (0: never; ``inf``:
            the slew is not done at the horizon).
        max_tip_m: max_t |w(L, t)|, the peak tip deflection [m].
        final_error_m: y(T) - r(T) per output [m], shape (n_outputs,).
        diverged_step: the RK4 step at which the state or an output became non-finite or
            exceeded ``explode_m`` (-1: it did not), int32.
    """

    peak_voltage_V: jax.Array
    settle_time_s: jax.Array
    max_modal_tip_m: jax.Array
    slew_time_s: jax.Array
    max_tip_m: jax.Array
    final_error_m: jax.Array
    diverged_step: jax.Array

    @property
    def diverged(self) -> jax.Array:
        return self.diverged_step >= 0


def _compiled_outside_trace(fn: Callable) -> Callable:
    """``fn``, run as one compiled program per set of shapes when called on concrete values outside
    a trace (operation by operation, the first call of ``trajectory_metrics`` took 1.5 s on the CPU,
    compiled 0.27 s), and as itself under ``jit``, ``vmap`` or ``grad``: the same numbers either way.
    ``fn.jitted`` is the compiled form, ``fn.__wrapped__`` the plain one."""
    jitted = jax.jit(fn)
    signature = inspect.signature(fn)

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        bound = signature.bind(*args, **kwargs)  # every argument by position: one program per shapes
        bound.apply_defaults()
        # A list of samples is an array (not a pytree of scalars).
        args = tuple(jnp.asarray(a) if isinstance(a, (list, tuple)) else a for a in bound.args)
        if is_concrete(args) and not tracing():
            return jitted(*args)
        return fn(*args)

    wrapper.jitted = jitted
    return wrapper


@_compiled_outside_trace
def peak_voltage(traj: Trajectory) -> jax.Array:
    """max_t |u_i(t)| of the commanded voltages [V], shape (n_inputs,)."""
    return jnp.max(jnp.abs(traj.u), axis=-2)


@_compiled_outside_trace
def max_modal_tip(traj: Trajectory) -> jax.Array:
    """max_t |phi_i(L) a_i(t)|, the peak modal contributions to the tip [m], shape (n_modes,)."""
    return jnp.max(jnp.abs(traj.y[..., 1:]), axis=-2)


@_compiled_outside_trace
def tip_deflection(traj: Trajectory) -> jax.Array:
    """w(L, t) = sum_i phi_i(L) a_i(t), the tip deflection [m] at every sample."""
    return jnp.sum(traj.y[..., 1:], axis=-1)


@_compiled_outside_trace
def final_error(traj: Trajectory) -> jax.Array:
    """y(t_final) - r(t_final) per output, in output units (m)."""
    return traj.y[..., -1, :] - traj.r[..., -1, :]


def slew_target(traj: Trajectory) -> jax.Array:
    """r(inf) per output [m]: where the reference comes to rest (``Trajectory.r_final``; a hand-built
    trajectory without it: the reference at the last sample)."""
    return traj.r[..., -1, :] if traj.r_final is None else traj.r_final


@_compiled_outside_trace
def slew(traj: Trajectory) -> jax.Array:
    """The joint move asked for, r_1(inf) - y_1(0) [m of tip arc]."""
    return slew_target(traj)[..., 0] - traj.y[..., 0, 0]


@_compiled_outside_trace
def settle_time(t: jax.Array, y: jax.Array, target: jax.Array, tol: float = 0.01, scale: Any = None) -> jax.Array:
    """Last time [s] at which ``y`` is outside ``tol * |scale|`` of ``target``.

    ``target`` is a constant or one value per sample (a moving reference); ``scale``
    defaults to ``target``. 0 if ``y`` never leaves the band; ``inf`` if it is still
    outside at the last sample (it did not settle within the horizon). ``y`` has shape
    (n_samples,).
    """
    scale = target if scale is None else scale
    # ~(inside) rather than (outside): a NaN sample counts as outside, never as settled.
    return _last_time(t, ~(jnp.abs(y - target) <= tol * jnp.abs(scale)))


@_compiled_outside_trace
def joint_settle_time(traj: Trajectory, tol: float = 0.01) -> jax.Array:
    """Settle time [s] of the joint: last time |y_1 - r_1(t)| > tol * |slew|."""
    return settle_time(traj.t, traj.y[:, 0], traj.r[:, 0], tol, slew(traj))


def _last_time(t: jax.Array, outside: jax.Array) -> jax.Array:
    """Last sample time where ``outside`` holds: 0 if never, ``inf`` at the last sample."""
    idx = jnp.arange(outside.shape[-1])
    last = jnp.max(jnp.where(outside, idx, -1))
    t_last = t[jnp.clip(last, 0, outside.shape[-1] - 1)]
    return jnp.where(last < 0, 0.0, jnp.where(last == outside.shape[-1] - 1, jnp.inf, t_last))


@_compiled_outside_trace
def slew_time(traj: Trajectory, tol: float = 0.01, tip_tol_m: float = 1e-4) -> jax.Array:
    """Slew time [s]: last time the joint is outside ``tol`` of the slew about its final target
    r_1(inf), or |w(L)| > ``tip_tol_m`` (``inf``: not done within the horizon)."""
    outside = ~(jnp.abs(traj.y[:, 0] - slew_target(traj)[0]) <= tol * jnp.abs(slew(traj)))  # NaN: outside
    outside |= ~(jnp.abs(tip_deflection(traj)) <= tip_tol_m)
    return _last_time(traj.t, outside)


@_compiled_outside_trace
def reaching_time(t: jax.Array, s: jax.Array, band: jax.Array) -> jax.Array:
    """First time [s] at which |s| <= band (``inf`` if never), for s of shape (n_samples,).

    With ``sign`` switching in a discrete-time loop, s settles in a band of width about
    k * dt instead of crossing zero exactly; pass that band (or eps for smooth switches).
    """
    inside = jnp.abs(s) <= band
    first = jnp.argmax(inside)
    return jnp.where(jnp.any(inside), t[first], jnp.inf)


@_compiled_outside_trace
def trajectory_metrics(
    traj: Trajectory, tol: float = 0.01, explode_m: float = math.inf, every: int = 1, tip_tol_m: float = 1e-4
) -> Metrics:
    """``Metrics`` of a stored trajectory (``every``: steps per stored sample, for ``diverged_step``;
    ``tol``: the joint's settling band, a fraction of the slew; ``tip_tol_m``: the tip band [m]).

    Pure JAX (jit, vmap); called on concrete arrays outside a trace it runs compiled, like every
    metric here (``_compiled_outside_trace``).
    """
    finite = jnp.all(jnp.isfinite(traj.x), axis=-1) & jnp.all(jnp.isfinite(traj.u), axis=-1)
    bad = ~finite | jnp.any(jnp.abs(traj.y) > explode_m, axis=-1)
    diverged_step = jnp.where(jnp.any(bad), jnp.argmax(bad) * every, -1).astype(jnp.int32)
    return Metrics(
        peak_voltage_V=peak_voltage(traj),
        settle_time_s=joint_settle_time(traj, tol),
        max_modal_tip_m=max_modal_tip(traj),
        slew_time_s=slew_time(traj, tol, tip_tol_m),
        max_tip_m=jnp.max(jnp.abs(tip_deflection(traj)), axis=-1),
        final_error_m=final_error(traj),
        diverged_step=diverged_step,
    )


@dataclasses.dataclass(frozen=True)
class Spec:
    """What a closed-loop response must achieve to pass.

    Attributes:
        u_limit_V: limit of each commanded voltage [V] per input [motor, pzt1, ...]
            (``None``: the problem's limits, by default motor 10 V, PZT 200 V).
        settle_time_s: latest allowed slew time [s]: the joint inside its band and, with
            ``tip_tol_m``, the tip deflection inside its band from then on (``None``: done
            within the horizon).
        max_modal_tip_m: largest allowed peak modal tip contribution |phi_i(L) a_i| [m],
            every mode (default 5 mm).
        settle_tol: the joint's settling band, a fraction of the slew (0.01 = 1 %).
        tip_tol_m: the tip band [m]: the slew is done once |w(L)| = |sum_i phi_i(L) a_i|
            stays below it (default 0.1 mm); ``None`` judges the joint alone (its settle time).
    """

    u_limit_V: Sequence[float] | None = None
    settle_time_s: float | None = None
    max_modal_tip_m: float = 5e-3
    settle_tol: float = 0.01
    tip_tol_m: float | None = 1e-4

    def __post_init__(self) -> None:
        """The criteria that need no problem, checked at construction (concrete values only;
        ``resolved`` checks the rest against the problem's inputs and horizon)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name, value in values.items():
            if value is not None:
                check_numeric(f"Spec.{name}", value)
        if not is_concrete(values):
            return
        if self.u_limit_V is not None:
            limits = np.asarray(self.u_limit_V, dtype=float)
            if limits.ndim > 1 or limits.size == 0 or not np.all(np.isfinite(limits) & (limits > 0)):
                raise ValueError(f"Spec.u_limit_V must be finite and > 0 per input [V], got {fmt(limits)}")
        if self.settle_time_s is not None:
            check_shape("Spec.settle_time_s", self.settle_time_s, ())
            if not (math.isfinite(self.settle_time_s) and self.settle_time_s > 0):
                raise ValueError(f"Spec.settle_time_s must be None or finite and > 0 [s], got {self.settle_time_s!r}")
        for name in ("max_modal_tip_m", "settle_tol", *(() if self.tip_tol_m is None else ("tip_tol_m",))):
            check_shape(f"Spec.{name}", values[name], ())
        if not (math.isfinite(self.max_modal_tip_m) and self.max_modal_tip_m > 0):
            raise ValueError(f"Spec.max_modal_tip_m must be finite and > 0 [m], got {self.max_modal_tip_m!r}")
        if not (0 < self.settle_tol <= 0.5):  # NaN: refused
            raise ValueError(f"Spec.settle_tol must lie in (0, 0.5] (a fraction of the slew), got {self.settle_tol!r}")
        if self.tip_tol_m is not None and not (math.isfinite(self.tip_tol_m) and self.tip_tol_m > 0):
            raise ValueError(f"Spec.tip_tol_m must be None or finite and > 0 [m], got {self.tip_tol_m!r}")

    def resolved(self, u_limit: Any, t_final: float) -> Spec:
        """This spec with ``u_limit_V`` filled in from ``u_limit`` (per input) and checked."""
        n_in = int(np.size(u_limit))
        limits = u_limit if self.u_limit_V is None else self.u_limit_V
        limits = np.asarray(limits, dtype=float)
        if limits.ndim and limits.shape not in ((1,), (n_in,)):
            raise ValueError(f"Spec.u_limit_V must hold one limit per input ({n_in}) [V], got {fmt(limits)}")
        limits = np.broadcast_to(limits, (n_in,))
        if not np.all(np.isfinite(limits)) or np.any(limits <= 0):
            raise ValueError(f"Spec.u_limit_V must be finite and > 0 per input, got {limits.tolist()}")
        if self.settle_time_s is not None and not (0 < self.settle_time_s <= t_final):
            raise ValueError(f"Spec.settle_time_s = {self.settle_time_s!r} must lie in (0, t_final = {t_final:g}] s")
        return dataclasses.replace(self, u_limit_V=tuple(float(v) for v in limits))

    def settle_max(self, t_final: float) -> float:
        return t_final if self.settle_time_s is None else float(self.settle_time_s)

    @property
    def recorder_tip_tol_m(self) -> float:
        """The tip band the metrics are measured with (0.1 mm when the spec ignores the tip)."""
        return 1e-4 if self.tip_tol_m is None else float(self.tip_tol_m)

    def done_time(self, m: Metrics) -> jax.Array:
        """The time [s] the spec judges: ``slew_time_s`` with a tip band, else ``settle_time_s``."""
        return m.settle_time_s if self.tip_tol_m is None else m.slew_time_s

    def passed(self, m: Metrics, t_final: float) -> jax.Array:
        """True where a response passes (works on batches; a diverged response fails)."""
        # Explicit broadcasts: a batch (leading axis) works under jax_numpy_rank_promotion="raise".
        limits = jnp.broadcast_to(jnp.asarray(self.u_limit_V, dtype=m.peak_voltage_V.dtype), m.peak_voltage_V.shape)
        ok = ~m.diverged
        ok &= jnp.all(m.peak_voltage_V <= limits, axis=-1)
        done = self.done_time(m)
        ok &= jnp.isfinite(done) & (done <= self.settle_max(t_final))
        ok &= jnp.all(m.max_modal_tip_m <= self.max_modal_tip_m, axis=-1)
        return ok

    def margin(self, m: Metrics, slew: Any) -> jax.Array:
        """Largest log-ratio of a criterion to its threshold (< 0: passes) [-], smooth in the response.

        The criteria: every peak commanded voltage within its limit, the joint inside the
        settling band at the horizon (|e_1(T)| <= settle_tol |slew|), with ``tip_tol_m`` the
        tip deflection inside its band at the horizon, every peak modal tip contribution
        below ``max_modal_tip_m``.
        """
        dtype = m.peak_voltage_V.dtype
        limits = jnp.broadcast_to(jnp.asarray(self.u_limit_V, dtype=dtype), m.peak_voltage_V.shape)
        e1 = jnp.abs(m.final_error_m[..., :1])
        # |slew| per response, (..., 1): a batch of slews pairs with the batch of errors.
        band = self.settle_tol * jnp.broadcast_to(jnp.abs(jnp.asarray(slew, dtype=dtype))[..., None], e1.shape)
        tiny = jnp.finfo(dtype).tiny
        margins = jnp.concatenate(
            [
                jnp.log(jnp.maximum(m.peak_voltage_V, tiny) / limits),
                jnp.log(jnp.maximum(e1, tiny) / band),
                jnp.log(jnp.maximum(m.max_modal_tip_m, tiny) / self.max_modal_tip_m),
                *(
                    []
                    if self.tip_tol_m is None
                    else [
                        jnp.log(
                            jnp.maximum(jnp.abs(jnp.sum(m.final_error_m[..., 1:], -1, keepdims=True)), tiny)
                            / self.tip_tol_m
                        )
                    ]
                ),
            ],
            axis=-1,
        )
        return jnp.max(margins, axis=-1)

    def to_dict(self) -> dict[str, Any]:
        return {
            "u_limit_V": None if self.u_limit_V is None else list(self.u_limit_V),
            "settle_time_s": self.settle_time_s,
            "max_modal_tip_m": self.max_modal_tip_m,
            "settle_tol": self.settle_tol,
            "tip_tol_m": self.tip_tol_m,
        }
