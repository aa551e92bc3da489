"""Gradient-based gain tuning: optax on the differentiable closed loop.

``tune`` minimises the cost of ``tuning.cost`` over the log-gains of ``tuning.space`` with
optax Adam (default, exponentially decaying step) or optax L-BFGS (zoom line search). One
jitted step does the simulation, its reverse pass and the optimiser update; its inputs
keep their shapes and dtypes, so it compiles once. A step whose cost or gradient is not
finite is not applied: the tuner goes back to the previous point and retries with half
the step, and counts the rejection. The best point so far (feasible first, then lowest
cost) is checkpointed to JSON every ``checkpoint_every`` iterations and on Ctrl-C; a run
with ``resume=True`` continues from that file, optimiser state included.

For robust tuning pass ``plants``: a ``jf.Model`` with a leading batch axis (for example
``tuning.build_plants(tuning.sample(key, n).params)``). The cost is then the risk measure
(``"mean"`` or ``"cvar"`` at level ``cvar_alpha``) of the per-plant costs, or their soft
failure rate (``"pass"``, ``tuning.cost.aggregate_plants``), each plant simulated with the
controller designed on the nominal model. The batch goes through
``tuning.montecarlo.robust_evaluate``: plants in ``lax.map`` chunks of ``chunk_size``, each
chunk's closed loop under ``jax.checkpoint``, so the reverse pass holds one chunk's
trajectories at a time rather than every plant's.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxflex as jf

from .cost import RISKS, evaluate
from .montecarlo import robust_evaluate
from .problem import TuningProblem
from .space import GainSpace, gain_space

OPTIMIZERS = ("adam", "lbfgs")
CHECKPOINT_FORMAT = "jaxflex-tune-checkpoint/1"


@dataclasses.dataclass
class TuneResult:
    """Outcome of ``tune``.

    Attributes:
        gains: the tuned ``jf.SMCGains`` (best point: feasible first, then lowest cost).
        initial_gains: the starting gains.
        history: one dict per iteration (cost, terms, peak voltages, settle time, gains, ...).
        summary: ``{"initial": ..., "tuned": ...}`` re-simulated at ``problem.dt`` with the
            public ``jf.simulate`` (see ``summarize``), plus ``iterations`` and ``wall_time_s``.
        n_simulations: closed-loop simulations run (each with its reverse pass), rejected
            steps and line-search trials included.
        n_rejected: steps rejected for a non-finite cost or gradient.
        compilations: number of compiled versions of the jitted step (1 unless shapes changed).
        space: the ``GainSpace`` searched.
        stopped: why the loop ended (``"iterations"``, ``"rejections"``).
    """

    gains: jf.SMCGains
    initial_gains: jf.SMCGains
    history: list[dict]
    summary: dict
    n_simulations: int
    n_rejected: int
    compilations: int
    space: GainSpace
    stopped: str


def gains_dict(gains: jf.SMCGains) -> dict[str, list[float]]:
    """``{"lam": [...], "k": [...], "eps": [...]}`` as Python floats."""
    return {name: np.asarray(getattr(gains, name), dtype=float).tolist() for name in ("lam", "k", "eps")}


def gains_from_dict(d: dict, dtype: Any = None) -> jf.SMCGains:
    return jf.SMCGains.create(d["lam"], d["k"], d["eps"], dtype=dtype)


def summarize(problem: TuningProblem, gains: jf.SMCGains, plant: jf.Model | None = None) -> dict:
    """Re-simulate ``gains`` with ``jf.simulate`` (eager, stability-checked) and report them.

    Returns ``gains`` (lists), ``peak_voltage_V`` [motor, pzt1, ...] (commanded, V),
    ``settle_time_s`` (last time the joint is outside 1% of the slew; None if it never
    settles), ``max_modal_tip_m``, ``final_error`` (per output, m), ``cost`` and
    ``feasible``.
    """
    out = jax.device_get(evaluate(problem, gains, plant))
    settle = float(out["settle_time_s"])
    return {
        "gains": gains_dict(gains),
        "peak_voltage_V": np.asarray(out["peak_voltage_V"], dtype=float).tolist(),
        "settle_time_s": settle if math.isfinite(settle) else None,
        "max_modal_tip_m": np.asarray(out["max_modal_tip_m"], dtype=float).tolist(),
        "final_error": np.asarray(out["final_error"], dtype=float).tolist(),
        "cost": float(out["cost"]),
        "feasible": bool(out["feasible"]),
    }


def _make_optimizer(name: str, learning_rate: float, lr_decay: float) -> optax.GradientTransformation:
    if name == "adam":
        # Per-step exponential decay: the schedule depends on the step count only, so a
        # resumed run continues it exactly, whatever the total number of iterations.
        # Gradients are clipped to unit norm first: far outside the voltage limits the penalty's
        # gradient is 10^2-10^3 times the settle term's, and Adam's momentum would otherwise
        # carry that memory well past the limit once the penalty switches off. b2 = 0.9 lets
        # the step normalisation follow the gradient's magnitude as it falls. b1 = 0.5 (less
        # momentum than Adam's usual 0.9): with 0.9 the first approach overshoots the voltage
        # boundary and spends ~35 iterations coming back (default job: 70 simulations to the
        # grid's best cost with b1 = 0.9, 44 with 0.7, 39 with 0.5; same final gains).
        schedule = optax.exponential_decay(learning_rate, 1, lr_decay, end_value=learning_rate * 1e-3)
        return optax.chain(optax.clip_by_global_norm(1.0), optax.adam(schedule, b1=0.5, b2=0.9))
    if name == "lbfgs":
        return optax.lbfgs()
    raise ValueError(f"tuner.optimizer must be one of {OPTIMIZERS}, got {name!r}")


def _fingerprint(problem: TuningProblem, space: GainSpace, settings: dict, plants: Any) -> str:
    """Hash of everything a checkpoint's continuation depends on (not the iteration count)."""
    w = dataclasses.asdict(problem.weights)
    data = {
        "t_final": problem.t_final,
        "dt": problem.dt,
        "switching": problem.switching,
        "y_ref": np.asarray(problem.y_ref, dtype=float).tolist(),
        "u_limit": problem.limits.tolist(),
        "weights": w,
        "eps": [problem.eps_rule, problem.eps_rate, problem.eps_courant],
        "saturate": problem.saturate,
        "A": np.asarray(problem.model.A, dtype=float).round(12).tolist(),
        "names": space.names(),
        "lo": space.lo.tolist(),
        "hi": space.hi.tolist(),
        "base": gains_dict(space.base),
        "settings": settings,
    }
    h = hashlib.sha256(json.dumps(data, sort_keys=True).encode())
    if plants is not None:
        for leaf in jax.tree_util.tree_leaves(plants):
            h.update(np.ascontiguousarray(np.asarray(leaf, dtype=float)).tobytes())
    return h.hexdigest()[:16]


