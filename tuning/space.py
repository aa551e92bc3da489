"""The search space of the tuner: positive gains in log space, a mask, bounds and the ε rule.

The free parameters form one flat vector θ of natural logarithms: log λ_i and log k_i of
every free channel and, when ε is tuned, the log switching rate log(k_i / ε_i). Fixed
entries keep the values of the base gains. θ is clipped to box bounds after every step,
which is also what keeps RK4 stable under tracing: λ and k/ε never exceed
``TuningProblem.rate_limit()`` (half RK4's limit 2.78 / dt).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from .problem import TuningProblem


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """Map between a flat log-parameter vector θ and ``jf.SMCGains``.

    Attributes:
        base: gains supplying the fixed entries (and the starting point).
        free_lam, free_k: which channels' λ and k are optimised (tuples of bools).
        tune_eps: optimise the switching rate k/ε of every channel with a free k or λ.
        lo, hi: box bounds on θ (natural logs), shape (n_params,).
        problem: the problem whose ε rule and step size the space follows.
    """

    base: jf.SMCGains
    free_lam: tuple[bool, ...]
    free_k: tuple[bool, ...]
    tune_eps: bool
    lo: np.ndarray
    hi: np.ndarray
    problem: TuningProblem

    @property
    def n_params(self) -> int:
        return int(self.lo.shape[0])

    def names(self) -> list[str]:
        """Parameter names in θ order, e.g. ``log_lam_theta``, ``log_k_a1``, ``log_rate_a2``."""
        ch = self.problem.channel_names()
        out = [f"log_lam_{c}" for c, f in zip(ch, self.free_lam) if f]
        out += [f"log_k_{c}" for c, f in zip(ch, self.free_k) if f]
        if self.tune_eps:
            out += [f"log_rate_{c}" for c in ch]
        return out

    def base_rates(self) -> np.ndarray:
        """k/ε [1/s] per channel at the base gains: their own ε when ε is tuned (a tuning
        run continued from tuned gains starts where they are), else the ε rule's."""
        eps = self.base.eps if self.tune_eps else self.base_eps()
        return np.asarray(self.base.k, dtype=float) / np.asarray(eps, dtype=float)

    def base_eps(self) -> np.ndarray:
        if self.problem.eps_rule == "fixed":
            return np.asarray(self.base.eps, dtype=float)
        return np.asarray(self.problem.eps_for(np.asarray(self.base.k, dtype=float)))

    def initial(self) -> jnp.ndarray:
        """θ of the base gains (clipped into the bounds)."""
        lam = np.log(np.asarray(self.base.lam, dtype=float))
        k = np.log(np.asarray(self.base.k, dtype=float))
        parts = [lam[list(self.free_lam)], k[list(self.free_k)]]
        if self.tune_eps:
            parts.append(np.log(self.base_rates()))
        theta = np.concatenate(parts) if parts else np.zeros(0)
        return jnp.asarray(np.clip(theta, self.lo, self.hi))

    def clip(self, theta: jnp.ndarray) -> jnp.ndarray:
        return jnp.clip(theta, jnp.asarray(self.lo), jnp.asarray(self.hi))

    def gains(self, theta: jnp.ndarray) -> jf.SMCGains:
        """The ``SMCGains`` of θ (pure JAX; works under jit, grad and vmap over θ)."""
        n = self.problem.n_channels
        free_lam = np.flatnonzero(self.free_lam)
        free_k = np.flatnonzero(self.free_k)
        i = 0
        lam = jnp.asarray(self.base.lam)
        k = jnp.asarray(self.base.k)
        if free_lam.size:
            lam = lam.at[free_lam].set(jnp.exp(theta[i : i + free_lam.size]))
            i += free_lam.size
        if free_k.size:
            k = k.at[free_k].set(jnp.exp(theta[i : i + free_k.size]))
            i += free_k.size
        if self.tune_eps:
            eps = k / jnp.exp(theta[i : i + n])
        elif self.problem.eps_rule == "fixed":
            eps = jnp.asarray(self.base.eps)
        else:
            eps = self.problem.eps_for(k)
        return jf.SMCGains(lam=lam, k=k, eps=eps)


