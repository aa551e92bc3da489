"""``jaxflex montecarlo``: robustness of a controller over sampled plants.

Writes ``summary.json`` (pass rate, failures, statistics, sensitivities, settings),
``samples.npz`` and ``samples.csv`` (one row per sample: metrics and sampled deviations),
``histograms.png`` and ``scatter.png`` (the metrics against the sampled parameters they
depend on most, by rank correlation) to ``--out``; with ``--screen M`` also ``screen.json``
and ``screen.png`` (each source of uncertainty alone, M samples each: what breaks the loop).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import shutil
import sys
from typing import Any

import numpy as np

from ..argtypes import path, positive_int, seed


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "montecarlo",
        help="Monte Carlo robustness of a controller over sampled plants (a controller.json; default: the paper's "
        "decoupled SMC): pass rate, statistics, plots",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--samples", type=positive_int, default=4096, help="number of sampled plants (default 4096)")
    p.add_argument("--seed", type=seed, default=0, help="PRNG seed: same seed, same numbers (default 0)")
    p.add_argument(
        "--gains",
        type=path,
        default=None,
        help="JSON with the gains: a `jaxflex tune` summary.json (its tuned gains), a montecarlo summary.json, "
        "or {lam, k, eps}; default: the paper's gains",
    )
    p.add_argument(
        "--controller",
        type=path,
        default=None,
        help="controller.json of `jaxflex tune`: its controller, reference, dt, horizon and limits (not with --gains)",
    )
    p.add_argument(
        "--config",
        type=path,
        default=None,
        help="TOML file whose [plant] is the nominal rig the plants spread around (not with --controller, "
        "whose file carries its rig); default: the paper's rig",
    )
    p.add_argument("--out", type=path, required=True, help="output folder")
    p.add_argument(
        "--t-final", type=float, default=None, help="horizon [s] (default: the controller file's, else 40 s)"
    )
    p.add_argument("--dt", type=float, default=None, help="RK4 step [s] (default: the controller file's, else 1 ms)")
    p.add_argument("--batch-size", type=positive_int, default=1024, help="samples per compiled batch (1024)")
    p.add_argument("--engine", choices=("stream", "simulate"), default="stream", help="integration engine")
    add_uncertainty_args(p)
    p.add_argument("--tip-deflection-mm", type=float, default=0.0, help="spread of an initial tip deflection [mm]")
    p.add_argument("--disturbance-nm", type=float, default=0.0, help="spread of a constant joint torque [N m]")
    p.add_argument(
        "--noise-std", type=float, nargs="+", default=None, help="sensor noise std per state (one value or one each)"
    )
    p.add_argument("--max-modal-tip-mm", type=float, default=5.0, help="spec: peak modal tip contribution [mm]")
    p.add_argument("--settle-time", type=float, default=None, help="spec: latest slew time [s] (default: horizon)")
    p.add_argument(
        "--tip-tol-mm",
        type=float,
        default=0.1,
        help="spec: the tip band of the slew time [mm] (default 0.1; 0 judges the joint alone, its settle time)",
    )
    p.add_argument("--saturate", action="store_true", help="clip the applied voltages at the limits")
    p.add_argument(
        "--host-devices",
        type=positive_int,
        default=None,
        help="on a CPU, split it into this many JAX devices (default 1; the same numbers on any count)",
    )
    p.add_argument(
        "--screen",
        type=positive_int,
        default=None,
        metavar="M",
        help="also screen one source of uncertainty at a time, M samples each (screen.json, screen.png)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted study (Ctrl-C, SIGTERM) from the batches kept in OUT/partial, with the options "
        "it ran with: the numbers of an uninterrupted run",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def add_uncertainty_args(parser) -> None:
    """The options that choose the sampled distribution (shared with ``jaxflex tune --robust``)."""
    g = parser.add_argument_group("uncertainty (tuning.Uncertainty)")
    g.add_argument(
        "--uncertainty",
        choices=("default", "structural", "none"),
        help="preset (default: default): default (E, rho 5%%, J_m 10%%, B_m 20%%, k_m 5%%, xi 50%%, d31 10%%, "
        "E_c 5%%, patches 1 mm), structural (only E, rho, J_m, B_m, xi; actuators calibrated) or none",
    )
    g.add_argument("--scale", type=float, help="multiply every spread of the preset by this factor (default 1)")
    g.add_argument(
        "--spread",
        action="append",
        metavar="NAME=VALUE",
        help="relative spread of one LinkParams field, after --scale (repeatable; 0 removes it), e.g. d31=0.02",
    )
    g.add_argument("--patch-shift-mm", type=float, default=None, help="spread of the patch positions [mm]")
    g.add_argument("--kind", choices=("uniform", "normal"), help="distribution of the spreads (default uniform)")


def uncertainty_from_args(args: argparse.Namespace, **kwargs: Any):
    """The ``tuning.Uncertainty`` that ``add_uncertainty_args``' options describe.

    Options not given are ``None`` (so that ``jaxflex tune`` can tell them apart) and take
    their defaults here: the default preset, scale 1, no overrides, uniform spreads.
    """
    from ..sampling import Uncertainty, parse_spread

    scale = 1.0 if args.scale is None else args.scale
    if not math.isfinite(scale) or scale < 0:
        raise ValueError(f"--scale must be a finite number >= 0, got {scale}")
    shift = args.patch_shift_mm
    if shift is not None and (not math.isfinite(shift) or shift < 0):
        raise ValueError(f"--patch-shift-mm must be a finite number >= 0, got {shift}")
    spreads = dict(parse_spread(text) for text in args.spread or [])
    return Uncertainty.preset(
        args.uncertainty or "default",
        scale=scale,
        spreads=spreads,
        patch_shift_m=None if shift is None else shift * 1e-3,
        kind=args.kind or "uniform",
        **kwargs,
    )


def _set_host_devices(n: int | None) -> None:
    """Ask for ``n`` CPU devices; only possible before JAX's first computation."""
    import jax

    if n is None or n == 1:
        return
    try:
        jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError as exc:  # backend already initialised: keep what there is
        print(f"jaxflex montecarlo: note: {exc}", file=sys.stderr)


