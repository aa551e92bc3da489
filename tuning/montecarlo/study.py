"""``monte_carlo``: one controller, designed on the nominal model, on every sampled plant."""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from collections.abc import Sequence
from typing import IO, Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from .. import memory
from ..problem import TuningProblem, default_problem
from ..sampling import Samples, Uncertainty, sample
from .batch import ENGINES, BatchConfig, Shared, items_of, resolve_devices, run_batch
from .partial import PartialStore, digest
from .results import METRIC_KEYS, MonteCarloResult, metrics_dict, nominal_report, passed
from .stats import summarize

_SAMPLE = "sample__"  # per-sample keys of a batch's part (index, deviations) beside its metrics
_DEV = _SAMPLE + "deviation__"
NAMES = {"samples": "the number of samples", "batch": "batch_size"}
"""How ``monte_carlo``'s memory refusals name the study's size and its batch (the CLI passes its options)."""


@dataclasses.dataclass(frozen=True)
class SampleStream:
    """``tuning.sample(key, n, uncertainty, nominal)``, drawn a batch at a time.

    Sample i is the same as in ``sample(key, n, ...)`` (each is drawn from ``fold_in(key, i)`` alone),
    but a study of any size holds one batch of them at a time: pass a stream instead of ``Samples``
    to ``monte_carlo`` for a study whose samples would not fit in memory at once. Make one with
    ``SampleStream.create``.
    """

    key: Any
    n: int
    uncertainty: Uncertainty
    nominal: jf.LinkParams

    @classmethod
    def create(
        cls, key: Any, n: int, uncertainty: Uncertainty | None = None, nominal: jf.LinkParams | None = None
    ) -> SampleStream:
        """The stream of ``sample(key, n, uncertainty, nominal)`` (checked as ``sample`` checks them)."""
        uncertainty = Uncertainty() if uncertainty is None else uncertainty
        nominal = jf.LinkParams.paper() if nominal is None else nominal
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"the number of samples n must be a positive integer, got {n!r}")
        if isinstance(key, (bool, int, float, np.number)) or not hasattr(key, "dtype"):
            sample(key, 1, uncertainty, nominal)  # refuses it, naming the fix
        if not isinstance(uncertainty, Uncertainty):
            raise ValueError(f"uncertainty must be a tuning.Uncertainty, got {type(uncertainty).__name__}")
        uncertainty.validate()
        nominal.validate()
        return cls(key, int(n), uncertainty, nominal)

    def __len__(self) -> int:
        return self.n

    def take(self, start: int, stop: int) -> Samples:
        """Samples ``start`` to ``stop - 1``."""
        return sample(self.key, int(stop - start), self.uncertainty, self.nominal, start=int(start))

    def validate(self, width: int) -> None:
        """Draw every sample, ``width`` at a time (one compiled shape), and refuse a non-physical one."""
        width = min(int(width), self.n)
        for lo in range(0, self.n, width):
            self.take(min(lo, self.n - width), min(lo, self.n - width) + width)


def _window(samples: Samples | SampleStream, start: int, width: int) -> tuple[Samples, int]:
    """(``width`` samples that hold sample ``start`` on (those of the batch), the offset of ``start`` in them):
    every batch draws one shape."""
    n = len(samples)
    lo = max(min(start, n - width), 0)
    if isinstance(samples, SampleStream):
        return samples.take(lo, lo + width), start - lo
    return samples.take(slice(lo, lo + width)), start - lo


def _wait(tree: Any) -> None:
    """Block until ``tree``'s arrays are computed, back in Python every few ms: Ctrl-C and SIGTERM then act at
    once (a blocking read of a batch in flight holds them until the batch ends)."""
    for leaf in jax.tree_util.tree_leaves(tree):
        while not leaf.is_ready():
            time.sleep(0.005)


def _run_one(cfg, shared, samples, nominal_params, start, stop, batch, devs) -> dict[str, np.ndarray]:
    """Items ``start`` to ``stop - 1`` of the study (the nominal plant is item ``len(samples)``), padded to
    ``batch`` with the last: their metrics, input-gain errors, and the samples' index and deviations."""
    n = len(samples)
    width = min(batch, n)
    drawn, offset = _window(samples, start, width)
    items = items_of(drawn, nominal_params)  # the nominal plant after the window: item `width`
    k, m = stop - start, min(stop, n) - min(start, n)
    idx = offset + np.minimum(np.arange(batch), k - 1)  # pad the last batch with its last item
    out = run_batch(cfg, shared, items.take(idx), devs)
    _wait(out)
    metrics, gain_error = out
    part = metrics_dict(jax.tree_util.tree_map(lambda a: np.asarray(a)[:k], metrics), np.asarray(gain_error)[:k])
    part[_SAMPLE + "index"] = np.asarray(drawn.index)[offset : offset + m]
    for name, v in drawn.deviation.items():
        part[_DEV + name] = np.asarray(v)[offset : offset + m]
    return part


