"""Control laws: pytrees evaluated as ``controller(t, x, reference) -> (u, aux)``.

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
from ._decoupled import DecoupledSMC as DecoupledSMC
from ._joint import JointLinearisedSMC as JointLinearisedSMC

__all__ = ["Controller", "DecoupledSMC", "JointLinearisedSMC"]
