"""Gradient-based tuning of any controller: optax on the differentiable closed loop.

``tune`` minimises the cost of ``tuning.cost`` over a ``tuning.space.Space`` (a selection
of the controller's and the reference's leaves; by default, for the SMC controllers,
``tuning.gain_space``: λ and k of every channel in log space) with optax Adam (default,
exponentially decaying step) or optax L-BFGS (zoom line search). The pieces, the optax way:

* ``tuning.step``: ``TunerState``, the ``Stepper`` (``init`` and the jitted step: value and
  gradient, finiteness check, update, clip) and ``advance`` (accept or reject a step);
* ``tuning.checkpoint``: the state as JSON, written atomically, with a fingerprint, and the
  history appended beside it (a checkpoint costs the same at any iteration);
* this module: the driver (validation, progress bar, retries, callback, Ctrl-C) and the
  re-simulated summary.

A step whose cost or gradient is not finite is not applied: the tuner goes back to the
previous point and retries with half the step, and counts the rejection. The best point
so far (feasible first, then lowest cost) is checkpointed every ``checkpoint_every``
iterations and on Ctrl-C or SIGTERM (``KeyboardInterrupt``); a run with ``resume=True``
continues from that file, optimiser state included. A fresh run refuses to replace a
checkpoint unless ``overwrite=True``.

For robust tuning pass ``plants``: a ``jf.Model`` with a leading batch axis (for example
``tuning.build_plants(tuning.sample(key, n).params)``). The cost is then the risk measure
(``"mean"`` or ``"cvar"`` at level ``cvar_alpha``) of the per-plant costs, or their soft
failure rate (``"pass"``, ``tuning.cost.aggregate_plants``), each plant simulated with the
controller designed on the nominal model, through ``tuning.montecarlo.robust_evaluate``
(plants in ``lax.map`` chunks of ``chunk_size``, each chunk under ``jax.checkpoint``).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

import jaxflex as jf

from .checkpoint import Checkpointer, describe, fingerprint_data, hash_data
from .cost import RISKS, Evaluation, evaluate
from .gradient import check_gradient
from .problem import TuningProblem
from .space import Space, as_controller, gain_space, smc_gains
from .step import OPTIMIZERS, NonFiniteStart, Stepper, TunerState, advance, init_state


@dataclasses.dataclass
class TuneResult:
    """Outcome of ``tune``.

    Attributes:
        controller, reference: the tuned pair (best point: feasible first, then lowest cost).
        initial_controller, initial_reference: the starting pair (the space's initial point).
        history: one dict per iteration (cost, terms, peak voltages, settle time, gains, ...).
        summary: ``{"initial": ..., "tuned": ...}`` re-simulated at ``problem.dt`` with the
            public ``jf.simulate`` (see ``summarize``), plus ``iterations`` and ``wall_time_s``.
        n_simulations: closed-loop simulations run (each differentiated: forward
            sensitivities or a reverse pass, ``gradient``), rejected steps and line-search
            trials included.
        n_rejected: steps rejected for a non-finite cost or gradient.
        compilations: traces of the jitted step (1 unless shapes changed).
        space: the ``Space`` searched.
        stopped: why the loop ended (``"iterations"``, ``"rejections"``).
        state: the final ``TunerState``.
        gradient: how the steps differentiated the cost (``"forward"`` or ``"reverse"``).
        timing_s: where this session's wall time went [s]: ``"prepare"`` (checks and set-up),
            ``"first_step"`` (the first step: its tracing and compilation, or loading from the
            compile cache, and one run), ``"steps"`` (the later steps with their checkpoints;
            ``"n_steps"`` steps in all, rejected ones included), ``"summaries"`` (re-simulating
            the initial and tuned points) and ``"total"``.
    """

    controller: Any
    reference: Any
    initial_controller: Any
    initial_reference: Any
    history: list[dict]
    summary: dict
    n_simulations: int
    n_rejected: int
    compilations: int
    space: Space
    stopped: str
    state: TunerState | None = None
    gradient: str = "reverse"
    timing_s: dict = dataclasses.field(default_factory=dict)

    @property
    def gains(self) -> jf.SMCGains | None:
        """The tuned controller's ``jf.SMCGains`` (None for a controller without them)."""
        return smc_gains(self.controller)

    @property
    def initial_gains(self) -> jf.SMCGains | None:
        return smc_gains(self.initial_controller)

    def at_bounds(self, rtol: float = 1e-3) -> list[dict]:
        """The tuned point's parameters that sit on a bound of the search space
        (``Space.at_bounds``): the search could go no further that way."""
        if self.state is None or self.state.best_theta is None:
            return []
        return self.space.at_bounds(self.state.best_theta, rtol)


def gains_dict(gains: jf.SMCGains) -> dict[str, list[float]]:
    """``{"lam": [...], "k": [...], "eps": [...]}`` as Python floats."""
    return {name: np.asarray(getattr(gains, name), dtype=float).tolist() for name in ("lam", "k", "eps")}


def gains_from_dict(d: dict, dtype: Any = None) -> jf.SMCGains:
    return jf.SMCGains.create(d["lam"], d["k"], d["eps"], dtype=dtype)


def _parameters(controller: Any, max_size: int = 16) -> dict[str, Any]:
    """Small floating-point leaves of a controller by dotted path (for a controller without SMC gains)."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(controller)[0]:
        arr = np.asarray(leaf)
        if arr.dtype.kind == "f" and arr.size <= max_size:
            name = "".join(str(k) for k in path).lstrip(".")
            out[name] = arr.item() if arr.ndim == 0 else arr.tolist()
    return out


def summarize(
    problem: TuningProblem, controller: Any = None, plant: jf.Model | None = None, reference: Any = None
) -> dict:
    """Re-simulate ``controller`` with ``jf.simulate`` (eager, step-size checked) and report it.

    ``controller`` defaults to the problem's (a ``jf.SMCGains`` means the problem's
    controller with those gains), ``plant`` to the nominal model, ``reference`` to the
    problem's. Returns ``gains`` (lists; for a controller without SMC gains ``parameters``,
    its small leaves by path), ``peak_voltage_V`` [motor, pzt1, ...] (commanded, V),
    ``settle_time_s`` (last time the joint is outside ``spec.settle_tol`` of the slew; None if
    it never settles), ``slew_time_s`` (the joint settled and |tip| inside the spec's tip band
    from then on; None if not done), ``max_tip_m``, ``max_modal_tip_m``, ``final_error`` (per output, m), ``cost`` and
    ``feasible``.
    """
    controller = as_controller(problem, controller)
    # Eager: the simulation's checks, the jitted loop, then the cost and metrics as one program.
    ev: Evaluation = jax.device_get(evaluate(problem, controller, plant, reference))
    m = ev.metrics
    settle = float(m.settle_time_s)
    slew_t = float(m.slew_time_s)
    gains = smc_gains(controller)
    head = {"gains": gains_dict(gains)} if gains is not None else {"parameters": _parameters(controller)}
    return {
        **head,
        "peak_voltage_V": np.asarray(m.peak_voltage_V, dtype=float).tolist(),
        "settle_time_s": settle if math.isfinite(settle) else None,
        "slew_time_s": slew_t if math.isfinite(slew_t) else None,
        "max_tip_m": float(m.max_tip_m),
        "max_modal_tip_m": np.asarray(m.max_modal_tip_m, dtype=float).tolist(),
        "final_error": np.asarray(m.final_error_m, dtype=float).tolist(),
        "cost": float(ev.cost),
        "feasible": bool(ev.feasible),
    }


_SMC_DEFAULTS = {"free_lam": True, "free_k": True, "tune_eps": False, "lam_bounds": (1e-3, math.inf), "k_span": 1e6}


def _resolve_space(problem: TuningProblem, space: Any, smc: dict) -> Space:
    given = [name for name, v in smc.items() if v is not None]
    if isinstance(space, jf.SMCGains) or (callable(space) and not isinstance(space, Space)):
        raise ValueError(
            f"tune(problem, space): got a {type(space).__name__} as the space; the start is problem.controller: "
            "pass problem.replace(controller=problem.controller.replace(gains=...)) instead"
        )
    if space is not None:
        if given:
            raise ValueError(f"{', '.join(given)} build the SMC gain space: give them or space=, not both")
        if isinstance(space, Space):
            return space
        return Space.build(problem, space)  # a list of leaf paths
    if not given and _structure_job(problem):
        from .structures import structure_space  # (structures builds on this package's problem and space)

        return structure_space(problem)
    if smc_gains(problem.controller) is None:
        raise ValueError(
            f"problem.controller ({type(problem.controller).__name__}) has no SMC gains: pass space=, e.g. "
            "tuning.space.Space.build(problem, ['controller.kp', 'controller.kd']) or a list of leaf paths"
        )
    kwargs = {name: _SMC_DEFAULTS[name] if v is None else v for name, v in smc.items()}
    return gain_space(problem, **kwargs)


def _structure_job(problem: TuningProblem) -> bool:
    """A job of ``tuning.structures`` other than the paper's (``slew_problem``: a collocated, partial or
    LQR controller, or any named structure on a slew reference), whose space is ``structure_space``: the
    paper's decoupled and joint-only SMC on a set-point keep ``gain_space``."""
    ctrl, ref = problem.controller, jf.as_reference(problem.reference)
    if isinstance(ctrl, (jf.CollocatedSMC, jf.PartialSMC, jf.LQR)):
        return True
    return isinstance(ctrl, (jf.DecoupledSMC, jf.JointLinearisedSMC)) and not isinstance(ref, jf.Setpoint)