def _whole(part: dict[str, np.ndarray], k: int, m: int) -> bool:
    """Whether a kept batch holds ``k`` items' metrics and ``m`` samples' entries."""
    return (
        all(key in part and len(part[key]) == k for key in (*METRIC_KEYS, "diverged", "diverged_step"))
        and len(part.get(_SAMPLE + "index", ())) == m
    )


def _settings(cfg, shared, samples, nominal_params, batch, per_device, devs) -> dict[str, Any]:
    """What fixes every sample's numbers: the manifest of a study's kept batches."""
    if isinstance(samples, SampleStream):
        drawn = {
            "key": digest(samples.key),
            "uncertainty": samples.uncertainty.to_dict(),
            "around": digest(samples.nominal),
        }
    else:
        drawn = {"digest": digest(samples)}
    return {
        "n_samples": len(samples),
        "samples": drawn,
        "nominal_params": digest(nominal_params),
        "controller_reference_loop": digest(shared),
        "batch": {"items": batch, "per_device": per_device, "devices": len(devs)},
        "config": dataclasses.asdict(cfg),
        "jax": jax.__version__,
    }


def _check_memory(problem, samples, nominal_params, cfg, batch, n, names) -> None:
    """Refuse a study whose batch or per-sample results would not fit (``tuning.memory``)."""
    names = {**NAMES, **(names or {})}
    shape = memory.LoopShape.of(problem.truth)
    if isinstance(samples, SampleStream):
        n_dev = n_deviations(samples.uncertainty, samples.nominal)
    else:
        n_dev = sum(int(np.prod(np.shape(v)[1:], dtype=int)) for v in samples.deviation.values())
    check_montecarlo(
        shape, problem.n_steps, n, batch, n_deviations=n_dev, engine=cfg.engine, save_every=cfg.save_every,
        n_elements=max(cfg.n_elements, jf.plant.min_elements(max(cfg.truth_modes, cfg.n_modes))), names=names,
    )  # fmt: skip


def n_deviations(uncertainty: Uncertainty, nominal: jf.LinkParams) -> int:
    """The numbers a sample of ``uncertainty`` around ``nominal`` records as its deviations."""
    n = sum(int(np.size(getattr(nominal, k))) for k, v in uncertainty.relative.items() if v > 0)
    return n + (int(np.size(nominal.r_s)) if uncertainty.patch_shift_m > 0 else 0)


def check_montecarlo(
    shape: memory.LoopShape,
    n_steps: int,
    n: int,
    batch: int,
    *,
    n_deviations: int,
    engine: str = "stream",
    save_every: int = 1,
    n_elements: int = 40,
    names: dict[str, str] | None = None,
) -> None:
    """Refuse a study of ``n`` samples in batches of ``batch`` items that would not fit, naming the number of
    samples (its per-sample results) or the batch size (a batch's plants and loops) and the largest that fits."""
    names = {**NAMES, **(names or {})}
    record = memory.record_bytes(shape.n_inputs + 2 * shape.n_outputs + 5 + n_deviations)

    def batch_bytes(b: int) -> float:
        return memory.montecarlo_batch_bytes(shape, n_steps, b, engine=engine, save_every=save_every,
                                             n_elements=n_elements)  # fmt: skip

    def study(k: int) -> float:
        return memory.montecarlo_results_bytes(k, record) + batch_bytes(min(batch, k + 1))

    memory.check(
        study,
        n,
        subject=f"a Monte Carlo study of {names['samples']} = {n}",
        param=names["samples"],
        counts=f"{record} bytes of results a sample, kept for the summary, and a batch of {batch}",
    )
    memory.check(
        lambda b: memory.montecarlo_results_bytes(n, record) + batch_bytes(b),
        batch,
        subject=f"a Monte Carlo batch of {batch} samples ({names['batch']})",
        param=names["batch"],
        counts="each sample's plant built and its closed loop, beside the study's results",
    )


