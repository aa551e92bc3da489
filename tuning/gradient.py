"""The tuner's gradient: reverse mode through the RK4 loop, or forward sensitivities.

``value_and_grad`` of the tuning cost has two ways through a run of n steps:

* **reverse** (``jax.value_and_grad``): one forward pass that stores every stage's matrix
  products (the loop's checkpoint policy; the rest is recomputed), then a reverse pass. Its
  cost does not grow with the number of parameters p.
* **forward** (``forward_value_and_grad``): ``jf.simulate_jvp`` carries the p state
  sensitivities dx/dθ_j through the same RK4 stages as the state (no residuals, no
  reverse pass through the loop), then one reverse pass over the stored samples gives
  the cost's derivative with respect to the states and θ, contracted with dx/dθ. Its cost
  grows with p.

``"auto"`` picks forward for p <= ``FORWARD_MAX_PARAMS`` on one plant with the built-in
cost, reverse otherwise (robust tuning over a batch of plants and custom cost functions
always take reverse mode). Both give the same gradient to round-off (the tests compare
them to 1e-10 relative). ``jaxflex bench`` (row 3) times both against a forward run.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

import jaxflex as jf

from .cost import Evaluation, evaluate, evaluate_trajectory
from .problem import TuningProblem
from .space import Space

GRADIENTS = ("auto", "forward", "reverse")
FORWARD_MAX_PARAMS = 2
"""``"auto"`` takes forward mode up to this many parameters: measured on the CPU (README, "The
gradient"), forward and reverse mode cost the same at 2 parameters and reverse mode is cheaper
from 3 on (the default slew job tunes 4, the paper's job 6)."""


def check_gradient(gradient: str) -> None:
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient must be one of {GRADIENTS}, got {gradient!r}")


def resolve_gradient(gradient: str, n_params: int, *, robust: bool, custom_cost: bool, sampled: bool = False) -> str:
    """``"forward"`` or ``"reverse"`` for a tuning run (see the module docstring; a sampled loop,
    ``jf.Sampled``, is differentiated in reverse mode only)."""
    check_gradient(gradient)
    if sampled:
        if gradient == "forward":
            raise ValueError(
                "gradient='forward' runs the continuous loop's sensitivities; a sampled loop takes 'reverse'"
            )
        return "reverse"
    if gradient == "forward" and (robust or custom_cost):
        what = "a batch of plants (robust tuning)" if robust else "a custom cost function (evaluate_fn)"
        raise ValueError(f"gradient='forward' needs one plant and the built-in cost; this run has {what}")
    if gradient != "auto":
        return gradient
    return "forward" if n_params <= FORWARD_MAX_PARAMS and not (robust or custom_cost) else "reverse"


def parameter_tangents(space: Space, theta: jax.Array) -> tuple[tuple[Any, Any], tuple[Any, Any]]:
    """((controller, reference) at θ, their derivatives along each θ_j: leading axis p)."""
    basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
    return jax.vmap(lambda e: jax.jvp(space.unflatten, (theta,), (e,)), out_axes=((None, None), 0))(basis)


def forward_value_and_grad(
    problem: TuningProblem, space: Space, theta: jax.Array
) -> tuple[tuple[jax.Array, tuple[Evaluation, Any, Any]], jax.Array]:
    """``jax.value_and_grad(cost, has_aux=True)(θ)`` of ``tuning.cost.evaluate`` on the
    nominal plant, by forward sensitivities (``jf.simulate_jvp``): ((cost, (evaluation,
    controller, reference)), gradient)."""
    (controller, reference), tangents = parameter_tangents(space, theta)
    u_limit = problem.limits if problem.saturate else None
    t_final, dt = float(problem.t_final), float(problem.dt)
    traj, dx = jf.simulate_jvp(problem.model, controller, reference, tangents, t_final=t_final, dt=dt, u_limit=u_limit)

    def cost_of_states(th, xs):
        c, r = space.unflatten(th)
        ev = evaluate_trajectory(problem, jf.trajectory_from_states(problem.model, c, r, xs, dt=dt, u_limit=u_limit), r)
        return ev.cost, (ev, c, r)

    value, vjp, aux = jax.vjp(cost_of_states, theta, traj.x, has_aux=True)
    g_theta, g_x = vjp(jnp.ones_like(value))
    return (value, aux), g_theta + jnp.einsum("nx,pnx->p", g_x, dx)


def value_and_grad(problem: TuningProblem, space: Space, gradient: str = "auto"):
    """θ -> ((cost, (evaluation, controller, reference)), dcost/dθ) of ``tuning.cost.evaluate``
    on the nominal plant, the way the tuner differentiates it (``gradient``: ``"auto"``,
    ``"forward"`` or ``"reverse"``; see the module docstring). Pure JAX: jit it."""
    mode = resolve_gradient(gradient, len(space.names()), robust=False, custom_cost=False, sampled=problem.sampled)
    if mode == "forward":
        return lambda theta: forward_value_and_grad(problem, space, theta)

    def cost(theta):
        controller, reference = space.unflatten(theta)
        ev = evaluate(problem, controller, None, reference)
        return ev.cost, (ev, controller, reference)

    return jax.value_and_grad(cost, has_aux=True)
