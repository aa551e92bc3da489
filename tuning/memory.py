"""One memory estimate for every command: the peak bytes of a run from its shape, and the check against
what this machine has free.

Every command checks its run before it allocates (``simulate``, ``tune`` and ``tune --robust N``,
``montecarlo``, ``sweep``, ``compare``) and refuses one that would take more than ``FRACTION`` (half)
of the memory available, with a ``ValueError`` that names the setting to change and the largest value
that fits (``check``).

The estimates count what grows with the run, per step of the horizon, per plant or per sample, in
units of one stored sample of the closed loop (``LoopShape.sample_bytes``: t, x, y, r, u and
u_applied of one step), with constants measured from XLA's own buffer assignment (``jax.jit(f).lower(
...).compile().memory_analysis()``, jax 0.10 on the CPU; ``tests/test_memory.py`` checks one against it):

* every run: the scan's int32 step indices (4 bytes a step);
* a stored response (``simulate``, a Monte Carlo's ``"simulate"`` engine, a sweep's points): every
  stored sample, with the copies made while it is measured and written;
* a tuning step: what its gradient keeps per step of the horizon. Reverse mode (``tuning.gradient``)
  keeps the scan's carries and the RK4 stages' matrix products (the loop's ``dots_saveable``
  checkpoint policy), then the cost's cotangents of the stored response: 5.3 stored samples a step
  measured in the continuous loop, 7.2 in the sampled loop (its estimator and held commands).
  Forward mode carries the p state sensitivities: 2 stored samples per direction (1 + p). Robust
  tuning differentiates chunks of plants under ``jax.checkpoint`` (``robust_evaluate``): one chunk's
  residuals at a time, 4.5 stored samples per plant of the chunk, and holds the N plants built, each
  built by a FEM eigenproblem (four matrices of the beam's degrees of freedom while it is solved);
* a Monte Carlo batch: per sample its plant's FEM build and model, the loop's working set (about 16
  stored samples: it stores nothing per step with the ``"stream"`` engine), and the per-sample results
  of the whole study on the host (``RESULT_COPIES`` copies of a sample's record while the summary,
  tables and plots are made).

Available memory (``available_bytes``): the least of ``/proc/meminfo``'s ``MemAvailable``, the limit less
the use of the process's memory cgroup and of each above it (v2 ``memory.max``, v1
``memory.limit_in_bytes``), the physical memory, and on an accelerator the default device's free memory;
``None`` (no check) where none can be read. Tests replace ``available_bytes`` to try the refusals
without allocating.

It lives here, with the commands, not in ``jaxflex.simulate``: the core's ``simulate`` runs inside
``jit``, ``vmap`` and ``grad`` of its callers' programs and cannot know what they keep around it (a
gradient, a batch, the per-sample results), while each command knows its whole run and the option or
config key that sizes it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
from collections.abc import Callable
from typing import Any

GIB = 2**30
FRACTION = 0.5
"""Share of the available memory one run may take (the estimates are rounded up, not exact)."""

STEP_INDEX_BYTES = 4
"""The scan's int32 step indices, one per step, in every run (``jnp.arange(n_steps)`` scanned over)."""
WORKING_COPIES = 2
"""A stored response while ``jaxflex simulate`` measures and writes it (the metrics' temporaries, the host
copies, the file), as a multiple of the response: peak RSS measured 1.4x at 1000 s and 1.3x at 4000 s."""
REVERSE = 6.0
"""Stored samples a step that reverse mode keeps in the continuous loop (measured 4.2-5.3)."""
REVERSE_SAMPLED = 8.0
"""The same in the sampled loop (measured 7.2)."""
FORWARD = 2.5
"""Stored samples a step per direction (1 + p) of forward sensitivities (measured 2.0)."""
ROBUST_PER_PLANT = 5.0
"""Stored samples a step per plant of a checkpointed chunk (measured 4.0 continuous, 4.5 sampled)."""
ROBUST_BASE = 4.0
"""Stored samples a step a robust step keeps beside its chunk (the aggregate, the recomputed chunk's inputs)."""
SWEEP = 2.0
"""Stored samples a step per point of a sweep chunk (the response and the cost's temporaries)."""
FEM_MATRICES = 5
"""Matrices of the beam's degrees of freedom while a plant's FEM eigenproblem is solved (measured 4.0)."""
MC_LOOP = 16.0
"""Stored samples a Monte Carlo sample's closed loop works in (``"stream"``: measured 6.7 continuous, 11 sampled)."""
MC_SIMULATE = 1.5
"""Stored samples a saved step of the ``"simulate"`` engine takes with its metrics (measured 1.0-1.4)."""
MAX_DEVIATIONS = 40
"""Deviations a sample records at most, for a check that does not know the distribution (the default one: 13)."""
RESULT_COPIES = 6
"""Copies of a Monte Carlo sample's record (metrics, deviations) while the study is summarised and written."""


