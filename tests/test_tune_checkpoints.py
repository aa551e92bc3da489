"""Checkpoints that scale and never clobber (issue 27): an append-only history beside a bounded
checkpoint, no fresh run over a checkpoint unasked, one run per output folder, SIGTERM handled as
Ctrl-C, every field of a checkpoint checked by name, and an early stop that says so."""

import contextlib
import io
import json
import math
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import pytest
from _cli import last_line, run_cli, subprocess_env

import jaxflex as jf
import tuning
from jaxflex.cli import main
from tuning.checkpoint import Checkpointer, fingerprint_data, hash_data, history_path
from tuning.report import plot_history
from tuning.step import TunerState

REPO = pathlib.Path(__file__).resolve().parents[1]
# The paper's job on a 20 ms horizon: every step compiles once and runs in milliseconds.
TINY = "[problem]\ncontroller = 'decoupled'\nreference = 'step'\nt_final = 0.02\ndt = 1e-3\n"


@pytest.fixture(scope="module")
def cfg(tmp_path_factory) -> pathlib.Path:
    path = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    path.write_text(TINY + "[tuner]\niterations = 2\ncheckpoint_every = 1\n")
    return path


@pytest.fixture(scope="module")
def problem():
    return tuning.default_problem(t_final=0.02, dt=1e-3)


def _rec(i: int, cost: float = 1.0) -> dict:
    return {"iteration": i, "cost": cost, "feasible": False, "peak_voltage_V": [1.0, 2.0, 3.0]}


def _state(problem, history, iteration=None) -> tuple[TunerState, Checkpointer, TunerState]:
    space = tuning.gain_space(problem)
    theta = space.initial()
    opt = tuning.Stepper(problem, space).init(theta)
    n = len(history)
    state = TunerState(theta=theta, opt_state=opt, prev=(theta, opt), iteration=n if iteration is None else iteration,
                       n_simulations=n, best=history[-1] if n else None, best_theta=theta if n else None,
                       history=history)  # fmt: skip
    return state, space, TunerState(theta=theta, opt_state=opt)


def _checkpointer(problem, space, path) -> Checkpointer:
    data = fingerprint_data(problem, space, {"optimizer": "adam"})
    return Checkpointer(path, hash_data(data), data, 100)


# --- an append-only history beside a bounded checkpoint -------------------------------------------


def test_a_checkpoint_appends_the_new_records_and_stays_bounded(problem, tmp_path):
    # Before: every checkpoint rewrote (and fsynced) the whole history inside checkpoint.json,
    # so that a run slowed down as it went (99 it/s, then ~10 it/s by iteration 10 000).
    state, space, template = _state(problem, [_rec(i) for i in range(1000)])
    ck = _checkpointer(problem, space, tmp_path / "checkpoint.json")
    ck.write(state)
    hist = history_path(tmp_path / "checkpoint.json")
    assert hist.name == "checkpoint.history.jsonl"
    first, size = hist.read_bytes(), (tmp_path / "checkpoint.json").stat().st_size
    h = state.history
    for i in range(1000, 1010):
        h = h.append(_rec(i))
    ck.write(state.replace(history=h, iteration=1010, best=h[-1]))
    # The history file grew by the ten new records only, its first part untouched; the checkpoint
    # holds no history (its size does not follow the iteration count).
    after = hist.read_bytes()
    assert after.startswith(first) and after[len(first) :].count(b"\n") == 10
    assert abs((tmp_path / "checkpoint.json").stat().st_size - size) < 100
    saved = json.loads((tmp_path / "checkpoint.json").read_text())
    assert saved["history"] == {"file": hist.name, "records": 1010, "bytes": len(after)}
    back = _checkpointer(problem, space, tmp_path / "checkpoint.json").read(template)
    assert list(back.history) == list(h) and back.iteration == 1010


def test_a_retried_step_replaces_the_last_record_in_the_history_file(problem, tmp_path):
    state, space, template = _state(problem, [_rec(0), _rec(1)])
    ck = _checkpointer(problem, space, tmp_path / "c.json")
    ck.write(state)
    retried = {**_rec(1, 0.5), "retried": True}
    ck.write(state.replace(history=state.history.replace_last(retried)))
    back = _checkpointer(problem, space, tmp_path / "c.json").read(template)
    assert list(back.history) == [_rec(0), retried]


