"""The closed loop in diffrax: the library a JAX user picks instead of jaxflex.

The vector field is what a diffrax user writes with jaxflex's pieces: the controller of the loop
(``u = controller(t, x, reference)[0]``), clipped to ``u_limit``, and the plant's matrices,
``x' = A x + B clip(u)``, as a ``diffrax.ODETerm`` whose ``args`` is the controller (so that
``vmap`` and ``grad`` over the gains act on it). Two solvers:

* ``RK4``: the classical Runge--Kutta method, fixed steps (``ConstantStepSize``, ``dt0`` = the
  loop's dt, ``max_steps`` = the number of steps). diffrax (0.7) ships no classical RK4; it is
  defined the way diffrax defines its own explicit methods (``AbstractERK`` with a
  ``ButcherTableau``; no embedded error estimate, which a constant step size does not use);
* ``Tsit5`` with a ``PIDController`` (adaptive; ``atol`` per state, ``rtol`` times the state's scale).

Both save the final state only (``SaveAt(t1=True)``) unless output times are given, and use the
default adjoint (``RecursiveCheckpointAdjoint``) under ``grad``. diffrax is imported only inside
these functions (it is part of the optional ``bench`` extra).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, ClassVar  # ClassVar at module level: dataclasses reads the string annotations

import jax.numpy as jnp
import numpy as np

MAX_ADAPTIVE_STEPS = 100_000
"""``max_steps`` of the adaptive solves (the tightest tolerance of the sweeps takes ~10 000 steps)."""


def missing() -> str | None:
    """Why the diffrax entries cannot run (``None``: they can)."""
    import importlib.util

    if importlib.util.find_spec("diffrax") is None:
        return "diffrax is not installed (pip install 'jaxflex[bench]')"
    return None


@functools.cache
def rk4_solver() -> Any:
    """The classical RK4 as a diffrax solver (an ``AbstractERK`` with its Butcher tableau)."""
    import diffrax

    rk4_tableau = diffrax.ButcherTableau(
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        c=np.array([0.5, 0.5, 1.0]),
    )

    class RK4(diffrax.AbstractERK):
        """Classical 4th-order Runge--Kutta (4 stages, no error estimate: fixed steps only)."""

        tableau: ClassVar[diffrax.ButcherTableau] = rk4_tableau
        interpolation_cls: ClassVar[Callable[..., Any]] = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

        def order(self, terms):
            return 4

    return RK4()


def vector_field(loop: Any) -> Callable:
    """(t, x, controller) -> x' of the loop's plant under ``controller`` (jaxflex's controller, clipped)."""
    A, B = jnp.asarray(loop.model.A), jnp.asarray(loop.model.B)
    u_limit = jnp.asarray(loop.u_limit)
    reference = loop.reference

    def f(t, x, controller):
        u = controller(t, x, reference)[0]
        return A @ x + B @ jnp.clip(u, -u_limit, u_limit)

    return f


def _solve(loop, controller, solver, stepsize_controller, dt0, max_steps, ts, t_final):
    import diffrax

    saveat = diffrax.SaveAt(t1=True) if ts is None else diffrax.SaveAt(ts=jnp.asarray(ts))
    return diffrax.diffeqsolve(
        diffrax.ODETerm(vector_field(loop)),
        solver,
        t0=0.0,
        t1=t_final,
        dt0=dt0,
        y0=jnp.asarray(loop.x0),
        args=controller,
        saveat=saveat,
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
    )


def rk4(loop: Any, *, dt: float | None = None, ts: Any = None, t_final: float | None = None) -> Callable:
    """controller -> diffrax solution by fixed-step RK4 at ``dt`` (default the loop's) over ``t_final``.

    ``ts``: output times (default: the final state only). ``max_steps`` is the number of steps.
    """
    import diffrax

    dt = loop.dt if dt is None else float(dt)
    t_final = loop.t_final if t_final is None else float(t_final)
    n_steps = round(t_final / dt)

    def solve(controller):
        return _solve(loop, controller, rk4_solver(), diffrax.ConstantStepSize(), dt, n_steps, ts, t_final)

    return solve


def tsit5(
    loop: Any,
    *,
    ts: Any = None,
    t_final: float | None = None,
    max_steps: int = MAX_ADAPTIVE_STEPS,
) -> Callable:
    """(controller, rtol, atol) -> diffrax solution by adaptive Tsit5 with a ``PIDController``.

    ``rtol`` (a scalar) and ``atol`` (per state, shape (n_states,)) are arguments, so that one
    compilation serves every tolerance of a sweep.
    """
    import diffrax

    t_final = loop.t_final if t_final is None else float(t_final)

    def solve(controller, rtol, atol):
        pid = diffrax.PIDController(rtol=rtol, atol=atol)
        return _solve(loop, controller, diffrax.Tsit5(), pid, None, max_steps, ts, t_final)

    return solve


def final_state(solve: Callable) -> Callable:
    """The solution's final state: ``solve(...).ys[-1]``."""

    def run(*args):
        return solve(*args).ys[-1]

    return run
