"""Rest-to-rest slews: the minimum-jerk (quintic) profile, and its input-shaped version.

A set-point asks for the whole slew at t = 0 and leaves the sliding surface to shape the
motion; a slew reference says how to get there, and its acceleration r'' is the
feedforward the SMC laws add (``control_law``'s ``y_ref_ddot``).

``QuinticSlew`` moves every output from ``start`` to ``stop`` along the minimum-jerk
polynomial, r = start + (stop - start) s(tau), with tau = clip((t - t0) / T, 0, 1) and

    s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5,   s' = 30 tau^2 (1 - tau)^2,
    s'' = 60 tau (1 - tau) (1 - 2 tau),

so r, r' and r'' are continuous, r' = r'' = 0 at both ends, and the peak acceleration is
(10 / sqrt(3)) (stop - start) / T^2.

``ShapedSlew`` convolves a base reference with the impulses of a zero-vibration shaper
tuned to one mode (natural frequency omega, damping ratio xi):

    K = exp(-xi pi / sqrt(1 - xi^2)),   omega_d = omega sqrt(1 - xi^2),   dT = pi / omega_d
    ZV:  A = [1, K] / (1 + K)            at t_j = [0, dT]
    ZVD: A = [1, 2K, K^2] / (1 + K)^2    at t_j = [0, dT, 2 dT]
    r(t) = sum_j A_j base(t - t_j)        (and likewise r', r'')

The shaped command leaves no residual vibration of that mode (ZV) and, for ZVD, also
none to first order in an error of omega, at the price of dT (ZV) or 2 dT (ZVD) of delay.
Every parameter but the shaper's kind is an array leaf, so durations, frequencies and
damping ratios can be batched with ``vmap`` and differentiated.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_range, check_shape, fmt, is_concrete
from ._base import Reference
from ._setpoint import Setpoint

SHAPER_KINDS = ("zv", "zvd")
"""Input shapers ``ShapedSlew`` implements: zero vibration, and zero vibration and derivative."""

REFERENCE_KINDS = ("step", "quintic", *SHAPER_KINDS)
"""Kinds ``slew_reference`` builds: a set-point, a quintic slew, a ZV- or ZVD-shaped quintic slew."""


def _check_finite(name: str, value: Any) -> None:
    if not np.all(np.isfinite(np.asarray(value, dtype=float))):
        raise ValueError(f"{name} must be finite, got {fmt(value)}")


def _check_positive(name: str, value: Any, unit: str) -> None:
    arr = np.asarray(value, dtype=float)
    if np.any(np.isnan(arr) | (arr <= 0)):
        raise ValueError(f"{name} must be > 0 [{unit}], got {fmt(value)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite [{unit}], got {fmt(value)}")


def _check_kind(kind: Any, valid: tuple[str, ...]) -> None:
    if not isinstance(kind, str) or kind not in valid:
        raise ValueError(f"kind must be one of {valid}, got {kind!r}")


def _float_dtype(*values: Any) -> Any:
    # A Python float is weakly typed: float32 inputs stay float32, integers become the default float.
    return jnp.result_type(float, *(jnp.asarray(v) for v in values))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class QuinticSlew(Reference):
    """Minimum-jerk rest-to-rest slew of every output from ``start`` to ``stop``.

    r(t) = start + (stop - start) s(tau), s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5,
    tau = clip((t - t0) / duration, 0, 1); r' and r'' are the analytic derivatives (zero
    before ``t0`` and after ``t0 + duration``).

    Attributes:
        start: the outputs at rest before the slew [m]: [L theta (tip arc), phi_i(L) a_i
            (modal tip displacements)], shape (n_outputs,).
        stop: the outputs at rest after the slew [m], shape (n_outputs,) (the modal entries
            are normally 0, as in ``start``).
        duration: the slew's duration T [s], a scalar (> 0).
        t0: when the slew starts [s], a scalar.

    Build it with ``QuinticSlew.create(stop, duration)``.

    Example:
        >>> ref = QuinticSlew.create(jnp.array([1.1 * jnp.pi / 4, 0.0, 0.0]), 0.2)  # 45 degrees in 0.2 s
    """

    start: jax.Array
    stop: jax.Array
    duration: jax.Array
    t0: jax.Array

    @classmethod
    def create(cls, stop: Any, duration: Any, start: Any = None, t0: Any = 0.0, dtype: Any = None) -> QuinticSlew:
        """The slew from ``start`` (default: zeros like ``stop``) to ``stop`` in ``duration`` [s] from ``t0`` [s].

        The parameters broadcast to a common shape; leading batch axes (``stop`` of shape
        (n_sets, n_outputs), ``duration`` or ``t0`` of shape (n_sets,)) give a batch of slews
        for ``jax.vmap``. Concrete values are checked here: finite, with ``duration`` > 0.
        """
        dtype = dtype or _float_dtype(stop, duration, t0, *(() if start is None else (start,)))
        stop = jnp.asarray(stop, dtype=dtype)
        if stop.ndim < 1:
            raise ValueError(f"stop must have shape (n_outputs,), got shape {stop.shape}")
        start = jnp.zeros_like(stop) if start is None else jnp.asarray(start, dtype=dtype)
        duration, t0 = jnp.asarray(duration, dtype=dtype), jnp.asarray(t0, dtype=dtype)
        try:
            outputs = jnp.broadcast_shapes(stop.shape, start.shape)
            if outputs[-1:] != stop.shape[-1:]:
                raise ValueError
        except ValueError:
            message = f"start must broadcast to the shape of stop, {stop.shape}, got shape {start.shape}"
            raise ValueError(message) from None
        try:
            batch = jnp.broadcast_shapes(outputs[:-1], duration.shape, t0.shape)
        except ValueError:
            raise ValueError(
                f"the batch axes of stop and start {outputs[:-1]}, duration {duration.shape} and t0 {t0.shape} "
                "do not broadcast"
            ) from None
        outputs = (*batch, outputs[-1])
        ref = cls(
            start=jnp.broadcast_to(start, outputs),
            stop=jnp.broadcast_to(stop, outputs),
            duration=jnp.broadcast_to(duration, batch),
            t0=jnp.broadcast_to(t0, batch),
        )
        ref._check_values()
        return ref

    def _check_values(self) -> None:
        if is_concrete(self):
            _check_finite("start", self.start)
            _check_finite("stop", self.stop)
            _check_positive("duration", self.duration, "s")
            _check_finite("t0", self.t0)

    def validate(self, n_outputs: int) -> None:
        check_shape("start", self.start, (n_outputs,))
        check_shape("stop", self.stop, (n_outputs,))
        check_shape("duration", self.duration, ())
        check_shape("t0", self.t0, ())
        self._check_values()

    @property
    def end_time(self) -> jax.Array:
        """t0 + duration [s]: when the outputs come to rest at ``stop``."""
        return self.t0 + self.duration

    def __call__(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        T = self.duration
        # Double where: a duration <= 0 (rejected by validate, but possible under a trace)
        # gives a step at t0 instead of a division by zero whose NaN would reach every gradient.
        positive = T > 0
        T_safe = jnp.where(positive, T, jnp.ones_like(T))
        tau = jnp.where(positive, (t - self.t0) / T_safe, jnp.where(t >= self.t0, 1.0, 0.0))
        # Clipping holds the outputs at rest outside the slew: s' and s'' vanish at tau = 0
        # and 1, so no branch is needed, and the clip's zero gradient there is the true one.
        tau = jnp.clip(tau, 0.0, 1.0)
        one_minus = 1.0 - tau
        s = tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))
        s_dot = 30.0 * (tau * one_minus) ** 2
        s_ddot = 60.0 * tau * one_minus * (1.0 - 2.0 * tau)
        inv_T = 1.0 / T_safe
        delta = self.stop - self.start
        return self.start + delta * s, delta * (s_dot * inv_T), delta * (s_ddot * inv_T**2)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ShapedSlew(Reference):
    """A base reference convolved with a ZV or ZVD input shaper tuned to one mode.

    r(t) = sum_j A_j base(t - t_j), and likewise r' and r'', with the impulses of
    ``impulses()`` (see the module's docstring): the command is delayed by
    ``shaper_duration`` and leaves no residual vibration of the mode (omega, xi).

    Attributes:
        base: the reference to shape, normally a ``QuinticSlew`` (any ``Reference``).
        omega: the mode's natural frequency [rad/s], a scalar (> 0).
        xi: the mode's damping ratio [-], a scalar in [0, 1).
        kind: "zv" (two impulses) or "zvd" (three; robust to an error of omega), static.

    Build it with ``ShapedSlew.create(base, omega, xi, kind)``.

    Example:
        >>> slew = QuinticSlew.create(jnp.array([1.1 * jnp.pi / 4, 0.0, 0.0]), 0.1)
        >>> ref = ShapedSlew.create(slew, model.omega[0], 0.01, kind="zvd")
    """

    base: Reference
    omega: jax.Array
    xi: jax.Array
    kind: str = dataclasses.field(default="zv", metadata=dict(static=True))

    @classmethod
    def create(cls, base: Reference, omega: Any, xi: Any, kind: str = "zv") -> ShapedSlew:
        """``base`` shaped for the mode (``omega`` [rad/s], ``xi``) by a ``kind`` ("zv" | "zvd") shaper.

        ``omega`` and ``xi`` take the floating dtype of ``base``'s leaves and broadcast to a
        common shape (leading axes: a batch for ``jax.vmap``, with a base batched alike).
        Concrete values are checked here: omega > 0, 0 <= xi < 1.
        """
        _check_kind(kind, SHAPER_KINDS)
        if not isinstance(base, Reference):
            raise TypeError(f"base must be a jaxflex.Reference (e.g. a QuinticSlew), got {type(base).__name__}")
        dtype = _float_dtype(omega, xi, *jax.tree_util.tree_leaves(base))
        omega, xi = jnp.asarray(omega, dtype=dtype), jnp.asarray(xi, dtype=dtype)
        try:
            batch = jnp.broadcast_shapes(omega.shape, xi.shape)
        except ValueError:
            raise ValueError(f"omega (shape {omega.shape}) and xi (shape {xi.shape}) do not broadcast") from None
        ref = cls(base=base, omega=jnp.broadcast_to(omega, batch), xi=jnp.broadcast_to(xi, batch), kind=kind)
        ref._check_values()
        return ref

    def _check_values(self) -> None:
        if is_concrete(self.omega, self.xi):
            _check_positive("omega", self.omega, "rad/s")
            check_range("xi", self.xi, 0.0, 1.0, hi_open=True)

    def validate(self, n_outputs: int) -> None:
        _check_kind(self.kind, SHAPER_KINDS)
        check_shape("omega", self.omega, ())
        check_shape("xi", self.xi, ())
        self._check_values()
        self.base.validate(n_outputs)

    @property
    def n_impulses(self) -> int:
        """2 for ZV, 3 for ZVD."""
        return 2 if self.kind == "zv" else 3

    def half_period(self) -> jax.Array:
        """dT = pi / omega_d [s], half the damped period: the spacing of the impulses."""
        return jnp.pi / (self.omega * jnp.sqrt(1.0 - self.xi**2))

    def impulses(self) -> tuple[jax.Array, jax.Array]:
        """(amplitudes A_j [-], which sum to 1; times t_j [s]), each of shape (n_impulses,)."""
        K = jnp.exp(-self.xi * jnp.pi / jnp.sqrt(1.0 - self.xi**2))
        one = jnp.ones_like(K)
        if self.kind == "zv":
            amplitudes = jnp.stack([one, K]) / (1.0 + K)
        else:
            amplitudes = jnp.stack([one, 2.0 * K, K**2]) / (1.0 + K) ** 2
        times = jnp.arange(self.n_impulses, dtype=amplitudes.dtype) * self.half_period()
        return amplitudes, times

    @property
    def shaper_duration(self) -> jax.Array:
        """The delay the shaper adds [s]: (n_impulses - 1) dT."""
        return (self.n_impulses - 1) * self.half_period()

    @property
    def end_time(self) -> jax.Array | None:
        """When the shaped reference comes to rest [s]: the base's ``end_time`` plus ``shaper_duration``
        (``None`` if the base's end is not known)."""
        end = getattr(self.base, "end_time", None)
        return None if end is None else end + self.shaper_duration

    def __call__(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        amplitudes, times = self.impulses()
        # Two or three impulses: a Python sum traces each shifted base once, no vmap needed.
        shifted = [self.base(t - times[j]) for j in range(self.n_impulses)]
        return tuple(sum(amplitudes[j] * values[i] for j, values in enumerate(shifted)) for i in range(3))


def slew_reference(kind: str, stop: Any, duration: Any = None, omega: Any = None, xi: Any = None) -> Reference:
    """A reference of one of ``REFERENCE_KINDS`` from rest at 0 to ``stop`` [m], shape (n_outputs,).

    "step": ``Setpoint(stop)`` (``duration``, ``omega`` and ``xi`` are not used);
    "quintic": ``QuinticSlew.create(stop, duration)``; "zv" / "zvd": that slew shaped by
    ``ShapedSlew.create(slew, omega, xi, kind)`` for the mode at ``omega`` [rad/s] with
    damping ratio ``xi``.

    Example:
        >>> ref = slew_reference("zvd", jnp.array([1.1 * jnp.pi / 4, 0.0, 0.0]), 0.1, model.omega[0], 0.01)
    """
    _check_kind(kind, REFERENCE_KINDS)
    if kind == "step":
        return Setpoint(jnp.asarray(stop, dtype=_float_dtype(stop)))
    if duration is None:
        raise ValueError(f"duration [s] is required for kind {kind!r}")
    slew = QuinticSlew.create(stop, duration)
    if kind == "quintic":
        return slew
    for name, value in (("omega", omega), ("xi", xi)):
        if value is None:
            raise ValueError(f"{name} is required for kind {kind!r}")
    return ShapedSlew.create(slew, omega, xi, kind)
