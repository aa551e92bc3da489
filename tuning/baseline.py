"""Gradient-free baselines on the same vmapped simulation: CMA-ES and random search.

Both search the tuner's space (a ``tuning.space.Space``, e.g. ``tuning.gain_space``: log-gains
in box bounds) and evaluate one population per jitted, vmapped call of the same cost as the
tuner. They are
the reference the gradient tuner is measured against (closed-loop simulations needed to
reach a target cost), and the tool to use where gradients are useless, e.g. with
``sign`` switching.

CMA-ES is the (μ/μ_w, λ) evolution strategy with cumulative step-size adaptation and rank-1
plus rank-μ covariance updates (Hansen, "The CMA Evolution Strategy: A Tutorial", 2016,
default parameters). Samples outside the bounds are clipped before they are evaluated.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from .cost import evaluate
from .problem import TuningProblem
from .space import Space, smc_gains

METHODS = ("cmaes", "random")


@dataclasses.dataclass
class BaselineResult:
    """Outcome of a gradient-free search.

    Attributes:
        method: ``"cmaes"`` or ``"random"``.
        controller, reference: the best pair found.
        theta: its point in the space.
        cost: its cost.
        n_simulations: closed-loop simulations run.
        simulations_to_target: simulations until the first point with cost <= target
            (None if no target was given or it was not reached).
        best_so_far: best cost after each population, with ``simulations`` counts.
    """

    method: str
    controller: Any
    reference: Any
    theta: np.ndarray
    cost: float
    n_simulations: int
    simulations_to_target: int | None
    best_so_far: list[dict]

    @property
    def gains(self) -> jf.SMCGains | None:
        """The best controller's SMC gains (None for a controller without them)."""
        return smc_gains(self.controller)


def _cost(problem: TuningProblem, space: Space, theta: jax.Array) -> jax.Array:
    controller, reference = space.unflatten(theta)
    return evaluate(problem, controller, None, reference).cost


def _population_cost(problem: TuningProblem, space: Space):
    @jax.jit
    def cost(thetas):
        return jax.vmap(lambda th: _cost(problem, space, th))(thetas)

    return cost


def search(
    problem: TuningProblem,
    space: Space,
    *,
    method: str = "cmaes",
    budget: int = 2000,
    popsize: int | None = None,
    sigma0: float = 1.0,
    seed: int = 0,
    target: float | None = None,
    progress: bool = False,
) -> BaselineResult:
    """Minimise the tuning cost without gradients.

    Args:
        problem, space: the cost and the search space of the gradient tuner.
        method: ``"cmaes"`` (default) or ``"random"`` (uniform in the log-space box).
        budget: maximum number of closed-loop simulations.
        popsize: points per generation / batch (default 4 + 3 ln n for CMA-ES, 16 for random).
        sigma0: CMA-ES initial step in log-gain units (1.0 = a factor e).
        seed: seed of NumPy's generator.
        target: stop at the first population that reaches this cost.
        progress: draw a progress bar (``jf.io.Progress``).
    """
    if method not in METHODS:
        raise ValueError(f"baseline method must be one of {METHODS}, got {method!r}")
    if not isinstance(budget, (int, np.integer)) or budget < 1:
        raise ValueError(f"baseline budget must be a positive integer, got {budget!r}")
    if not (sigma0 > 0 and math.isfinite(sigma0)):
        raise ValueError(f"sigma0 must be > 0, got {sigma0!r}")
    n = space.n_params
    if n < 1:
        raise ValueError("baseline: the space selects no free entry")
    lam_pop = popsize or (4 + int(3 * math.log(n)) if method == "cmaes" else 16)
    if lam_pop < 2:
        raise ValueError(f"popsize must be >= 2, got {lam_pop}")
    rng = np.random.default_rng(seed)
    cost_fn = _population_cost(problem, space)
    lo, hi = space.lo, space.hi
    best_theta, best_cost = None, math.inf
    n_sims, to_target = 0, None
    trace: list[dict] = []
    bar = jf.io.Progress(budget, method) if progress else None

    if method == "cmaes":
        mu = lam_pop // 2
        w = math.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
        w /= w.sum()
        mueff = 1.0 / np.sum(w**2)
        cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
        cs = (mueff + 2) / (n + mueff + 5)
        c1 = 2 / ((n + 1.3) ** 2 + mueff)
        cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
        damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + cs
        chi_n = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))
        mean = np.asarray(space.initial(), dtype=float)
        sigma = float(sigma0)
        C = np.eye(n)
        pc, ps = np.zeros(n), np.zeros(n)
        B, D = np.eye(n), np.ones(n)
        gen = 0
    while n_sims + lam_pop <= budget:
        if method == "cmaes":
            z = rng.standard_normal((lam_pop, n))
            y = (z * D) @ B.T
            x = np.clip(mean + sigma * y, lo, hi)
        else:
            x = rng.uniform(lo, hi, size=(lam_pop, n))
        costs = np.asarray(cost_fn(jnp.asarray(x)), dtype=float)
        costs = np.where(np.isfinite(costs), costs, np.inf)
        i = int(np.argmin(costs))
        if costs[i] < best_cost:
            best_cost, best_theta = float(costs[i]), x[i].copy()
        if target is not None and to_target is None and np.any(costs <= target):
            to_target = n_sims + 1 + int(np.flatnonzero(costs <= target)[0])
        n_sims += lam_pop
        trace.append({"simulations": n_sims, "best_cost": best_cost})
        if bar is not None:
            bar.update(lam_pop, f"best {best_cost:.4g}")
        if to_target is not None:
            break
        if method == "cmaes":
            order = np.argsort(costs)[:mu]
            # Use the clipped points' steps so that the update sees what was evaluated.
            y_sel = (x[order] - mean) / sigma
            old_mean = mean
            mean = mean + sigma * (w @ y_sel)
            inv_sqrt_c = B @ np.diag(1 / D) @ B.T
            ps = (1 - cs) * ps + math.sqrt(cs * (2 - cs) * mueff) * inv_sqrt_c @ (mean - old_mean) / sigma
            gen += 1
            hsig = np.linalg.norm(ps) / math.sqrt(1 - (1 - cs) ** (2 * gen)) / chi_n < 1.4 + 2 / (n + 1)
            pc = (1 - cc) * pc + hsig * math.sqrt(cc * (2 - cc) * mueff) * (mean - old_mean) / sigma
            rank_mu = (y_sel.T * w) @ y_sel
            C = (1 - c1 - cmu) * C + c1 * (np.outer(pc, pc) + (1 - hsig) * cc * (2 - cc) * C) + cmu * rank_mu
            sigma *= math.exp((cs / damps) * (np.linalg.norm(ps) / chi_n - 1))
            C = 0.5 * (C + C.T)
            evals, B = np.linalg.eigh(C)
            D = np.sqrt(np.maximum(evals, 1e-20))
    if bar is not None:
        bar.close()
    if best_theta is None:
        raise ValueError(f"baseline budget {budget} is smaller than one population ({lam_pop})")
    controller, reference = space.unflatten(jnp.asarray(best_theta))
    return BaselineResult(
        method=method,
        controller=controller,
        reference=reference,
        theta=best_theta,
        cost=best_cost,
        n_simulations=n_sims,
        simulations_to_target=to_target,
        best_so_far=trace,
    )