def _check_settings(
    iterations, learning_rate, lr_decay, risk, cvar_alpha, chunk_size, plants, evaluate_fn, checkpoint_every,
    resume, checkpoint_path, optimizer, max_retries, gradient="auto", overwrite=False,
) -> None:  # fmt: skip
    if not isinstance(iterations, (int, np.integer)) or isinstance(iterations, bool) or iterations < 0:
        raise ValueError(f"tuner.iterations must be a non-negative integer, got {iterations!r}")
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"tuner.optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
    if not (0.0 < learning_rate <= 10.0):
        raise ValueError(f"tuner.learning_rate must lie in (0, 10], got {learning_rate!r}")
    if not (0.0 < lr_decay <= 1.0):
        raise ValueError(f"tuner.lr_decay must lie in (0, 1], got {lr_decay!r}")
    if risk not in RISKS:
        raise ValueError(f"risk must be one of {RISKS}, got {risk!r}")
    if not (0.0 <= cvar_alpha < 1.0):
        raise ValueError(f"cvar_alpha must lie in [0, 1), got {cvar_alpha!r}")
    if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    if not isinstance(max_retries, (int, np.integer)) or max_retries < 0:
        raise ValueError(f"tuner.max_retries must be a non-negative integer, got {max_retries!r}")
    if plants is not None and evaluate_fn is not None:
        raise ValueError("evaluate_fn cannot be combined with plants")
    if plants is None and risk != "mean":
        raise ValueError(f'risk={risk!r} aggregates over a batch of plants: pass plants= (or keep risk="mean")')
    if not isinstance(checkpoint_every, (int, np.integer)) or checkpoint_every < 1:
        raise ValueError(f"tuner.checkpoint_every must be a positive integer, got {checkpoint_every!r}")
    if not isinstance(resume, bool) or not isinstance(overwrite, bool):
        raise ValueError(f"resume and overwrite must be True or False, got {resume!r} and {overwrite!r}")
    if resume and checkpoint_path is None:
        raise ValueError("resume=True needs a checkpoint_path")
    if resume and overwrite:
        raise ValueError("resume=True continues the checkpoint, overwrite=True replaces it: give one of them")
    check_gradient(gradient)


