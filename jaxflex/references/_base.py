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

    @property
    def end_time(self) -> Any:
        """When the reference comes to rest [s]: r(t) = r(end_time) for every t >= end_time.

        ``None`` (the default): not known. A reference of your own that comes to rest should say
        when, so that a slew cut short by the horizon is refused (``check_horizon``) and the slew
        metrics measure against its final value (``final_value``) rather than against r(t_final).
        """
        return None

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


def final_value(reference: Reference, t_final: Any) -> jax.Array:
    """r(inf), the outputs at which ``reference`` comes to rest: r(max(end_time, t_final)) [m].

    The target the slew metrics measure against (README, Model notes 16). A reference whose
    ``end_time`` is ``None`` gives r(t_final). Pure JAX: traced durations give a traced value, and
    a slew that ends after the horizon then has a target its response has not reached.
    """
    end = reference.end_time
    t = t_final if end is None else jnp.maximum(end, t_final)
    return reference(jnp.asarray(t))[0]


def check_horizon(reference: Reference, t_final: Any) -> None:
    """Raise ``ValueError`` if a concrete ``reference`` comes to rest after ``t_final`` [s].

    A slew cut short by the horizon never reaches its target: ``simulate`` runs it (the start of a
    slew is worth a look) and its slew metrics say it is not done (``slew_time_s`` inf), while every
    job that judges a run (a tuning problem, ``jaxflex simulate``, ``jaxflex montecarlo``) refuses it
    with this check. A batch of references is judged by its latest end; a reference of unknown
    end (``end_time`` None) or a traced one passes.
    """
    end = reference.end_time
    if end is None or not is_concrete(end, t_final):
        return
    last = float(np.max(np.asarray(end, dtype=float)))
    horizon = float(t_final)
    if last <= horizon * (1.0 + 1e-9):
        return
    parts = []
    for name, owner in (("t0", reference), ("duration", reference), ("duration", getattr(reference, "base", None))):
        value = getattr(owner, name, None)
        if value is not None and is_concrete(value):
            parts.append(f"{name} {float(np.max(np.asarray(value, dtype=float))):g} s")
    if hasattr(reference, "shaper_duration") and is_concrete(reference):
        parts.append(f"shaper {float(np.max(np.asarray(reference.shaper_duration, dtype=float))):g} s")
    how = f" ({type(reference).__name__}: {', '.join(parts)})" if parts else f" ({type(reference).__name__})"
    raise ValueError(
        f"the reference ends at t = {last:g} s{how}, after the horizon t_final = {horizon:g} s: a slew cut short "
        f"by the horizon never reaches its target; give t_final >= {last:g} s or a shorter slew"
    )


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
