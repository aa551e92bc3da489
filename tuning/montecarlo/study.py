"""``monte_carlo``: one controller, designed on the nominal model, on every sampled plant."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import IO, Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from ..problem import TuningProblem, default_problem
from ..sampling import Samples, Uncertainty
from .batch import ENGINES, BatchConfig, Shared, items_of, resolve_devices, run_batch
from .results import MonteCarloResult, metrics_dict, nominal_report, passed
from .stats import summarize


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
) -> MonteCarloResult:
    """Run ``controller`` (designed on the nominal model) on every sampled plant.

    Args:
        controller: the ``jf.Controller`` under test, built on ``problem.model`` (e.g.
            ``jf.DecoupledSMC.build(problem.model, gains)``, or ``problem.controller``;
            ``None`` means ``problem.controller``).
        samples: ``tuning.sample(key, n, uncertainty)``.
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
    if not isinstance(samples, Samples):
        raise ValueError(f"samples must be tuning.Samples (from tuning.sample), got {type(samples).__name__}")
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
        disturbed=bool(np.any(np.asarray(samples.disturbance_torque) != 0)),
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
    items = items_of(samples, nominal_params)
    total = n + 1  # the nominal plant rides along as the last item
    # Every device gets the same per-device shape whatever the device count, so each
    # sample runs through the same compiled kernel and the numbers do not change with it.
    per_device = min(int(batch_size), total)
    n_batches = -(-n // (per_device * len(devs)))
    per_device = -(-total // (n_batches * len(devs))) if n_batches > 1 else per_device
    batch = per_device * len(devs)
    bar = None
    if progress:
        bar = jf.io.Progress(n, "montecarlo", stream=None if progress is True else progress)
    chunks, n_pass, n_div = [], 0, 0
    t_final = float(problem.t_final)
    for start in range(0, total, batch):
        stop = min(start + batch, total)
        idx = np.minimum(np.arange(start, start + batch), stop - 1)  # pad the last batch with its last item
        metrics, gain_error = run_batch(cfg, shared, items.take(idx), devs)
        part = metrics_dict(jax.tree_util.tree_map(lambda a, k=stop - start: np.asarray(a)[:k], metrics),
                            np.asarray(gain_error)[: stop - start])  # fmt: skip
        chunks.append(part)
        m = min(stop, n) - start
        if bar is not None and m > 0:
            n_pass += int(passed(part, spec, t_final)[:m].sum())
            n_div += int(part["diverged"][:m].sum())
            bar.update(m, info=f"pass {n_pass / max(start + m, 1):.1%} diverged {n_div}")
    if bar is not None:
        bar.close()
    metrics = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    metrics["passed"] = passed(metrics, spec, t_final)
    nominal = {k: v[-1] for k, v in metrics.items()}
    per_sample = {k: v[:n] for k, v in metrics.items()}
    per_sample["index"] = np.asarray(samples.index)
    deviation = {k: np.asarray(v) for k, v in samples.deviation.items()}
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