def test_a_torn_history_line_after_sigkill_is_dropped_on_resume(problem, tmp_path):
    # A run killed while it appended leaves a torn last line, or lines that no checkpoint.json
    # stands on yet: a resume reads what the checkpoint counts, and the next write overwrites the rest.
    state, space, template = _state(problem, [_rec(0), _rec(1), _rec(2)])
    path = tmp_path / "checkpoint.json"
    _checkpointer(problem, space, path).write(state)
    hist = history_path(path)
    good = hist.read_bytes()
    hist.write_bytes(good + b'{"index": 3, "record": {"iteration": 3, "co')
    ck = _checkpointer(problem, space, path)
    back = ck.read(template)
    assert list(back.history) == list(state.history) and back.iteration == 3
    ck.write(back.replace(history=back.history.append(_rec(3)), iteration=4))
    assert hist.read_bytes() == good + b'{"index": 3, "record": ' + json.dumps(_rec(3)).encode() + b"}\n"
    again = _checkpointer(problem, space, path).read(template)
    assert [r["iteration"] for r in again.history] == [0, 1, 2, 3]
    # A history file shorter than the checkpoint stands on is damaged, and named.
    hist.write_bytes(good[:-10])
    with pytest.raises(ValueError, match=r"damaged .*checkpoint.history.jsonl holds \d+ bytes"):
        _checkpointer(problem, space, path).read(template)


# --- a fresh run never replaces a checkpoint unasked ----------------------------------------------


def _fake_checkpoint(folder: pathlib.Path) -> bytes:
    folder.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"format": "jaxflex-tune-checkpoint/2", "iteration": 300, "iterations": 300}).encode()
    (folder / "checkpoint.json").write_bytes(text)
    return text


def test_a_fresh_tune_refuses_a_folder_that_holds_a_checkpoint(capsys, tmp_path, cfg):
    # Before: a fresh tune into the folder of a longer run replaced its checkpoint without a word.
    out = tmp_path / "run"
    text = _fake_checkpoint(out)
    rc, _, err = run_cli(capsys, ["tune", "--config", cfg, "--out", out, "--quiet"])
    assert rc == 2 and "Traceback" not in err
    line = last_line(err)
    assert line.startswith(f"jaxflex tune: error: --out {out} holds the checkpoint of an earlier tune")
    assert "iteration 300 of 300" in line and "--resume" in line and "--overwrite" in line
    assert (out / "checkpoint.json").read_bytes() == text
    rc, _, err = run_cli(capsys, ["tune", "--config", cfg, "--out", out, "--resume", "--overwrite"])
    assert rc == 2 and "give one of them" in last_line(err)


def test_tune_refuses_to_replace_a_checkpoint_without_overwrite(problem, tmp_path):
    text = _fake_checkpoint(tmp_path)
    with pytest.raises(ValueError, match=r"holds the checkpoint of an earlier tuning run .*iteration 300 of 300.*"
                                         r"resume=True continues it, overwrite=True replaces it"):  # fmt: skip
        tuning.tune(problem, iterations=1, checkpoint_path=tmp_path / "checkpoint.json", progress=False)
    with pytest.raises(ValueError, match="give one of them"):
        tuning.tune(problem, iterations=1, checkpoint_path=tmp_path / "checkpoint.json", resume=True, overwrite=True)
    assert (tmp_path / "checkpoint.json").read_bytes() == text


def test_a_fifo_as_checkpoint_is_refused_without_hanging(capsys, tmp_path, cfg):
    out = tmp_path / "out"
    out.mkdir()
    os.mkfifo(out / "checkpoint.json")
    rc, _, err = run_cli(capsys, ["tune", "--config", cfg, "--out", out, "--quiet"])
    assert rc == 2 and "holds the checkpoint of an earlier tune (checkpoint.json, unreadable)" in last_line(err)
    rc, _, err = run_cli(capsys, ["tune", "--config", cfg, "--out", out, "--quiet", "--resume"])
    assert rc == 2 and "checkpoint.json is not a jaxflex tune checkpoint (not a regular file)" in last_line(err)