def gain_space(
    problem: TuningProblem,
    base: jf.SMCGains,
    *,
    free_lam: Any = True,
    free_k: Any = True,
    tune_eps: bool = False,
    lam_bounds: tuple[float, float] = (1e-3, math.inf),
    k_span: float = 1e6,
) -> GainSpace:
    """Build the search space around ``base`` gains.

    Args:
        problem: the tuning problem (its dt bounds the rates, its ε rule gives ε).
        base: starting gains; fixed entries keep their values.
        free_lam, free_k: a bool or one bool per channel (True: optimised).
        tune_eps: also optimise the switching rate k/ε per channel.
        lam_bounds: bounds on λ [1/s]; the upper one is capped at ``problem.rate_limit()``.
        k_span: k may move by this factor either way from its base value.

    Raises:
        ValueError: naming the setting, for masks of the wrong length, bad bounds, or base
            gains outside the region where RK4 is stable at ``problem.dt``.
    """
    n = problem.n_channels
    base.validate(n)
    masks = []
    for name, m in (("free_lam", free_lam), ("free_k", free_k)):
        arr = np.broadcast_to(np.asarray(m, dtype=bool), (n,)) if np.ndim(m) == 0 else np.asarray(m, dtype=bool)
        if arr.shape != (n,):
            raise ValueError(f"tuner.{name} must be a bool or {n} bools (one per channel), got {m!r}")
        masks.append(tuple(bool(x) for x in arr))
    rate_max = problem.rate_limit()
    lam_lo, lam_hi = float(lam_bounds[0]), min(float(lam_bounds[1]), rate_max)
    if not (0.0 < lam_lo < lam_hi):
        raise ValueError(f"tuner.lam_bounds must satisfy 0 < low < high <= {rate_max:.4g} 1/s, got {lam_bounds}")
    if not (k_span > 1.0 and math.isfinite(k_span)):
        raise ValueError(f"tuner.k_span must be a finite factor > 1, got {k_span!r}")
    lam0 = np.asarray(base.lam, dtype=float)
    k0 = np.asarray(base.k, dtype=float)
    space = GainSpace(base, masks[0], masks[1], bool(tune_eps), np.zeros(0), np.zeros(0), problem)
    rates = space.base_rates()
    # A relative 1e-9 of slack: gains tuned up to the bound come back with k/eps = bound
    # up to round-off.
    slack = rate_max * (1.0 + 1e-9)
    if np.any(lam0 > slack) or (problem.switching != "sign" and np.any(rates > slack)):
        raise ValueError(
            f"initial gains are too fast for dt = {problem.dt:g} s: lambda = {lam0.tolist()} and k/eps = "
            f"{rates.tolist()} 1/s must stay <= {rate_max:.4g} 1/s (half RK4's limit {jf.RK4_STABILITY_LIMIT} / dt)"
        )
    lo, hi = [], []
    for i in range(n):
        if masks[0][i]:
            lo.append(math.log(lam_lo))
            hi.append(math.log(lam_hi))
    for i in range(n):
        if masks[1][i]:
            k_hi = k0[i] * k_span
            if problem.eps_rule == "fixed" and not tune_eps and problem.switching != "sign":
                # A fixed eps bounds k through the switching rate k/eps.
                k_hi = min(k_hi, rate_max * float(np.asarray(base.eps)[i]))
            lo.append(math.log(k0[i] / k_span))
            hi.append(math.log(max(k_hi, k0[i])))
    if tune_eps:
        for _ in range(n):
            lo.append(0.0)  # k/eps >= 1 1/s
            hi.append(math.log(rate_max))
    return dataclasses.replace(space, lo=np.asarray(lo, dtype=float), hi=np.asarray(hi, dtype=float))
