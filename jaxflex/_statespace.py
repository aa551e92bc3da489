"""The model and linearised closed loops as state-space systems, for the tools control
engineers already use (numpy arrays; python-control through ``to_control``).

``to_statespace(model)`` is the open loop x' = A x + B u, y = C x + D u with named states,
inputs and outputs (and, by default, the tip deflection w(L) = sum_i phi_i(L) a_i as a last
output). ``closed_loop_statespace(plant, controller)`` linearises any ``jf.Controller`` on a
plant at rest with zero tracking error (``jax.jacfwd``, where a smoothed switch is steepest;
exact for a law linear in the state, such as ``jf.LQR``) with the set-points of a
``jf.Setpoint`` as its inputs. ``frequency_response`` evaluates C (jωI - A)^-1 B + D.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .plant import Model
from .references import Setpoint


@dataclasses.dataclass(frozen=True)
class StateSpace:
    """A linear system x' = A x + B u, y = C x + D u (numpy arrays) with names and units.

    Attributes:
        A, B, C, D: the matrices, shapes (n, n), (n, m), (p, n), (p, m).
        states, inputs, outputs: names with units, e.g. ``"theta [rad]"``, ``"u_m [V]"``.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    @property
    def poles(self) -> np.ndarray:
        """Eigenvalues of A [1/s], sorted by real part, then imaginary part."""
        ev = np.linalg.eigvals(self.A)
        return ev[np.lexsort((ev.imag, ev.real))]


def _state_names(n_modes: int) -> tuple[str, ...]:
    modes = [f"a_{i + 1} [m]" for i in range(n_modes)]
    rates = [f"a_{i + 1}_dot [m/s]" for i in range(n_modes)]
    return ("theta [rad]", *modes, "theta_dot [rad/s]", *rates)


def _output_rows(model: Model, tip: bool) -> tuple[np.ndarray, tuple[str, ...]]:
    C = np.asarray(model.C, dtype=float)
    names = ["y_joint [m] (L theta)", *(f"y_mode{i + 1} [m] (phi_{i + 1}(L) a_{i + 1})" for i in range(model.n_modes))]
    if tip:
        C = np.vstack([C, C[1:].sum(axis=0)])
        names.append("tip [m] (w(L) = sum_i phi_i(L) a_i)")
    return C, tuple(names)


def to_statespace(model: Model, *, tip: bool = True) -> StateSpace:
    """The open-loop model as a ``StateSpace``: inputs [u_m, u_p^1, ...] [V], outputs the
    model's C (y_1 = L theta, y_{1+i} = phi_i(L) a_i [m]) and, with ``tip``, w(L) [m]."""
    if not isinstance(model, Model):
        raise TypeError(f"model must be a jaxflex.Model (build_model), got {type(model).__name__}")
    A, B = np.asarray(model.A, dtype=float), np.asarray(model.B, dtype=float)
    C, outputs = _output_rows(model, tip)
    inputs = ("u_m [V]", *(f"u_p{i + 1} [V]" for i in range(model.n_inputs - 1)))
    return StateSpace(A, B, C, np.zeros((C.shape[0], B.shape[1])), _state_names(model.n_modes), inputs, outputs)


def _linearised(plant: Model, controller: Any) -> tuple[jax.Array, jax.Array]:
    """(d x'/d x, d x'/d r) of ``controller`` on ``plant`` at x = 0, r = 0, t = 0."""
    dtype = jnp.result_type(plant.A)
    x0 = jnp.zeros(plant.n_states, dtype)
    r0 = jnp.zeros(plant.n_outputs, dtype)

    def rhs(x, r):
        u, _ = controller(jnp.zeros((), dtype), x, Setpoint(r))
        return plant.A @ x + plant.B @ u

    return jax.jacfwd(rhs, argnums=(0, 1))(x0, r0)


_linearised_jit = jax.jit(_linearised)


def closed_loop_statespace(plant: Model, controller: Any, *, tip: bool = True) -> StateSpace:
    """``controller`` on ``plant`` linearised at rest with zero tracking error (no saturation).

    Inputs: the set-point of every output, r = [L theta_d, phi_i(L) a_i,d] [m] (a
    ``jf.Setpoint``); outputs as ``to_statespace``. A = the closed-loop Jacobian (as
    ``jf.closed_loop_jacobian``), B = d x' / d r.
    """
    if not isinstance(plant, Model):
        raise TypeError(f"plant must be a jaxflex.Model (build_model), got {type(plant).__name__}")
    try:  # one compiled program (operation by operation: ~1 s on the CPU the first time)
        A, B = _linearised_jit(plant, controller)
    except TypeError:  # a controller that is not a pytree cannot be a jit argument: the same, eagerly
        A, B = _linearised(plant, controller)
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ValueError("the linearised closed loop is not finite: check the controller's gains and the plant")
    C, outputs = _output_rows(plant, tip)
    inputs = tuple(f"r_{name.split(' ')[0]} [m]" for name in outputs[: plant.n_outputs])
    return StateSpace(A, B, C, np.zeros((C.shape[0], B.shape[1])), _state_names(plant.n_modes), inputs, outputs)


def frequency_response(system: StateSpace, omega: Sequence[float] | np.ndarray) -> np.ndarray:
    """C (j omega I - A)^-1 B + D at each angular frequency [rad/s]: shape (p, m, n_omega), complex."""
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    if omega.ndim != 1 or not np.all(np.isfinite(omega)):
        raise ValueError(f"omega must be finite angular frequencies [rad/s], got {omega.tolist()}")
    n = system.A.shape[0]
    out = np.empty((system.C.shape[0], system.B.shape[1], omega.size), dtype=complex)
    for k, w in enumerate(omega):
        out[:, :, k] = system.C @ np.linalg.solve(1j * w * np.eye(n) - system.A, system.B) + system.D
    return out


def to_control(system: StateSpace | Model) -> Any:
    """A python-control ``StateSpace`` of a ``StateSpace`` (or of a model's open loop).

    Needs python-control (``pip install 'jaxflex[control]'``).
    """
    try:
        import control
    except ImportError:
        raise ImportError("to_control needs python-control: pip install 'jaxflex[control]'") from None
    if isinstance(system, Model):
        system = to_statespace(system)
    if not isinstance(system, StateSpace):
        raise TypeError(f"system must be a jaxflex.StateSpace or Model, got {type(system).__name__}")
    return control.ss(
        system.A,
        system.B,
        system.C,
        system.D,
        states=list(system.states),
        inputs=list(system.inputs),
        outputs=list(system.outputs),
    )
