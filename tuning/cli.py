"""``jaxflex tune`` (the main job) and ``jaxflex sweep``.

``jaxflex tune [--config FILE.toml] --out DIR [--resume]`` tunes the SMC gains of every
channel and writes ``DIR/summary.json``, ``DIR/history.json``, ``DIR/response.png``,
``DIR/cost_history.png`` and ``DIR/checkpoint.json``.

``jaxflex tune --robust N [--seed S] [--risk pass|mean|cvar [--cvar-alpha A]] [--holdout M]``
first runs the nominal job, then tunes from its gains against N training plants drawn
from ``--uncertainty`` (``tuning.Uncertainty.preset``: default, structural or none, with
``--scale``, ``--spread NAME=VALUE`` and ``--patch-shift-mm``) with key ``S`` (saturated
plants, the memory-lean ``tuning.montecarlo.robust_evaluate`` cost; default risk ``pass``,
the soft failure rate), and runs the start, nominal-tuned and
robust-tuned gains on M saturated held-out plants drawn with another key (``--holdout-seed``,
default S + 1). ``summary.json`` then also holds ``robust``, ``nominal_tuned`` and
``holdout``.

``jaxflex sweep [--config FILE.toml] --out DIR [--x SPEC] [--y SPEC] [--tuned DIR]
[--baseline cmaes]`` simulates a grid of two gains and writes heat maps, the raw numbers
(CSV or NPZ) and ``DIR/comparison.json``: paper gains, grid best and tuned gains, and,
with ``--baseline``, the closed-loop simulations the gradient tuner and a gradient-free
search need to reach the grid's best cost.
"""

from __future__ import annotations

import argparse
import csv
import io as _io
import pathlib
import sys
import time

import numpy as np

import jaxflex as jf

from .argtypes import SEED_MAX, non_negative_int, positive_int
from .argtypes import seed as seed_arg
from .baseline import METHODS, search
from .config import load_config, problem_from_config, tuner_kwargs
from .export import write_controller
from .gradient import FORWARD_MAX_PARAMS
from .montecarlo.cli import add_uncertainty_args, uncertainty_from_args
from .report import format_table, plot_history, plot_response, plot_sweep
from .space import gain_space, get_path, law_of, smc_gains
from .structures import REFERENCES, STRUCTURES, is_paper_job, reference_report, structure_space
from .sweep import leaf_names, parse_name, sweep
from .tuner import gains_from_dict, summarize, tune

SUMMARY_KEYS = (
    "gains",
    "parameters",
    "peak_voltage_V",
    "settle_time_s",
    "slew_time_s",
    "max_tip_m",
    "max_modal_tip_m",
    "final_error",
    "cost",
)


def _keys(summary: dict) -> dict:
    return {k: summary[k] for k in SUMMARY_KEYS if k in summary}


def _summary_header(problem, initial: dict, tuned: dict, iterations: int) -> dict:
    """The summary.json keys every tuning run writes: both gain sets and the problem's settings."""
    return {
        "initial": _keys(initial),
        "tuned": _keys(tuned),
        "dt": problem.dt,
        "t_final": problem.t_final,
        "switching": problem.switching,
        "u_limit_V": problem.limits.tolist(),
        "iterations": iterations,
    }


def _history_record(result, s: dict) -> dict:
    """What history.json holds for any tuning run: the search space, the counts and every iteration."""
    return {
        "parameters": result.space.names(),
        "lower_bounds": result.space.lo.tolist(),
        "upper_bounds": result.space.hi.tolist(),
        "n_simulations": result.n_simulations,
        "n_rejected": result.n_rejected,
        "compilations": result.compilations,
        "gradient": result.gradient,
        "stopped": result.stopped,
        "tuned_feasible": s["tuned"]["feasible"],
        "history": result.history,
    }


def _print_at_bounds(at_bounds: list[dict], problem, paper: bool, which: str = "") -> None:
    """One note per tuned parameter that ended on a bound of the search space, in the leaf's own
    units (the log in brackets for a leaf searched in log space), with what sets the bound where
    it is known."""
    for e in at_bounds:
        name = e["name"]
        if "natural" in e:
            (value, bound), plain = e["natural"], name.removeprefix("log_")
            what = f"{plain} = {value:.4g} ({name} = {e['value']:.4g}) is at its {e['side']} bound {bound:.4g}"
        else:
            what = f"{name} = {e['value']:.4g} is at its {e['side']} bound {e['bound']:.4g}"
        why = ""
        if e["side"] == "upper" and name.startswith(("log_lam_", "log_rate_")):
            why = (
                " (tuner.lam_max)"
                if paper and name.startswith("log_lam_")
                else f" (RK4's step-size limit at dt = {problem.dt:g} s: a smaller [problem] dt raises it)"
            )
        print(f"note: the {which}tuned {what}{why}: the search could go no further that way")


