"""A memory-bounded robust tuning cost over a batch of plants, and the batch plant builder.

``robust_evaluate`` / ``robust_cost`` give the tuning cost of ``tuning.cost`` on every
plant of a batch (``tuning.cost.evaluate_plant``), aggregated by ``aggregate_plants`` (mean,
CVaR_alpha or the soft failure rate), with bounded memory for reverse mode: the plants go
through ``lax.map`` in chunks, each chunk's closed loops under ``jax.checkpoint``, so the
backward pass holds the residuals of one chunk at a time.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from ..cost import RISKS, Evaluation, aggregate_plants, evaluate_plant
from ..problem import TuningProblem


def _check_plants(plants: Any) -> int:
    if not isinstance(plants, jf.Model) or np.ndim(plants.A) != 3:
        shape = np.shape(plants.A) if isinstance(plants, jf.Model) else None
        raise ValueError(
            "plants must be a jf.Model with a leading batch axis (tuning.build_plants), got "
            + (f"a Model with A of shape {shape}" if shape is not None else type(plants).__name__)
        )
    n = int(plants.A.shape[0])
    if n < 1:
        raise ValueError("plants must hold at least one plant, got an empty batch")
    return n


def robust_evaluate(
    problem: TuningProblem,
    controller: Any,
    plants: jf.Model,
    risk: str = "mean",
    cvar_alpha: float = 0.9,
    *,
    reference: Any = None,
    chunk_size: int = 8,
    checkpoint: bool = True,
) -> Evaluation:
    """``tuning.cost.evaluate`` over a batch of plants, aggregated, with bounded memory.

    The same ``Evaluation`` as ``tuning.cost.evaluate_batch_plants`` (``cost`` is the mean
    or CVaR_alpha of ``plant_costs``, or for ``risk="pass"`` the soft failure rate;
    ``metrics`` are worst cases; ``feasible`` means every plant), but the plants go through
    ``lax.map`` in chunks of ``chunk_size`` (vmapped inside a chunk) and each chunk's
    closed loops are wrapped in ``jax.checkpoint``. Reverse mode then keeps only the chunk
    inputs during the forward pass and recomputes one chunk at a time in the backward pass:
    peak memory ~ chunk_size * horizon instead of n_plants * horizon, for about one extra
    forward pass of compute. Forward mode (``jax.jacfwd``) works on it too.

    Args:
        problem: the tuning problem (weights, horizon, limits, spec).
        controller: the ``jf.Controller`` (``None``: ``problem.controller``); differentiate
            with respect to its leaves.
        plants: a ``jf.Model`` with a leading batch axis (``build_plants``).
        risk: ``"mean"``, ``"cvar"`` or ``"pass"`` (``tuning.cost.RISKS``).
        cvar_alpha: the CVaR level, in [0, 1).
        reference: the ``jf.Reference`` to track (``None``: ``problem.reference``).
        chunk_size: plants per chunk (>= 1).
        checkpoint: recompute each chunk in the backward pass (``jax.checkpoint``).
    """
    if risk not in RISKS:
        raise ValueError(f"risk must be one of {RISKS}, got {risk!r}")
    number = isinstance(cvar_alpha, (int, float, np.floating)) and not isinstance(cvar_alpha, bool)
    if not (number and 0.0 <= cvar_alpha < 1.0):
        raise ValueError(f"cvar_alpha must lie in [0, 1), got {cvar_alpha!r}")
    if not isinstance(chunk_size, (int, np.integer)) or isinstance(chunk_size, bool) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    n = _check_plants(plants)
    controller = problem.controller if controller is None else controller
    reference = problem.reference if reference is None else reference
    chunk = min(int(chunk_size), n)
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    padded = jax.tree_util.tree_map(
        lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a, plants
    )
    grouped = jax.tree_util.tree_map(lambda a: a.reshape(n_chunks, chunk, *a.shape[1:]), padded)
    one = evaluate_plant(problem, risk)

    def run_chunk(ctrl, ref, plants_c):
        return jax.vmap(lambda p: one(ctrl, ref, p))(plants_c)

    if checkpoint:
        run_chunk = jax.checkpoint(run_chunk)
    per = jax.lax.map(lambda pc: run_chunk(controller, reference, pc), grouped)
    per = jax.tree_util.tree_map(lambda a: a.reshape(n_chunks * chunk, *a.shape[2:])[:n], per)
    return aggregate_plants(per, risk, cvar_alpha)


def robust_cost(
    controller: Any,
    problem: TuningProblem,
    plants: jf.Model,
    *,
    risk: str = "mean",
    cvar_alpha: float = 0.9,
    chunk_size: int = 8,
    checkpoint: bool = True,
    reference: Any = None,
) -> jax.Array:
    """Mean or CVaR_alpha over ``plants`` of the tuning cost of ``controller``, or their soft
    failure rate for ``risk="pass"`` (a scalar, [-]).

    ``problem`` is the tuning problem: the controller is designed on ``problem.model`` and
    judged by ``problem.weights``; ``plants`` is a ``jf.Model`` with a leading batch axis
    (``build_plants``). Differentiate with ``jax.grad`` (memory ~ ``chunk_size`` plants'
    trajectories, see ``robust_evaluate``) or ``jax.jacfwd`` (memory independent of the
    horizon, one forward pass per parameter).

    Example:
        >>> plants = build_plants(sample(jax.random.key(1), 256).params)
        >>> grad = jax.grad(lambda g: robust_cost(ctrl.replace(gains=g), problem, plants, risk="cvar"))(ctrl.gains)
    """
    return robust_evaluate(
        problem, controller, plants, risk, cvar_alpha, reference=reference, chunk_size=chunk_size, checkpoint=checkpoint
    ).cost


def build_plants(
    params: jf.LinkParams,
    n_elements: int = 40,
    n_modes: int = 2,
    *,
    pzt_cross_stiffness: bool = True,
    truth_modes: int = 0,
) -> jf.Model:
    """``jaxflex.build_model`` over a batch of parameters (``vmap``, one eigenproblem each); with
    ``truth_modes`` > ``n_modes``, each parameter set's truth model (``jf.truth_model``) instead."""
    if not isinstance(params, jf.LinkParams):
        raise ValueError(f"params must be a batch of jf.LinkParams (e.g. tuning.sample(...).params), got "
                         f"{type(params).__name__}")  # fmt: skip
    if np.ndim(params.rho) != 1:
        raise ValueError(
            f"params must hold a batch of parameter sets (a leading sample axis on every field), got "
            f"params.rho of shape {np.shape(params.rho)}"
        )
    params.validate()
    if truth_modes > n_modes:
        n_el = max(int(n_elements), jf.plant.min_elements(int(truth_modes)))
        return truth_builder(n_el, int(truth_modes), bool(pzt_cross_stiffness))(params)
    return plant_builder(int(n_elements), int(n_modes), bool(pzt_cross_stiffness))(params)


@functools.lru_cache(maxsize=16)
def truth_builder(n_elements: int, n_modes: int, cross: bool):
    """``plant_builder`` of truth models (``jf.truth_model``)."""
    return jax.jit(jax.vmap(lambda p: jf.truth_model(p, n_modes, n_elements, pzt_cross_stiffness=cross)))


@functools.lru_cache(maxsize=16)
def plant_builder(n_elements: int, n_modes: int, cross: bool):
    """One jitted batch builder per discretisation (compiled once per batch shape)."""
    return jax.jit(jax.vmap(lambda p: jf.build_model(p, n_elements, n_modes, pzt_cross_stiffness=cross)))
