"""``jaxflex compare``: every controller structure on every reference, tuned by the same
gradients and checked by the same Monte Carlo, side by side.

Each row is a structure × reference (``tuning.structures``), tuned nominally from its
starting values (the paper's job, ``decoupled`` or ``joint`` on a ``step``, on its own 40 s
horizon; every other row on the slew horizon), then simulated on ``--samples`` held-out
plants of the ``--uncertainty`` distribution (the same plants for every row). The best
``--robust-best`` rows by pass rate are then robust-tuned on ``--robust`` training plants
(saturated; the soft failure rate for the paper's job, the CVaR of the cost for a slew) and
checked on the same held-out plants.

Writes to ``--out``: ``comparison.json`` (every row: nominal slew time, peak voltages, peak
tip deflection, pass rate, p50/p95 slew time over every held-out plant, failures),
``comparison.csv``, ``responses.png`` (the nominal responses overlaid: angle, tip
deflection, the voltages with their limits), and ``rows/<name>/controller.json`` per row.
``comparison.json`` is rewritten after each row, and ``--resume`` skips the rows it holds.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import pathlib
import time
from typing import Any

import numpy as np

from .argtypes import non_negative_int, positive_int, seed
from .montecarlo.cli import add_uncertainty_args, uncertainty_from_args
from .montecarlo.stats import slew_time_percentiles
from .space import law_of
from .structures import REFERENCES, SLEW_T_FINAL, STRUCTURES, is_paper_job, slew_problem, structure_space

#: The rows of a full comparison: every structure on every reference.
ROWS = tuple((s, r) for s in STRUCTURES for r in REFERENCES)


def _row_problem(structure: str, reference: str, t_final: float | None, model: Any = None, *,
                 sampled: bool = False, params: Any = None):  # fmt: skip
    """A row's job: a slew row in the real-time loop when ``sampled`` (the paper's job stays continuous)."""
    import jaxflex as jf

    paper = is_paper_job(structure, reference)
    overrides = {} if t_final is None or paper else {"t_final": t_final}
    if sampled and not paper:
        problem = slew_problem(structure, reference, model=model, params=params, realtime=True, **overrides)
        fastest = float(np.max(np.abs(np.linalg.eigvals(np.asarray(problem.truth.A, dtype=float)))))
        if problem.dt * fastest > jf.RK4_STABILITY_LIMIT:  # a step row's dt = 1 ms: RK4 cannot hold the truth modes
            impl = problem.implementation.replace(integrator="exact")
            problem = problem.replace(implementation=impl)
        return problem
    return slew_problem(structure, reference, model=model, **overrides)


def _loop_columns(problem, controller) -> dict[str, Any]:
    """The real-time loop's columns of a row: the sampled loop's spectral radius on the truth plant and
    its margins at the motor input (``jf.loop_margins``); None for a row of the continuous loop."""
    import jaxflex as jf

    if not problem.sampled:
        return {"loop": "continuous", "spectral_radius": None, "gain_margin": None, "phase_margin_deg": None,
                "delay_margin_s": None}  # fmt: skip
    n = problem.model.n_modes
    radius = jf.sampled_spectral_radius(problem.truth, controller, problem.implementation, design_modes=n)
    m = jf.loop_margins(problem.truth, controller, problem.implementation, design_modes=n)

    def finite(v):
        return float(v) if math.isfinite(float(v)) else None

    return {
        "loop": "sampled",
        "spectral_radius": radius,
        "gain_margin": finite(m["gain_margin"]),
        "phase_margin_deg": finite(m["phase_margin_deg"]),
        "delay_margin_s": finite(m["delay_margin_s"]),
    }


def _tune_row(problem, structure: str, reference: str, iterations: int, **kwargs):
    from .tuner import tune

    space = None if is_paper_job(structure, reference) else structure_space(problem, tune_eps=True)
    return tune(problem, space, iterations=iterations, progress=False, **kwargs)


def _mc_row(problem, controller, reference, samples, rig) -> dict[str, Any]:
    from .montecarlo import monte_carlo

    p = problem.replace(controller=controller, reference=reference)
    res = monte_carlo(
        controller,
        samples,
        p,
        progress=False,
        batch_size=min(1024, len(samples) + 1),
        nominal_params=rig.params,
        pzt_cross_stiffness=rig.pzt_cross_stiffness,
    )
    p50, p95 = slew_time_percentiles(res.per_sample)
    f = res.summary["failures"]
    return {
        "pass_rate": res.pass_rate,
        "n_pass": res.summary["n_pass"],
        "slew_time_p50_s": p50,
        "slew_time_p95_s": p95,
        "diverged": f["diverged"],
        "over_voltage": f["any_voltage"],
        "not_done": f["not_settled"],
        "peak_voltage_p95_V": [
            res.summary["stats"][k]["p95"] for k in res.summary["stats"] if k.startswith("peak_voltage_")
        ],
    }


def _check_memory(args: argparse.Namespace, rig: Any, rows: list[tuple[str, str]], uncertainty: Any) -> None:
    """The largest row's runs, checked before the first row (``tuning.memory``): its tune (robust on ``--robust``
    plants where ``--robust-best`` asks for it) and the Monte Carlo of ``--samples`` held-out plants."""
    from . import memory
    from .montecarlo.study import check_montecarlo, n_deviations
    from .structures import SLEW_DT, TRUTH_MODES

    modes = max(rig.n_modes, TRUTH_MODES if args.implementation == "sampled" else 0)
    shape = memory.LoopShape(2 * (1 + modes), 1 + modes, rig.n_patches + 1)
    paper = any(is_paper_job(*r) for r in rows)
    slew = any(not is_paper_job(*r) for r in rows)
    n = max(40_000 if paper else 1, round((args.t_final or SLEW_T_FINAL) / SLEW_DT) if slew else 1)
    n_el = max(rig.n_elements, memory._min_elements(modes))
    n_plants = args.robust if args.robust_best > 0 else 0
    memory.check(
        lambda r: memory.tune_bytes(shape, n, mode="reverse", n_params=0, sampled=True, n_plants=r, n_elements=n_el),
        n_plants,
        subject=f"robust tuning of the best rows on --robust {n_plants} plants",
        param="--robust",
        counts="every plant built at once (its FEM eigenproblem), then held",
        lo=0,
    )
    n_dev = n_deviations(uncertainty, rig.params)
    check_montecarlo(
        shape, n, args.samples, min(1024, args.samples + 1), n_deviations=n_dev, n_elements=n_el,
        names={"samples": "--samples", "batch": "its batch"},
    )  # fmt: skip


def _nominal(summary: dict) -> dict[str, Any]:
    return {
        "slew_time_s": summary.get("slew_time_s"),
        "peak_voltage_V": summary["peak_voltage_V"],
        "max_tip_m": summary.get("max_tip_m"),
        "within_limits": summary["feasible"],
    }


def format_rows(rows: list[dict], limits: Any) -> str:
    """The comparison table as text."""
    head = ["row", "slew [s]", "motor [V]", "PZT [V]", "tip [mm]", "pass", "p50 [s]", "p95 [s]", "radius", "GM",
            "PM [deg]", "delay margin [s]"]  # fmt: skip
    lines = []
    for r in rows:
        n = r["nominal"]
        mc = r["montecarlo"]
        lp = r.get("loop_columns") or {}

        def opt(v, f="{:.3g}"):
            return "-" if v is None else f.format(v)

        if n is None:  # the row could not run (its starting controller is unstable in the loop)
            why = "unstable" if "unstable" in r.get("error", "unstable") else "refused"
            lines.append([r["name"], why, "-", "-", "-", f"{mc['pass_rate']:.1%}", "-", "-",
                          opt(lp.get("spectral_radius"), "{:.4f}"), "-", "-", "-"])  # fmt: skip
            continue
        t = "not done" if n["slew_time_s"] is None else f"{n['slew_time_s']:.3f}"

        def pct(v):
            return "not done" if v is None else f"{v:.3f}"

        lines.append([
            r["name"], t, f"{n['peak_voltage_V'][0]:.3g}", f"{max(n['peak_voltage_V'][1:], default=0.0):.3g}",
            f"{n['max_tip_m'] * 1e3:.3g}", f"{mc['pass_rate']:.1%}", pct(mc["slew_time_p50_s"]),
            pct(mc["slew_time_p95_s"]), opt(lp.get("spectral_radius"), "{:.5f}"), opt(lp.get("gain_margin")),
            opt(lp.get("phase_margin_deg")), opt(lp.get("delay_margin_s")),
        ])  # fmt: skip
    widths = [max(len(head[j]), *(len(line[j]) for line in lines)) for j in range(len(head))]
    out = ["  ".join(h.ljust(w) if j == 0 else h.rjust(w) for j, (h, w) in enumerate(zip(head, widths)))]
    for line in lines:
        out.append("  ".join(c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(line, widths))))
    return "\n".join(out)


def _write_csv(rows: list[dict], path: pathlib.Path) -> None:
    import jaxflex as jf

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["row", "structure", "reference", "robust", "slew_time_s", "peak_motor_V", "peak_pzt_V", "max_tip_m",
                "pass_rate", "slew_time_p50_s", "slew_time_p95_s", "diverged", "over_voltage", "not_done",
                "spectral_radius", "gain_margin", "phase_margin_deg", "delay_margin_s"])  # fmt: skip
    for r in rows:
        n, mc = r["nominal"], r["montecarlo"]
        lp = r.get("loop_columns") or {}
        loop = [lp.get(k) for k in ("spectral_radius", "gain_margin", "phase_margin_deg", "delay_margin_s")]
        if n is None:
            w.writerow([r["name"], r["structure"], r["reference"], int(r["robust"]), None, None, None, None,
                        mc["pass_rate"], None, None, None, None, None, *loop])  # fmt: skip
            continue
        w.writerow([r["name"], r["structure"], r["reference"], int(r["robust"]), n["slew_time_s"],
                    n["peak_voltage_V"][0], max(n["peak_voltage_V"][1:], default=0.0), n["max_tip_m"],
                    mc["pass_rate"], mc["slew_time_p50_s"], mc["slew_time_p95_s"], mc["diverged"],
                    mc["over_voltage"], mc["not_done"], *loop])  # fmt: skip
    jf.io.atomic_write_text(path, buf.getvalue())


def _parse_rows(text: str | None) -> list[tuple[str, str]]:
    if text is None:
        return list(ROWS)
    rows = []
    for item in text.split(","):
        parts = item.strip().split(":")
        if len(parts) != 2:
            raise ValueError(f"--rows expects STRUCTURE:REFERENCE[,...] (e.g. collocated:quintic), got {item!r}")
        s, r = parts
        if s not in STRUCTURES:
            raise ValueError(f"--rows: controller must be one of {STRUCTURES}, got {s!r}")
        if r not in REFERENCES:
            raise ValueError(f"--rows: reference must be one of {REFERENCES}, got {r!r}")
        rows.append((s, r))
    return rows


def run(args: argparse.Namespace) -> int:
    import jax

    import jaxflex as jf

    from .config import note_unused_sections
    from .export import write_controller
    from .montecarlo import SampleStream, build_plants
    from .report import closed_loop_bode, plot_trajectory
    from .sampling import sample
    from .structures import reference_report

    t0 = time.perf_counter()
    rows_wanted = _parse_rows(args.rows)
    if args.t_final is not None and not (0 < args.t_final <= 100):
        raise ValueError(f"--t-final must lie in (0, 100] s, got {args.t_final!r}")
    if args.robust_best > 0 and args.robust < 1:
        raise ValueError(f"--robust must be >= 1 with --robust-best {args.robust_best}, got {args.robust}")
    uncertainty = uncertainty_from_args(args)
    out = pathlib.Path(args.out)
    done: dict[str, dict] = {}
    if args.resume:
        try:
            previous = jf.io.read_json(out / "comparison.json", f"--resume: {out / 'comparison.json'}")
            done = {r["name"]: r for r in previous["rows"]}
        except (KeyError, TypeError) as exc:
            raise ValueError(f"--resume: cannot read {out / 'comparison.json'} ({exc})") from None
    rig = jf.Rig.paper()
    if args.config is not None:
        from .config import load_config

        cfg = load_config(args.config)
        note_unused_sections(cfg, "compare", args.config)
        rig = cfg["rig"]
    _check_memory(args, rig, rows_wanted, uncertainty)
    # The held-out plants, drawn a batch at a time by each row's Monte Carlo (the same plants for every row).
    holdout = SampleStream.create(jax.random.key(args.holdout_seed), args.samples, uncertainty, rig.params)
    model = rig.model()  # the nominal model of every row, built once
    n_steps_total = len(rows_wanted) + args.robust_best
    bar = jf.io.Progress(n_steps_total, "compare", stream=None if not args.quiet else io.StringIO())
    rows: list[dict] = []
    tuned: dict[str, tuple[Any, Any, Any]] = {}
    closed: dict[str, Any] = {}  # closed-loop poles and bandwidth of the plotted rows

    def save() -> None:
        doc = {
            "rows": rows,
            "samples": args.samples,
            "holdout_seed": args.holdout_seed,
            "uncertainty": {"preset": args.uncertainty or "default", **uncertainty.to_dict()},
            "iterations": args.iterations,
            "spec": jf.Spec().to_dict(),
            "plant": rig.to_table(),
            "implementation": args.implementation,
            "closed_loop": closed,
            "wall_time_s": time.perf_counter() - t0,
        }
        jf.io.atomic_write_json(out / "comparison.json", doc)

    sampled = args.implementation == "sampled"
    for structure, reference in rows_wanted:
        name = f"{structure}:{reference}"
        problem = _row_problem(structure, reference, args.t_final, model, sampled=sampled, params=rig.params)
        if name in done:
            rows.append(done[name])
            bar.update(1, f"{name} (from the previous run)")
            continue
        t_row = time.perf_counter()
        try:
            problem.check_loop()
        except ValueError as exc:  # the structure's start is unstable in this loop: a row that cannot run
            rows.append({
                "name": name, "structure": structure, "reference": reference, "robust": False,
                "t_final": problem.t_final, "dt": problem.dt, "nominal": None, "error": str(exc),
                "montecarlo": {"pass_rate": 0.0, "n_pass": 0, "slew_time_p50_s": None, "slew_time_p95_s": None},
                "loop_columns": _loop_columns(problem, problem.controller), "wall_time_s": time.perf_counter() - t_row,
            })  # fmt: skip
            save()
            bar.update(1, f"{name}: unstable at the start")
            continue
        result = _tune_row(problem, structure, reference, args.iterations)
        mc = _mc_row(problem, result.controller, result.reference, holdout, rig)
        row = {
            "name": name,
            "structure": structure,
            "reference": reference,
            "robust": False,
            "t_final": problem.t_final,
            "dt": problem.dt,
            "nominal": _nominal(result.summary["tuned"]),
            "montecarlo": mc,
            "loop_columns": _loop_columns(problem, result.controller),
            "reference_tuned": reference_report(result.reference),
            "wall_time_s": time.perf_counter() - t_row,
        }
        rows.append(row)
        tuned[name] = (problem, result.controller, result.reference)
        write_controller(out / "rows" / name.replace(":", "-") / "controller.json", problem, result.controller,
                         result.reference, rig=rig)  # fmt: skip
        save()
        bar.update(1, f"{name}: pass {mc['pass_rate']:.1%}")

    ranked = sorted(
        (r for r in rows if not r["robust"] and r["nominal"] is not None),
        key=lambda r: (-r["montecarlo"]["pass_rate"], r["montecarlo"]["slew_time_p95_s"] or math.inf),
    )
    for r in ranked[: args.robust_best]:
        name = r["name"] + ":robust"
        if name in done:
            rows.append(done[name])
            bar.update(1, f"{name} (from the previous run)")
            continue
        if r["name"] not in tuned:  # a resumed row: tune it again to start from it
            problem = _row_problem(r["structure"], r["reference"], args.t_final, model, sampled=sampled,
                                   params=rig.params)  # fmt: skip
            res = _tune_row(problem, r["structure"], r["reference"], args.iterations)
            tuned[r["name"]] = (problem, res.controller, res.reference)
        problem, ctrl, ref = tuned[r["name"]]
        t_row = time.perf_counter()
        train = sample(jax.random.key(args.seed), args.robust, uncertainty, rig.params)
        plants = build_plants(
            train.params, rig.n_elements, rig.n_modes, pzt_cross_stiffness=rig.pzt_cross_stiffness,
            truth_modes=problem.truth.n_modes,
        )  # fmt: skip
        rp = problem.replace(saturate=True, controller=ctrl, reference=ref)
        risk = "pass" if is_paper_job(r["structure"], r["reference"]) else "cvar"  # as jaxflex tune --robust
        res = _tune_row(rp, r["structure"], r["reference"], args.robust_iterations, plants=plants, risk=risk)
        mc = _mc_row(rp, res.controller, res.reference, holdout, rig)
        rows.append({
            **r, "name": name, "robust": True, "nominal": _nominal(res.summary["tuned"]), "montecarlo": mc,
            "loop_columns": _loop_columns(rp, res.controller),
            "reference_tuned": reference_report(res.reference), "wall_time_s": time.perf_counter() - t_row,
            "n_train": args.robust,
        })  # fmt: skip
        write_controller(
            out / "rows" / name.replace(":", "-") / "controller.json", rp, res.controller, res.reference, rig=rig
        )
        save()
        bar.update(1, f"{name}: pass {mc['pass_rate']:.1%}")
    bar.close()

    limits = _row_problem(*rows_wanted[0], args.t_final, model).limits
    print(format_rows(rows, limits))
    # The responses overlaid: the best reference of every structure (by pass rate), on 2 slew horizons.
    best: dict[str, dict] = {}
    for r in ranked:
        best.setdefault(r["structure"], r)
    trajs = {}
    for r in best.values():
        if r["name"] not in tuned:
            continue
        problem, ctrl, ref = tuned[r["name"]]
        t_show = round(2 * SLEW_T_FINAL / problem.dt) * problem.dt
        trajs[r["name"]] = jf.simulate(problem.truth, ctrl, ref, t_final=t_show, dt=problem.dt,
                                       implementation=problem.implementation)  # fmt: skip
    if trajs:
        first = next(iter(tuned.values()))[0]
        plot_trajectory(trajs, out / "responses.png", limits, float(np.asarray(first.model.length)))
    if trajs:
        # (of each continuous law on the design model: the sampled loops' margins are the table's columns)
        closed.update(closed_loop_bode({n: law_of(tuned[n][1]) for n in trajs}, model, out / "closed_loop_bode.png"))
    _write_csv(rows, out / "comparison.csv")
    save()
    print(f"wrote {out}/comparison.json, comparison.csv, responses.png, closed_loop_bode.png, rows/*/controller.json "
          f"({time.perf_counter() - t0:.1f} s)")  # fmt: skip
    return 0


def register(subparsers) -> None:
    """Add the ``compare`` subcommand."""
    p = subparsers.add_parser(
        "compare", help="tune every controller structure on every reference; Monte Carlo pass rates side by side"
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--config", help="TOML file whose [plant] is the rig of every row (default: the paper's rig)")
    p.add_argument("--rows", help="STRUCTURE:REFERENCE[,...] (default: every structure on every reference)")
    p.add_argument("--iterations", type=non_negative_int, default=150, help="nominal tuning iterations per row (150)")
    p.add_argument("--samples", type=positive_int, default=1024, help="held-out Monte Carlo plants per row (1024)")
    p.add_argument("--holdout-seed", type=seed, default=1, help="PRNG seed of the held-out plants (default 1)")
    p.add_argument("--robust-best", type=non_negative_int, default=2, help="robust-tune the best N rows (default 2)")
    p.add_argument("--robust", type=positive_int, default=8, help="training plants of robust tuning (default 8)")
    p.add_argument("--robust-iterations", type=non_negative_int, default=30, help="robust tuning iterations (30)")
    p.add_argument("--seed", type=seed, default=0, help="PRNG seed of the training plants (default 0)")
    p.add_argument("--t-final", type=float, help=f"horizon of the slew rows [s] (default {SLEW_T_FINAL:g})")
    p.add_argument("--resume", action="store_true", help="keep the rows of OUT/comparison.json, run the rest")
    p.add_argument(
        "--implementation",
        choices=("sampled", "continuous"),
        default="sampled",
        help="the slew rows' loop: sampled (default: jaxflex tune's real-time loop, on a 4-mode truth plant) or "
        "continuous (the idealised loop); the paper's rows run continuous",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_uncertainty_args(p)
    p.set_defaults(func=run)