def _progress_text(rec: dict) -> str:
    v, st = rec["peak_voltage_V"], rec["settle_time_s"]
    volts = ", ".join(f"{x:.3g}" for x in v)
    text = f"cost {rec['cost']:.4g}  V [{volts}]  settle {'-' if st is None else f'{st:.2f}'} s"
    if rec.get("terms", {}).get("slew", 0.0) and "slew_time_s" in rec:  # a slew job: its slew time too
        sl = rec["slew_time_s"]
        text += f"  slew {'-' if sl is None else f'{sl:.3f}'} s"
    return text


def _refuse_existing(path: pathlib.Path) -> None:
    """A fresh run would replace the checkpoint at ``path``: refuse, naming the folder and the fix."""
    if path.exists() or path.is_symlink():
        raise ValueError(
            f"{path.parent} holds the checkpoint of an earlier tuning run ({path.name}, {describe(path)}): "
            "resume=True continues it, overwrite=True replaces it"
        )


def _run(
    stepper: Stepper,
    state: TunerState,
    *,
    iterations: int,
    max_retries: int,
    checkpointer: Checkpointer | None,
    checkpoint_every: int,
    progress: bool,
    callback: Callable[[dict], None] | None,
    t_start: float,
    timing: dict,
) -> tuple[TunerState, str]:
    """Step until ``iterations`` accepted steps or too many rejections; checkpoint on the way and on Ctrl-C.

    A ``KeyboardInterrupt`` (Ctrl-C, or SIGTERM as ``jaxflex.cli.Terminated``) is raised again after the
    checkpoint is written, with ``tune_iteration`` (the iterations it holds) and ``tune_checkpoint``
    (its path, or None) set on it.
    """

    def save(st: TunerState) -> None:
        if checkpointer is not None:
            checkpointer.write(st, time.perf_counter() - t_start)

    t_loop = time.perf_counter()
    timing["prepare"] = t_loop - t_start
    timing["first_step"], timing["n_steps"] = 0.0, 0
    bar = jf.io.Progress(iterations, "tune") if progress else None
    if bar is not None and state.iteration:
        bar.update(state.iteration)
    stopped = "iterations"
    try:
        while state.iteration < iterations:
            out = stepper.step(state.theta, state.opt_state, state.step_scale)
            if timing["n_steps"] == 0:
                jax.block_until_ready(out.theta)
                timing["first_step"] = time.perf_counter() - t_loop
            timing["n_steps"] += 1
            try:
                state, rec, stop = advance(state, out, stepper.space, max_retries=max_retries)
            except NonFiniteStart as exc:
                raise ValueError(str(exc)) from None
            if stop is not None:
                stopped = stop
                break
            if rec is None:
                continue
            if callback is not None:
                callback(rec)
            if bar is not None:
                bar.update(1, _progress_text(rec))
            if state.iteration % checkpoint_every == 0:
                save(state)
    except KeyboardInterrupt as exc:
        save(state)
        exc.tune_iteration = state.iteration
        exc.tune_checkpoint = None if checkpointer is None else checkpointer.path
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    save(state)
    timing["steps"] = time.perf_counter() - t_loop - timing["first_step"]
    return state, stopped


