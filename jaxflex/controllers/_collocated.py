"""Collocated joint control: rigid-body computed torque from the hub angle and rate alone,
and its extension with PZT damping channels (README, Model notes 14).

``CollocatedSMC`` (PZTs at 0 V):

    v = -lambda e' - k sigma((lambda e + e') / eps) + r_1'',   e = L theta - r_1(t)
    u_m = (J_r v / L + B_m theta') / k_m,   J_r = J_m + rho S L^3 / 3

with the nominal rigid inertia J_r, friction B_m and motor constant k_m. Only the hub
angle and rate enter (what a potentiometer and a tachometer measure): no modal coordinate
is fed back, and the modes are excited by the slew through the inertial coupling and
damped by their own xi. On a rigid link it makes the joint y_1'' = v exactly.

``PartialSMC`` adds a sliding mode channel per mode on the PZTs,

    u_p = D_pp^-1 v_p,   v_p,i = -lambda_i e_i' - k_i sigma((lambda_i e_i + e_i') / eps_i),
    e_i = phi_i(L) a_i - r_{1+i}(t)

with D_pp the PZT block of C A B (modal tip acceleration per volt). It does not cancel the
beam's stiffness or the slew's inertial coupling (no C A^2 x term): the PZTs only damp the
modes, within their own voltage authority, and the motor ignores them.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_model_finite, check_shape, fmt, is_concrete
from ..plant import Model
from ._base import Controller
from ._decoupling import DecouplingError
from ._smc import SWITCHING, SMCGains, control_law


def _dtype(model: Model) -> Any:
    return jnp.result_type(model.A)


#: What ``CollocatedSMC``'s gains are, said when their shape is wrong.
_JOINT_ONLY = (
    "CollocatedSMC controls the joint alone: lam, k and eps of one channel, shape (1,) (PartialSMC takes one "
    "channel per output)"
)


def _gains(gains: SMCGains | None, default: SMCGains, n: int, dtype: Any, n_outputs: int) -> SMCGains:
    """``gains`` (or ``default``) in ``dtype``, cut to their first ``n`` channels: gains of ``n``
    channels or of all ``n_outputs`` (a full set, e.g. ``SMCGains.paper()``); any other number of
    channels is refused (it is neither)."""
    if gains is not None:
        for name in ("lam", "k", "eps"):
            shape = np.shape(getattr(gains, name))
            if shape[-1:] not in ((), (n,), (n_outputs,)):
                raise ValueError(
                    f"gains.{name} must have shape ({n},), the joint's channel (or ({n_outputs},), one entry per "
                    f"output, of which the joint's is used), got shape {shape}: CollocatedSMC controls the joint alone"
                )
    gains = default if gains is None else gains
    return jax.tree_util.tree_map(lambda g: jnp.atleast_1d(jnp.asarray(g, dtype=dtype))[..., :n], gains)


def _rigid(model: Model) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(J_r, B_m, k_m) of the nominal model: its hub entries of M, H and f."""
    return model.M[0, 0], model.H[0, 0], model.f[0, 0]


