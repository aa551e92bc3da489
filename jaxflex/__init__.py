"""jaxflex: a differentiable JAX simulator of a flexible, piezo-actuated one-link manipulator.

The data flow, one module per stage: parameters (``LinkParams``) -> beam FEM and modal
model (``build_model``) -> state-feedback decoupling (``decouple``) -> controller
(``jaxflex.controllers``: ``DecoupledSMC``, ``JointLinearisedSMC``, ``CollocatedSMC``,
``PartialSMC``, ``LQR``, or your own ``Controller``) -> reference (``jaxflex.references``:
``Setpoint``, ``QuinticSlew``, ``ShapedSlew``, or your own ``Reference``) -> RK4 closed loop
(``simulate``; a batch of controllers on one plant: ``simulate_batch``) -> ``Trajectory`` or
``Metrics``.

Float64 is enabled on import (``jax_enable_x64``), because the decoupling gains span
about 15 orders of magnitude (README, Model notes 13). Set ``JAXFLEX_ENABLE_X64=0``
before the import to leave JAX's precision setting alone.

The import also raises XLA:CPU's small-loop threshold in ``XLA_FLAGS`` so that one trajectory's
RK4 loop compiles as one function (``jaxflex._xla``; README, "Speed on the CPU"): import jaxflex before
computing anything with JAX, or set ``JAXFLEX_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS`` alone.
"""

import os as _os

import jax as _jax

from . import _xla as _xla  # first: adds the small-loop option to XLA_FLAGS before anything computes

if _os.environ.get("JAXFLEX_ENABLE_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

from . import controllers as controllers
from . import io as io
from . import plant as plant
from . import plots as plots
from . import references as references
from ._integrate import RK4_STABILITY_LIMIT as RK4_STABILITY_LIMIT
from ._integrate import SensorNoise as SensorNoise
from ._integrate import check_step_size as check_step_size
from ._integrate import closed_loop_jacobian as closed_loop_jacobian
from ._integrate import max_stable_dt as max_stable_dt
from ._integrate import simulate as simulate
from ._integrate import simulate_batch as simulate_batch
from ._integrate import simulate_jvp as simulate_jvp
from ._integrate import trajectory_from_states as trajectory_from_states
from ._metrics import Metrics as Metrics
from ._metrics import Spec as Spec
from ._metrics import final_error as final_error
from ._metrics import joint_settle_time as joint_settle_time
from ._metrics import max_modal_tip as max_modal_tip
from ._metrics import peak_voltage as peak_voltage
from ._metrics import reaching_time as reaching_time
from ._metrics import settle_time as settle_time
from ._metrics import slew as slew
from ._metrics import slew_target as slew_target
from ._metrics import slew_time as slew_time
from ._metrics import tip_deflection as tip_deflection
from ._metrics import trajectory_metrics as trajectory_metrics
from ._realtime import Continuous as Continuous
from ._realtime import Sampled as Sampled
from ._realtime import check_sampled_loop as check_sampled_loop
from ._realtime import discretise as discretise
from ._realtime import loop_at_input as loop_at_input
from ._realtime import loop_margins as loop_margins
from ._realtime import sampled_loop_matrix as sampled_loop_matrix
from ._realtime import sampled_spectral_radius as sampled_spectral_radius
from ._realtime import truncate as truncate
from ._recorders import Recorder as Recorder
from ._recorders import RunningMetrics as RunningMetrics
from ._recorders import Store as Store
from ._sensors import Sensors as Sensors
from ._statespace import StateSpace as StateSpace
from ._statespace import closed_loop_statespace as closed_loop_statespace
from ._statespace import frequency_response as frequency_response
from ._statespace import to_control as to_control
from ._statespace import to_statespace as to_statespace
from ._trajectory import Trajectory as Trajectory
from .controllers import LQR as LQR
from .controllers import CollocatedSMC as CollocatedSMC
from .controllers import Controller as Controller
from .controllers import DecoupledSMC as DecoupledSMC
from .controllers import HubEstimator as HubEstimator
from .controllers import JointLinearisedSMC as JointLinearisedSMC
from .controllers import Observer as Observer
from .controllers import OutputFeedback as OutputFeedback
from .controllers import PartialSMC as PartialSMC
from .controllers._decoupling import Decoupling as Decoupling
from .controllers._decoupling import DecouplingError as DecouplingError
from .controllers._decoupling import decouple as decouple
from .controllers._decoupling import relative_degrees as relative_degrees
from .controllers._smc import SWITCHING as SWITCHING
from .controllers._smc import SMCGains as SMCGains
from .controllers._smc import control_law as control_law
from .controllers._smc import sliding_surface as sliding_surface
from .controllers._smc import switch as switch
from .plant import LinkParams as LinkParams
from .plant import Model as Model
from .plant import MotorElectrics as MotorElectrics
from .plant import Rig as Rig
from .plant import build_model as build_model
from .plant import truth_model as truth_model
from .plant import with_motor as with_motor
from .references import QuinticSlew as QuinticSlew
from .references import Reference as Reference
from .references import Setpoint as Setpoint
from .references import ShapedSlew as ShapedSlew
from .references import as_reference as as_reference

__version__ = "0.1.0"

__all__ = [
    "LQR",
    "RK4_STABILITY_LIMIT",
    "SWITCHING",
    "CollocatedSMC",
    "Continuous",
    "Controller",
    "DecoupledSMC",
    "Decoupling",
    "DecouplingError",
    "HubEstimator",
    "JointLinearisedSMC",
    "LinkParams",
    "Metrics",
    "Model",
    "MotorElectrics",
    "Observer",
    "OutputFeedback",
    "PartialSMC",
    "QuinticSlew",
    "Recorder",
    "Reference",
    "Rig",
    "RunningMetrics",
    "SMCGains",
    "Sampled",
    "SensorNoise",
    "Sensors",
    "Setpoint",
    "ShapedSlew",
    "Spec",
    "StateSpace",
    "Store",
    "Trajectory",
    "as_reference",
    "build_model",
    "check_sampled_loop",
    "check_step_size",
    "closed_loop_jacobian",
    "closed_loop_statespace",
    "control_law",
    "controllers",
    "decouple",
    "discretise",
    "final_error",
    "frequency_response",
    "joint_settle_time",
    "loop_at_input",
    "loop_margins",
    "max_modal_tip",
    "max_stable_dt",
    "peak_voltage",
    "plant",
    "plots",
    "reaching_time",
    "references",
    "relative_degrees",
    "sampled_loop_matrix",
    "sampled_spectral_radius",
    "settle_time",
    "simulate",
    "simulate_batch",
    "simulate_jvp",
    "slew",
    "slew_target",
    "slew_time",
    "sliding_surface",
    "switch",
    "tip_deflection",
    "to_control",
    "to_statespace",
    "trajectory_from_states",
    "trajectory_metrics",
    "truncate",
    "truth_model",
    "with_motor",
]
