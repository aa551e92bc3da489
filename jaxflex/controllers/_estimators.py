"""Output feedback for the sampled loop: estimators that turn the sensors' vector into a state, and
the controller that runs a state-feedback law on their estimate (README, "The real-time loop").

* ``solve_dare`` / ``kalman_gain``: the discrete algebraic Riccati equation in pure JAX (structure-
  preserving doubling), differentiable by implicit differentiation, as ``solve_care`` is.
* ``Observer``: x̂_k = x̄_k + L (y_k - C_y x̄_k), x̄_k = Phi x̂_{k-1} + Gamma h_{k-1} on the design model
  discretised at the sample period (the "current" estimator: it uses y_k at t_k). ``Observer.kalman``
  takes the steady-state Kalman gain from the DARE, ``Observer.luenberger`` a gain you give.
* ``HubEstimator``: the hub angle from the encoder and the rate from the tachometer or from a
  difference of encoder samples, each through a first-order low-pass of cut-off ``cutoff``; the
  modal coordinates at 0 (what a collocated law needs, and nothing more).
* ``OutputFeedback(law, estimator)``: the law on the estimate; it remembers its last d + 1 commands, so
  that its estimator is told the input actually applied through the computation delay.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .._realtime import discretise
from .._sensors import Sensors
from .._validation import fmt, is_concrete
from ..plant import Model
from ._base import Controller

_SDA_ITER = 60


def _lu_solve(a, b):
    return jax.scipy.linalg.lu_solve(jax.scipy.linalg.lu_factor(a), b)


def _sym(X):
    return 0.5 * (X + X.T)


def _dare_residual(X, A, B, Q, R):
    S = R + B.T @ X @ B
    return _sym(A.T @ X @ A - A.T @ X @ B @ _lu_solve(S, B.T @ X @ A) + Q)


def _sda(A, B, Q, R):
    """The stabilising solution of the DARE by the structure-preserving doubling algorithm (quadratic
    convergence; a fixed number of doublings, each exact when converged)."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    G = _sym(B @ _lu_solve(R, B.T))

    def body(_, carry):
        Ak, Gk, Hk = carry
        W = eye + Gk @ Hk
        WA = _lu_solve(W, Ak)
        WG = _lu_solve(W, Gk)
        return Ak @ WA, _sym(Gk + Ak @ WG @ Ak.T), _sym(Hk + Ak.T @ Hk @ WA)

    _, _, X = jax.lax.fori_loop(0, _SDA_ITER, body, (A, G, _sym(Q)))
    return X


@jax.custom_jvp
def _dare(A, B, Q, R):
    X = _sda(A, B, Q, R)
    # one Newton (Hewer) step polishes the doubling's last bits: X = Ac^T X Ac + Q + K^T R K
    S = R + B.T @ X @ B
    K = _lu_solve(S, B.T @ X @ A)
    Ac = A - B @ K
    return _stein(Ac, _sym(Q + K.T @ R @ K))


def _stein(Ac, E):
    """Y with Y = Ac^T Y Ac + E (Kronecker form, row-major vec(M Y N) = (M kron N^T) vec Y)."""
    n = Ac.shape[0]
    L = jnp.eye(n * n, dtype=Ac.dtype) - jnp.kron(Ac.T, Ac.T)
    return _sym(_lu_solve(L, E.reshape(n * n)).reshape(n, n))


@_dare.defjvp
def _dare_jvp(primals, tangents):
    A, B, Q, R = primals
    X = _dare(A, B, Q, R)
    S = R + B.T @ X @ B
    Ac = A - B @ _lu_solve(S, B.T @ X @ A)
    # d(residual) at fixed X, by the envelope theorem: dX = Ac^T dX Ac + d_theta F(X)
    _, dF = jax.jvp(lambda a, b, q, r: _dare_residual(X, a, b, q, r), primals, tangents)
    return X, _stein(Ac, dF)


def solve_dare(A: Any, B: Any, Q: Any, R: Any) -> jax.Array:
    """The stabilising solution X of A^T X A - X - A^T X B (R + B^T X B)^-1 B^T X A + Q = 0.

    Pure JAX (doubling, then one Newton step), under ``jit``/``vmap``; differentiable in A, B, Q
    and R by implicit differentiation (a Stein equation). Matches
    ``scipy.linalg.solve_discrete_are`` to 1e-9 relative on well-conditioned problems; on the design
    model read by films (P's condition number ~5e9) it is the closer of the two to a 40-digit solution
    (6e-10 against scipy's 3.7e-8, relative, on the Kalman gain)."""
    dtype = jnp.result_type(A, B, Q, R, 1.0)
    return _dare(*(jnp.asarray(v, dtype) for v in (A, B, Q, R)))


