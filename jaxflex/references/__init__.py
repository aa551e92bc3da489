"""References the closed loop tracks: ``ref(t) -> (r, r', r'')`` per output.

A reference is a pytree (its arrays are leaves, so they can be traced, batched with
``vmap`` and differentiated) with a ``__call__(t)`` that returns the reference value, its
rate and its acceleration, each of shape (n_outputs,), in output units (README, Model
notes 10: metres of tip arc for the joint, metres of modal tip displacement for the
modes). ``Setpoint`` is the constant reference; a plain array passed where a reference
is expected means ``Setpoint(array)``. A new reference is one small module: subclass
``Reference``, register it as a dataclass pytree and implement ``__call__``.
"""

from ._base import Reference as Reference
from ._base import as_reference as as_reference
from ._setpoint import Setpoint as Setpoint

__all__ = ["Reference", "Setpoint", "as_reference"]
