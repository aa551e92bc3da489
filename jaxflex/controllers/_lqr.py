"""A linear-quadratic regulator around the reference, with rigid-body feedforward: a baseline
to compare the sliding mode laws of the paper (§4–5) with.

    u = u_ff(t) - K (x - x_ref(t)),     K = R^{-1} B^T P   (P: ``solve_care`` of the nominal A, B)

    x_ref = [r_1 / L, 0, ..., r_1' / L, 0, ...]      (joint from the tip-arc reference, modes at 0)
    u_ff  = [(J_r r_1'' / L + B_m r_1' / L) / k_m, 0, ..., 0]

with J_r = J_m + rho S L^3 / 3 (M[0, 0]), B_m = H[0, 0] and k_m = f[0, 0] of the nominal
model: the computed torque of the rigid link on the motor alone, the PZTs fed back only.
Q = diag(exp(log_q)) and R = diag(exp(log_r)); the default is Bryson's rule,
Q_ii = 1 / x_max,i^2 and R_jj = 1 / u_max,j^2 (``bryson_weights``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_range, check_shape, is_concrete
from ..plant import Model
from ._base import Controller
from ._riccati import lqr_gain

X_MAX_JOINT = (0.05, 0.5)
"""Bryson's x_max of the joint: theta [rad] (~3 degrees), theta' [rad/s]."""
X_MAX_MODE = (5e-4, 0.5)
"""Bryson's x_max of each modal coordinate: a_i [m] (1 mm of tip deflection with |phi_i(L)| = 2)
and a_i' [m/s] (~ omega a_i at the pinned-hub frequencies, 365 and 1322 rad/s)."""
U_MAX = (10.0, 200.0)
"""Bryson's u_max: the motor [V], each PZT [V] (the paper's saturation limits)."""

# |log| beyond this overflows exp in float64 (and Q, R are then not finite).
_LOG_BOUND = 700.0