def _check_robust_args(args: argparse.Namespace) -> None:
    """Refuse robust-tuning options that make no sense, before any computation."""
    robust_only = {"--seed": args.seed, "--risk": args.risk, "--cvar-alpha": args.cvar_alpha, "--holdout": args.holdout,
                   "--holdout-seed": args.holdout_seed, "--chunk-size": args.chunk_size}  # fmt: skip
    for name in ("--uncertainty", "--scale", "--spread", "--patch-shift-mm", "--kind"):
        robust_only[name] = getattr(args, name[2:].replace("-", "_"))  # None unless given
    if args.robust is None:
        given = [name for name, v in robust_only.items() if v is not None]
        if given:
            raise ValueError(f"{', '.join(given)} {'applies' if len(given) == 1 else 'apply'} only with --robust N")
        return
    if args.resume:
        raise ValueError("--resume is not supported with --robust (two runs share the folder)")
    if args.seed is None:
        args.seed = 0
    if args.cvar_alpha is not None:
        if args.risk != "cvar":
            raise ValueError("--cvar-alpha needs --risk cvar")
        if not (0.0 <= args.cvar_alpha < 1.0):
            raise ValueError(f"--cvar-alpha must lie in [0, 1), got {args.cvar_alpha:g}")
    if args.holdout_seed is None and args.seed == SEED_MAX:
        raise ValueError(f"--seed {args.seed} leaves no default --holdout-seed (seed + 1): give --holdout-seed")
    if args.holdout_seed is not None and args.holdout_seed == args.seed:
        raise ValueError(f"--holdout-seed must differ from --seed ({args.seed}): the held-out plants must be new ones")


def _holdout(problem, columns: dict, n: int, seed: int, batch_size: int, uncertainty, rig: jf.Rig) -> dict:
    """Pass rates of each controller on ``n`` plants drawn from ``uncertainty`` around ``rig`` with
    ``jax.random.key(seed)``."""
    import jax

    from .montecarlo import monte_carlo
    from .sampling import sample

    samples = sample(jax.random.key(seed), n, uncertainty, rig.params)
    out = {"n_samples": n, "seed": seed, "saturate": bool(problem.saturate), "t_final": problem.t_final}
    for name, controller in columns.items():
        res = monte_carlo(controller, samples, problem, progress=False, batch_size=min(batch_size, n + 1),
                          nominal_params=rig.params, pzt_cross_stiffness=rig.pzt_cross_stiffness)  # fmt: skip
        f = res.summary["failures"]
        out[name] = {
            "pass_rate": res.pass_rate,
            "n_pass": res.summary["n_pass"],
            "diverged": f["diverged"],
            "over_voltage": f["voltage"],
            "over_any_voltage": f["any_voltage"],
            "not_settled": f["not_settled"],
            "modal_tip": f["modal_tip"],
            "peak_voltage_p95_V": [res.summary["stats"][f"peak_voltage_{c}_V"]["p95"] for c in _inputs(problem)],
            "settle_time_p50_s": res.summary["stats"]["settle_time_s"]["p50"],
        }
    return out


def _describe_uncertainty(u) -> str:
    spreads = ", ".join(f"{k} {v:.3g}" for k, v in u.relative.items()) or "no parameter spread"
    return f"{u.kind} spreads {spreads}; patch shift {u.patch_shift_m * 1e3:g} mm"


def _describe_rig(rig: jf.Rig, model: jf.Model) -> str:
    p = rig.params
    omega = ", ".join(f"{w:.1f}" for w in np.asarray(model.omega, float))
    return (
        f"L {float(p.L):g} m, E {float(p.E):.3g} Pa, rho {float(p.rho):g} kg/m^3, {rig.n_patches} patches, "
        f"{rig.n_modes} modes (omega {omega} rad/s), {rig.n_elements} elements"
    )


def _switching(problem) -> str:
    return getattr(law_of(problem.controller), "switching", None) or "no"


def describe_loop(problem) -> str:
    """One line on the loop a problem's controller runs in (README, "The real-time loop")."""
    impl = problem.implementation
    if not problem.sampled:
        return "loop: continuous (the idealised loop: the law at every RK4 stage on the exact state)"
    s = impl.sensors
    parts = [f"sampled every {impl.period * 1e3:g} ms, {impl.delay} sample(s) of delay"]
    if s is not None:
        enc = f"{s.encoder_counts}-count encoder" if s.encoder_counts else "exact angle"
        tach = f"tachometer ({float(s.tach_std):g} rad/s noise)" if s.tachometer else "rate from differences"
        parts.append(f"{enc}, {tach}, {s.n_films} film(s)")
    est = getattr(problem.controller, "estimator", None)
    if est is not None:
        parts.append(f"{type(est).__name__}")
    parts.append(f"truth plant of {problem.truth.n_modes} modes (design model {problem.model.n_modes})")
    motor = jf.plant.motor_of(problem.truth)
    if motor is not None:
        parts.append(
            f"motor electrics R {float(motor.R):g} ohm, L {float(motor.L):g} H, k_t {float(motor.k_t):g} N m/A, "
            f"k_b {float(motor.k_b):g} V s/rad"
        )
    return "loop: " + "; ".join(parts)


def _inputs(problem) -> list[str]:
    return ["motor"] + [f"pzt{i + 1}" for i in range(problem.model.n_inputs - 1)]