@dataclasses.dataclass(frozen=True)
class LoopShape:
    """The sizes of one closed loop: the plant integrated (a truth plant's, in the sampled loop)."""

    n_states: int
    n_outputs: int
    n_inputs: int
    itemsize: int = 8

    @classmethod
    def of(cls, plant: Any) -> LoopShape:
        """The shape of a loop on ``plant`` (a ``jf.Model``)."""
        import numpy as np

        itemsize = int(np.dtype(plant.A.dtype).itemsize)
        return cls(int(plant.n_states), int(plant.n_outputs), int(plant.n_inputs), itemsize)

    @property
    def sample_bytes(self) -> int:
        """One stored sample of a response: t, x, y, r, u, u_applied."""
        return self.itemsize * (1 + self.n_states + 2 * self.n_outputs + 2 * self.n_inputs)

    @property
    def plant_bytes(self) -> int:
        """One plant's model (A, B, C, M, K, ... of a ``jf.Model``, the sampled parameters)."""
        return self.itemsize * (4 * self.n_states**2 + 200)


def _read(path: str) -> str | None:
    try:
        return pathlib.Path(path).read_text()
    except (OSError, UnicodeDecodeError):
        return None


def _meminfo_available() -> int | None:
    text = _read("/proc/meminfo")
    for line in (text or "").splitlines():
        if line.startswith("MemAvailable:"):
            parts = line.split()
            if len(parts) >= 2 and parts[1].isdigit():
                return int(parts[1]) * 1024
    return None


def _cgroup_one(base: str, limit_name: str, used_name: str, cache_key: str) -> int | None:
    """One cgroup's limit less its use, its reclaimable page cache counted as free (``None``: no limit)."""
    limit, used = _read(f"{base}/{limit_name}"), _read(f"{base}/{used_name}")
    if limit is None or used is None or not limit.strip().isdigit() or not used.strip().isdigit():
        return None
    cap = int(limit.strip())
    if cap >= 2**60:  # cgroup v1's "no limit" (v2 writes "max")
        return None
    cache = 0
    for line in (_read(f"{base}/memory.stat") or "").splitlines():
        key, _, value = line.partition(" ")
        if key == cache_key and value.strip().isdigit():
            cache = int(value)
    return max(cap - int(used.strip()) + cache, 0)


def _cgroup_free() -> int | None:
    """The least free share of this process's memory cgroup and its ancestors (their limits all hold):
    cgroup v2 (``memory.max``) or v1 (``memory.limit_in_bytes``), as ``/proc/self/cgroup`` places it."""
    places = []
    for line in (_read("/proc/self/cgroup") or "").splitlines():
        hierarchy, _, rest = line.partition(":")
        controllers, _, path = rest.partition(":")
        if hierarchy == "0" and not controllers:
            places.append(("/sys/fs/cgroup", path, "memory.max", "memory.current", "inactive_file"))
        elif "memory" in controllers.split(","):
            places.append(
                ("/sys/fs/cgroup/memory", path, "memory.limit_in_bytes", "memory.usage_in_bytes", "total_inactive_file")
            )
    best = None
    for root, path, *names in places:
        parts = [p for p in path.strip().split("/") if p]
        for depth in range(len(parts), -1, -1):  # the cgroup, then each parent up to the mount's root
            free = _cgroup_one("/".join([root, *parts[:depth]]), *names)
            if free is not None:
                best = free if best is None else min(best, free)
    return best


def _physical() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def _device_free() -> int | None:
    """Free memory of the default device on an accelerator (``None`` on the CPU, whose memory is the host's)."""
    try:
        import jax

        if jax.default_backend() == "cpu":
            return None
        stats = jax.devices()[0].memory_stats() or {}
        limit = stats.get("bytes_limit")
        return None if limit is None else max(int(limit) - int(stats.get("bytes_in_use", 0)), 0)
    except Exception:  # a backend without memory statistics: the host's figures stand
        return None


def available_bytes() -> int | None:
    """Memory this process can still take [bytes]: the least of MemAvailable, the cgroup's free share, the
    physical memory and an accelerator's free memory; ``None`` where none is known."""
    known = [v for v in (_meminfo_available(), _cgroup_free(), _physical(), _device_free()) if v is not None]
    return min(known) if known else None


