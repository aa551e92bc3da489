"""References the closed loop tracks: ``ref(t) -> (r, r', r'')`` per output.

A reference is a pytree (its arrays are leaves, so they can be traced, batched with
``vmap`` and differentiated) with a ``__call__(t)`` that returns the reference value, its
rate and its acceleration, each of shape (n_outputs,), in output units (README, Model
notes 10: metres of tip arc for the joint, metres of modal tip displacement for the
modes). ``Setpoint`` is the constant reference; a plain array passed where a reference
is expected means ``Setpoint(array)``. ``QuinticSlew`` is a minimum-jerk rest-to-rest
slew, and ``ShapedSlew`` convolves a base slew with a ZV or ZVD input shaper tuned to one
mode; ``slew_reference(kind, ...)`` builds any of ``REFERENCE_KINDS`` by name. A new
reference is one small module: subclass ``Reference``, register it as a dataclass pytree
and implement ``__call__``.
"""

from ._base import Reference as Reference
from ._base import as_reference as as_reference
from ._base import check_horizon as check_horizon
from ._base import final_value as final_value
from ._setpoint import Setpoint as Setpoint
from ._slew import REFERENCE_KINDS as REFERENCE_KINDS
from ._slew import QuinticSlew as QuinticSlew
from ._slew import ShapedSlew as ShapedSlew
from ._slew import slew_reference as slew_reference

__all__ = [
    "REFERENCE_KINDS",
    "QuinticSlew",
    "Reference",
    "Setpoint",
    "ShapedSlew",
    "as_reference",
    "check_horizon",
    "final_value",
    "slew_reference",
]
