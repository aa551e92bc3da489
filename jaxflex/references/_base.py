"""The ``Reference`` protocol and the conversion of plain arrays to set-points."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_shape, fmt, is_concrete


class Reference:
    """Base class of references: a pytree evaluated as ``ref(t) -> (r, r_dot, r_ddot)``.

    Subclasses are registered dataclasses (``jax.tree_util.register_dataclass``) whose
    array fields are leaves; ``__call__`` must be pure JAX in ``t`` (a scalar time [s],
    traced inside the integrator, where RK4 evaluates it at each stage's own time).
    """

    def __call__(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        # The protocol's one required method: a subclass is the reference.
        raise NotImplementedError(f"{type(self).__name__} must implement __call__(t) -> (r, r_dot, r_ddot)")

    def validate(self, n_outputs: int) -> None:
        """Raise ``ValueError`` for a reference that does not fit ``n_outputs`` outputs.

        Called eagerly by ``simulate`` before any computation; the default evaluates the
        reference at t = 0 and checks the shapes and, for concrete values, finiteness.
        """
        r = jax.eval_shape(self, jnp.zeros(()))
        for name, value in zip(("r", "r_dot", "r_ddot"), r):
            check_shape(f"reference(t).{name}", value, (n_outputs,))
        if is_concrete(self):
            for name, value in zip(("r", "r_dot", "r_ddot"), self(jnp.zeros(()))):
                if not np.all(np.isfinite(np.asarray(value))):
                    raise ValueError(f"reference(0).{name} must be finite, got {fmt(value)}")


def as_reference(reference: Any, dtype: Any = None) -> Reference:
    """``reference`` itself if it is a ``Reference``, else ``Setpoint(reference)``."""
    from ._setpoint import Setpoint

    if isinstance(reference, Reference):
        return reference
    if callable(reference):
        raise TypeError(
            f"reference must be a jaxflex.Reference pytree or an array (a set-point), got {type(reference).__name__}: "
            "subclass jaxflex.Reference and register it as a dataclass"
        )
    return Setpoint(jnp.asarray(reference, dtype=dtype))
