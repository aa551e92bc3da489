"""jaxflex: a differentiable JAX simulator of a flexible, piezo-actuated one-link manipulator.

The data flow, one module per stage: parameters (``LinkParams``) -> beam FEM and modal
model (``build_model``) -> state-feedback decoupling (``decouple``) -> sliding mode
controller (``SMCGains``) -> RK4 closed loop (``simulate``) -> ``Trajectory``.

Float64 is enabled on import (``jax_enable_x64``), because the decoupling gains span
about 15 orders of magnitude (DESIGN.md item 13). Set ``JAXFLEX_ENABLE_X64=0`` before the
import to leave JAX's precision setting alone.
"""

import os as _os

import jax as _jax

if _os.environ.get("JAXFLEX_ENABLE_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

from . import io as io
from ._controller import SWITCHING as SWITCHING
from ._controller import SMCGains as SMCGains
from ._controller import control_law as control_law
from ._controller import sliding_surface as sliding_surface
from ._controller import switch as switch
from ._decoupling import Decoupling as Decoupling
from ._decoupling import DecouplingError as DecouplingError
from ._decoupling import decouple as decouple
from ._decoupling import relative_degrees as relative_degrees
from ._integrate import RK4_STABILITY_LIMIT as RK4_STABILITY_LIMIT
from ._integrate import Trajectory as Trajectory
from ._integrate import closed_loop_jacobian as closed_loop_jacobian
from ._integrate import max_stable_dt as max_stable_dt
from ._integrate import simulate as simulate
from ._metrics import final_error as final_error
from ._metrics import joint_settle_time as joint_settle_time
from ._metrics import max_modal_tip as max_modal_tip
from ._metrics import peak_voltage as peak_voltage
from ._metrics import reaching_time as reaching_time
from ._metrics import settle_time as settle_time
from ._model import Model as Model
from ._model import build_model as build_model
from ._params import LinkParams as LinkParams

__version__ = "0.1.0"

__all__ = [
    "RK4_STABILITY_LIMIT",
    "SWITCHING",
    "Decoupling",
    "DecouplingError",
    "LinkParams",
    "Model",
    "SMCGains",
    "Trajectory",
    "build_model",
    "closed_loop_jacobian",
    "control_law",
    "decouple",
    "final_error",
    "joint_settle_time",
    "max_modal_tip",
    "max_stable_dt",
    "peak_voltage",
    "reaching_time",
    "relative_degrees",
    "settle_time",
    "simulate",
    "sliding_surface",
    "switch",
]