def gib(n: float) -> str:
    return f"{n / GIB:.3g} GiB"


def largest(need: Callable[[int], float], limit: float, hi: int, lo: int = 1) -> int:
    """The largest ``v`` in ``[lo, hi]`` with ``need(v) <= limit`` (``need`` non-decreasing), ``lo - 1`` if none."""
    if hi < lo or need(lo) > limit:
        return lo - 1
    a, b = lo, hi
    while a < b:
        m = (a + b + 1) // 2
        if need(m) <= limit:
            a = m
        else:
            b = m - 1
    return a


def check(
    need: Callable[[int], float],
    value: int,
    *,
    subject: str,
    param: str,
    show: Callable[[int], str] = str,
    counts: str = "",
    lo: int = 1,
    also: Callable[[], str] | None = None,
) -> None:
    """Refuse (``ValueError``) a run of size ``value`` whose estimate ``need(value)`` [bytes] exceeds
    ``FRACTION`` of ``available_bytes()``, naming ``param`` and the largest size in ``[lo, value)`` that fits.

    ``subject`` says what is sized (``"--samples 1000000000"``), ``counts`` what the bytes hold,
    ``show`` writes a size as the user gives it, ``also`` another way out (appended after "or").
    """
    avail = available_bytes()
    if avail is None:
        return
    limit = FRACTION * avail
    have = need(value)
    if have <= limit:
        return
    fits = largest(need, limit, value - 1, lo)
    where = f"more than half of this machine's {gib(avail)}"
    counted = f" ({counts})" if counts else ""
    other = also() if also is not None else ""
    if fits < lo:
        fix = f"even {param} = {show(lo)} needs {gib(need(lo))}" + (f": {other}" if other else ": free memory")
        raise ValueError(f"{subject} needs about {gib(have)}{counted}, {where}; {fix}")
    raise ValueError(
        f"{subject} needs about {gib(have)}{counted}, {where}: give {param} <= {show(fits)}"
        + (f", or {other}" if other else "")
    )


# --- the estimates [bytes] -------------------------------------------------------------------------------


def steps_of(t_final: float, dt: float) -> int:
    return max(round(float(t_final) / float(dt)), 1)