_DIFFERENTIATED = {"forward": "forward sensitivities", "reverse": "reverse pass"}


def _run_tune(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    _check_robust_args(args)
    if args.resume and args.overwrite:
        raise ValueError("--resume continues the checkpoint in --out, --overwrite replaces it: give one of them")
    if not args.resume and not args.overwrite:  # a fresh run never replaces an earlier run's work unasked
        from .checkpoint import describe

        for name in ("checkpoint.json", "checkpoint_nominal.json"):
            path = pathlib.Path(args.out) / name
            if path.exists() or path.is_symlink():
                raise ValueError(
                    f"--out {path.parent} holds the checkpoint of an earlier tune ({name}, {describe(path)}): "
                    "give --resume to continue it, or --overwrite to start afresh and replace it"
                )
    cfg = load_config(args.config)
    kwargs = tuner_kwargs(cfg)
    kwargs["overwrite"] = args.overwrite
    if args.iterations is not None:
        kwargs["iterations"] = args.iterations
    if args.optimizer is not None:
        kwargs["optimizer"] = args.optimizer
    if args.gradient is not None:
        kwargs["gradient"] = args.gradient
    if args.tune_eps:
        kwargs["tune_eps"] = True
    if kwargs["iterations"] == 0 and not args.resume:
        what = "--iterations 0" if args.iterations is not None else f"config {args.config}: tuner.iterations = 0"
        raise ValueError(f"{what} runs no optimiser step, and without --resume there is no checkpoint: give at least 1")
    structure = args.controller or cfg["problem"]["controller"]
    reference = args.reference or cfg["problem"]["reference"]
    if getattr(args, "implementation", None) is not None:
        cfg["realtime"]["implementation"] = args.implementation
    paper = is_paper_job(structure, reference)
    if paper and args.implementation == "sampled":
        raise ValueError(
            "--implementation sampled: the paper's job (decoupled or joint on a step) runs in the continuous loop it "
            "was designed in (its decoupling gains reach 1e9 V/m); the slew jobs run sampled"
        )
    problem = problem_from_config(cfg, structure, reference)
    if not paper:
        for key in ("free_lam", "free_k"):
            if not np.all(kwargs.pop(key)):
                raise ValueError(f"config: tuner.{key} applies to the paper's decoupled/joint job on a step only")
        for key in ("lam_bounds", "k_span", "tune_eps"):  # the structure's space sets them (switching rates tuned)
            kwargs.pop(key, None)
        if args.tune_eps:
            does = (
                "has no switching rate (it tunes log Q and log R)"
                if problem.switching is None
                else f"on a {reference} reference tunes its switching rates k/eps already"
            )
            print(
                f"jaxflex tune: note: --tune-eps changes nothing here: the {structure} controller's space {does} "
                "(the flag is for the paper's job)"
            )
    kwargs["space"] = None if paper else structure_space(problem, tune_eps=True)
    job = {"structure": structure, "reference": reference, "paper_job": paper}
    from .memory import check_tune  # the run's memory, before it allocates

    check_tune(problem, kwargs, robust=args.robust, chunk=args.chunk_size, holdout=args.holdout)
    if args.robust is not None:
        return _run_robust(args, cfg, problem, kwargs, t0, job)
    out = pathlib.Path(args.out)
    if args.resume and not (out / "checkpoint.json").exists():
        raise ValueError(f"--resume: no checkpoint at {out / 'checkpoint.json'}")
    if any(k.startswith("plant.") for k in cfg["given"]):
        print(f"jaxflex tune: rig of {args.config}: {_describe_rig(cfg['rig'], problem.model)}")
    print(
        f"jaxflex tune: {structure} controller, {reference} reference, slew {cfg['problem']['slew_deg']:g} deg, "
        f"horizon {problem.t_final:g} s, dt {problem.dt:g} s, {_switching(problem)} switching, "
        f"limits {problem.limits.tolist()} V, {kwargs['optimizer']}, {kwargs['iterations']} iterations"
    )
    print(f"jaxflex tune: {describe_loop(problem)}")
    t_setup = time.perf_counter() - t0
    try:
        result = tune(problem, checkpoint_path=out / "checkpoint.json", resume=args.resume, progress=not args.quiet,
                      **kwargs)  # fmt: skip
    except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: the tuner has written its checkpoint
        if getattr(exc, "tune_checkpoint", None) is not None:
            print(
                f"jaxflex tune: checkpoint at iteration {exc.tune_iteration} of {kwargs['iterations']} written to "
                f"{exc.tune_checkpoint}; continue with the same command and --resume",
                file=sys.stderr,
            )
        raise
    t_after = time.perf_counter()
    s = result.summary
    # "paper gains" only where they are: the paper's job started from no [initial] of its own.
    start = "paper gains" if paper and not any(k.startswith("initial.") for k in cfg["given"]) else "start"
    print(format_table({start: s["initial"], "tuned": s["tuned"]}, problem.limits))
    print(
        f"closed-loop simulations: {result.n_simulations} (each with its {_DIFFERENTIATED[result.gradient]}), "
        f"rejected steps: {result.n_rejected}, compilations of the step: {result.compilations}"
    )
    if not s["tuned"]["feasible"]:
        print("warning: the tuned gains do NOT keep every commanded voltage within its limit")
    if s["tuned"]["settle_time_s"] is None:
        print("warning: the tuned slew does not settle within the horizon")
    elif not paper and s["tuned"]["slew_time_s"] is None:
        print("warning: the tuned slew is not done within the horizon (joint within 1 % and |tip| < 0.1 mm)")
    at_bounds = result.at_bounds()
    _print_at_bounds(at_bounds, problem, paper)
    columns = {
        start: (result.initial_controller, result.initial_reference),
        "tuned": (result.controller, result.reference),
    }
    u_limit = problem.limits if problem.saturate else None
    write_controller(out / "controller.json", problem, result.controller, result.reference, rig=cfg["rig"])
    if problem.sampled:
        loop_record = {
            "loop": describe_loop(problem),
            "tuned_spectral_radius": jf.sampled_spectral_radius(
                problem.truth, result.controller, problem.implementation, design_modes=problem.model.n_modes
            ),
        }
    else:
        loop_record = {
            "tuned_max_rate_times_dt": _max_rate(result.controller) * problem.dt,
            "tuned_max_stable_dt_s": jf.max_stable_dt(problem.model, result.controller, u_limit),
        }
    jf.io.atomic_write_json(out / "history.json", {**_history_record(result, s), **loop_record})
    summary = {
        **_summary_header(problem, s["initial"], s["tuned"], s["iterations"]),
        **job,
        "loop": describe_loop(problem),
        "reference_tuned": reference_report(result.reference),
        "at_bounds": at_bounds,
        # Setup, optimisation (earlier sessions of a resumed run included), re-simulation, plots.
        "wall_time_s": t_setup + s["wall_time_s"] + (time.perf_counter() - t_after),
        # This session's share of it [s]: the job's setup (model build, problem), the tuner's first
        # step (its compilation included) and its later steps, the summaries' re-simulations, then
        # the plots and files (the interpreter's start and the imports come before all of these).
        "timing_s": {
            "setup": t_setup + result.timing_s["prepare"],
            **{k: result.timing_s[k] for k in ("first_step", "steps", "n_steps", "summaries")},
            "outputs": time.perf_counter() - t_after,
        },
    }
    jf.io.atomic_write_json(out / "summary.json", summary)  # before the plots: a plot that fails loses nothing
    written = ["summary.json", "controller.json", "history.json", *_draw(args, out, problem, columns, result)]
    summary["wall_time_s"] = t_setup + s["wall_time_s"] + (time.perf_counter() - t_after)
    summary["timing_s"]["outputs"] = time.perf_counter() - t_after
    jf.io.atomic_write_json(out / "summary.json", summary)
    print(f"wrote {out}/{', '.join(written)} ({summary['wall_time_s']:.1f} s)")
    return _early_stop(result, s["iterations"], kwargs)


def _draw(args: argparse.Namespace, out: pathlib.Path, problem, columns: dict, result) -> list[str]:
    """Draw a tune's figures (none with --no-plots), after its numbers are written: a figure that cannot be
    drawn is a warning and loses nothing. The names of those written."""
    plots = {
        "response.png": lambda path: plot_response(problem, columns, path),
        "cost_history.png": lambda path: plot_history(result.history, path, problem.limits),
    }
    written = []
    for name, draw in ({} if args.no_plots else plots).items():
        try:
            draw(out / name)
            written.append(name)
        except Exception as exc:  # the numbers are written; a figure that cannot be drawn is a warning
            print(f"jaxflex tune: warning: could not draw {out / name} ({type(exc).__name__}: {exc})", file=sys.stderr)
    return written


def _early_stop(result, iterations: int, kwargs: dict) -> int:
    """0, or for a run that stopped early (not a finished run) its reason on stderr and exit code 3."""
    if result.stopped == "iterations":
        return 0
    print(
        f"jaxflex tune: stopped early at iteration {iterations} of {kwargs['iterations']}: "
        f"{kwargs['max_retries'] + 1} steps in a row were rejected (a non-finite cost or gradient; "
        f"tuner.max_retries = {kwargs['max_retries']}); the outputs hold the best point so far (exit 3)",
        file=sys.stderr,
    )
    return 3


def _max_rate(controller) -> float:
    """The fastest λ or k/ε of a SMC controller [1/s] (0 for a law without them)."""
    gains = smc_gains(controller)
    if gains is None:
        return 0.0
    return float(np.max(np.maximum(np.asarray(gains.lam), np.asarray(gains.k) / np.asarray(gains.eps))))


def _run_robust(
    args: argparse.Namespace, cfg: dict, nominal_problem, kwargs: dict, t0: float, job: dict | None = None
) -> int:
    """Nominal tuning (as the plain job), then robust tuning from its gains on saturated plants."""
    import jax

    from .montecarlo import build_plants
    from .sampling import sample

    out = pathlib.Path(args.out)
    # The paper's job is judged by pass rate, so its default risk is the soft failure rate; a slew
    # job's cost already holds the slew time and the limits, and its default risk is their CVaR
    # (the soft failure rate would trade the slew time for margin).
    paper = job is None or job.get("paper_job", True)
    risk = args.risk or ("pass" if paper else "cvar")
    alpha = 0.9 if args.cvar_alpha is None else args.cvar_alpha
    chunk = args.chunk_size or 8
    n_holdout = 256 if args.holdout is None else args.holdout
    holdout_seed = args.seed + 1 if args.holdout_seed is None else args.holdout_seed
    print(
        f"jaxflex tune --robust {args.robust}: slew {cfg['problem']['slew_deg']:g} deg, "
        f"horizon {nominal_problem.t_final:g} s, dt {nominal_problem.dt:g} s, saturated plants, "
        f"limits {nominal_problem.limits.tolist()} V, risk {risk}"
        + (f" (alpha {alpha:g})" if risk == "cvar" else "")
        + f", {kwargs['iterations']} iterations, training seed {args.seed}, held-out seed {holdout_seed}"
    )
    uncertainty = uncertainty_from_args(args)
    print(f"  plants drawn from: {_describe_uncertainty(uncertainty)}; {describe_loop(nominal_problem)}")
    rig = cfg["rig"]
    train = sample(jax.random.key(args.seed), args.robust, uncertainty, rig.params)
    plants = build_plants(
        train.params, rig.n_elements, rig.n_modes, pzt_cross_stiffness=rig.pzt_cross_stiffness,
        truth_modes=nominal_problem.truth.n_modes,
    )  # fmt: skip
    quiet = args.quiet
    t_nom = time.perf_counter()
    # The nominal job as `jaxflex tune` runs it (saturation as configured: where the commanded
    # voltages stay within the limits it never acts), then the robust job from its gains.
    nominal = tune(nominal_problem, checkpoint_path=out / "checkpoint_nominal.json", progress=not quiet, **kwargs)
    t_rob = time.perf_counter()
    problem = nominal_problem.replace(saturate=True, controller=nominal.controller, reference=nominal.reference)
    if kwargs.get("space") is not None:
        kwargs = {**kwargs, "space": structure_space(problem, tune_eps=True)}
    result = tune(problem, plants=plants, risk=risk, cvar_alpha=alpha, chunk_size=chunk,
                  checkpoint_path=out / "checkpoint.json", progress=not quiet, **kwargs)  # fmt: skip
    t_after = time.perf_counter()
    s, sn = result.summary, nominal.summary
    columns = {"start gains": nominal.initial_controller, "nominal-tuned": nominal.controller,
               "robust-tuned": result.controller}  # fmt: skip
    holdout = _holdout(problem, columns, n_holdout, holdout_seed, 1024, uncertainty, rig)
    table = {"start gains": sn["initial"], "nominal-tuned": sn["tuned"], "robust-tuned": s["tuned"]}
    print("on the nominal plant (saturated for the robust-tuned column):")
    print(format_table(table, problem.limits))
    names = list(columns)
    w = max(len(n) for n in names)
    print(f"on {n_holdout} held-out plants (seed {holdout_seed}):")
    print(f"  {'':<{w}}  {'pass rate':>9}  {'diverged':>8}  {'over V':>6}  {'not settled':>11}")
    for name in names:
        h = holdout[name]
        print(f"  {name:<{w}}  {h['pass_rate']:>9.1%}  {h['diverged']:>8d}  {h['over_any_voltage']:>6d}"
              f"  {h['not_settled']:>11d}")  # fmt: skip
    print(
        f"closed-loop simulations: nominal {nominal.n_simulations}, robust {result.n_simulations} "
        f"(x {args.robust} plants), rejected steps: {nominal.n_rejected} / {result.n_rejected}"
    )
    at_bounds = result.at_bounds()
    _print_at_bounds(at_bounds, problem, bool(job and job.get("paper_job")), "robust-tuned ")
    jf.io.atomic_write_json(out / "history.json", {**_history_record(result, s), "nominal_history": nominal.history})
    write_controller(out / "controller.json", problem, result.controller, result.reference, rig=cfg["rig"])
    summary = {
        **_summary_header(problem, sn["initial"], s["tuned"], s["iterations"]),
        **(job or {}),
        "reference_tuned": reference_report(result.reference),
        "at_bounds": at_bounds,
        "nominal_tuned": _keys(sn["tuned"]),
        "robust": {
            "n_train": args.robust,
            "seed": args.seed,
            "risk": risk,
            "cvar_alpha": alpha if risk == "cvar" else None,
            "chunk_size": chunk,
            "uncertainty": {"preset": args.uncertainty or "default", **uncertainty.to_dict()},
            "saturate": True,
            "start": "nominal-tuned",
            "nominal_saturate": bool(nominal_problem.saturate),
            "stopped": result.stopped,
            "tune_eps": bool(kwargs.get("tune_eps", False)),
            "n_simulations": result.n_simulations,
            "final_training_cost": result.history[-1]["cost"] if result.history else None,
            "tune_wall_time_s": t_after - t_rob,
            "nominal_tune_wall_time_s": t_rob - t_nom,
            # The two tuner runs' own split (TuneResult.timing_s): first step, later steps, summaries.
            "tune_timing_s": result.timing_s,
            "nominal_tune_timing_s": nominal.timing_s,
        },
        "holdout": holdout,
        "holdout_pass_rate": {name: holdout[name]["pass_rate"] for name in names},
        "wall_time_s": time.perf_counter() - t0,
    }
    jf.io.atomic_write_json(out / "summary.json", summary)  # before the plots: a plot that fails loses nothing
    written = ["summary.json", "controller.json", "history.json", *_draw(args, out, problem, columns, result)]
    print(f"wrote {out}/{', '.join(written)} ({time.perf_counter() - t0:.1f} s)")
    return _early_stop(result, s["iterations"], kwargs)


def _axis(spec: str, controller, option: str = "sweep axis") -> tuple[str, np.ndarray]:
    parts = spec.split(":")
    if len(parts) not in (4, 5):
        raise ValueError(f"{option} must be NAME:LOW:HIGH:N[:lin], got {spec!r}")
    name = parts[0]
    try:
        parse_name(name, controller)
    except ValueError as exc:
        raise ValueError(f"{option} {spec!r}: {exc}") from None
    try:
        lo, hi, n = float(parts[1]), float(parts[2]), int(parts[3])
    except ValueError:
        raise ValueError(f"{option} {spec!r}: LOW and HIGH must be numbers and N an integer") from None
    if not (0 < lo < hi < np.inf) or not (2 <= n <= 1000):
        raise ValueError(f"{option} {spec!r}: need 0 < LOW < HIGH < inf and 2 <= N <= 1000")
    if len(parts) == 5 and parts[4] != "lin":
        raise ValueError(f"{option} {spec!r}: the fifth field may only be 'lin'")
    values = np.linspace(lo, hi, n) if len(parts) == 5 else np.geomspace(lo, hi, n)
    return name, values


def _first_reaching(history: list[dict], target: float) -> int | None:
    for h in history:
        if h["cost"] <= target:
            return int(h["simulations"])
    return None


def _run_sweep(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    cfg = load_config(args.config)
    if args.baseline != "none" and args.baseline_budget < 1:
        raise ValueError(f"--baseline-budget must be >= 1, got {args.baseline_budget}")
    if args.baseline != "none" and args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1 with --baseline {args.baseline} (one baseline run per seed), got 0")
    # The sweep maps the paper's job unless the config names another.
    given = cfg.get("given", set())
    structure = cfg["problem"]["controller"] if "problem.controller" in given else "decoupled"
    reference = cfg["problem"]["reference"] if "problem.reference" in given else "step"
    problem = problem_from_config(cfg, structure, reference)
    base = problem.controller  # the config's initial gains
    x = _axis(args.x, base, "--x")
    y = _axis(args.y, base, "--y")
    tuned_dir = pathlib.Path(args.tuned) if args.tuned else None
    tuned_summary = history = None
    if tuned_dir is not None:
        try:
            tuned_summary = jf.io.read_json(tuned_dir / "summary.json", f"--tuned {tuned_dir}: summary.json")
            history = jf.io.read_json(tuned_dir / "history.json", f"--tuned {tuned_dir}: history.json")["history"]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"--tuned {tuned_dir}: cannot read summary.json and history.json ({exc})") from None
        # The tune's costs and settle times are of its own horizon and step: compared with a grid
        # of another, they would mislead (a 10 s tune against a 2 s grid).
        if not isinstance(tuned_summary, dict):
            raise ValueError(f"--tuned {tuned_dir}: summary.json is not a jaxflex tune summary (a JSON object)")
        job = (tuned_summary.get("structure"), tuned_summary.get("reference"))  # (absent in older summaries)
        if None not in job and job != (structure, reference):
            raise ValueError(
                f"--tuned {tuned_dir} tuned the {job[0]} controller on a {job[1]} reference and the sweep maps the "
                f"{structure} controller on a {reference} reference: give the sweep a config with "
                f"problem.controller = {job[0]!r} and problem.reference = {job[1]!r} (and the tune's horizon and dt)"
            )
        for key, unit, mine in (("t_final", "horizon", problem.t_final), ("dt", "step dt", problem.dt)):
            theirs = tuned_summary.get(key)
            if not isinstance(theirs, (int, float)) or isinstance(theirs, bool):
                raise ValueError(f"--tuned {tuned_dir}: summary.json holds no {key} (is it a jaxflex tune folder?)")
            if abs(theirs - mine) > 1e-9 * max(abs(mine), 1e-300):
                raise ValueError(
                    f"--tuned {tuned_dir} was tuned with a {unit} of {theirs:g} s and the sweep's is {mine:g} s: "
                    f"give the sweep the tune's config (problem.{key} = {theirs:g})"
                )
        try:  # the tuned point, read before the sweep runs
            tuned = base.replace(gains=gains_from_dict(tuned_summary["tuned"]["gains"], dtype=base.gains.lam.dtype))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"--tuned {tuned_dir}: summary.json holds no tuned SMC gains ({exc})") from None
    out = pathlib.Path(args.out)
    n_pts = x[1].size * y[1].size
    from .memory import check_sweep

    check_sweep(problem, n_pts, args.chunk)
    print(f"jaxflex sweep: {x[0]} x {y[0]}, {n_pts} closed-loop simulations at dt {problem.dt:g} s")
    res = sweep(problem, base, x, y, chunk=args.chunk)
    t_sweep = time.perf_counter() - t0

    _write_raw(res, out, args.format)
    # Grid best: the feasible point that settles first (or, if none settles, the cheapest feasible one).
    i_settle = res.best("settle")
    if i_settle is None:
        i_settle = res.best("cost")
    i_cost = res.best("cost", feasible_only=False)
    marks = {}
    if i_settle is not None:
        marks["grid best (feasible, settle)"] = _coords(res, i_settle)
    columns = {"paper gains": summarize(problem, base)}
    if i_settle is not None:
        columns["grid best"] = summarize(problem, res.controller(i_settle))
    if tuned_summary is not None:
        columns["tuned"] = summarize(problem, tuned)
        names = leaf_names(tuned)
        marks["tuned"] = tuple(_entry(tuned, *names[n]) for n in (x[0], y[0]))
    plot_sweep(res, out / "sweep.png", marks=marks)
    print(format_table(columns, problem.limits))

    comparison: dict = {
        "x": x[0],
        "y": y[0],
        "grid_points": n_pts,
        "sweep_wall_time_s": t_sweep,
        "feasible_points": int(np.sum(res.feasible)),
        "columns": columns,
        "grid_best_cost": None if i_cost is None else res.point(i_cost),
    }
    settled = i_settle is not None and columns["grid best"]["settle_time_s"] is not None
    if settled and tuned_summary is not None and columns["tuned"]["settle_time_s"] is not None:
        ratio = columns["tuned"]["settle_time_s"] / columns["grid best"]["settle_time_s"]
        comparison["tuned_over_grid_best_settle"] = ratio
        print(f"tuned settle time / grid-best feasible settle time = {ratio:.4f}")
    if i_cost is not None:
        target = float(res.cost.ravel()[i_cost])
        comparison["target_cost"] = target
        if history is not None:
            comparison["gradient_simulations_to_target"] = _first_reaching(history, target)
            print(f"grid-best cost {target:.6g}: gradient tuner reaches it after "
                  f"{comparison['gradient_simulations_to_target']} closed-loop simulations")  # fmt: skip
        if args.baseline != "none":
            space = gain_space(problem, base, **_space_kwargs(cfg))
            runs = []
            for seed in range(args.seeds):
                b = search(problem, space, method=args.baseline, budget=args.baseline_budget, seed=seed,
                           target=target, progress=not args.quiet)  # fmt: skip
                runs.append({"seed": seed, "simulations_to_target": b.simulations_to_target,
                             "n_simulations": b.n_simulations, "best_cost": b.cost})  # fmt: skip
                reached = "not reached" if b.simulations_to_target is None else b.simulations_to_target
                print(f"{args.baseline} seed {seed}: {reached} (best cost {b.cost:.6g} in {b.n_simulations})")
            comparison["baseline"] = {"method": args.baseline, "budget": args.baseline_budget, "runs": runs}
    comparison["wall_time_s"] = time.perf_counter() - t0
    jf.io.atomic_write_json(out / "comparison.json", comparison)
    print(f"wrote {out}/sweep.{args.format}, sweep.png, comparison.json ({comparison['wall_time_s']:.1f} s)")
    return 0