def bryson_weights(model: Model, x_max: Any = None, u_max: Any = None) -> tuple[jax.Array, jax.Array]:
    """(log_q, log_r) of Bryson's rule, Q_ii = 1 / x_max,i^2 and R_jj = 1 / u_max,j^2.

    Args:
        model: the nominal ``Model`` (for the numbers of modes and inputs, and the dtype).
        x_max: acceptable excursion per state [theta (rad), a_i (m), theta' (rad/s), a_i' (m/s)],
            shape (n_states,) (default ``X_MAX_JOINT`` and ``X_MAX_MODE``: 0.05 rad, 0.5 mm,
            0.5 rad/s, 0.5 m/s).
        u_max: acceptable voltage per input [V], shape (n_inputs,) (default ``U_MAX``:
            10 V on the motor, 200 V on each PZT).

    The defaults are set by two limits of the paper's link. The motor drives a hub of small
    inertia, so weight on the rates makes a fast real pole: with the defaults the nominal closed
    loop's fastest pole is ~1.9e3 rad/s, inside RK4's limit at dt = 1e-3 s (2.78e3 rad/s), while
    a_i' ~ 5e-3 m/s or theta' ~ 0.1 rad/s put it beyond 1e4 rad/s. And a 45 degree set-point
    saturates the motor: theta ~ 0.01 rad overshoots it by ~40%, 0.05 rad by ~0.3%.
    """
    n_m, n_in = model.n_modes, model.n_inputs
    dtype = jnp.result_type(model.A)
    if x_max is None:
        x_max = [X_MAX_JOINT[0], *[X_MAX_MODE[0]] * n_m, X_MAX_JOINT[1], *[X_MAX_MODE[1]] * n_m]
    if u_max is None:
        u_max = [U_MAX[0], *[U_MAX[1]] * (n_in - 1)]
    x_max, u_max = jnp.asarray(x_max, dtype), jnp.asarray(u_max, dtype)
    check_shape("x_max", x_max, (model.n_states,))
    check_shape("u_max", u_max, (n_in,))
    if is_concrete(x_max, u_max):
        for name, v in (("x_max", x_max), ("u_max", u_max)):
            check_range(name, v, 0.0, np.inf, lo_open=True, hi_open=True)
    return -2.0 * jnp.log(x_max), -2.0 * jnp.log(u_max)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LQR(Controller):
    """LQR state feedback about the reference, with the rigid link's computed torque fed forward.

    Attributes:
        K: the gain R^{-1} B^T P, shape (n_inputs, n_states) [V per state unit].
        log_q: natural log of Q's diagonal, shape (n_states,).
        log_r: natural log of R's diagonal, shape (n_inputs,).
        A: the nominal model's state matrix the gain was designed on, (n_states, n_states).
        B: the nominal model's input matrix, (n_states, n_inputs).
        feedforward: [J_r, B_m] / (k_m L) [V s^2/m, V s/m]: u_m,ff = feedforward @ [r_1'', r_1'].
        length: beam length L [m] (theta_ref = r_1 / L).

    ``K`` is what the law uses; ``log_q`` and ``log_r`` record the weights it came from, and
    ``A``, ``B`` let ``with_weights`` recompute it. Gradients with respect to the weights
    flow through the Riccati solution, so differentiate through ``from_weights`` (or
    ``with_weights``), not with respect to ``log_q`` of a built controller, whose ``K`` is
    already fixed. ``aux`` is the state error x - x_ref, shape (n_states,).

    Example:
        >>> ctrl = LQR.build(model)  # Bryson's rule
        >>> cost = lambda lq: jnp.sum(jf.simulate(model, LQR.from_weights(model, lq, ctrl.log_r), ref,
        ...                                       t_final=0.3, dt=1e-3).y[:, 0] ** 2)
        >>> jax.grad(cost)(ctrl.log_q)
    """

    reference_at_t: ClassVar[bool] = True  # reads the reference at its own t only

    K: jax.Array
    log_q: jax.Array
    log_r: jax.Array
    A: jax.Array
    B: jax.Array
    feedforward: jax.Array
    length: jax.Array

    @classmethod
    def build(cls, model: Model, log_q: Any = None, log_r: Any = None) -> LQR:
        """The LQR of ``model`` with Q = diag(exp(log_q)), R = diag(exp(log_r)).

        Either weight left ``None`` takes Bryson's rule (``bryson_weights(model)``). Raises
        ``ValueError`` for weights of the wrong shape or not finite, and (concrete values)
        when the Riccati equation has no stabilising solution.
        """
        if not isinstance(model, Model):
            raise TypeError(f"model must be a jaxflex.Model (build_model), got {type(model).__name__}")
        default_q, default_r = bryson_weights(model)
        return cls.from_weights(model, default_q if log_q is None else log_q, default_r if log_r is None else log_r)

    @classmethod
    def from_weights(cls, model: Model, log_q: Any, log_r: Any) -> LQR:
        """The LQR of ``model`` for the weights ``log_q`` (n_states,) and ``log_r`` (n_inputs,).

        Pure JAX: under ``jit``, ``vmap`` and ``grad`` the gain K is a differentiable function
        of the weights (and of the model), so a cost of a simulation of the returned
        controller has gradients with respect to ``log_q`` and ``log_r``.
        """
        if not isinstance(model, Model):
            raise TypeError(f"model must be a jaxflex.Model (build_model), got {type(model).__name__}")
        dtype = jnp.result_type(model.A)
        log_q, log_r = jnp.asarray(log_q, dtype), jnp.asarray(log_r, dtype)
        _check_weights(log_q, log_r, model.n_states, model.n_inputs)
        K = lqr_gain(model.A, model.B, jnp.diag(jnp.exp(log_q)), jnp.diag(jnp.exp(log_r)))
        feedforward = jnp.stack([model.M[0, 0], model.H[0, 0]]) / (model.f[0, 0] * model.length)
        return cls(
            K=K,
            log_q=log_q,
            log_r=log_r,
            A=model.A,
            B=model.B,
            feedforward=feedforward,
            length=jnp.asarray(model.length, dtype),
        )

    def with_weights(self, log_q: Any = None, log_r: Any = None) -> LQR:
        """This controller with new weights (``None``: its own) and K recomputed from its A, B.

        Pure JAX like ``from_weights``; ``lambda c, r: (c.with_weights(), r)`` is the tie that
        makes a tuner searching ``controller.log_q`` or ``controller.log_r`` see the new gain.
        """
        log_q = self.log_q if log_q is None else jnp.asarray(log_q, jnp.result_type(self.A))
        log_r = self.log_r if log_r is None else jnp.asarray(log_r, jnp.result_type(self.A))
        _check_weights(log_q, log_r, self.A.shape[-1], self.B.shape[-1])
        K = lqr_gain(self.A, self.B, jnp.diag(jnp.exp(log_q)), jnp.diag(jnp.exp(log_r)))
        return dataclasses.replace(self, K=K, log_q=log_q, log_r=log_r)

    def replace(self, **changes: Any) -> LQR:
        return dataclasses.replace(self, **changes)

    def reference_state(self, t: jax.Array, reference: Any) -> tuple[jax.Array, jax.Array]:
        """(x_ref, u_ff) at time t: the joint's state from r_1 and its computed torque."""
        r, r_dot, r_ddot = reference(t)
        n_q = self.K.shape[-1] // 2
        zeros = jnp.zeros(n_q - 1, r.dtype)
        x_ref = jnp.concatenate([r[:1] / self.length, zeros, r_dot[:1] / self.length, zeros])
        u_m = self.feedforward[0] * r_ddot[:1] + self.feedforward[1] * r_dot[:1]
        u_ff = jnp.concatenate([u_m, jnp.zeros(self.K.shape[0] - 1, u_m.dtype)])
        return x_ref, u_ff

    def __call__(self, t: jax.Array, x: jax.Array, reference: Any) -> tuple[jax.Array, jax.Array]:
        """(u, e): u_ff - K e [V] and the state error e = x - x_ref, shape (n_states,)."""
        x_ref, u_ff = self.reference_state(t, reference)
        e = x - x_ref
        return u_ff - self.K @ e, e

    def validate(self, plant: Model) -> None:
        n_x, n_in = plant.n_states, plant.n_inputs
        check_shape("controller.K", self.K, (n_in, n_x))
        check_shape("controller.log_q", self.log_q, (n_x,))
        check_shape("controller.log_r", self.log_r, (n_in,))
        check_shape("controller.A", self.A, (n_x, n_x))
        check_shape("controller.B", self.B, (n_x, n_in))
        check_shape("controller.feedforward", self.feedforward, (2,))
        check_shape("controller.length", self.length, ())
        if is_concrete(self.K, self.feedforward, self.length):
            for name in ("K", "feedforward", "length"):
                value = np.asarray(getattr(self, name))
                if not np.all(np.isfinite(value)):
                    raise ValueError(f"controller.{name} must be finite (is the LQR's Riccati problem solvable?)")
            check_range("controller.length", self.length, 0.0, np.inf, lo_open=True, hi_open=True)

    def rates(self) -> dict[str, float]:
        # The law is linear: the integrator's Jacobian of the closed loop already holds -B K
        # exactly, so there is no rate to add to its step-size check.
        return {}


def _check_weights(log_q: jax.Array, log_r: jax.Array, n_states: int, n_inputs: int) -> None:
    check_shape("log_q", log_q, (n_states,))
    check_shape("log_r", log_r, (n_inputs,))
    if is_concrete(log_q, log_r):
        check_range("log_q", log_q, -_LOG_BOUND, _LOG_BOUND)
        check_range("log_r", log_r, -_LOG_BOUND, _LOG_BOUND)