def simulate_bytes(shape: LoopShape, n_steps: int, every: int = 1) -> float:
    """A run that stores its response every ``every`` steps, while it is measured and written."""
    return WORKING_COPIES * shape.sample_bytes * (n_steps // every + 1) + STEP_INDEX_BYTES * n_steps


def gradient_bytes(
    shape: LoopShape, n_steps: int, *, mode: str = "reverse", n_params: int = 0, sampled: bool = False, chunk: int = 0
) -> float:
    """One tuning step on one plant (``chunk`` = 0) or on a chunk of plants under ``jax.checkpoint``."""
    if chunk:
        per_step = ROBUST_PER_PLANT * chunk + ROBUST_BASE
    elif mode == "forward":
        per_step = FORWARD * (1 + n_params)
    else:
        per_step = REVERSE_SAMPLED if sampled else REVERSE
    return per_step * shape.sample_bytes * n_steps + STEP_INDEX_BYTES * n_steps


def fem_bytes(n_elements: int, itemsize: int = 8) -> float:
    """One plant's FEM build (``jf.build_model``, ``jf.truth_model``): its eigenproblem's matrices."""
    return FEM_MATRICES * itemsize * (2 * int(n_elements) + 2) ** 2


def tune_bytes(
    shape: LoopShape,
    n_steps: int,
    *,
    mode: str,
    n_params: int,
    sampled: bool,
    n_plants: int = 0,
    chunk: int = 8,
    n_elements: int = 40,
) -> float:
    """A tuning run: its steps' gradient, the summaries' re-simulations; with ``n_plants``, the robust run
    after the nominal one (the plants built at once, then held while a chunk at a time is differentiated)."""
    nominal = max(
        gradient_bytes(shape, n_steps, mode=mode, n_params=n_params, sampled=sampled), simulate_bytes(shape, n_steps)
    )
    if not n_plants:
        return nominal
    held = n_plants * shape.plant_bytes
    build = n_plants * (shape.plant_bytes + fem_bytes(n_elements, shape.itemsize))
    step = held + gradient_bytes(shape, n_steps, chunk=min(chunk, n_plants))
    return max(nominal, build, step)


def record_bytes(n_values: int) -> int:
    """One Monte Carlo sample's record: ``n_values`` numbers (metrics and deviations) and its flags."""
    return 8 * (n_values + 2) + 2


def montecarlo_batch_bytes(
    shape: LoopShape, n_steps: int, batch: int, *, engine: str = "stream", save_every: int = 1, n_elements: int = 40
) -> float:
    """One Monte Carlo batch on the device: each sample's plant built and its closed loop."""
    per = fem_bytes(n_elements, shape.itemsize) + shape.plant_bytes + MC_LOOP * shape.sample_bytes
    if engine == "simulate":
        per += MC_SIMULATE * shape.sample_bytes * (n_steps // save_every + 1)
    return batch * per + STEP_INDEX_BYTES * n_steps


def montecarlo_results_bytes(n_samples: int, record: int) -> float:
    """The per-sample results of a whole study on the host, while it is summarised and written."""
    return RESULT_COPIES * n_samples * record


def sweep_bytes(shape: LoopShape, n_steps: int, chunk: int) -> float:
    """One sweep chunk: ``chunk`` stored responses and their costs."""
    return chunk * SWEEP * shape.sample_bytes * (n_steps + 1) + STEP_INDEX_BYTES * n_steps


# --- the checks of each kind of run ------------------------------------------------------------------------


def down(x: float, digits: int = 4) -> str:
    """``x`` to ``digits`` significant digits, rounded down (a largest size advised must fit)."""
    if not (x > 0 and math.isfinite(x)):
        return f"{x:g}"
    scale = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    return f"{math.floor(x / scale * (1 + 1e-12)) * scale:.{digits}g}"


def seconds(dt: float) -> Callable[[int], str]:
    """A number of steps of ``dt`` as the horizon it makes (rounded down)."""
    return lambda steps: f"{down(steps * dt)} s"


def up(x: float, digits: int = 3) -> str:
    """``x`` to ``digits`` significant digits, rounded up (a bound advised to the user must hold)."""
    if not (x > 0 and math.isfinite(x)):
        return f"{x:g}"
    scale = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    return f"{math.ceil(x / scale * (1 - 1e-12)) * scale:.{digits}g}"


def check_stored(
    shape: LoopShape,
    t_final: float,
    dt: float,
    *,
    what: str,
    param: str = "--t-final",
    dt_what: str = "dt",
    step_param: str | None = None,
    counts: str = "while they are measured and written",
) -> None:
    """Refuse a horizon whose stored response (every step) does not fit while it is measured and written:
    ``jaxflex simulate``'s check, which every command that runs a controller.json's horizon shares.
    ``what`` and ``dt_what`` name the horizon and the step, ``param`` (and ``step_param``) the fix."""
    n = steps_of(t_final, dt)

    def larger_dt() -> str:
        fits = largest(lambda k: simulate_bytes(shape, k), FRACTION * (available_bytes() or 0), n)
        return "" if fits < 1 else f"{step_param} >= {up(t_final / fits)} s"

    check(
        lambda k: simulate_bytes(shape, k),
        n,
        subject=f"{what} = {t_final:g} s at {dt_what} = {dt:g} s stores {n + 1:.3g} samples and",
        param=param,
        show=seconds(dt),
        counts=counts,
        also=larger_dt if step_param else None,
    )


def longest_horizon(dt: float) -> float:
    """The longest horizon [s] at step ``dt``: ``tuning.export.T_FINAL_MAX``, or ``MAX_STEPS`` steps where
    that is shorter, rounded down to a multiple of ``dt``."""
    from jaxflex._integrate import MAX_STEPS

    from .export import T_FINAL_MAX

    steps = T_FINAL_MAX / dt * (1 + 1e-12)  # (inf for a subnormal dt: MAX_STEPS then)
    return (MAX_STEPS if steps >= MAX_STEPS else math.floor(steps)) * dt


def loaded_shape(loaded: Any) -> LoopShape:
    """The loop a ``controller.json`` runs in (``tuning.export.LoadedController``): its truth plant's sizes in
    the sampled loop (its extra modes, the motor's current), without building it."""
    model = loaded.model
    extra = max(int(loaded.truth_modes) - int(model.n_modes), 0) if loaded.sampled else 0
    motor = 1 if loaded.sampled and loaded.motor is not None else 0
    itemsize = int(getattr(model.A.dtype, "itemsize", 8))
    return LoopShape(model.n_states + 2 * extra + motor, model.n_outputs + extra, model.n_inputs, itemsize)


def check_simulate(loaded: Any, what: str) -> None:
    """``jaxflex simulate``'s check: refuse a run whose stored trajectory (every step) would not fit while it is
    measured and written, naming the longest horizon that does (a horizon of 1e5 s at dt = 0.5 ms is 2e8
    samples)."""
    check_stored(loaded_shape(loaded), loaded.t_final, loaded.dt, what=what)


def check_tune(
    problem: Any,
    kwargs: dict,
    *,
    robust: int | None = None,
    chunk: int | None = None,
    holdout: int | None = None,
) -> None:
    """``jaxflex tune``'s check, before the nominal run: its gradient over the horizon (``problem.t_final`` at
    ``problem.dt``), and with ``robust`` plants the robust run (``--chunk-size``, ``--robust``) and the held-out
    Monte Carlo (``--holdout``). ``kwargs`` are the tuner's (its space, gradient and gain-space settings)."""
    from .gradient import resolve_gradient
    from .tuner import _resolve_space

    smc = {k: kwargs.get(k) for k in ("free_lam", "free_k", "tune_eps", "lam_bounds", "k_span")}
    space = kwargs.get("space")
    if space is None:
        space = _resolve_space(problem, None, smc)
    n_params = int(space.n_params)
    sampled = bool(problem.sampled)
    mode = resolve_gradient(kwargs.get("gradient", "auto"), n_params, robust=False, custom_cost=False, sampled=sampled)
    shape = LoopShape.of(problem.truth)
    n = int(problem.n_steps)
    dt, t_final = float(problem.dt), float(problem.t_final)
    n_el = max(int(problem.model.nodal.shape[0]) // 2 - 1, _min_elements(problem.truth.n_modes))
    how = "reverse pass" if mode == "reverse" else f"forward sensitivities of {n_params} parameters"

    def nominal(k: int) -> float:
        return tune_bytes(shape, k, mode=mode, n_params=n_params, sampled=sampled)

    check(
        nominal,
        n,
        subject=f"tuning over problem.t_final = {t_final:g} s at problem.dt = {dt:g} s ({n} steps)",
        param="problem.t_final",
        show=seconds(dt),
        counts=f"what the {how} keeps of every step",
    )
    if robust is None:
        return
    chunk = 8 if chunk is None else int(chunk)

    def with_chunk(c: int) -> float:
        return tune_bytes(
            shape, n, mode=mode, n_params=n_params, sampled=sampled, n_plants=robust, chunk=c, n_elements=n_el
        )

    def horizon() -> str:
        fits = largest(
            lambda k: tune_bytes(
                shape, k, mode=mode, n_params=n_params, sampled=sampled, n_plants=robust, chunk=1, n_elements=n_el
            ),
            FRACTION * (available_bytes() or 0),
            n,
        )
        return f"problem.t_final <= {seconds(dt)(fits)}" if fits >= 1 else "free memory"

    check(
        lambda r: tune_bytes(
            shape, n, mode=mode, n_params=n_params, sampled=sampled, n_plants=r, chunk=1, n_elements=n_el
        ),
        robust,
        subject=f"robust tuning on --robust {robust} plants",
        param="--robust",
        counts="every plant built at once (its FEM eigenproblem), then held",
    )
    check(
        with_chunk,
        min(chunk, robust),
        subject=f"robust tuning with --chunk-size {chunk} over {n} steps",
        param="--chunk-size",
        counts="the residuals of one chunk of plants a step, and the plants held",
        also=horizon,
    )
    if robust:
        from .montecarlo.study import check_montecarlo

        n_hold = 256 if holdout is None else int(holdout)
        check_montecarlo(
            shape,
            n,
            n_hold,
            min(1024, n_hold + 1),
            n_deviations=MAX_DEVIATIONS,
            n_elements=n_el,
            names={"samples": "--holdout", "batch": "its batch"},
        )


def _min_elements(n_modes: int) -> int:
    import jaxflex as jf

    return int(jf.plant.min_elements(int(n_modes)))


def check_sweep(problem: Any, n_points: int, chunk: int) -> None:
    """``jaxflex sweep``'s check: one chunk of ``--chunk`` points' stored responses and costs."""
    shape = LoopShape.of(problem.truth)
    n = int(problem.n_steps)
    chunk = min(int(chunk), int(n_points))

    def horizon() -> str:
        fits = largest(lambda k: sweep_bytes(shape, k, 1), FRACTION * (available_bytes() or 0), n)
        return f"problem.t_final <= {seconds(float(problem.dt))(fits)}" if fits >= 1 else "free memory"

    check(
        lambda c: sweep_bytes(shape, n, c),
        chunk,
        subject=f"a sweep chunk of --chunk {chunk} points over {n} steps",
        param="--chunk",
        counts="every point's stored response and its cost",
        also=horizon,
    )