def _space_kwargs(cfg: dict) -> dict:
    """The ``tuning.gain_space`` keywords among the tuner's."""
    kwargs = tuner_kwargs(cfg)
    return {k: kwargs[k] for k in ("free_lam", "free_k", "tune_eps", "lam_bounds", "k_span")}


def _entry(controller, parts: tuple[str, ...], index: int) -> float:
    return float(np.asarray(get_path(controller, parts)).ravel()[index])


def _coords(res, index: int) -> tuple[float, float]:
    iy, ix = np.unravel_index(index, res.cost.shape)
    return float(res.x_values[ix]), float(res.y_values[iy])


def _write_raw(res, out: pathlib.Path, fmt: str) -> None:
    Y, X = np.meshgrid(res.y_values, res.x_values, indexing="ij")
    cols = {
        res.x_name: X.ravel(),
        res.y_name: Y.ravel(),
        "cost": res.cost.ravel(),
        "settle_time_s": res.settle_time_s.ravel(),
        "feasible": res.feasible.ravel().astype(int),
    }
    pv = res.peak_voltage_V.reshape(-1, res.peak_voltage_V.shape[-1])
    for i in range(pv.shape[1]):
        cols["peak_motor_V" if i == 0 else f"peak_pzt{i}_V"] = pv[:, i]
    mt = res.max_modal_tip_m.reshape(-1, res.max_modal_tip_m.shape[-1])
    for i in range(mt.shape[1]):
        cols[f"max_mode{i + 1}_tip_m"] = mt[:, i]
    if fmt == "npz":
        with jf.io.atomic_open(out / "sweep.npz", "wb") as fh:
            np.savez(fh, x_values=res.x_values, y_values=res.y_values, **cols)
        return
    buf = _io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(list(cols))
    for row in zip(*cols.values()):
        writer.writerow([f"{v:.10g}" if isinstance(v, float | np.floating) else v for v in row])
    jf.io.atomic_write_text(out / "sweep.csv", buf.getvalue())