def _encode_array(a: Any) -> dict:
    arr = np.asarray(a)
    flat = arr.ravel().tolist()
    if arr.dtype.kind == "f":
        flat = [v if math.isfinite(v) else repr(v) for v in flat]
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": flat}


def _decode_array(d: dict) -> np.ndarray:
    data = [float(v) if isinstance(v, str) else v for v in d["data"]]
    return np.asarray(data, dtype=np.dtype(d["dtype"])).reshape(d["shape"])


def _encode_tree(tree: Any) -> list[dict]:
    return [_encode_array(leaf) for leaf in jax.tree_util.tree_leaves(tree)]


def _decode_tree(template: Any, leaves: list[dict]) -> Any:
    treedef = jax.tree_util.tree_structure(template)
    tmpl_leaves = jax.tree_util.tree_leaves(template)
    if len(leaves) != len(tmpl_leaves):
        raise ValueError("checkpoint optimiser state does not match this optimiser")
    restored = []
    for t, d in zip(tmpl_leaves, leaves):
        arr = _decode_array(d)
        if arr.shape != np.shape(t):
            raise ValueError("checkpoint optimiser state does not match this optimiser (shape)")
        restored.append(jnp.asarray(arr, dtype=jnp.asarray(t).dtype))
    return jax.tree_util.tree_unflatten(treedef, restored)