def load_gains(path: pathlib.Path | None, n_channels: int):
    """Gains from a tune or montecarlo summary.json, or a {lam, k, eps} file; None: paper gains."""
    import jaxflex as jf

    if path is None:
        return jf.SMCGains.paper(n_channels - 1), "paper"
    jf.io.check_path(path, "--gains")
    if not pathlib.Path(path).exists():
        raise ValueError(f"--gains: file {str(path)!r} not found")
    data = jf.io.read_json(path, f"--gains: {str(path)!r}", ": give a JSON file")
    for where in (("tuned", "gains"), ("gains",), ()):
        node: Any = data
        for key in where:
            node = node.get(key) if isinstance(node, dict) else None
        if isinstance(node, dict) and all(k in node for k in ("lam", "k", "eps")):
            break
    else:
        raise ValueError(f"--gains: {str(path)!r} holds no gains (expected tuned.gains, gains or lam/k/eps)")
    try:
        gains = jf.SMCGains.create(node["lam"], node["k"], node["eps"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--gains: bad gains in {str(path)!r}: {exc}") from None
    gains.validate(n_channels)
    return gains, str(path)


def _eps_rate_for(dt: float) -> float:
    """``TuningProblem.eps_rate`` for a study at ``dt``: the default, unless the tuner's bound is lower."""
    import jaxflex as jf

    from ..problem import TuningProblem

    return min(TuningProblem.eps_rate, 0.5 * jf.RK4_STABILITY_LIMIT / dt)


def _check_dt(problem, option: str) -> None:
    """Refuse a step too large for RK4 with the controller under test, naming the option and the largest
    step, or so small that the horizon holds more steps than a run takes."""
    import jaxflex as jf
    from jaxflex._integrate import MAX_STEPS

    if problem.t_final / problem.dt > MAX_STEPS:
        raise ValueError(
            f"{option} = {problem.dt:g} s is too small: the horizon of {problem.t_final:g} s would take "
            f"{problem.t_final / problem.dt:.3g} steps, more than the {MAX_STEPS} (2**31 - 1) a run takes"
        )
    u_limit = problem.limits if problem.saturate else None
    if problem.sampled:
        problem.check_loop()
        return
    try:
        jf.check_step_size(problem.model, problem.controller, float(problem.dt), u_limit)
    except ValueError as exc:
        from jaxflex._integrate import advised_dt

        limit = advised_dt(jf.max_stable_dt(problem.model, problem.controller, u_limit))
        reason = str(exc).partition("stability limit: ")[2].partition(". Use dt")[0] or str(exc)
        raise ValueError(
            f"{option} = {problem.dt:g} s is too large: beyond RK4's stability limit with these gains ({reason}); "
            f"the largest allowed is {limit:g} s"
        ) from None


_NAMES = {"samples": "--samples", "batch": "--batch-size"}
_SCREEN_NAMES = {"samples": "--screen", "batch": "--batch-size"}


def _say_kept(partial: pathlib.Path) -> None:
    """On Ctrl-C or SIGTERM: how many batches the study kept, and how to go on."""
    from .partial import MANIFEST

    try:
        n_batches = json.loads((partial / MANIFEST).read_text())["n_batches"]
    except (OSError, ValueError, KeyError, TypeError):
        return
    kept = len(list(partial.glob("batch_*.npz")))
    print(
        f"jaxflex montecarlo: kept {kept} of {n_batches} batches in {partial}: run the same command with --resume "
        "to continue from them (the numbers of an uninterrupted run)",
        file=sys.stderr,
    )


def _check_horizon(problem, args: argparse.Namespace) -> None:
    """``jaxflex simulate``'s checks of the horizon, before the first batch: a Monte Carlo runs the horizons whose
    response simulate can store and re-run (a file's ``t_final`` and ``dt`` named as the file names them)."""
    from ..memory import LoopShape, check_stored

    if args.t_final is not None:
        what = "--t-final"
    elif args.controller is not None:
        what = f"t_final of {args.controller}"
    else:
        what = "the default horizon"
    step = "--dt" if args.dt is not None else (f"dt of {args.controller}" if args.controller is not None else "dt")
    check_stored(
        LoopShape.of(problem.truth),
        float(problem.t_final),
        float(problem.dt),
        what=what,
        dt_what=step,
        step_param=None if problem.sampled else "--dt",  # (a sampled loop's dt divides its period)
        counts="while jaxflex simulate measures and writes them: a Monte Carlo runs what simulate can re-run",
    )


def run(args: argparse.Namespace) -> int:
    from .partial import MANIFEST, PartialStore

    partial = pathlib.Path(args.out) / "partial"
    if args.resume and not (partial / MANIFEST).exists():
        raise ValueError(f"--resume: no interrupted study in {partial} (a study that finished removes it)")
    if not args.resume and (partial / MANIFEST).exists():  # the batches of an interrupted study are not discarded
        PartialStore(partial, {}, 0, hint="--resume").check_fresh()
    _set_host_devices(args.host_devices)
    import jax

    import jaxflex as jf

    from ..memory import LoopShape
    from ..problem import default_problem
    from .screen import screen, screen_sources
    from .stats import slew_time_percentiles
    from .study import SampleStream, check_montecarlo, monte_carlo, n_deviations

    names = ("t_final", "dt", "settle_time", "tip_deflection_mm", "disturbance_nm", "max_modal_tip_mm", "tip_tol_mm")
    for name in names:
        value = getattr(args, name)
        positive = name in ("t_final", "dt", "settle_time", "max_modal_tip_mm")
        if value is not None and (not math.isfinite(value) or value < 0 or (value == 0 and positive)):
            bound = "> 0" if positive else ">= 0"
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number {bound}, got {value}")
    if args.noise_std is not None and not all(math.isfinite(v) and v >= 0 for v in args.noise_std):
        raise ValueError(f"--noise-std must be finite numbers >= 0 [state units], got {args.noise_std}")
    overrides = {"saturate": bool(args.saturate)}
    if args.t_final is not None:
        overrides["t_final"] = args.t_final
    if args.dt is not None:
        overrides["dt"] = args.dt
        # Monte Carlo tunes nothing: the tuner's switching-rate rule (problem.eps_rate, at most half
        # RK4's limit / dt) does not apply. The RK4 check of the gains under test does (below).
        overrides["eps_rate"] = _eps_rate_for(args.dt)
    rig = None
    if args.config is not None:
        if args.controller is not None:
            raise ValueError(
                "give --config or --controller, not both: the controller file carries the plant it was designed on"
            )
        from ..config import load_config, note_unused_sections

        cfg = load_config(args.config)
        note_unused_sections(cfg, "montecarlo", args.config)
        rig = cfg["rig"]
    if args.controller is not None:
        if args.gains is not None:
            raise ValueError("give --controller or --gains, not both")
        from ..export import read_controller
        from ..problem import TuningProblem

        loaded = read_controller(args.controller)
        problem = TuningProblem(
            model=loaded.model,
            controller=loaded.controller,
            reference=loaded.reference,
            t_final=overrides.get("t_final", loaded.t_final),
            dt=overrides.get("dt", loaded.dt),
            eps_rate=_eps_rate_for(overrides.get("dt", loaded.dt)),
            u_limit=loaded.u_limit_V,
            saturate=bool(args.saturate) or loaded.saturate,
            implementation=loaded.implementation,
            plant=loaded.truth() if loaded.sampled else None,
        )
        source = str(args.controller)
        # The nominal plant the samples spread around: the file's rig (older files: the default preset).
        rig = loaded.rig or jf.Rig.paper(loaded.model.n_modes, int(loaded.record["model"]["n_elements"]))
    else:
        rig = rig or jf.Rig.paper()
        problem = default_problem(model=rig.model(), **overrides)
        gains, source = load_gains(args.gains, problem.n_channels)
        # The paper's controller on the nominal model, with the gains under test.
        problem = problem.replace(controller=jf.DecoupledSMC.build(problem.model, gains, problem.switching))
    ratio = float(problem.t_final) / float(problem.dt)
    if abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio):
        origin = f"of {args.controller}" if args.controller is not None else "(the default)"
        horizon = "--t-final" if args.t_final is not None else f"the horizon {origin}"
        step = "--dt" if args.dt is not None else f"the dt {origin}"
        raise ValueError(
            f"{horizon} = {float(problem.t_final):g} s must be a multiple of {step} = {float(problem.dt):g} s "
            f"(ratio {ratio:.6g})"
        )
    problem.validate()
    where = f"the dt of {args.controller}" if args.controller is not None else "the default dt (set --dt)"
    _check_dt(problem, "--dt" if args.dt is not None else where)
    _check_horizon(problem, args)
    uncertainty = uncertainty_from_args(
        args,
        tip_deflection_m=args.tip_deflection_mm * 1e-3,
        disturbance_torque_Nm=args.disturbance_nm,
        noise_std=None
        if args.noise_std is None
        else (args.noise_std[0] if len(args.noise_std) == 1 else args.noise_std),
    )
    uncertainty.validate(problem.model.n_states)
    if args.screen is not None:
        screen_sources(uncertainty, what="--screen")  # refuse before the study runs
    tip_tol = None if args.tip_tol_mm == 0 else args.tip_tol_mm * 1e-3
    spec = jf.Spec(settle_time_s=args.settle_time, max_modal_tip_m=args.max_modal_tip_mm * 1e-3, tip_tol_m=tip_tol)
    out = pathlib.Path(args.out)
    # The samples are drawn a batch at a time (sample i as tuning.sample draws it): a study of any size.
    samples = SampleStream.create(jax.random.key(args.seed), args.samples, uncertainty, rig.params)
    # The study's memory (and the screen's rows, studies of --screen samples), before the first batch.
    for n, names in ((args.samples, _NAMES), (args.screen, _SCREEN_NAMES)):
        if n is not None:
            check_montecarlo(
                LoopShape.of(problem.truth), problem.n_steps, n, min(args.batch_size, n + 1),
                n_deviations=n_deviations(uncertainty, rig.params), engine=args.engine, names=names,
            )  # fmt: skip
    if not args.no_progress:
        n_steps = problem.n_steps
        print(
            f"jaxflex montecarlo: {args.samples} samples and the nominal plant in batches of up to "
            f"{min(args.batch_size, args.samples + 1)}, {n_steps} steps each ({float(problem.t_final):g} s at dt "
            f"{float(problem.dt):g} s); Ctrl-C keeps the batches done in {partial} (--resume continues)",
            file=sys.stderr,
        )
    try:
        result = monte_carlo(
            problem.controller,
            samples,
            problem,
            nominal_params=rig.params,
            pzt_cross_stiffness=rig.pzt_cross_stiffness,
            uncertainty=uncertainty,
            spec=spec,
            batch_size=args.batch_size,
            engine=args.engine,
            progress=not args.no_progress,
            partial=partial,
            resume=args.resume,
            keep_partial=True,
            resume_hint="--resume",
            names=_NAMES,
        )
    except KeyboardInterrupt:
        _say_kept(partial)
        raise
    summary = dict(result.summary)
    p50, p95 = slew_time_percentiles(result.per_sample)
    summary.update(slew_time_p50_s=p50, slew_time_p95_s=p95)
    summary.update(plant=rig.to_table(), plant_source=str(args.config or args.controller or "default preset"))
    summary.update(seed=args.seed, gains_source=source, devices=[str(d) for d in jax.devices()[: summary["n_devices"]]])
    jf.io.atomic_write_json(out / "summary.json", summary)
    write_tables(result, out)
    plot_histograms(result, out / "histograms.png")
    plot_scatter(result, out / "scatter.png")
    shutil.rmtree(partial, ignore_errors=True)  # the study's files are written: its kept batches are not needed
    _print_report(summary)
    if args.screen is not None:
        table = screen(problem.controller, jax.random.key(args.seed), args.screen, problem, uncertainty, spec=spec,
                       nominal_params=rig.params, pzt_cross_stiffness=rig.pzt_cross_stiffness,
                       batch_size=args.batch_size, engine=args.engine, progress=not args.no_progress)  # fmt: skip
        table.update(seed=args.seed, gains=summary["gains"], spec=summary["spec"], saturate=bool(problem.saturate))
        jf.io.atomic_write_json(out / "screen.json", table)
        plot_screen(table, out / "screen.png")
        _print_screen(table)
    return 0


def _print_screen(table: dict) -> None:
    print(f"one source of uncertainty at a time, {table['n']} samples each:")
    print(f"  {'source':<16}{'spread':>8}{'pass':>8}{'diverged':>10}{'over V':>8}{'gain error p50':>16}")
    for r in [*table["rows"], table["all"]]:
        spread = "" if r["spread"] is None else f"{r['spread']:g}"
        gain = "-" if r["input_gain_error_p50"] is None else f"{r['input_gain_error_p50']:.3g}"
        print(
            f"  {r['source']:<16}{spread:>8}{r['pass_rate']:>8.1%}{r['diverged']:>10d}{r['over_voltage']:>8d}{gain:>16}"
        )


def plot_screen(table: dict, path: pathlib.Path) -> None:
    """Pass rate and input-gain error per source of uncertainty (one at a time)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import jaxflex as jf

    rows = [*table["rows"], table["all"]]
    names = [r["source"] + ("" if r["spread"] is None else f" ±{r['spread']:g}") for r in rows]
    y = np.arange(len(rows))[::-1]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10.0, 0.45 * len(rows) + 1.6), sharey=True)
    a.barh(y, [r["pass_rate"] for r in rows], color=["tab:blue"] * (len(rows) - 1) + ["tab:gray"])
    a.set_xlim(0, 1)
    a.set_xlabel("pass rate")
    a.set_yticks(y, names, fontsize=8)

    def gain_error(key: str) -> np.ndarray:  # None (a controller without one): not drawn
        return np.array([np.nan if r[key] is None else max(r[key], 1e-16) for r in rows])

    err, worst = gain_error("input_gain_error_p50"), gain_error("input_gain_error_worst")
    b.barh(y, worst, color="tab:orange", alpha=0.4, label="worst")
    b.barh(y, err, color="tab:orange", label="p50")
    b.set_xscale("log")
    b.axvline(1.0, color="k", ls="--", lw=1, label="1: a channel gain can flip sign")
    b.set_xlabel("input-gain error max|C A_p B_p G - I|")
    b.legend(fontsize=7)
    fig.suptitle(f"One source of uncertainty at a time ({table['n']} samples each)", fontsize=11)
    fig.tight_layout()
    jf.io.atomic_savefig(fig, path, dpi=100)
    plt.close(fig)


def _table(result) -> dict[str, np.ndarray]:
    from .stats import columns, deviation_columns

    ps = result.per_sample
    n_modes = ps["max_modal_tip_m"].shape[1]
    cols = {"index": ps["index"], "passed": ps["passed"].astype(int), "diverged": ps["diverged"].astype(int)}
    dt = result.summary["dt"]
    cols["diverged_at_s"] = np.where(ps["diverged"], ps["diverged_step"] * dt, np.inf)
    cols.update(columns(ps, n_modes))
    cols.update({f"dev_{k}": v for k, v in deviation_columns(result.deviation).items()})
    return cols


_CSV_BLOCK = 65536
_SCATTER_MAX = 20000
"""Most points a scatter plot draws (every k-th sample of a larger study: the same picture, bounded memory)."""


def write_tables(result, out: pathlib.Path) -> None:
    """``samples.npz`` (arrays as computed) and ``samples.csv`` (one row per sample)."""
    import jaxflex as jf

    arrays = {f"metric_{k}": np.asarray(v) for k, v in result.per_sample.items()}
    arrays.update({f"deviation_{k}": np.asarray(v) for k, v in result.deviation.items()})
    with jf.io.atomic_open(out / "samples.npz", "wb") as fh:
        np.savez(fh, **arrays)
    cols = _table(result)
    # Written a block of rows at a time: the text of a large study is never held whole.
    with jf.io.atomic_open(out / "samples.csv", "w") as fh:
        writer = csv.writer(fh)
        writer.writerow(list(cols))
        n = len(next(iter(cols.values())))
        for lo in range(0, n, _CSV_BLOCK):
            block = [np.asarray(v[lo : lo + _CSV_BLOCK]).tolist() for v in cols.values()]
            writer.writerows([f"{v:.10g}" if isinstance(v, float) else int(v) for v in row] for row in zip(*block))


def plot_histograms(result, path: pathlib.Path) -> None:
    """Histograms of the metrics, passing samples and failing (not diverged) ones stacked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import jaxflex as jf

    from .stats import columns

    ps, sm = result.per_sample, result.summary
    n_modes = ps["max_modal_tip_m"].shape[1]
    cols = columns(ps, n_modes)
    names = [k for k in cols if not k.startswith("abs_final_error_mode")]
    limits = sm["u_limit_V"]
    ok = ~ps["diverged"]
    fig, axes = plt.subplots(2, math.ceil(len(names) / 2), figsize=(4.2 * math.ceil(len(names) / 2), 7.0))
    for ax, name in zip(axes.flat, names):
        x = cols[name]
        log = name.startswith(("peak_voltage", "max_modal", "abs_final", "input_gain"))
        good = ok & np.isfinite(x) & ((x > 0) if log else True)
        if not np.any(good):
            ax.set_title(f"{name}\n(no finite values)", fontsize=9)
            continue
        xs = np.log10(x[good]) if log else x[good]
        bins = np.linspace(xs.min(), xs.max() + 1e-12, 40)
        passed = ps["passed"][good]
        ax.hist(
            [xs[passed], xs[~passed]],
            bins=bins,
            stacked=True,
            color=["tab:green", "tab:orange"],
            label=["pass", "fail"],
        )
        if name.startswith("peak_voltage"):
            j = ["motor", "pzt1", "pzt2", "pzt3", "pzt4"].index(name.split("_")[2])
            ax.axvline(np.log10(limits[j]), color="k", ls="--", lw=1, label=f"limit {limits[j]:g} V")
        if name.startswith("max_modal"):
            ax.axvline(np.log10(sm["spec"]["max_modal_tip_m"]), color="k", ls="--", lw=1, label="spec")
        ax.set_xlabel(("log10 " if log else "") + name, fontsize=9)
        ax.set_ylabel("samples")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    fig.suptitle(
        f"Monte Carlo, {sm['n_samples']} samples: pass {sm['pass_rate']:.1%}, "
        f"diverged {sm['failures']['diverged']} (not shown)",
        fontsize=11,
    )
    fig.tight_layout()
    jf.io.atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def plot_scatter(result, path: pathlib.Path, top: int = 3) -> None:
    """Key metrics against the ``top`` sampled deviations they correlate with most (Spearman)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import jaxflex as jf

    from .stats import columns, deviation_columns

    ps, sm = result.per_sample, result.summary
    n_modes = ps["max_modal_tip_m"].shape[1]
    cols = columns(ps, n_modes)
    devs = deviation_columns(result.deviation)
    pzt = [k for k in cols if k.startswith("peak_voltage_pzt")]
    metrics = [*pzt[:2], "settle_time_s", "max_modal_tip_mode1_m"]
    if not devs:
        return
    fig, axes = plt.subplots(len(metrics), top + 1, figsize=(3.6 * (top + 1), 2.9 * len(metrics)), squeeze=False)
    ranked_div = sorted(devs, key=lambda d: -abs(_div_corr(devs[d], ps["diverged"])))
    thin = -(-ps["diverged"].size // _SCATTER_MAX)  # every thin-th sample is drawn (all up to _SCATTER_MAX)
    for row, name in zip(axes, metrics):
        sens = sm["sensitivity"].get(name, {})
        ranked = sorted(sens, key=lambda d: -abs(sens[d]))[:top]
        y = cols[name][::thin]
        for ax, dev in zip(row, ranked):
            x = devs[dev][::thin]
            good = ~ps["diverged"][::thin] & np.isfinite(y)
            ok = ps["passed"][::thin]
            ax.scatter(x[good & ok], y[good & ok], s=3, c="tab:green", label="pass")
            ax.scatter(x[good & ~ok], y[good & ~ok], s=3, c="tab:orange", label="fail")
            if name.startswith(("peak_voltage", "max_modal")) and np.any(y[good] > 0):
                ax.set_yscale("log")
            ax.set_xlabel(f"{dev} ({'m' if dev.startswith('patch') else 'relative'})", fontsize=8)
            ax.set_ylabel(name, fontsize=8)
            ax.set_title(f"Spearman {sens[dev]:+.2f}", fontsize=8)
        ax = row[-1]
        dev = ranked_div[0]
        div = ps["diverged"]
        ax.hist(
            [devs[dev][~div], devs[dev][div]],
            bins=30,
            stacked=True,
            color=["tab:blue", "tab:red"],
            label=["finite", "diverged"],
        )
        ax.set_xlabel(f"{dev}", fontsize=8)
        ax.set_title("divergence vs the most telling deviation", fontsize=8)
        ax.legend(fontsize=7)
    axes[0, 0].legend(fontsize=7, markerscale=3)
    fig.suptitle("Metrics against the sampled parameters that matter most (diverged samples excluded)", fontsize=11)
    fig.tight_layout()
    jf.io.atomic_savefig(fig, path, dpi=100)
    plt.close(fig)


def _div_corr(x: np.ndarray, diverged: np.ndarray) -> float:
    from .stats import spearman

    return spearman(x, diverged.astype(float)) if 0 < diverged.sum() < diverged.size else 0.0


def _print_report(summary: dict) -> None:
    f = summary["failures"]
    print(
        f"jaxflex montecarlo: {summary['n_samples']} samples on {summary['n_devices']} device(s), "
        f"{summary['wall_time_s']:.1f} s"
    )
    print(f"  pass rate {summary['pass_rate']:.2%} ({summary['n_pass']} of {summary['n_samples']})")
    p50, p95 = summary.get("slew_time_p50_s"), summary.get("slew_time_p95_s")
    fmt = lambda v: "not done" if v is None else f"{v:.3f} s"  # noqa: E731
    print(f"  slew time (joint within 1 %, |tip| < 0.1 mm) over every sample: p50 {fmt(p50)}, p95 {fmt(p95)}")
    volt = ", ".join(f"{k} {v}" for k, v in f["voltage"].items())
    print(
        f"  failures: diverged {f['diverged']}, over the voltage limit ({volt}), not settled {f['not_settled']}, "
        f"late {f['settle_time']}, modal tip {f['modal_tip']}"
    )
    print(f"  {'metric':<28}{'mean':>12}{'p5':>12}{'p50':>12}{'p95':>12}{'worst':>12}")
    for name, st in summary["stats"].items():
        vals = "".join(
            f"{st[k]:12.4g}" if st[k] is not None else f"{'-':>12}" for k in ("mean", "p5", "p50", "p95", "worst")
        )
        print(f"  {name:<28}{vals}")