def register(subparsers) -> None:
    """Add the ``tune`` and ``sweep`` subcommands."""
    p = subparsers.add_parser(
        "tune",
        help="tune a controller and its slew within the voltage limits (the main job: collocated, quintic)",
        epilog="exit status: 0 done; 2 bad input, a refused checkpoint, or --out in use by another run; 3 stopped "
        "early (tuner.max_retries + 1 steps in a row rejected for a non-finite cost or gradient: the outputs hold the "
        "best point so far); 130 Ctrl-C and 143 SIGTERM (the checkpoint is written: continue with --resume)",
    )
    p.add_argument("--config", help="TOML file (see tuning/config.py); default: the 45 deg slew job")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.json")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="start afresh over the checkpoint in OUT, replacing it (without --resume or --overwrite a tune refuses "
        "a folder that holds one)",
    )
    p.add_argument(
        "--controller",
        choices=STRUCTURES,
        help="controller structure (default: the config's problem.controller, collocated)",
    )
    p.add_argument(
        "--reference", choices=REFERENCES, help="reference (default: the config's problem.reference, quintic)"
    )
    p.add_argument("--iterations", type=non_negative_int, help="override tuner.iterations")
    p.add_argument("--optimizer", choices=("adam", "lbfgs"), help="override tuner.optimizer")
    p.add_argument(
        "--gradient",
        choices=("auto", "forward", "reverse"),
        help=f"override tuner.gradient: auto (default: forward sensitivities for <= {FORWARD_MAX_PARAMS} parameters "
        "on one plant), forward or reverse; the same gradient to round-off",
    )
    p.add_argument("--tune-eps", action="store_true", help="also tune each channel's switching rate k/eps")
    p.add_argument(
        "--implementation",
        choices=("sampled", "continuous"),
        help="override realtime.implementation: sampled (default for a slew job: 1 kHz, one sample of delay, "
        "encoder, tachometer and films, on a 4-mode truth plant) or continuous (the idealised loop: the law at "
        "every RK4 stage on the exact state of the 2-mode model; the paper's job always)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="write the numbers only (no response.png, cost_history.png)")
    r = p.add_argument_group("robust tuning")
    r.add_argument(
        "--robust",
        type=positive_int,
        metavar="N",
        help="tune on N plants drawn from the --uncertainty distribution (saturated); compare on held-out plants",
    )
    r.add_argument("--seed", type=seed_arg, default=None, help="PRNG seed of the training plants (default 0)")
    r.add_argument(
        "--risk",
        choices=("mean", "cvar", "pass"),
        help="risk over the training plants: pass (the soft failure rate; default of the paper's job), mean or cvar "
        "(default of a slew job)",
    )
    r.add_argument("--cvar-alpha", type=float, help="CVaR level in [0, 1) with --risk cvar (default 0.9)")
    r.add_argument("--holdout", type=positive_int, help="held-out plants for the comparison (default 256)")
    r.add_argument("--holdout-seed", type=seed_arg, help="PRNG seed of the held-out plants (default seed + 1)")
    r.add_argument("--chunk-size", type=positive_int, help="plants per checkpointed chunk (default 8)")
    add_uncertainty_args(p)  # training and held-out plants
    p.set_defaults(func=_run_tune)

    s = subparsers.add_parser("sweep", help="simulate a grid of two gains; heat maps, feasible region, baseline")
    s.add_argument("--config", help="TOML file (the same as for tune)")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--x", default="lam_theta:0.05:3:40", help="NAME:LOW:HIGH:N[:lin] (default lam_theta:0.05:3:40)")
    s.add_argument("--y", default="k_theta:0.002:0.05:40", help="NAME:LOW:HIGH:N[:lin] (default k_theta:0.002:0.05:40)")
    s.add_argument("--tuned", help="folder of a tune run: mark its point, add it to the table")
    s.add_argument("--format", choices=("csv", "npz"), default="csv", help="raw numbers (default csv)")
    s.add_argument("--baseline", choices=("none", *METHODS), default="none", help="gradient-free search to compare")
    s.add_argument("--baseline-budget", type=int, default=3000, help="simulations per baseline run (default 3000)")
    s.add_argument("--seeds", type=non_negative_int, default=3, help="baseline runs with seeds 0..N-1 (default 3)")
    s.add_argument("--chunk", type=positive_int, default=32, help="points per vmapped batch (default 32)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_run_sweep)
