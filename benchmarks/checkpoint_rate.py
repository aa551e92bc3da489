"""The tuning rate over a long run: checkpointing must not slow a run down as its history grows.

``python -m benchmarks.checkpoint_rate [--iterations 100000] [--out DIR]`` runs one tune through
the public API (``tuning.tune``, checkpointing every ``--checkpoint-every`` iterations into a
temporary folder) on the cheapest problem there is: the paper's decoupled SMC on its set-point,
``--t-final`` 3 ms at ``--dt`` 1 ms (three RK4 steps), so that an iteration costs about a
millisecond and whatever grows with the history shows. It records the wall time of every
iteration (the tuner's ``callback``) and reports the rate over the first 1000 iterations (after the
first step, which compiles) and over the last 1000, with the rate in ten windows between. It prints
a table and writes ``DIR/checkpoint_rate.json`` (atomically, ``jf.io.atomic_write_json``).

The acceptance is judged on the plain rate (1000 iterations over their wall time). On a shared machine
that rate follows the other processes' load and the disk's fsync latency (two fsyncs per checkpoint),
so each window also reports two rates that show what grows with the history and little else: the
*median* rate (``--checkpoint-every`` iterations over the median wall time of the window's blocks of
that many iterations, each block with one checkpoint write: a stall of the machine moves it little) and the
*CPU* rate (iterations per second of this process's CPU time, ``time.process_time``).

Acceptance (issue 27): the last-1000 rate is at least 80 % of the first-1000 rate. Before the
history was appended (``tuning.checkpoint``), every checkpoint rewrote and fsynced the whole
history, and a run's rate fell by an order of magnitude over 10^4 iterations.

Not a test (``tests/`` is where pytest looks): a benchmark of minutes, whose numbers depend on the
machine.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import tempfile
import time

import numpy as np

import jaxflex as jf
import tuning
from tuning.checkpoint import history_path

WINDOW = 1000  # iterations per reported rate
TARGET = 0.8  # last-window rate / first-window rate, at least


def run(iterations: int, t_final: float, dt: float, checkpoint_every: int, folder: pathlib.Path) -> dict:
    """One tune of ``iterations`` iterations with a checkpoint in ``folder``: the rates and the files' sizes."""
    if iterations < 2 * WINDOW + 1:
        raise ValueError(f"--iterations must be at least {2 * WINDOW + 1} (two windows of {WINDOW} and the first)")
    problem = tuning.default_problem(t_final=t_final, dt=dt)
    stamps, cpu = np.zeros(iterations), np.zeros(iterations)
    count = [0]

    def stamp(rec: dict) -> None:
        stamps[count[0]] = time.perf_counter()
        cpu[count[0]] = time.process_time()
        count[0] += 1

    path = folder / "checkpoint.json"
    t0 = time.perf_counter()
    result = tuning.tune(
        problem, iterations=iterations, checkpoint_path=path, checkpoint_every=checkpoint_every, progress=False,
        callback=stamp,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    n = count[0]
    if n != iterations or result.stopped != "iterations":
        raise RuntimeError(f"the run stopped after {n} of {iterations} iterations ({result.stopped})")

    # stamps[i]: the end of iteration i. The first window starts after the first step (its compilation).
    def window(s: int) -> dict:
        blocks = np.diff(stamps[s : s + WINDOW + 1 : checkpoint_every])
        return {
            "from": s,
            "to": s + WINDOW,
            "rate_it_s": WINDOW / (stamps[s + WINDOW] - stamps[s]),
            "median_rate_it_s": checkpoint_every / float(np.median(blocks)),
            "cpu_rate_it_s": WINDOW / max(cpu[s + WINDOW] - cpu[s], 1e-9),
        }

    head, tail = window(0), window(n - 1 - WINDOW)
    first, last = head["rate_it_s"], tail["rate_it_s"]
    windows = [window(int(s)) for s in np.linspace(0, n - 1 - WINDOW, 10).astype(int)]
    return {
        "iterations": n,
        "t_final_s": t_final,
        "dt_s": dt,
        "checkpoint_every": checkpoint_every,
        "window": WINDOW,
        "first_rate_it_s": first,
        "last_rate_it_s": last,
        "ratio": last / first,
        "target_ratio": TARGET,
        "passes": bool(last >= TARGET * first),
        "median_ratio": tail["median_rate_it_s"] / head["median_rate_it_s"],
        "cpu_ratio": tail["cpu_rate_it_s"] / head["cpu_rate_it_s"],
        "windows": windows,
        "first_step_s": result.timing_s["first_step"],
        "steps_s": result.timing_s["steps"],
        "wall_s": wall,
        "n_rejected": result.n_rejected,
        "checkpoint_bytes": path.stat().st_size,
        "history_file_bytes": history_path(path).stat().st_size,
        "host": {
            "machine": platform.machine(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "jax": __import__("jax").__version__,
            "jaxflex": jf.__version__,
        },
    }


def format_table(r: dict) -> str:
    lines = [
        f"tune of {r['iterations']} iterations (T = {r['t_final_s'] * 1e3:g} ms, dt = {r['dt_s'] * 1e3:g} ms, "
        f"a checkpoint every {r['checkpoint_every']}): {r['wall_s']:.1f} s",
        f"{'iterations':>17}  {'rate [it/s]':>11}  {'median':>8}  {'CPU':>8}",
    ]
    for w in r["windows"]:
        lines.append(
            f"{w['from']:>8}-{w['to']:<8}  {w['rate_it_s']:>11.1f}  {w['median_rate_it_s']:>8.1f}  "
            f"{w['cpu_rate_it_s']:>8.1f}"
        )
    lines += [
        f"first {r['window']}: {r['first_rate_it_s']:.1f} it/s, last {r['window']}: {r['last_rate_it_s']:.1f} it/s, "
        f"ratio {r['ratio']:.3f} (target >= {r['target_ratio']:g}: {'pass' if r['passes'] else 'FAIL'}); "
        f"median ratio {r['median_ratio']:.3f}, CPU ratio {r['cpu_ratio']:.3f}",
        f"checkpoint.json {r['checkpoint_bytes']} bytes, history file {r['history_file_bytes'] / 2**20:.1f} MiB",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.checkpoint_rate", description=__doc__.split("\n")[0])
    p.add_argument("--iterations", type=int, default=100_000, help="tuner iterations (default 100000)")
    p.add_argument("--t-final", type=float, default=0.003, help="horizon [s] (default 0.003: three steps)")
    p.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 0.001)")
    p.add_argument("--checkpoint-every", type=int, default=10, help="iterations per checkpoint (default 10)")
    p.add_argument("--out", default="bench", help="folder for checkpoint_rate.json (default ./bench)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="jaxflex-checkpoint-rate-") as tmp:
        r = run(args.iterations, args.t_final, args.dt, args.checkpoint_every, pathlib.Path(tmp))
    print(format_table(r))
    out = pathlib.Path(args.out) / "checkpoint_rate.json"
    jf.io.atomic_write_json(out, r)
    print(f"wrote {out}")
    return 0 if r["passes"] else 1


if __name__ == "__main__":
    sys.exit(main())