def _rates(gains: SMCGains, switching: str, names: tuple[str, ...]) -> dict[str, float]:
    if switching == "sign" or not is_concrete(gains):
        return {}
    k, eps = np.asarray(gains.k, float), np.asarray(gains.eps, float)
    return {
        f"{name} switches at the rate k/eps = {fmt(k[i])}/{fmt(eps[i])}": k[i] / eps[i] for i, name in enumerate(names)
    }


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CollocatedSMC(Controller):
    """SMC of the joint by rigid-body computed torque on the hub angle and rate; PZTs at 0 V.

    Attributes:
        gains: ``SMCGains`` of the joint channel, shape (1,) each (output units: metres of
            tip arc).
        inertia: J_r, the nominal rigid inertia about the hub [kg m^2].
        friction: B_m, the nominal motor friction [N m s/rad].
        motor_constant: k_m [N m/V].
        length: L [m] (y_1 = L theta).
        n_inputs: number of plant inputs (static; the PZT commands are 0 V).
        switching: the switching function (static).

    Build it with ``CollocatedSMC.build(model, gains)``; ``aux`` is the joint's sliding
    surface, shape (1,).
    """

    reference_at_t: ClassVar[bool] = True  # reads the reference at its own t only

    gains: SMCGains
    inertia: jax.Array
    friction: jax.Array
    motor_constant: jax.Array
    length: jax.Array
    n_inputs: int = dataclasses.field(default=3, metadata=dict(static=True))
    switching: str = dataclasses.field(default="tanh", metadata=dict(static=True))

    @classmethod
    def build(cls, model: Model, gains: SMCGains | None = None, switching: str = "tanh") -> CollocatedSMC:
        """The collocated controller of ``model``; ``gains`` of one channel, or of every output
        (the joint's is taken; another number of channels is refused). Default λ = 5 1/s,
        k = 5 m/s², ε = 1 m/s: λ and k/ε of 5 1/s, slow enough for RK4 at dt = 1 ms, since the
        hub's light inertia amplifies the loop gain ~115× (README, Model notes 14)."""
        if switching not in SWITCHING:
            raise ValueError(f"switching must be one of {SWITCHING}, got {switching!r}")
        dtype = _dtype(model)
        gains = _gains(gains, SMCGains.create(5.0, 5.0, 1.0, dtype=dtype), 1, dtype, model.n_outputs)
        j_r, b_m, k_m = _rigid(model)
        return cls(gains, j_r, b_m, k_m, jnp.asarray(model.length, dtype), model.n_inputs, switching)

    def replace(self, **changes: Any) -> CollocatedSMC:
        return dataclasses.replace(self, **changes)

    def hub(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(theta, theta'): the only measurements the law uses."""
        n_q = x.shape[-1] // 2
        return x[0], x[n_q]

    def motor(self, t: jax.Array, x: jax.Array, reference: Any) -> tuple[jax.Array, jax.Array]:
        """(u_m, s): the motor command [V], shape (1,), and the joint's sliding surface [m/s]."""
        r, r_dot, r_ddot = reference(t)
        theta, theta_dot = self.hub(x)
        e = self.length * theta - r[:1]
        e_dot = self.length * theta_dot - r_dot[:1]
        v, s = control_law(self.gains, e, e_dot, self.switching, r_ddot[:1])
        u_m = (self.inertia * v / self.length + self.friction * theta_dot) / self.motor_constant
        return u_m, s

    def __call__(self, t: jax.Array, x: jax.Array, reference: Any) -> tuple[jax.Array, jax.Array]:
        """(u, s): [u_m, 0, ...] [V] and the joint's sliding surface [m/s], shape (1,)."""
        u_m, s = self.motor(t, x, reference)
        return jnp.concatenate([u_m, jnp.zeros(self.n_inputs - 1, u_m.dtype)]), s

    def validate(self, plant: Model) -> None:
        if self.n_inputs != plant.n_inputs:
            raise ValueError(f"controller.n_inputs = {self.n_inputs} must equal the plant's {plant.n_inputs} inputs")
        self.gains.validate(1, channels=_JOINT_ONLY)
        for name in ("inertia", "motor_constant", "length"):
            value = getattr(self, name)
            check_shape(f"controller.{name}", value, ())
            if is_concrete(value) and not float(value) > 0:
                raise ValueError(f"controller.{name} must be > 0, got {fmt(value)}")

    def rates(self) -> dict[str, float]:
        return _rates(self.gains, self.switching, ("the joint",))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PartialSMC(Controller):
    """The collocated joint (``CollocatedSMC``'s law) plus a PZT damping channel per mode.

    Attributes:
        gains: ``SMCGains`` of every channel [joint, mode 1, ...], shape (n_outputs,) each
            (output units: metres of tip arc, metres of modal tip displacement).
        inertia, friction, motor_constant, length: the joint law's J_r, B_m, k_m and L
            (as in ``CollocatedSMC``).
        modal: [C_p; C_p A] of the nominal model, the modal outputs and their rates, shape
            (2 n_modes, n_states).
        G: D_pp^-1 [V s^2/m], the inverse of the PZT block of C A B, shape (n_patches, n_modes).
        switching: the switching function (static).

    Build it with ``PartialSMC.build(model, gains)``; ``aux`` is every channel's sliding
    surface, shape (n_outputs,).
    """

    reference_at_t: ClassVar[bool] = True  # reads the reference at its own t only

    gains: SMCGains
    inertia: jax.Array
    friction: jax.Array
    motor_constant: jax.Array
    length: jax.Array
    modal: jax.Array
    G: jax.Array
    switching: str = dataclasses.field(default="tanh", metadata=dict(static=True))

    @classmethod
    def build(cls, model: Model, gains: SMCGains | None = None, switching: str = "tanh") -> PartialSMC:
        """The partial controller of ``model``; ``gains`` of every channel [joint, mode 1, ...]
        (default: the joint as ``CollocatedSMC.build``'s, λ = k/ε = 5 1/s; the modes λ = 20 1/s,
        k = 1e-3 m/s², k/ε = 100 1/s)."""
        if switching not in SWITCHING:
            raise ValueError(f"switching must be one of {SWITCHING}, got {switching!r}")
        n = model.n_outputs
        dtype = _dtype(model)
        if gains is None:
            k = np.r_[5.0, np.full(n - 1, 1e-3)]
            rate = np.r_[5.0, np.full(n - 1, 100.0)]
            gains = SMCGains.create(np.r_[5.0, np.full(n - 1, 20.0)], k, k / rate, dtype=dtype)
        gains = jax.tree_util.tree_map(lambda g: jnp.broadcast_to(jnp.asarray(g, dtype=dtype), (n,)), gains)
        check_model_finite(model)  # a NaN would end in numpy's "SVD did not converge"
        c_p = model.C[1:]
        d_pp = (c_p @ model.A @ model.B)[:, 1:]
        if d_pp.shape[0] != d_pp.shape[1]:
            raise DecouplingError(
                f"PartialSMC needs one PZT per mode, got {d_pp.shape[1]} PZTs and {d_pp.shape[0]} modes"
            )
        if is_concrete(d_pp) and np.linalg.cond(np.asarray(d_pp)) > 1e12:
            cond = np.linalg.cond(np.asarray(d_pp))
            raise DecouplingError(f"the PZTs cannot drive the modes independently: cond(D_pp) = {cond:.3g}")
        j_r, b_m, k_m = _rigid(model)
        length = jnp.asarray(model.length, dtype)
        return cls(gains, j_r, b_m, k_m, length, jnp.concatenate([c_p, c_p @ model.A]), jnp.linalg.inv(d_pp), switching)

    def replace(self, **changes: Any) -> PartialSMC:
        return dataclasses.replace(self, **changes)

    @property
    def joint(self) -> CollocatedSMC:
        """The motor's law alone (this controller with its PZTs at 0 V)."""
        g1 = jax.tree_util.tree_map(lambda g: g[..., :1], self.gains)
        n_inputs = self.G.shape[0] + 1
        return CollocatedSMC(
            g1, self.inertia, self.friction, self.motor_constant, self.length, n_inputs, self.switching
        )

    def __call__(self, t: jax.Array, x: jax.Array, reference: Any) -> tuple[jax.Array, jax.Array]:
        """(u, s): [u_m, u_p] [V] and the sliding surfaces [joint, mode 1, ...] [m/s]."""
        u_m, s_m = self.joint.motor(t, x, reference)
        r, r_dot, r_ddot = reference(t)
        z = self.modal @ x
        n = self.G.shape[1]
        modal_gains = jax.tree_util.tree_map(lambda g: g[..., 1:], self.gains)
        v, s_p = control_law(modal_gains, z[:n] - r[1:], z[n:] - r_dot[1:], self.switching, r_ddot[1:])
        return jnp.concatenate([u_m, self.G @ v]), jnp.concatenate([s_m, s_p])

    def validate(self, plant: Model) -> None:
        self.joint.validate(plant)
        check_shape("controller.modal", self.modal, (2 * plant.n_modes, plant.n_states))
        check_shape("controller.G", self.G, (plant.n_inputs - 1, plant.n_modes))
        self.gains.validate(plant.n_outputs)

    def rates(self) -> dict[str, float]:
        names = ("the joint", *(f"mode {i + 1}" for i in range(int(np.shape(self.gains.k)[-1]) - 1)))
        return _rates(self.gains, self.switching, names)
