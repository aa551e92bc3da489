"""The ``Controller`` protocol."""

from __future__ import annotations

from typing import Any, ClassVar

import jax


class Controller:
    """Base class of control laws: a pytree ``controller(t, x, reference) -> (u, aux)``.

    ``t`` is the time [s] (a traced scalar), ``x`` the measured state
    [theta, a_i, theta', a_i'] of shape (n_states,), ``reference`` a
    ``jaxflex.Reference`` (``reference(t) -> (r, r', r'')``). Returns the commanded
    voltages ``u`` of shape (n_inputs,) [V] and ``aux``, a pytree of what the law exposes
    (stored per sample in ``Trajectory.aux``; return ``()`` for nothing).
    """

    reference_at_t: ClassVar[bool] = False
    """True when the law reads ``reference`` at its own ``t`` only (never ahead or behind):
    ``simulate_jvp`` may then evaluate the reference at every RK4 stage ahead of the loop.
    A law that previews the reference leaves it False (the default)."""

    def __call__(self, t: jax.Array, x: jax.Array, reference: Any) -> tuple[jax.Array, Any]:
        # The protocol's one required method: a subclass is the control law.
        raise NotImplementedError(f"{type(self).__name__} must implement __call__(t, x, reference) -> (u, aux)")

    def validate(self, plant: Any) -> None:
        """Raise ``ValueError`` naming a setting that does not fit ``plant`` (a ``Model``).

        Called eagerly by ``simulate`` when the controller's values are concrete (not
        under ``jit``/``vmap``/``grad``). The default checks nothing.
        """

    def rates(self) -> dict[str, float]:
        """Named rates [1/s] of the law (for example k/eps of a smoothed switch), used by
        the RK4 step-size check to say which setting sets the step (default: none)."""
        return {}
