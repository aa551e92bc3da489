"""The constant reference: a set-point held from t = 0."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_shape, fmt, is_concrete
from ._base import Reference


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Setpoint(Reference):
    """A constant reference r(t) = y, r' = r'' = 0.

    Attributes:
        y: the set-point per output [m]: [L theta_d (tip arc), phi_i(L) a_i (modal tip
            displacements)], shape (n_outputs,).

    Example:
        >>> ref = Setpoint(jnp.array([1.1 * jnp.pi / 4, 0.0, 0.0]))  # 45 degrees, no vibration
    """

    y: jax.Array

    @property
    def end_time(self) -> float:
        """0: a set-point is at rest from the start."""
        return 0.0

    def validate(self, n_outputs: int) -> None:
        check_shape("y_ref", self.y, (n_outputs,))
        if is_concrete(self.y) and not np.all(np.isfinite(np.asarray(self.y))):
            raise ValueError(f"y_ref must be finite, got {fmt(self.y)}")

    def __call__(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        zero = jnp.zeros_like(self.y)
        return self.y, zero, zero