def _strong(tree: Any) -> Any:
    """Leaves as arrays of explicit dtype (no weakly typed Python scalars)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


def _record(aux: dict, iteration: int, scale: float, n_sims: int) -> dict:
    aux = jax.device_get(aux)
    settle = float(aux["settle_time_s"])
    return {
        "iteration": iteration,
        "cost": float(aux["cost"]),
        "terms": {k: float(v) for k, v in aux["terms"].items()},
        "peak_voltage_V": np.asarray(aux["peak_voltage_V"], dtype=float).tolist(),
        "settle_time_s": settle if math.isfinite(settle) else None,
        "soft_settle_s": float(aux["soft_settle_s"]),
        "max_modal_tip_m": np.asarray(aux["max_modal_tip_m"], dtype=float).tolist(),
        "feasible": bool(aux["feasible"]),
        "gains": {k: np.asarray(v, dtype=float).tolist() for k, v in aux["gains"].items()},
        "step_scale": scale,
        "simulations": n_sims,
    }


def _better(rec: dict, best: dict | None) -> bool:
    if best is None:
        return True
    if rec["feasible"] != best["feasible"]:
        return rec["feasible"]
    return rec["cost"] < best["cost"]


def tune(
    problem: TuningProblem,
    initial: jf.SMCGains | None = None,
    *,
    iterations: int = 150,
    optimizer: str = "adam",
    learning_rate: float = 0.3,
    lr_decay: float = 0.97,
    free_lam: Any = True,
    free_k: Any = True,
    tune_eps: bool = False,
    lam_bounds: tuple[float, float] = (1e-3, math.inf),
    k_span: float = 1e6,
    plants: jf.Model | None = None,
    risk: str = "mean",
    cvar_alpha: float = 0.9,
    chunk_size: int = 8,
    checkpoint_path: str | pathlib.Path | None = None,
    checkpoint_every: int = 10,
    resume: bool = False,
    max_retries: int = 8,
    progress: bool = True,
    callback: Callable[[dict], None] | None = None,
    evaluate_fn: Callable[..., dict] | None = None,
) -> TuneResult:
    """Tune the SMC gains of every channel by gradient descent on the closed-loop cost.

    Args:
        problem: the scenario and cost (``tuning.default_problem()``).
        initial: starting gains (default ``jf.SMCGains.paper()`` with ε from the problem's rule).
        iterations: optimiser updates in total (a resumed run counts the earlier ones).
        optimizer: ``"adam"`` (default) or ``"lbfgs"``.
        learning_rate: Adam's initial step in log-gain units (0.3 ≈ 35% per step).
        lr_decay: Adam's step shrinks by this factor every iteration (floor: 1e-3 of it).
        free_lam, free_k: bool or one bool per channel; False fixes that gain.
        tune_eps: also optimise each channel's switching rate k/ε (bounded for stability).
        lam_bounds: bounds on λ [1/s] (upper one capped at ``problem.rate_limit()``).
        k_span: each k may move by this factor from its initial value.
        plants: optional batch of plants (``jf.Model`` with a leading axis) for robust tuning.
        risk: ``"mean"``, ``"cvar"`` or ``"pass"`` (the soft failure rate) over ``plants``
            (``tuning.cost.aggregate_plants``); ``cvar_alpha`` the CVaR level in [0, 1).
        chunk_size: plants per checkpointed chunk of the robust cost (memory ~ chunk_size
            trajectories in the reverse pass; the result does not depend on it).
        checkpoint_path: JSON file for the best point and the optimiser state (None: none).
        checkpoint_every: write the checkpoint every this many iterations (and on Ctrl-C).
        resume: continue from ``checkpoint_path`` (it must exist and match these settings).
        max_retries: consecutive halvings of a rejected step before the tuner gives up.
        progress: draw a progress bar on stderr (``jf.io.Progress``).
        callback: called with each iteration's history record (may raise KeyboardInterrupt).
        evaluate_fn: replacement for ``tuning.cost.evaluate`` with the same signature
            ``(problem, gains, plant) -> dict`` (a custom cost).

    Returns:
        A ``TuneResult``; ``result.summary`` re-simulates the initial and tuned gains.

    Raises:
        ValueError: a setting out of range (named), non-finite cost at the initial gains, or
            a checkpoint that does not match the problem.
        KeyboardInterrupt: after writing the checkpoint.
    """
    t_start = time.perf_counter()
    problem.validate()
    if not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise ValueError(f"tuner.iterations must be a non-negative integer, got {iterations!r}")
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
    if plants is not None and evaluate_fn is not None:
        raise ValueError("evaluate_fn cannot be combined with plants")
    if plants is None and risk != "mean":
        raise ValueError(f'risk={risk!r} aggregates over a batch of plants: pass plants= (or keep risk="mean")')
    if not isinstance(checkpoint_every, (int, np.integer)) or checkpoint_every < 1:
        raise ValueError(f"tuner.checkpoint_every must be a positive integer, got {checkpoint_every!r}")
    if resume and checkpoint_path is None:
        raise ValueError("resume=True needs a checkpoint_path")
    if initial is None:
        paper = jf.SMCGains.paper(problem.model.n_modes)
        initial = jf.SMCGains(paper.lam, paper.k, problem.eps_for(paper.k))
    space = gain_space(
        problem, initial, free_lam=free_lam, free_k=free_k, tune_eps=tune_eps, lam_bounds=lam_bounds, k_span=k_span
    )
    if space.n_params == 0:
        raise ValueError("nothing to tune: every gain is fixed by the masks")
    start_gains = space.gains(space.initial())
    limit_dt = jf.max_stable_dt(problem.model, problem.decoupling, start_gains, problem.switching)
    if problem.dt > limit_dt:
        raise ValueError(f"problem.dt = {problem.dt:g} s exceeds the RK4 stability limit {limit_dt:.4g} s")
    evaluate_one = evaluate if evaluate_fn is None else evaluate_fn
    opt = _make_optimizer(optimizer, learning_rate, lr_decay)
    settings = {"optimizer": optimizer, "learning_rate": learning_rate, "lr_decay": lr_decay, "risk": risk}
    settings["cvar_alpha"] = cvar_alpha
    fingerprint = _fingerprint(problem, space, settings, plants)

    def value_fn(theta, plants_):
        gains = space.gains(theta)
        if plants_ is None:
            out = evaluate_one(problem, gains, None)
        else:
            out = robust_evaluate(problem, gains, plants_, risk, cvar_alpha, chunk_size=int(chunk_size))
        aux = {k: out[k] for k in ("cost", "terms", "peak_voltage_V", "settle_time_s", "soft_settle_s")}
        aux.update(max_modal_tip_m=out["max_modal_tip_m"], feasible=out["feasible"])
        aux["gains"] = {"lam": gains.lam, "k": gains.k, "eps": gains.eps}
        return out["cost"], aux

    def step(theta, opt_state, scale, plants_):
        (value, aux), grad = jax.value_and_grad(value_fn, has_aux=True)(theta, plants_)
        ok = jnp.isfinite(value) & jnp.all(jnp.isfinite(grad))
        safe_grad = jnp.where(ok, grad, 0.0)
        safe_value = jnp.where(ok, value, 0.0)
        if optimizer == "lbfgs":
            updates, new_state = opt.update(
                safe_grad,
                opt_state,
                theta,
                value=safe_value,
                grad=safe_grad,
                value_fn=lambda th: value_fn(th, plants_)[0],
            )
            trials = optax.tree_utils.tree_get(new_state, "num_linesearch_steps")
        else:
            updates, new_state = opt.update(safe_grad, opt_state, theta)
            trials = jnp.zeros((), jnp.int32)
        new_theta = space.clip(theta + scale * updates)
        new_theta = jnp.where(ok, new_theta, theta)
        # Same dtypes in as out (no weak types), so that the step never recompiles.
        new_state = jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o).astype(o.dtype), new_state, opt_state)
        return new_theta, new_state, ok, aux, grad, trials

    step_jit = jax.jit(step)

    theta = space.initial()
    opt_state = _strong(opt.init(theta))
    prev: tuple[Any, Any] | None = None
    history: list[dict] = []
    best: dict | None = None
    n_sims = n_rejected = 0
    scale = 1.0
    done = 0
    wall_before = 0.0
    ckpt = pathlib.Path(checkpoint_path) if checkpoint_path is not None else None

    if resume:
        if not ckpt.exists():
            raise ValueError(f"--resume: no checkpoint at {ckpt}")
        data = json.loads(ckpt.read_text())
        if data.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{ckpt} is not a jaxflex tune checkpoint")
        if data["fingerprint"] != fingerprint:
            raise ValueError(
                f"{ckpt} was written for a different problem or tuner settings (fingerprint "
                f"{data['fingerprint']} != {fingerprint}); remove it or use the same configuration"
            )
        theta = jnp.asarray(_decode_array(data["theta"]))
        opt_state = _decode_tree(opt_state, data["opt_state"])
        if data.get("prev") is not None:
            prev = (jnp.asarray(_decode_array(data["prev"]["theta"])), _decode_tree(opt_state, data["prev"]["state"]))
        history, best = data["history"], data["best"]
        n_sims, n_rejected, scale, done = (
            data["n_simulations"],
            data["n_rejected"],
            data["step_scale"],
            data["iteration"],
        )
        wall_before = data.get("wall_time_s", 0.0)

    def write_checkpoint() -> None:
        if ckpt is None:
            return
        jf.io.atomic_write_json(
            ckpt,
            {
                "format": CHECKPOINT_FORMAT,
                "fingerprint": fingerprint,
                "iteration": done,
                "best": best,
                "theta": _encode_array(theta),
                "opt_state": _encode_tree(opt_state),
                "prev": None if prev is None else {"theta": _encode_array(prev[0]), "state": _encode_tree(prev[1])},
                "step_scale": scale,
                "n_simulations": n_sims,
                "n_rejected": n_rejected,
                "wall_time_s": wall_before + time.perf_counter() - t_start,
                "history": history,
            },
        )

    bar = jf.io.Progress(iterations, "tune") if progress else None
    if bar is not None and done:
        bar.update(done)
    stopped = "iterations"
    retries = 0
    redo = False
    try:
        while done < iterations:
            new_theta, new_state, ok, aux, _, trials = step_jit(theta, opt_state, np.float64(scale), plants)
            n_sims += 1 + int(trials)
            if not bool(ok):
                n_rejected += 1
                if prev is None:
                    raise ValueError(
                        "the cost or its gradient is not finite at the initial gains "
                        f"{gains_dict(space.gains(theta))}: check the problem"
                    )
                retries += 1
                if retries > max_retries:
                    stopped = "rejections"
                    break
                scale *= 0.5
                theta, opt_state = prev
                redo = True
                continue
            rec = _record(aux, done, scale, n_sims)
            if redo:
                # Same point as the last record, now stepped with a smaller scale; the
                # rejection count and the reduced scale stand until a new point passes.
                rec["iteration"] = history[-1]["iteration"]
                rec["retried"] = True
                history[-1] = rec
                done -= 1
            else:
                history.append(rec)
                retries = 0
                if len(history) > 1:
                    scale = min(1.0, 2.0 * scale)
                    rec["step_scale"] = scale
            redo = False
            if _better(rec, best):
                best = rec
            prev = (theta, opt_state)
            theta, opt_state = new_theta, new_state
            done += 1
            if callback is not None:
                callback(rec)
            if bar is not None:
                v = rec["peak_voltage_V"]
                st = rec["settle_time_s"]
                bar.update(
                    1,
                    f"cost {rec['cost']:.4g}  V [{v[0]:.3g}, " + ", ".join(f"{x:.3g}" for x in v[1:]) + "]"
                    f"  settle {'-' if st is None else f'{st:.2f}'} s",
                )
            if done % checkpoint_every == 0:
                write_checkpoint()
    except KeyboardInterrupt:
        write_checkpoint()
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    write_checkpoint()

    if best is None:
        raise ValueError("the tuner evaluated no point (iterations = 0 and no checkpoint)")
    tuned = gains_from_dict(best["gains"], dtype=jnp.result_type(problem.model.A))
    summary = {
        "initial": summarize(problem, start_gains),
        "tuned": summarize(problem, tuned),
        "iterations": done,
        "wall_time_s": wall_before + time.perf_counter() - t_start,
    }
    return TuneResult(
        gains=tuned,
        initial_gains=start_gains,
        history=history,
        summary=summary,
        n_simulations=n_sims,
        n_rejected=n_rejected,
        compilations=int(step_jit._cache_size()),
        space=space,
        stopped=stopped,
    )
