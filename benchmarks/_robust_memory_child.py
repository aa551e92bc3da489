"""One robust tuning step in this process: ``python -m benchmarks._robust_memory_child CONFIG_JSON``.

Run by ``jaxflex robust-memory`` (``benchmarks.memory_bench``) in a fresh process per
configuration, so that the peak resident set size it reports (``resource.getrusage``, the
high-water mark of the whole process) belongs to that step alone. Builds the sampled plants,
then times the value and reverse-mode gradient of ``tuning.robust_cost`` with respect to the
controller's gains twice (the first call compiles) and prints one line
``RESULT {json}`` with the memory before the step, the peak, both times, the value and
whether the gradient is finite.

CONFIG_JSON holds ``plants``, ``chunk_size``, ``risk``, ``cvar_alpha``, ``t_final``, ``dt``,
``checkpoint``, ``seed`` and the gains ``lam``, ``k``, ``eps`` (one entry per channel).
"""

from __future__ import annotations

import json
import resource
import sys
import time
from collections.abc import Sequence
from typing import Any

REQUIRED = ("plants", "chunk_size", "risk", "cvar_alpha", "t_final", "dt", "checkpoint", "seed", "lam", "k", "eps")


def rss_mib() -> float:
    """Peak resident set size of this process so far [MiB] (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def measure(cfg: dict[str, Any]) -> dict[str, Any]:
    """Build the plants, then time two value-and-gradient steps of ``robust_cost``; the measures as a dict."""
    import jax
    import jax.numpy as jnp

    import jaxflex as jf
    import tuning
    from tuning.montecarlo import build_plants, robust_cost

    gains = jf.SMCGains.create(cfg["lam"], cfg["k"], cfg["eps"])
    problem = tuning.default_problem(t_final=cfg["t_final"], dt=cfg["dt"], saturate=True, gains=gains)
    controller = problem.controller
    samples = tuning.sample(jax.random.key(cfg["seed"]), cfg["plants"])
    plants = jax.block_until_ready(build_plants(samples.params))
    before = rss_mib()

    def cost(g):
        return robust_cost(
            controller.replace(gains=g),
            problem,
            plants,
            risk=cfg["risk"],
            cvar_alpha=cfg["cvar_alpha"],
            chunk_size=cfg["chunk_size"],
            checkpoint=cfg["checkpoint"],
        )

    step = jax.jit(jax.value_and_grad(cost))
    t0 = time.perf_counter()
    value, grad = jax.block_until_ready(step(controller.gains))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(step(controller.gains))
    second = time.perf_counter() - t0
    finite = all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(grad))
    return {
        "rss_before_step_MiB": before,
        "peak_rss_MiB": rss_mib(),
        "first_step_s": first,
        "step_s": second,
        "value": float(value),
        "grad_finite": finite,
    }


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if len(argv) != 1:
        print("usage: python -m benchmarks._robust_memory_child CONFIG_JSON", file=sys.stderr)
        return 2
    cfg = json.loads(argv[0])
    missing = [key for key in REQUIRED if key not in cfg]
    if missing:
        print(f"robust-memory child: the configuration lacks {missing}", file=sys.stderr)
        return 2
    print("RESULT " + json.dumps(measure(cfg)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
