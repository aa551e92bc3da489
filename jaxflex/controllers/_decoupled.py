"""The paper's controller: Falb–Wolovich decoupling with first-order SMC on every channel
(paper §3–4; README, Model notes 10–11).

    e = C x - r(t),  e' = C A x - r'(t),  v = -lambda e' - k sigma((lambda e + e') / eps) + r''(t)
    u = F x + G v

On the nominal model every channel is then y_i'' = v_i.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_model_finite, fmt, is_concrete
from ..plant import Model
from ._base import Controller
from ._decoupling import Decoupling, decouple
from ._smc import SWITCHING, SMCGains, control_law


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DecoupledSMC(Controller):
    """Decoupling u = F x + G v with a sliding mode law v on every decoupled channel.

    Attributes:
        gains: ``SMCGains`` with one entry per output [joint, mode 1, ...].
        feedback: [C; C A; F] of the nominal model, shape (2 n_outputs + n_inputs, n_states):
            the outputs, their rates and the decoupling's state feedback in one mat-vec.
        G: the decoupling's input gain D^-1, shape (n_inputs, n_outputs) [V s^2/m].
        switching: ``"sign"``, ``"tanh"`` (default), ``"sat"`` or ``"smooth"`` (static).

    Build it with ``DecoupledSMC.build(model, gains)``.
    """

    reference_at_t: ClassVar[bool] = True  # reads the reference at its own t only

    gains: SMCGains
    feedback: jax.Array
    G: jax.Array
    switching: str = dataclasses.field(default="tanh", metadata=dict(static=True))

    @classmethod
    def build(
        cls,
        model: Model,
        gains: SMCGains | None = None,
        switching: str = "tanh",
        *,
        decoupling: Decoupling | None = None,
    ) -> DecoupledSMC:
        """The decoupled SMC of ``model`` (``decouple(model)`` unless ``decoupling`` is given).

        Args:
            model: the nominal model the controller is designed on.
            gains: per-channel gains (default ``SMCGains.paper(model.n_modes)``).
            switching: the switching function sigma (``jaxflex.SWITCHING``).
            decoupling: a precomputed ``decouple(model)``; pass one with
                ``relative_degree=(1,) * n_outputs`` to build under ``jit``/``grad``.

        Example:
            >>> ctrl = DecoupledSMC.build(model, SMCGains.paper())
        """
        if switching not in SWITCHING:
            raise ValueError(f"switching must be one of {SWITCHING}, got {switching!r}")
        check_model_finite(model)
        dec = decouple(model) if decoupling is None else decoupling
        for name in ("F", "G"):
            if is_concrete(getattr(dec, name)) and not np.all(np.isfinite(np.asarray(getattr(dec, name)))):
                raise ValueError(f"decoupling.{name} holds non-finite values: recompute it with jf.decouple(model)")
        if any(d != 1 for d in dec.relative_degree):
            raise ValueError(
                f"the sliding surfaces s = lambda e + e' need relative degree 1 on every output, "
                f"got {dec.relative_degree}"
            )
        gains = SMCGains.paper(model.n_modes) if gains is None else gains
        dtype = jnp.result_type(model.A)
        gains = jax.tree_util.tree_map(lambda g: jnp.asarray(g, dtype=dtype), gains)
        feedback = jnp.concatenate([model.C, model.C @ model.A, dec.F], axis=0)
        return cls(gains=gains, feedback=feedback, G=dec.G, switching=switching)

    @property
    def n_outputs(self) -> int:
        return int(self.G.shape[-1])

    @property
    def C(self) -> jax.Array:
        """Output matrix of the nominal model, (n_outputs, n_states)."""
        return self.feedback[..., : self.n_outputs, :]

    @property
    def CA(self) -> jax.Array:
        """C A of the nominal model: the output rates, (n_outputs, n_states)."""
        n = self.n_outputs
        return self.feedback[..., n : 2 * n, :]

    @property
    def F(self) -> jax.Array:
        """The decoupling's state feedback F = -D^-1 C A^2, (n_inputs, n_states) [V per state unit]."""
        return self.feedback[..., 2 * self.n_outputs :, :]

    def replace(self, **changes: Any) -> DecoupledSMC:
        return dataclasses.replace(self, **changes)

    def __call__(self, t: jax.Array, x: jax.Array, reference: Any) -> tuple[jax.Array, jax.Array]:
        """(u, s): commanded voltages [V] and sliding surfaces [output unit / s]."""
        r, r_dot, r_ddot = reference(t)
        n = self.n_outputs
        # One mat-vec for [C; CA; F] x: under vmap it is one matrix product per stage.
        z = self.feedback @ x
        v, s = control_law(self.gains, z[:n] - r, z[n : 2 * n] - r_dot, self.switching, r_ddot)
        return z[2 * n :] + self.G @ v, s

    def validate(self, plant: Model) -> None:
        n_out, n_in, n_x = plant.n_outputs, plant.n_inputs, plant.n_states
        mine = (self.feedback.shape[-1], self.G.shape[-2], self.G.shape[-1])
        if mine != (n_x, n_in, n_out) or self.feedback.shape[-2] != 2 * n_out + n_in:
            raise ValueError(
                f"the controller was built for {mine[0]} states, {mine[1]} inputs and {mine[2]} outputs; the plant "
                f"has {n_x} states, {n_in} inputs and {n_out} outputs"
            )
        self.gains.validate(n_out)
        if is_concrete(self.feedback, self.G) and not (
            np.all(np.isfinite(np.asarray(self.feedback))) and np.all(np.isfinite(np.asarray(self.G)))
        ):
            raise ValueError("the controller's model or decoupling holds non-finite values: check the parameters")

    def rates(self) -> dict[str, float]:
        out = {}
        if self.switching != "sign" and is_concrete(self.gains):
            k, eps = np.asarray(self.gains.k, dtype=float), np.asarray(self.gains.eps, dtype=float)
            for i in range(k.size):
                out[f"channel {i} switches at the rate k/eps = {fmt(k[i])}/{fmt(eps[i])}"] = float(k[i] / eps[i])
        return out

    def input_gain_error(self, plant: Model) -> jax.Array:
        """max |C A_p B_p G - I|: how far the decoupled channels of ``plant`` are from y'' = v.

        On the nominal plant C A B G = I (each channel a double integrator with unit gain). On
        another plant entry (i, j) is the acceleration of output i per unit command of
        channel j, minus the ideal: 0.1 means a 10 % error in a channel's own gain or a 10 %
        leak into another channel; above 1 a channel's gain can change sign. Dimensionless.
        """
        d = self.C @ plant.A @ plant.B @ self.G
        return jnp.max(jnp.abs(d - jnp.eye(d.shape[0], dtype=d.dtype)))
