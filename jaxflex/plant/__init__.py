"""The plant: physical parameters -> beam finite elements -> modal model and state space
(paper §2; README, Model notes 1–9).

``LinkParams`` (SI units, a pytree) -> ``build_model`` (Hermite beam elements, clamped-free
modes, the modal mass, stiffness, damping and PZT force matrices) -> ``Model`` (A, B, C of
x = [theta, a, theta', a'], u = [u_m, u_p^1, ...], y = [L theta, phi_i(L) a_i]).
``Rig`` holds the parameters with the discretisation and reads and writes the ``[plant]``
table of a TOML file.
"""

from ._model import MAX_ELEMENTS as MAX_ELEMENTS
from ._model import MAX_MODES as MAX_MODES
from ._model import Model as Model
from ._model import MotorElectrics as MotorElectrics
from ._model import build_model as build_model
from ._model import has_motor as has_motor
from ._model import min_elements as min_elements
from ._model import motor_of as motor_of
from ._model import truth_model as truth_model
from ._model import with_motor as with_motor
from ._params import LinkParams as LinkParams
from ._rig import Rig as Rig

__all__ = [
    "MAX_ELEMENTS",
    "MAX_MODES",
    "LinkParams",
    "Model",
    "MotorElectrics",
    "Rig",
    "build_model",
    "has_motor",
    "min_elements",
    "motor_of",
    "truth_model",
    "with_motor",
]