def kalman_gain(Phi: Any, C: Any, Q: Any, R: Any) -> tuple[jax.Array, jax.Array]:
    """(L, P): the steady-state Kalman filter gain of x+ = Phi x + w, y = C x + v (cov Q, R), for the
    current estimator x̂ = x̄ + L (y - C x̄), and the prior covariance P (the DARE of (Phi^T, C^T))."""
    P = solve_dare(jnp.asarray(Phi).T, jnp.asarray(C).T, Q, R)
    C = jnp.asarray(C, P.dtype)
    S = C @ P @ C.T + jnp.asarray(R, P.dtype)
    return _lu_solve(S, C @ P).T, P


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Observer:
    """A fixed-gain observer on the design model, discretised at the sample period.

    Attributes:
        Phi, Gamma: the design model over one period (exact zero-order hold), shape (n, n), (n, m).
        C_y: the sensors' matrix on the design model, shape (n_y, n).
        L: the observer gain, shape (n, n_y).
        x0: the estimate before the first sample, shape (n,).
    """

    Phi: jax.Array
    Gamma: jax.Array
    C_y: jax.Array
    L: jax.Array
    x0: jax.Array

    @classmethod
    def kalman(cls, model: Model, sensors: Sensors, period: float, process_std: Any = (0.1, 1.0, 1.0),
               state_std: float = 1e-6) -> Observer:  # fmt: skip
        """The steady-state Kalman filter of ``model`` read by ``sensors`` at ``period`` [s].

        The process noise is white on each input, held over a sample (``process_std`` [V] per input:
        the model's error as a voltage), plus ``state_std`` on every state; the measurement noise is the
        sensors' (the encoder's quantum as q^2 / 12)."""
        dtype = jnp.result_type(model.A)
        Phi, Gamma = discretise(model.A, model.B, jnp.asarray(period, dtype))
        C_y = sensors.matrix(model)
        s = jnp.broadcast_to(jnp.asarray(process_std, dtype), (model.n_inputs,))
        Q = Gamma @ jnp.diag(s**2) @ Gamma.T + state_std**2 * jnp.eye(model.n_states, dtype=dtype)
        R = jnp.diag(jnp.maximum(sensors.noise_std(dtype), 1e-12) ** 2)
        L, _ = kalman_gain(Phi, C_y, Q, R)
        return cls(Phi, Gamma, C_y, L, jnp.zeros(model.n_states, dtype))

    @classmethod
    def luenberger(cls, model: Model, sensors: Sensors, period: float, gain: Any) -> Observer:
        """An observer of ``model`` read by ``sensors`` at ``period`` [s] with your gain L, shape
        (n_states, n_measurements); the error evolves as (I - L C_y) Phi (checked stable)."""
        dtype = jnp.result_type(model.A)
        Phi, Gamma = discretise(model.A, model.B, jnp.asarray(period, dtype))
        C_y = sensors.matrix(model)
        L = jnp.asarray(gain, dtype)
        if L.shape != (model.n_states, C_y.shape[0]):
            raise ValueError(f"gain must have shape (n_states, n_measurements) = {(model.n_states, C_y.shape[0])}, "
                             f"got {L.shape}")  # fmt: skip
        obs = cls(Phi, Gamma, C_y, L, jnp.zeros(model.n_states, dtype))
        if is_concrete(obs):
            rho = obs.error_radius()
            if not rho < 1.0 - 1e-9:  # (a zero gain leaves the rigid mode at 1 up to round-off)
                raise ValueError(f"the Luenberger gain makes the estimation error unstable: spectral radius {rho:.6g} "
                                 "of (I - L C_y) Phi, which must be < 1")  # fmt: skip
        return obs

    def replace(self, **changes: Any) -> Observer:
        return dataclasses.replace(self, **changes)

    def error_radius(self) -> float:
        """max |eig((I - L C_y) Phi)|: the estimation error's rate per sample (< 1: it converges)."""
        E = (np.eye(self.Phi.shape[0]) - np.asarray(self.L) @ np.asarray(self.C_y)) @ np.asarray(self.Phi)
        return float(np.max(np.abs(np.linalg.eigvals(E))))

    def init(self, y0: jax.Array) -> jax.Array:
        return self.x0

    def update(self, state: jax.Array, u_prev: jax.Array, y: jax.Array, t: Any = None, reference: Any = None):
        prior = self.Phi @ state + self.Gamma @ u_prev
        x_hat = prior + self.L @ (y - self.C_y @ prior)
        return x_hat, x_hat


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HubEstimator:
    """The hub's angle and rate from an encoder and a tachometer, or from differenced encoder samples.

    Attributes:
        period: the sample period T_s [s].
        cutoff: the rate's low-pass cut-off [rad/s] (inf: none), a first-order filter
            e_k = e_{k-1} + a (m_k - r'_k - e_{k-1}), a = 1 - exp(-cutoff T_s), of the measured rate m's
            deviation from the reference's hub rate r' = r_1' / L (the slew's own rate passes unfiltered).
        length: L [m] (y_1 = L theta).
        n_states: the design model's state size (static).
        rate: ``"tachometer"`` (the sensors' second entry) or ``"difference"`` ((theta_k -
            theta_{k-1}) / T_s) (static).
    """

    period: jax.Array
    cutoff: jax.Array
    length: jax.Array
    n_states: int = dataclasses.field(default=6, metadata=dict(static=True))
    rate: str = dataclasses.field(default="difference", metadata=dict(static=True))

    @classmethod
    def create(cls, model: Model, period: float, *, rate: str = "difference", cutoff: float = math.inf) -> HubEstimator:
        if rate not in ("tachometer", "difference"):
            raise ValueError(f"rate must be 'tachometer' or 'difference', got {rate!r}")
        if not (isinstance(period, (int, float)) and period > 0):
            raise ValueError(f"period must be > 0 [s], got {period!r}")
        if not (cutoff > 0):
            raise ValueError(f"cutoff must be > 0 [rad/s] (inf: no filter), got {cutoff!r}")
        dtype = jnp.result_type(model.A)
        return cls(jnp.asarray(period, dtype), jnp.asarray(cutoff, dtype), jnp.asarray(model.length, dtype),
                   model.n_states, rate)  # fmt: skip

    def replace(self, **changes: Any) -> HubEstimator:
        return dataclasses.replace(self, **changes)

    def alpha(self) -> jax.Array:
        return -jnp.expm1(-self.cutoff * self.period)

    def init(self, y0: jax.Array) -> tuple[jax.Array, jax.Array]:
        return (y0[0], jnp.zeros((), y0.dtype))

    def update(self, state: Any, u_prev: jax.Array, y: jax.Array, t: Any = None, reference: Any = None):
        theta_prev, dev_prev = state
        theta = y[0]
        if self.rate == "tachometer":
            raw, t_raw = y[1], t
        else:  # the difference is the rate half a sample back
            raw, t_raw = (theta - theta_prev) / self.period, None if t is None else t - 0.5 * self.period
        # The filter acts on the rate's deviation from the reference's hub rate r_1' / L: a slew's own
        # rate passes without lag, only the error and the noise are filtered.
        ref_rate = 0.0 if (reference is None or t is None) else reference(t_raw)[1][0] / self.length
        dev = dev_prev + self.alpha() * (raw - ref_rate - dev_prev)
        rate_now = dev + (0.0 if (reference is None or t is None) else reference(t)[1][0] / self.length)
        n_q = self.n_states // 2
        x_hat = jnp.zeros(self.n_states, y.dtype).at[0].set(theta).at[n_q].set(rate_now)
        return (theta, dev), x_hat


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class OutputFeedback(Controller):
    """A state-feedback law run on an estimator's estimate: a controller of the sampled loop that reads
    only the sensors.

    Attributes:
        law: a ``jaxflex.Controller`` on the design model's state (``CollocatedSMC``, ``LQR``, ...).
        estimator: ``Observer`` or ``HubEstimator`` (any pytree with ``init(y0)`` and
            ``update(state, u_prev, y) -> (state, x_hat)``).
        u_limit: the inputs' saturation [V] (the estimator is told the applied input), shape (n_inputs,),
            or None (the default: the plant gets the commands unsaturated).
        n_inputs: the number of plant inputs (static).
        delay: the loop's computation delay in samples (static): the command applied over the last
            period is the one computed ``delay + 1`` samples ago.

    ``aux`` is the law's. Build it with ``OutputFeedback.build(law, estimator, delay=...)``.
    """

    stateful: ClassVar[bool] = True
    reads_sensors: ClassVar[bool] = True

    law: Any
    estimator: Any
    u_limit: jax.Array | None = None
    n_inputs: int = dataclasses.field(default=3, metadata=dict(static=True))
    delay: int = dataclasses.field(default=0, metadata=dict(static=True))

    @classmethod
    def build(cls, law: Any, estimator: Any, *, delay: int = 0, u_limit: Any = None, n_inputs: int | None = None):
        if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
            raise ValueError(f"delay must be an integer >= 0 [samples], got {delay!r}")
        n = n_inputs if n_inputs is not None else int(getattr(law, "n_inputs", 0) or _inputs_of(estimator))
        lim = None if u_limit is None else jnp.broadcast_to(jnp.asarray(u_limit, float), (n,))
        return cls(law, estimator, lim, int(n), int(delay))

    def replace(self, **changes: Any) -> OutputFeedback:
        return dataclasses.replace(self, **changes)

    def init(self, measurement: jax.Array) -> Any:
        past = jnp.zeros((self.delay + 1, self.n_inputs), measurement.dtype)
        return self.estimator.init(measurement), past

    def update(self, state: Any, t: jax.Array, measurement: jax.Array, reference: Any):
        est, past = state
        applied = past[0] if self.u_limit is None else jnp.clip(past[0], -self.u_limit, self.u_limit)  # c_{k-1-d}
        est, x_hat = self.estimator.update(est, applied, measurement, t, reference)
        u, aux = self.law(t, x_hat, reference)
        return (est, jnp.concatenate([past[1:], u[None].astype(past.dtype)], axis=0)), u, aux

    def __call__(self, t, x, reference):
        raise ValueError("OutputFeedback carries a state: run it with implementation=jaxflex.Sampled(...)")

    def check_loop(self, implementation: Any) -> None:
        """Raise ``ValueError`` unless this controller was built for ``implementation`` (a ``jf.Sampled``):
        the same delay, an estimator at the same period reading the sensors it was built for."""
        if self.delay != implementation.delay:
            raise ValueError(
                f"OutputFeedback.delay = {self.delay} sample(s) but the loop's Sampled.delay = {implementation.delay}: "
                f"its estimator would be told the wrong applied input; build it with delay={implementation.delay}"
            )
        sensors, est = implementation.sensors, self.estimator
        if isinstance(est, HubEstimator):
            if (
                is_concrete(est.period)
                and abs(float(est.period) - implementation.period) > 1e-9 * implementation.period
            ):
                raise ValueError(
                    f"the HubEstimator's period = {float(est.period):g} s but the loop samples every "
                    f"{implementation.period:g} s: build it with HubEstimator.create(model, {implementation.period:g})"
                )
            if est.rate == "tachometer" and sensors is not None and not sensors.tachometer:
                raise ValueError(
                    "the HubEstimator reads a tachometer (rate='tachometer') and the sensors have none "
                    "(Sensors.tachometer = False): use rate='difference'"
                )
        elif isinstance(est, Observer) and sensors is not None:
            n_y = int(est.C_y.shape[-2])
            if n_y != sensors.n_measurements:
                raise ValueError(
                    f"the Observer was built for {n_y} measurements and the sensors give {sensors.n_measurements} "
                    f"({', '.join(sensors.names())}): build it with Observer.kalman(model, sensors, period)"
                )

    def design_modes(self) -> int | None:
        """The design model's modes, from the estimator's state size (None if it does not say)."""
        n = getattr(self.estimator, "n_states", None)
        if n is None and isinstance(self.estimator, Observer):
            n = int(self.estimator.Phi.shape[-1])
        return None if n is None else int(n) // 2 - 1

    def validate(self, plant: Model) -> None:
        if hasattr(self.law, "validate"):
            self.law.validate(plant)
        if self.n_inputs != plant.n_inputs:
            raise ValueError(f"OutputFeedback.n_inputs = {self.n_inputs} must equal the plant's {plant.n_inputs}")
        if self.u_limit is not None and is_concrete(self.u_limit):
            lim = np.asarray(self.u_limit)
            if np.any(np.isnan(lim) | (lim <= 0)):
                raise ValueError(f"OutputFeedback.u_limit must be > 0 per input [V] (inf: none), got {fmt(lim)}")

    def rates(self) -> dict[str, float]:
        return self.law.rates() if hasattr(self.law, "rates") else {}


def _inputs_of(estimator: Any) -> int:
    gamma = getattr(estimator, "Gamma", None)
    if gamma is None:
        raise ValueError("OutputFeedback.build: give n_inputs (the law does not say how many inputs it drives)")
    return int(gamma.shape[-1])