def check_controller(controller: Any, problem: TuningProblem) -> None:
    """Raise ``ValueError`` unless ``controller`` is a controller that fits ``problem.model``."""
    if isinstance(controller, jf.SMCGains):
        raise ValueError(
            "controller must be a jf.Controller, got jf.SMCGains: build one on the nominal model, e.g. "
            "jf.DecoupledSMC.build(problem.model, gains, problem.switching)"
        )
    if not callable(controller):
        raise ValueError(f"controller must be a jf.Controller built on problem.model, got {type(controller).__name__}")
    model = problem.model
    if hasattr(controller, "validate"):
        controller.validate(model)
    dtype = jnp.result_type(model.A)
    if getattr(controller, "stateful", False):  # a sampled loop's law: one update from its first state
        n_y = problem.implementation.sensors.n_measurements if getattr(controller, "reads_sensors", False) else None
        y = jnp.zeros(model.n_states if n_y is None else n_y, dtype)
        state = jax.eval_shape(controller.init, y)
        state = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), state)
        _, u, _ = jax.eval_shape(controller.update, state, jnp.zeros((), dtype), y, problem.reference)
    else:
        u, _ = jax.eval_shape(controller, jnp.zeros((), dtype), jnp.zeros(model.n_states, dtype), problem.reference)
    if tuple(u.shape) != (model.n_inputs,):
        raise ValueError(
            f"controller(t, x, reference) must return u of shape ({model.n_inputs},) (one voltage per input), "
            f"got shape {tuple(u.shape)}"
        )


def _motor_tuple(plant: jf.Model) -> tuple[float, ...] | None:
    motor = jf.plant.motor_of(plant)
    return None if motor is None else tuple(float(getattr(motor, f)) for f in ("R", "L", "k_t", "k_b"))


def _check_nominal(problem: TuningProblem, nominal: jf.LinkParams, n_elements: int, cross: bool) -> None:
    model = jf.build_model(nominal, n_elements, problem.model.n_modes, pzt_cross_stiffness=cross)
    a, b = np.asarray(model.A, float), np.asarray(problem.model.A, float)
    if a.shape != b.shape or not np.allclose(a, b, rtol=1e-9, atol=0):
        raise ValueError(
            "problem.model is not build_model(nominal_params): the samples would be drawn around a different "
            "plant than the controller's; pass the parameters the problem was built from"
        )


def _gains_report(controller: Any) -> dict[str, list[float]] | None:
    gains = getattr(controller, "gains", None)
    if not isinstance(gains, jf.SMCGains):
        return None
    return {name: np.asarray(getattr(gains, name), float).tolist() for name in ("lam", "k", "eps")}