def tune(
    problem: TuningProblem,
    space: Space | list | None = None,
    *,
    iterations: int = 150,
    optimizer: str = "adam",
    learning_rate: float = 0.3,
    lr_decay: float = 0.97,
    plants: jf.Model | None = None,
    risk: str = "mean",
    cvar_alpha: float = 0.9,
    chunk_size: int = 8,
    checkpoint_path: str | pathlib.Path | None = None,
    checkpoint_every: int = 10,
    resume: bool = False,
    overwrite: bool = False,
    max_retries: int = 8,
    progress: bool = True,
    callback: Callable[[dict], None] | None = None,
    evaluate_fn: Callable[..., Evaluation] | None = None,
    free_lam: Any = None,
    free_k: Any = None,
    tune_eps: bool | None = None,
    lam_bounds: tuple[float, float] | None = None,
    k_span: float | None = None,
    gradient: str = "auto",
) -> TuneResult:
    """Tune the controller (and reference) leaves of ``space`` by gradient descent on the closed-loop cost.

    Args:
        problem: the scenario and cost; ``problem.controller`` and ``problem.reference`` are
            the starting point (``tuning.default_problem()``: the paper's SMC gains).
        space: a ``tuning.space.Space`` or a list of leaf paths (``Space.build``); default:
            ``tuning.structure_space(problem)`` for a job of ``tuning.structures`` (a collocated,
            partial or LQR controller, or any SMC on a slew reference: ``slew_problem``), and
            ``tuning.gain_space(problem, free_lam=..., ...)`` for the paper's SMC on a set-point
            (or whenever one of the ``gain_space`` settings below is given).
        iterations: optimiser updates in total (a resumed run counts the earlier ones).
        optimizer: ``"adam"`` (default) or ``"lbfgs"``.
        learning_rate: Adam's initial step in θ units (log units: 0.3 ≈ 35% per step).
        lr_decay: Adam's step shrinks by this factor every iteration (floor: 1e-3 of it).
        plants: optional batch of plants (``jf.Model`` with a leading axis) for robust tuning.
        risk: ``"mean"``, ``"cvar"`` or ``"pass"`` (the soft failure rate) over ``plants``
            (``tuning.cost.aggregate_plants``); ``cvar_alpha`` the CVaR level in [0, 1).
        chunk_size: plants per checkpointed chunk of the robust cost (memory ~ chunk_size
            trajectories in the reverse pass; the result does not depend on it).
        checkpoint_path: JSON file for the state and the best point (None: none); the history
            is appended to ``tuning.checkpoint.history_path(checkpoint_path)`` beside it.
        checkpoint_every: write the checkpoint every this many iterations (and on Ctrl-C).
        resume: continue from ``checkpoint_path`` (it must exist and match these settings, and
            hold no more than ``iterations`` iterations).
        overwrite: start afresh over a checkpoint at ``checkpoint_path`` (without it, and
            without ``resume``, a run refuses to replace one).
        max_retries: consecutive halvings of a rejected step before the tuner gives up.
        progress: draw a progress bar on stderr (``jf.io.Progress``).
        callback: called with each iteration's history record (may raise KeyboardInterrupt).
        evaluate_fn: replacement for ``tuning.cost.evaluate`` with the signature
            ``(problem, controller, plant, reference) -> Evaluation`` (a custom cost).
        free_lam, free_k, tune_eps, lam_bounds, k_span: the ``gain_space`` settings of a SMC
            controller, used when ``space`` is None (defaults: all λ and k free, ε by the
            problem's rule, λ in [1e-3, rate_limit], k within a factor 1e6).
        gradient: how each step differentiates the cost: ``"auto"`` (default: forward
            sensitivities for up to ``tuning.gradient.FORWARD_MAX_PARAMS`` parameters on one
            plant, reverse mode otherwise), ``"forward"`` or ``"reverse"``; the same
            gradient to round-off (``tuning.gradient``).

    Returns:
        A ``TuneResult``; ``result.summary`` re-simulates the initial and tuned pairs.

    Raises:
        ValueError: a setting out of range (named), a start beyond RK4's step-size limit
            (``jf.check_step_size``), a non-finite cost at the start, a checkpoint that does not
            match the problem (the settings that differ named), a damaged one (the field
            named), one of more than ``iterations`` iterations, or a fresh run over a checkpoint
            without ``overwrite=True``.
        KeyboardInterrupt: after writing the checkpoint (``tune_iteration`` and ``tune_checkpoint``
            set on it).
    """
    t_start = time.perf_counter()
    problem.validate()
    _check_settings(
        iterations, learning_rate, lr_decay, risk, cvar_alpha, chunk_size, plants, evaluate_fn, checkpoint_every,
        resume, checkpoint_path, optimizer, max_retries, gradient, overwrite,
    )  # fmt: skip
    if checkpoint_path is not None and not resume and not overwrite:
        _refuse_existing(pathlib.Path(checkpoint_path))
    smc = {"free_lam": free_lam, "free_k": free_k, "tune_eps": tune_eps, "lam_bounds": lam_bounds, "k_span": k_span}
    space = _resolve_space(problem, space, smc)
    if space.n_params == 0:
        raise ValueError("nothing to tune: the space selects no free entry")
    initial_controller, initial_reference = space.unflatten(space.initial())
    problem.check_loop(initial_controller)
    stepper = Stepper(
        problem, space, optimizer=optimizer, learning_rate=learning_rate, lr_decay=lr_decay, plants=plants,
        risk=risk, cvar_alpha=cvar_alpha, chunk_size=chunk_size, evaluate_fn=evaluate_fn, gradient=gradient,
    )  # fmt: skip
    settings = {"optimizer": optimizer, "learning_rate": learning_rate, "lr_decay": lr_decay, "risk": risk}
    settings["cvar_alpha"] = cvar_alpha
    checkpointer = None
    if checkpoint_path is not None:
        data = fingerprint_data(problem, space, settings, plants)
        checkpointer = Checkpointer(pathlib.Path(checkpoint_path), hash_data(data, plants), data, int(iterations))
    state = init_state(stepper)
    if resume:
        state = checkpointer.read(state)
        if state.iteration > iterations:
            raise ValueError(
                f"iterations = {iterations} is below the {state.iteration} iterations of the checkpoint "
                f"{checkpointer.path}: give at least {state.iteration} to resume it (jaxflex tune: --iterations)"
            )
    timing: dict = {}
    state, stopped = _run(
        stepper, state, iterations=iterations, max_retries=max_retries, checkpointer=checkpointer,
        checkpoint_every=checkpoint_every, progress=progress, callback=callback, t_start=t_start, timing=timing,
    )  # fmt: skip
    if state.best_theta is None:
        raise ValueError("the tuner evaluated no point (iterations = 0 and no checkpoint)")
    controller, reference = space.unflatten(state.best_theta)
    t_summaries = time.perf_counter()
    summary = {
        "initial": summarize(problem, initial_controller, reference=initial_reference),
        "tuned": summarize(problem, controller, reference=reference),
        "iterations": state.iteration,
    }
    timing["summaries"] = time.perf_counter() - t_summaries
    timing["total"] = time.perf_counter() - t_start
    summary["wall_time_s"] = state.wall_time_s + timing["total"]
    return TuneResult(
        controller=controller,
        reference=reference,
        initial_controller=initial_controller,
        initial_reference=initial_reference,
        history=list(state.history),
        summary=summary,
        n_simulations=state.n_simulations,
        n_rejected=state.n_rejected,
        compilations=stepper.traces,
        space=space,
        stopped=stopped,
        state=state,
        gradient=stepper.gradient,
        timing_s=timing,
    )
