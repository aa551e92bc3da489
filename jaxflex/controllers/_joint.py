"""The paper's "only the joint controlled" (§5.1): the joint output linearised on the motor.

    u_m = (v_m - C_1 A^2 x) / (C_1 A B_1),   u_p = 0,
    v_m = -lambda e' - k sigma((lambda e + e') / eps) + r_1''(t),   e = C_1 x - r_1(t)

On the nominal model the joint is then exactly y_1'' = v_m (C_1 B = 0), while the modes run
free, excited by the slew through the inertial coupling and damped only by their own xi.
The law feeds back the modal coordinates (through C_1 A^2 x).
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


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class JointLinearisedSMC(Controller):
    """SMC of the joint output alone, input-output linearised on the motor; PZTs at 0 V.

    Attributes:
        gains: ``SMCGains`` of the joint channel, one entry each (shape (1,)).
        feedback: [C_1; C_1 A; -C_1 A^2 / d_m] of the nominal model, shape (3, n_states),
            with d_m = C_1 A B_1 [m/s^2 per V].
        motor_gain: 1 / d_m [V per m/s^2 of tip-arc acceleration].
        n_inputs: number of plant inputs (static; the PZT commands are 0 V).
        switching: the switching function (static).

    Build it with ``JointLinearisedSMC.build(model, gains)``; ``aux`` is the joint's
    sliding surface, shape (1,).
    """

    reference_at_t: ClassVar[bool] = True  # reads the reference at its own t only

    gains: SMCGains
    feedback: jax.Array
    motor_gain: jax.Array
    n_inputs: int = dataclasses.field(default=3, metadata=dict(static=True))
    switching: str = dataclasses.field(default="tanh", metadata=dict(static=True))

    @classmethod
    def build(cls, model: Model, gains: SMCGains | None = None, switching: str = "tanh") -> JointLinearisedSMC:
        """The joint-only controller of ``model``; ``gains`` of one channel (default λ = k = 10, ε = k/1000).

        Gains of several channels are cut to the joint's (the first entry).
        """
        if switching not in SWITCHING:
            raise ValueError(f"switching must be one of {SWITCHING}, got {switching!r}")
        dtype = jnp.result_type(model.A)
        gains = SMCGains.create(10.0, 10.0, 0.01, dtype=dtype) if gains is None else gains
        gains = jax.tree_util.tree_map(lambda g: jnp.asarray(g, dtype=dtype)[..., :1], gains)
        check_model_finite(model)
        c1 = model.C[0]
        c1a = c1 @ model.A
        d_m = c1a @ model.B[:, 0]
        if is_concrete(d_m) and (not np.isfinite(float(d_m)) or float(d_m) == 0.0):
            raise DecouplingError(f"the motor does not act on the joint output: C_1 A B_1 = {float(d_m):g}")
        feedback = jnp.stack([c1, c1a, -(c1a @ model.A) / d_m])
        return cls(gains=gains, feedback=feedback, motor_gain=1.0 / d_m, n_inputs=model.n_inputs, switching=switching)

    def replace(self, **changes: Any) -> JointLinearisedSMC:
        return dataclasses.replace(self, **changes)

    def __call__(self, t: jax.Array, x: jax.Array, reference: Any) -> tuple[jax.Array, jax.Array]:
        """(u, s): [u_m, 0, ...] [V] and the joint's sliding surface [m/s], shape (1,)."""
        r, r_dot, r_ddot = reference(t)
        z = self.feedback @ x
        v, s = control_law(self.gains, z[:1] - r[:1], z[1:2] - r_dot[:1], self.switching, r_ddot[:1])
        u_m = z[2:3] + self.motor_gain * v
        return jnp.concatenate([u_m, jnp.zeros(self.n_inputs - 1, u_m.dtype)]), s

    def validate(self, plant: Model) -> None:
        check_shape("controller.feedback", self.feedback, (3, plant.n_states))
        if self.n_inputs != plant.n_inputs:
            raise ValueError(f"controller.n_inputs = {self.n_inputs} must equal the plant's {plant.n_inputs} inputs")
        self.gains.validate(1)

    def rates(self) -> dict[str, float]:
        if self.switching == "sign" or not is_concrete(self.gains):
            return {}
        k, eps = float(np.asarray(self.gains.k)[0]), float(np.asarray(self.gains.eps)[0])
        return {f"channel 0 switches at the rate k/eps = {fmt(k)}/{fmt(eps)}": k / eps}