def monte_carlo(
    controller: Any,
    samples: Samples,
    problem: TuningProblem | None = None,
    *,
    reference: Any = None,
    nominal_params: jf.LinkParams | None = None,
    uncertainty: Uncertainty | None = None,
    spec: jf.Spec | None = None,
    batch_size: int = 1024,
    engine: str = "stream",
    save_every: int = 1,
    explode_m: float = 10.0,
    devices: int | Sequence[Any] | None = None,
    progress: bool | IO = True,
    pzt_cross_stiffness: bool = True,
    unroll: int = 1,
    partial: str | pathlib.Path | None = None,
    resume: bool = False,
    keep_partial: bool = False,
    resume_hint: str = "resume=True",
    names: dict[str, str] | None = None,
) -> MonteCarloResult:
    """Run ``controller`` (designed on the nominal model) on every sampled plant.

    Args:
        controller: the ``jf.Controller`` under test, built on ``problem.model`` (e.g.
            ``jf.DecoupledSMC.build(problem.model, gains)``, or ``problem.controller``;
            ``None`` means ``problem.controller``).
        samples: ``tuning.sample(key, n, uncertainty)``, or ``SampleStream.create(key, n, uncertainty)``
            (the same samples, drawn a batch at a time: a study of any size).
        problem: scenario, reference, horizon, dt and limits (default
            ``tuning.default_problem()``: 45° slew, 40 s, dt = 1 ms, 10 V / 200 V, commanded
            voltages applied unsaturated as in the tuner unless ``problem.saturate``).
        reference: the reference to track (default ``problem.reference``); pass a tuned
            pair as ``monte_carlo(result.controller, samples, problem, reference=result.reference)``.
        nominal_params: the parameters the samples were drawn around and ``problem.model``
            was built from (default ``jf.LinkParams.paper()``; checked).
        uncertainty: the ``Uncertainty`` the samples came from: supplies the sensor noise
            (``noise_std``) and is recorded in the summary.
        spec: the pass criteria (default ``problem.spec``; its ``u_limit_V`` defaults to the
            problem's limits, its ``settle_tol`` sets the settling band of the metrics).
        batch_size: samples per device per compiled batch (the last batches are evened
            out); memory ~ batch_size for ``"stream"``, ~ batch_size * horizon otherwise.
        engine: ``"stream"`` (``jf.simulate`` with ``jf.RunningMetrics``) or ``"simulate"``
            (``jf.Store(save_every)`` and ``jf.trajectory_metrics``); see ``tuning.montecarlo.batch``.
        save_every: storage thinning of the ``"simulate"`` engine (sets its resolution).
        explode_m: |output| [m] beyond which a sample counts as diverged (10 m: the link is
            1.1 m long).
        devices: devices to shard the samples over: ``None`` (all JAX sees), a count, or a
            list of devices.
        progress: draw a progress bar on stderr (or on the given stream).
        pzt_cross_stiffness: passed to ``build_model`` for the sampled plants.
        unroll: ``lax.scan`` unroll of the integrator (a performance knob).
        partial: a folder in which each batch's results are kept as soon as it is done
            (``tuning.montecarlo.partial``): an interrupted study (Ctrl-C, SIGTERM, a crash) keeps
            them, and ``resume=True`` runs only the others, for the numbers of an uninterrupted
            study. The folder is removed at the end unless ``keep_partial``.
        resume: take the batches kept in ``partial`` (they must be this study's: checked).
        resume_hint: how a refusal about ``partial`` names ``resume`` (the CLI: ``--resume``).
        names: how the memory refusals name the size of the study and of a batch
            (``{"samples": ..., "batch": ...}``; default ``NAMES``).

    Every batch is checked against the memory available first (``tuning.memory``): a study whose
    per-sample results or batch would not fit is refused, naming the largest that fits. Only one
    batch's plants and loops exist at a time; the per-sample results (a few hundred bytes each) are
    kept for the summary.

    Returns:
        ``MonteCarloResult``.

    Example:
        >>> problem = tuning.default_problem()
        >>> samples = tuning.sample(jax.random.key(0), 4096)
        >>> res = tuning.monte_carlo(problem.controller, samples, problem)
        >>> res.pass_rate, res.summary["stats"]["peak_voltage_pzt1_V"]["p95"]
    """
    t0 = time.perf_counter()
    problem = default_problem() if problem is None else problem
    if not isinstance(problem, TuningProblem):
        raise ValueError(f"problem must be a tuning.TuningProblem, got {type(problem).__name__}")
    if reference is not None:
        problem = problem.replace(reference=reference)
    problem.validate()
    controller = problem.controller if controller is None else controller
    check_controller(controller, problem)
    model = problem.model
    nominal_params = jf.LinkParams.paper(model.n_modes) if nominal_params is None else nominal_params
    spec = problem.spec if spec is None else spec
    if not isinstance(spec, jf.Spec):
        raise ValueError(f"spec must be a jf.Spec, got {type(spec).__name__}")
    spec = spec.resolved(problem.limits, problem.t_final)
    if not isinstance(samples, (Samples, SampleStream)):
        raise ValueError(
            f"samples must be tuning.Samples (from tuning.sample) or a SampleStream, got {type(samples).__name__}"
        )
    if not isinstance(batch_size, (int, np.integer)) or isinstance(batch_size, bool) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if engine == "simulate" and (
        not isinstance(save_every, (int, np.integer)) or save_every < 1 or problem.n_steps % save_every
    ):
        raise ValueError(
            f"save_every must be a positive integer dividing the {problem.n_steps} steps, got {save_every!r}"
        )
    if isinstance(explode_m, bool) or not (
        isinstance(explode_m, (int, float, np.floating, np.integer)) and math.isfinite(explode_m) and explode_m > 0
    ):
        raise ValueError(f"explode_m must be a finite number > 0 [m], got {explode_m!r}")
    if not isinstance(unroll, (int, np.integer)) or isinstance(unroll, bool) or unroll < 1:
        raise ValueError(f"unroll must be a positive integer, got {unroll!r}")
    dtype = jnp.result_type(model.A)
    noise_std = None
    if uncertainty is not None:
        if not isinstance(uncertainty, Uncertainty):
            raise ValueError(f"uncertainty must be a tuning.Uncertainty, got {type(uncertainty).__name__}")
        uncertainty.validate(model.n_states)
        noise_std = uncertainty.noise_vector(model.n_states)
    if noise_std is not None and getattr(problem.implementation, "sensors", None) is not None:
        raise ValueError(
            "uncertainty.noise_std is noise on the exact state; this loop reads sensors with noise of their own "
            "(jf.Sensors: tach_std, film_std, the encoder): set the noise there"
        )
    u_limit = jnp.asarray(problem.limits, dtype) if problem.saturate else None
    # The one step-size check (RK4's stability on the linearised nominal loop), before any batch.
    problem.check_loop(controller)
    n_elements = int(model.nodal.shape[0]) // 2 - 1
    cross = bool(pzt_cross_stiffness)
    _check_nominal(problem, nominal_params, n_elements, cross)
    cfg = BatchConfig(
        engine=engine,
        t_final=float(problem.t_final),
        dt=float(problem.dt),
        tol=float(spec.settle_tol),
        tip_tol_m=spec.recorder_tip_tol_m,
        explode_m=float(explode_m),
        save_every=int(save_every) if engine == "simulate" else 1,
        noisy=noise_std is not None,
        disturbed=bool(samples.uncertainty.disturbance_torque_Nm > 0)
        if isinstance(samples, SampleStream)
        else bool(np.any(np.asarray(samples.disturbance_torque) != 0)),
        saturate=bool(problem.saturate),
        unroll=int(unroll),
        n_elements=n_elements,
        n_modes=model.n_modes,
        cross=cross,
        truth_modes=problem.truth.n_modes if problem.truth.n_modes > model.n_modes else 0,
        motor=_motor_tuple(problem.truth),
    )
    shared = Shared(
        controller=controller,
        reference=problem.reference,
        u_limit=u_limit,
        noise_std=None if noise_std is None else jnp.asarray(noise_std, dtype),
        implementation=problem.implementation,
    )
    devs = resolve_devices(devices)
    n = len(samples)
    total = n + 1  # the nominal plant rides along as the last item
    # Every device gets the same per-device shape whatever the device count, so each
    # sample runs through the same compiled kernel and the numbers do not change with it.
    per_device = min(int(batch_size), total)
    n_batches = -(-n // (per_device * len(devs)))
    per_device = -(-total // (n_batches * len(devs))) if n_batches > 1 else per_device
    batch = per_device * len(devs)
    n_batches = -(-total // batch)
    _check_memory(problem, samples, nominal_params, cfg, batch, n, names)
    if isinstance(samples, SampleStream):
        samples.validate(batch)  # every sample physical, before the first batch (one at a time: nothing kept)
    store = None
    if partial is not None:
        store = PartialStore(partial, _settings(cfg, shared, samples, nominal_params, batch, per_device, devs),
                             n_batches, hint=resume_hint)  # fmt: skip
    kept = {} if store is None else store.start(bool(resume))
    bar = None
    if progress:
        bar = jf.io.Progress(n, "montecarlo", stream=None if progress is True else progress)
    chunks, n_pass, n_div = [], 0, 0
    t_final = float(problem.t_final)
    for b in range(n_batches):
        start, stop = b * batch, min((b + 1) * batch, total)
        part = kept.get(b)
        if part is None or not _whole(part, stop - start, min(stop, n) - min(start, n)):
            part = _run_one(cfg, shared, samples, nominal_params, start, stop, batch, devs)
            if store is not None:
                store.write(b, part)
        chunks.append(part)
        m = min(stop, n) - start
        if bar is not None and m > 0:
            n_pass += int(passed(part, spec, t_final)[:m].sum())
            n_div += int(part["diverged"][:m].sum())
            bar.update(m, info=f"pass {n_pass / max(start + m, 1):.1%} diverged {n_div}")
    if bar is not None:
        bar.close()
    if store is not None and not keep_partial:
        store.remove()
    metrics = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0] if not k.startswith(_SAMPLE)}
    metrics["passed"] = passed(metrics, spec, t_final)
    nominal = {k: v[-1] for k, v in metrics.items()}
    per_sample = {k: v[:n] for k, v in metrics.items()}
    per_sample["index"] = np.concatenate([c[_SAMPLE + "index"] for c in chunks])
    names_dev = [k[len(_DEV) :] for k in chunks[0] if k.startswith(_DEV)]
    deviation = {k: np.concatenate([c[_DEV + k] for c in chunks]) for k in names_dev}
    summary = summarize(per_sample, deviation, spec, t_final, problem.truth.n_modes)
    summary.update(
        t_final=t_final,
        dt=float(problem.dt),
        controller=type(controller).__name__,
        switching=getattr(controller, "switching", None),
        gains=_gains_report(controller),
        u_limit_V=list(spec.u_limit_V),
        saturate=bool(problem.saturate),
        y_ref=np.asarray(problem.reference(jnp.asarray(t_final, dtype))[0], float).tolist(),
        nominal=nominal_report(nominal),
        engine=engine,
        resolution_s=float(problem.dt) * cfg.save_every,
        n_devices=len(devs),
        batch_size=batch,
        uncertainty=None if uncertainty is None else uncertainty.to_dict(),
        wall_time_s=time.perf_counter() - t0,
    )
    return MonteCarloResult(per_sample=per_sample, deviation=deviation, summary=summary, nominal=nominal)
