"""Control laws: pytrees evaluated as ``controller(t, x, reference) -> (u, aux)``, and the
pieces they are built from: the Falb–Wolovich decoupling (``decouple``, paper §3) and the
first-order sliding mode law (``SMCGains``, ``control_law``, paper §4).

The structures: ``DecoupledSMC`` (the paper's full decoupling), ``JointLinearisedSMC`` (the
paper's joint-only linearisation), ``CollocatedSMC`` (rigid-body computed torque on the hub
angle and rate), ``PartialSMC`` (the collocated joint plus PZT damping channels) and ``LQR``
(state feedback about the reference from a Riccati equation JAX differentiates,
``solve_care``).

A controller is built from the nominal model and holds everything it needs (gains,
feedback matrices; flags such as the switching function as static fields). ``u`` is the
commanded voltage per input [V] ([u_m, u_p^1, ...]); ``aux`` is what the law exposes,
for example the sliding surfaces, and is stored in the ``Trajectory``. The integrator
(``jaxflex.simulate``) evaluates the controller at every RK4 stage at that stage's time,
on the measured state (the plant's state plus any sensor noise).

A new control law is one small module: subclass ``Controller``, register it as a
dataclass pytree (``jax.tree_util.register_dataclass``) and implement ``__call__``; it then
runs through ``simulate``, ``jit``, ``vmap``, ``grad``, the tuner and Monte Carlo.
"""

from ._base import Controller as Controller
from ._collocated import CollocatedSMC as CollocatedSMC
from ._collocated import PartialSMC as PartialSMC
from ._decoupled import DecoupledSMC as DecoupledSMC
from ._decoupling import Decoupling as Decoupling
from ._decoupling import DecouplingError as DecouplingError
from ._decoupling import decouple as decouple
from ._decoupling import relative_degrees as relative_degrees
from ._estimators import HubEstimator as HubEstimator
from ._estimators import Observer as Observer
from ._estimators import OutputFeedback as OutputFeedback
from ._estimators import kalman_gain as kalman_gain
from ._estimators import solve_dare as solve_dare
from ._joint import JointLinearisedSMC as JointLinearisedSMC
from ._lqr import LQR as LQR
from ._riccati import lqr_gain as lqr_gain
from ._riccati import solve_care as solve_care
from ._smc import SWITCHING as SWITCHING
from ._smc import SMCGains as SMCGains
from ._smc import control_law as control_law
from ._smc import sliding_surface as sliding_surface
from ._smc import switch as switch

__all__ = [
    "LQR",
    "SWITCHING",
    "CollocatedSMC",
    "Controller",
    "DecoupledSMC",
    "Decoupling",
    "DecouplingError",
    "HubEstimator",
    "JointLinearisedSMC",
    "Observer",
    "OutputFeedback",
    "PartialSMC",
    "SMCGains",
    "control_law",
    "decouple",
    "kalman_gain",
    "lqr_gain",
    "relative_degrees",
    "sliding_surface",
    "solve_care",
    "solve_dare",
    "switch",
]