# --- one run per output folder ----------------------------------------------------------------


@pytest.mark.parametrize(
    "argv", [["tune"], ["sweep"], ["montecarlo"], ["reproduce"]], ids=lambda a: a[0]
)  # fmt: skip
def test_a_second_run_into_a_locked_out_is_refused_naming_the_pid(capsys, tmp_path, argv):
    # Before: two runs into one --out overwrote each other's files.
    out = tmp_path / "out"
    with jf.io.lock_output_dir(out):
        assert (out / ".jaxflex.lock").read_text().strip() == str(os.getpid())
        rc, _, err = run_cli(capsys, [*argv, "--out", out])
        assert rc == 2 and "Traceback" not in err
        assert last_line(err) == (
            f"jaxflex {argv[0]}: error: --out {out} is in use by another jaxflex run (pid {os.getpid()}): "
            "wait for it to end, or give another --out"
        )
    assert not (out / ".jaxflex.lock").exists() and not out.exists()  # made for the lock: removed again


LOCKER = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
os.write(fd, f"{os.getpid()}\\n".encode())
print("locked", flush=True)
time.sleep(60)
"""


def test_a_lock_left_by_a_killed_process_does_not_block(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.Popen([sys.executable, "-c", LOCKER, str(out / ".jaxflex.lock")], stdout=subprocess.PIPE,
                            text=True)  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(ValueError, match=rf"--out {out} is in use by another jaxflex run \(pid {proc.pid}\)"):
            with jf.io.lock_output_dir(out):
                pass
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert (out / ".jaxflex.lock").read_text().strip() == str(proc.pid)  # the dead run's file is still there
    with jf.io.lock_output_dir(out):  # and blocks nothing: the kernel released its lock
        assert (out / ".jaxflex.lock").read_text().strip() == str(os.getpid())
    assert out.is_dir() and not (out / ".jaxflex.lock").exists()


# --- SIGTERM: the final checkpoint, a message, exit 143, and --resume continues -------------------


@pytest.fixture(scope="module")
def terminated(tmp_path_factory, cfg):
    """A long tune ended by SIGTERM once its first checkpoint is written: (folder, exit code, stderr)."""
    out = tmp_path_factory.mktemp("term") / "out"
    argv = [sys.executable, "-m", "jaxflex.cli", "tune", "--config", cfg, "--out", out, "--quiet",
            "--iterations", "100000"]  # fmt: skip
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=subprocess_env())
    try:
        deadline = time.monotonic() + 240
        while not (out / "checkpoint.json").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    return out, proc.returncode, err


def test_sigterm_writes_the_checkpoint_exits_143_and_resumes(capsys, terminated, cfg, tmp_path):
    # Before: SIGTERM (kill, timeout, systemd, Slurm) ended the run with 143, no message and no final checkpoint.
    out, rc, err = terminated
    assert rc == 143, err[-2000:]
    lines = err.strip().splitlines()
    assert lines[-1] == "jaxflex tune: terminated (SIGTERM)"
    saved = json.loads((out / "checkpoint.json").read_text())
    k = saved["iteration"]
    assert k > 0 and saved["history"]["records"] == k
    assert lines[-2] == (
        f"jaxflex tune: checkpoint at iteration {k} of 100000 written to {out / 'checkpoint.json'}; "
        "continue with the same command and --resume"
    )
    assert not (out / ".jaxflex.lock").exists()
    run = tmp_path / "out"
    shutil.copytree(out, run)
    rc, _, err = run_cli(capsys, ["tune", "--config", cfg, "--out", run, "--quiet", "--resume", "--iterations", k + 1])
    assert rc == 0, err[-2000:]
    history = json.loads((run / "history.json").read_text())["history"]
    assert [h["iteration"] for h in history] == list(range(k + 1))
    assert json.loads((run / "summary.json").read_text())["iterations"] == k + 1


def test_resume_refuses_fewer_iterations_than_the_checkpoint_holds(capsys, terminated, cfg, tmp_path):
    # Before: --iterations 100 on a 300-iteration checkpoint returned the 300-iteration result, silently.
    run = tmp_path / "out"
    shutil.copytree(terminated[0], run)
    k = json.loads((run / "checkpoint.json").read_text())["iteration"]
    rc, _, err = run_cli(capsys, ["tune", "--config", cfg, "--out", run, "--quiet", "--resume", "--iterations", k - 1])
    assert rc == 2
    assert last_line(err) == (
        f"jaxflex tune: error: iterations = {k - 1} is below the {k} iterations of the checkpoint "
        f"{run / 'checkpoint.json'}: give at least {k} to resume it (jaxflex tune: --iterations)"
    )


def test_a_refused_resume_names_the_settings_that_differ(capsys, terminated, tmp_path):
    # Before: "fingerprint 1a2b... != 3c4d...", naming no setting.
    run = tmp_path / "out"
    shutil.copytree(terminated[0], run)
    other = tmp_path / "other.toml"
    other.write_text(TINY.replace("t_final = 0.02", "t_final = 0.03") + "[tuner]\nlearning_rate = 0.1\n")
    rc, _, err = run_cli(capsys, ["tune", "--config", other, "--out", run, "--quiet", "--resume"])
    assert rc == 2
    line = last_line(err)
    assert line.startswith(f"jaxflex tune: error: {run / 'checkpoint.json'} was written for a different problem")
    assert "settings.learning_rate: 0.3 in the checkpoint, 0.1 now" in line
    assert "t_final: 0.02 in the checkpoint, 0.03 now" in line


def _edit(path: pathlib.Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _set(key, value):
    return lambda d: d.__setitem__(key, value)


DAMAGED = {  # case: (how the checkpoint is damaged, what the message says)
    "best is a string": (_set("best", "garbage"), r"best is a JSON string \(\"garbage\"\), expected an object"),
    "best without a cost": (lambda d: d["best"].pop("cost"), r"key 'best.cost' missing"),
    "iteration negative": (_set("iteration", -1), r"iteration is a JSON number \(-1\), expected an integer >= 0"),
    "iteration a float": (_set("iteration", 1.5), r"iteration is a JSON number \(1.5\), expected an integer"),
    "step_scale a string": (_set("step_scale", "1"), r"step_scale is a JSON string \(\"1\"\), expected a finite"),
    "step_scale zero": (_set("step_scale", 0.0), r"step_scale is a JSON number \(0.0\), expected a finite number in"),
    "theta not finite": (lambda d: d["theta"]["data"].__setitem__(0, "nan"), r"theta.data\[0\] is nan, expected a fin"),
    "theta a number": (_set("theta", 3.0), r"theta is a JSON number \(3.0\), expected an object with dtype"),
    "opt_state leaf shape": (
        lambda d: d["opt_state"][1].update(shape=[2], data=[0.0, 0.0]),
        r"opt_state\[1\] has shape \(2,\), this optimiser",
    ),
    "opt_state a dict": (_set("opt_state", {}), r"opt_state is a JSON object, expected a list of arrays"),
    "prev a list": (_set("prev", []), r"prev is a JSON array, expected an object with theta and state, or null"),
    "wall time negative": (_set("wall_time_s", -1.0), r"wall_time_s is a JSON number \(-1.0\)"),
    "history records": (
        lambda d: d["history"].update(records=99),
        r"history.jsonl holds \d+ records, the checkpoint 99",
    ),
    "history a list": (_set("history", ["a", "b"]), r"history is a JSON array, expected an object with file"),
}


@pytest.mark.parametrize("case", sorted(DAMAGED))
def test_a_checkpoint_field_of_the_wrong_type_is_named(capsys, terminated, tmp_path, cfg, case):
    # Before: "best": "garbage" gave a TypeError traceback; a NaN theta or a string count were taken.
    run = tmp_path / "out"
    shutil.copytree(terminated[0], run)
    change, message = DAMAGED[case]
    _edit(run / "checkpoint.json", change)
    rc, _, err = run_cli(capsys, ["tune", "--config", cfg, "--out", run, "--quiet", "--resume", "--iterations", 100000])
    assert rc == 2 and "Traceback" not in err, err[-2000:]
    line = last_line(err)
    assert line.startswith(f"jaxflex tune: error: {run / 'checkpoint.json'} is a damaged jaxflex tune checkpoint")
    assert line.endswith("delete it, or start afresh with --overwrite (tuning.tune: overwrite=True)")
    import re

    assert re.search(message, line), line


def test_string_history_entries_are_refused_on_resume(capsys, terminated, tmp_path, cfg):
    # Before: string entries in a checkpoint's history were resumed, and crashed plot_history after the run.
    run = tmp_path / "out"
    shutil.copytree(terminated[0], run)
    hist = run / "checkpoint.history.jsonl"
    lines = hist.read_text().splitlines()
    lines[0] = json.dumps({"index": 0, "record": "garbage"})
    hist.write_text("".join(line + "\n" for line in lines))
    _edit(run / "checkpoint.json", lambda d: d["history"].update(bytes=hist.stat().st_size))
    rc, _, err = run_cli(capsys, ["tune", "--config", cfg, "--out", run, "--quiet", "--resume", "--iterations", 100000])
    assert rc == 2 and "Traceback" not in err
    assert '(checkpoint.history.jsonl line 1 record is a JSON string ("garbage"), expected an object' in err


def test_plot_history_skips_records_it_cannot_draw(tmp_path):
    good = {"iteration": 0, "cost": 2.0, "peak_voltage_V": [1.0, 2.0, 3.0]}
    history = ["garbage", good, {"iteration": 1}, {"iteration": 2, "cost": "x"}, None, {"cost": math.nan}]
    plot_history(history, tmp_path / "h.png", [10.0, 200.0, 200.0])
    plot_history("garbage", tmp_path / "g.png", [10.0, 200.0, 200.0])
    assert (tmp_path / "h.png").stat().st_size > 0 and (tmp_path / "g.png").stat().st_size > 0


# --- an early stop says so; a plot that fails loses nothing --------------------------------------


@pytest.fixture(scope="module")
def stopped(tmp_path_factory, cfg):
    """A tune over an old checkpoint (--overwrite) that stops early on rejections, whose history plot
    fails: (folder, exit code, stdout, stderr)."""
    import tuning.cli as tcli
    import tuning.tuner as tuner

    out = tmp_path_factory.mktemp("stop") / "out"
    _fake_checkpoint(out)
    real = tuner.advance

    def advance(state, out_, space, *, max_retries):
        new, rec, stop = real(state, out_, space, max_retries=max_retries)
        return (new, None, "rejections") if new.iteration == 2 else (new, rec, stop)

    def broken_plot(*args, **kwargs):
        raise TypeError("string indices must be integers")

    stdout, stderr = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        mp.setattr(tuner, "advance", advance)
        mp.setattr(tcli, "plot_history", broken_plot)
        rc = main(["tune", "--config", str(cfg), "--out", str(out), "--quiet", "--overwrite", "--iterations", "5"])
    return out, rc, stdout.getvalue(), stderr.getvalue()


def test_an_early_stop_is_printed_and_exits_3(stopped):
    # Before: a run that hit max_retries exited 0 with nothing printed; only history.json said "rejections".
    out, rc, _, err = stopped
    assert rc == 3
    assert last_line(err) == (
        "jaxflex tune: stopped early at iteration 2 of 5: 9 steps in a row were rejected (a non-finite cost or "
        "gradient; tuner.max_retries = 8); the outputs hold the best point so far (exit 3)"
    )
    assert json.loads((out / "history.json").read_text())["stopped"] == "rejections"


def test_a_plot_that_fails_loses_no_summary(stopped):
    # Before: the plots came first; one that raised lost summary.json, controller.json and history.json.
    out, _, text, err = stopped
    assert f"jaxflex tune: warning: could not draw {out / 'cost_history.png'} (TypeError: string indices" in err
    assert json.loads((out / "summary.json").read_text())["iterations"] == 2
    for name in ("controller.json", "history.json", "response.png"):
        assert (out / name).stat().st_size > 0
    assert not (out / "cost_history.png").exists()
    assert f"wrote {out}/summary.json, controller.json, history.json, response.png (" in text


def test_overwrite_replaces_the_old_checkpoint(stopped):
    out = stopped[0]
    saved = json.loads((out / "checkpoint.json").read_text())
    assert saved["iteration"] == 2 and saved["iterations"] == 5 and saved["history"]["records"] == 2
