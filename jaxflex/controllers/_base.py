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

    stateful: ClassVar[bool] = False
    """True for a law that carries a state from sample to sample (a filter, an observer, a rate from
    differenced angles): it implements ``init`` and ``update`` and runs only in a sampled loop
    (``jaxflex.Sampled``). A stateless law (the default) is its ``__call__``."""

    reads_sensors: ClassVar[bool] = False
    """True for a law that reads the sensors' measurement vector (``jaxflex.Sensors``), not the
    design model's state: an output-feedback law such as ``jaxflex.OutputFeedback``."""

    def init(self, measurement: jax.Array) -> Any:
        """The state (a pytree) before the first sample, given the first measurement (stateful laws)."""
        return ()

    def update(self, state: Any, t: jax.Array, measurement: jax.Array, reference: Any) -> tuple[Any, jax.Array, Any]:
        """One sample at t_k: (new state, command u [V], aux). The default is the stateless law."""
        u, aux = self(t, measurement, reference)
        return state, u, aux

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
