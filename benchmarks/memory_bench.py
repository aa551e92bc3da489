"""``jaxflex robust-memory``: peak memory and time of one robust tuning step.

One step is what ``tuning.tune(..., plants=...)`` repeats: the value and the reverse-mode
gradient of ``tuning.robust_cost`` over a batch of sampled plants, over the full horizon.
Each configuration runs in a fresh Python process (``python -m benchmarks._robust_memory_child``,
a module of its own), so that its peak resident set size
(``resource.getrusage``, the high-water mark of the whole process: JAX, XLA's compiled
code, the plants and the step) belongs to it alone. The child processes run on the CPU
unless ``JAX_PLATFORMS`` says otherwise. Prints one table and writes
``DIR/robust_memory.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import subprocess
import sys
import time

from tuning.argtypes import positive_int

CHILD_MODULE = "benchmarks._robust_memory_child"
"""The module each configuration runs in a fresh process (``python -m``)."""


def child_command(cfg: dict) -> list[str]:
    """The command line of the child process that measures configuration ``cfg``."""
    return [sys.executable, "-m", CHILD_MODULE, json.dumps(cfg)]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "robust-memory",
        help="peak memory and time of one robust tuning step (value and gradient over sampled plants)",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--plants", type=positive_int, nargs="+", default=[256], help="batch sizes (default 256)")
    p.add_argument("--chunk-size", type=positive_int, nargs="+", default=[8], help="plants per chunk (default 8)")
    p.add_argument("--risk", choices=("mean", "cvar", "pass"), default="pass", help="risk measure (default pass)")
    p.add_argument("--t-final", type=float, default=40.0, help="horizon [s] (default 40, the tuning problem's)")
    p.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 1 ms)")
    p.add_argument("--no-checkpoint", action="store_true", help="also without jax.checkpoint (memory grows)")
    p.add_argument("--out", type=pathlib.Path, required=True, help="output folder")
    p.set_defaults(func=run)


def _check_problem(args: argparse.Namespace, gains: dict) -> None:
    """The child's problem (the paper's job at --t-final and --dt, saturated) built here first, so that a
    step RK4 cannot take or a horizon the problem refuses is an input error, before any child runs."""
    import jaxflex as jf
    import tuning

    try:
        controller_gains = jf.SMCGains.create(gains["lam"], gains["k"], gains["eps"])
        problem = tuning.default_problem(t_final=args.t_final, dt=args.dt, saturate=True, gains=controller_gains)
        jf.check_step_size(problem.model, problem.controller, args.dt, problem.limits)
    except ValueError as exc:
        rates = " (the gains switch at k/eps = 1000-1390 1/s: use --dt <= 1e-3 s, the default)"
        hint = rates if "eps" in str(exc) else ""
        raise ValueError(f"robust-memory --t-final {args.t_final:g} --dt {args.dt:g}: {exc}{hint}") from None


def run(args: argparse.Namespace) -> int:
    import jaxflex as jf

    for name in ("t_final", "dt"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number > 0 [s], got {value}")
    n_steps = round(args.t_final / args.dt)
    if args.dt >= args.t_final or abs(n_steps * args.dt - args.t_final) > 1e-9 * args.t_final:
        raise ValueError(f"--t-final {args.t_final:g} s must be a positive multiple of --dt {args.dt:g} s")
    # The nominal-tuned gains of `jaxflex tune` (README): a realistic point to take a step at.
    gains = {"lam": [0.3248, 10.0, 10.0], "k": [0.01844, 0.1, 0.01]}
    gains["eps"] = [gains["k"][0] / 1390.0, gains["k"][1] / 1000.0, gains["k"][2] / 1000.0]
    _check_problem(args, gains)
    rows = []
    checkpoints = [True] + ([False] if args.no_checkpoint else [])
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    root = pathlib.Path(__file__).resolve().parent.parent
    for ckpt in checkpoints:
        for n in args.plants:
            for chunk in args.chunk_size:
                cfg = {"plants": n, "chunk_size": chunk, "risk": args.risk, "cvar_alpha": 0.9,
                       "t_final": args.t_final, "dt": args.dt, "checkpoint": ckpt, "seed": 1, **gains}  # fmt: skip
                t0 = time.perf_counter()
                proc = subprocess.run(child_command(cfg), env=env, cwd=root, capture_output=True, text=True)
                line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
                if proc.returncode != 0 or line is None:
                    tail = (proc.stderr or proc.stdout)[-600:]
                    rows.append({**cfg, "error": f"exit {proc.returncode}: {tail}"})
                    print(f"plants {n} chunk {chunk}: failed (exit {proc.returncode})", file=sys.stderr)
                    continue
                rows.append({**cfg, **json.loads(line[len("RESULT ") :]), "process_s": time.perf_counter() - t0})
    header = f"{'plants':>7}{'chunk':>7}{'ckpt':>6}{'before step':>13}{'peak RSS':>11}{'1st step':>10}{'step':>8}"
    print(f"one robust tuning step: risk {args.risk}, {args.t_final:g} s at dt {args.dt:g} s (saturated plants)")
    print(header)
    for r in rows:
        if "error" in r:
            print(f"{r['plants']:>7}{r['chunk_size']:>7}{'yes' if r['checkpoint'] else 'no':>6}  failed")
            continue
        print(
            f"{r['plants']:>7}{r['chunk_size']:>7}{'yes' if r['checkpoint'] else 'no':>6}"
            f"{r['rss_before_step_MiB']:>9.0f} MiB{r['peak_rss_MiB']:>7.0f} MiB{r['first_step_s']:>9.1f}s"
            f"{r['step_s']:>7.1f}s"
        )
    jf.io.atomic_write_json(
        args.out / "robust_memory.json",
        {"rows": rows, "machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, "risk": args.risk},
    )
    print(f"wrote {args.out}/robust_memory.json")
    return 0 if all("error" not in r for r in rows) else 1
