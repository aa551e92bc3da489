"""Input files and paths at the edges (issue 27): one set of checks for a ``controller.json``
(``tuning.export.read_controller``, shared by ``simulate``, ``montecarlo --controller`` and ``validate``),
one bounded reader for every input file (``jf.io.read_bytes`` / ``read_text`` / ``read_json``: regular
files only, bounded size and JSON depth, no duplicate key) and output paths checked before the run.

Kept cheap: controller files written once per module from the default job's problem (no tuning),
checks in process; two subprocesses (a closed pipe, a full disk).
"""

from __future__ import annotations

import copy
import json
import os
import pathlib
import subprocess
import sys
import threading
import time

import pytest
from _cli import run_cli

import jaxflex as jf
from jaxflex.cli import main
from tuning.export import read_controller, write_controller
from tuning.structures import slew_problem

REPO = pathlib.Path(__file__).resolve().parents[1]


def _one_line_error(err: str, command: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert "Traceback" not in err and len(lines) == 1, err[-3000:]
    assert lines[0].startswith(f"jaxflex {command}: error: "), lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def problem():
    """The default job as jaxflex tune runs it: the collocated SMC on a quintic slew, in the real-time loop."""
    return slew_problem("collocated", "quintic", realtime=True)


@pytest.fixture(scope="module")
def files(problem, tmp_path_factory):
    """Its controller.json with the plant table (as jaxflex tune writes it) and without one (plant null: the
    default preset)."""
    root = tmp_path_factory.mktemp("controllers")
    out = {}
    for name, rig in (("plant", jf.Rig.paper()), ("preset", None)):
        path = root / f"{name}.json"
        write_controller(path, problem, rig=rig)
        out[name] = (path, json.loads(path.read_text()))
    return out


def _edited(files, tmp_path, name, edit):
    record = copy.deepcopy(files[name][1])
    edit(record)
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(record))
    return path


def _scale(*keys_factor):
    *keys, factor = keys_factor

    def edit(record):
        node = record
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] *= factor

    return edit


def _set(*keys_value):
    *keys, value = keys_value

    def edit(record):
        node = record
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value

    return edit


def _delete(*keys):
    def edit(record):
        node = record
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]

    return edit


@pytest.mark.parametrize("name", ["plant", "preset"])
def test_the_files_jaxflex_writes_pass_every_check(files, name):
    loaded = read_controller(files[name][0])
    assert (loaded.rig is None) == (name == "preset")


# --- defect 8: model.arrays must be the model of the plant table ------------------------------------------


@pytest.mark.parametrize(
    "name, edit, needle",
    [
        ("plant", _scale("model", "arrays", "B", 3, 1, 2.0), r"model.arrays.B[3][1] is 0.0844"),
        ("plant", _scale("model", "arrays", "M", 1, 1, 1.01), r"model.arrays.M[1][1] is "),
        ("plant", _scale("model", "arrays", "omega", 0, 1.001), r"model.arrays.omega[0] is "),
        ("plant", _scale("model", "arrays", "phi_tip", 1, -1.0), r"model.arrays.phi_tip[1] is -2.0"),
        ("plant", _scale("model", "arrays", "f", 1, 2, 1.5), r"model.arrays.f[1][2] is "),
        ("plant", _scale("plant", "E", 1.1), r"model.arrays.omega[0] is "),
        ("plant", _scale("model", "arrays", "H", 1, 1, 2.0), r"model.arrays.H[1][1] is "),
    ],
)
def test_model_arrays_that_are_not_the_plant_tables_model_are_refused(files, tmp_path, name, edit, needle):
    # Before: only A was compared, so doubling an entry of B was accepted (simulate ran the changed B,
    # montecarlo sampled around the plant: opposite verdicts on one file); M, omega and phi_tip were not checked.
    path = _edited(files, tmp_path, name, edit)
    with pytest.raises(ValueError) as exc:
        read_controller(path)
    message = str(exc.value)
    assert needle in message and "the plant table gives" in message, message


def test_a_file_without_a_plant_table_is_checked_against_the_default_preset(files, tmp_path):
    path = _edited(files, tmp_path, "preset", _scale("model", "arrays", "B", 3, 1, 2.0))
    with pytest.raises(ValueError, match=r"model.arrays.B\[3\]\[1\] is .*, the default preset \(plant is null\) gives"):
        read_controller(path)


def test_simulate_and_montecarlo_both_refuse_a_doubled_entry_of_b(files, tmp_path, capsys):
    path = _edited(files, tmp_path, "plant", _scale("model", "arrays", "B", 3, 1, 2.0))
    for command, extra in (("simulate", []), ("montecarlo", ["--samples", "2", "--no-progress"])):
        out = tmp_path / command
        rc, _, err = run_cli(capsys, [command, "--controller", path, "--out", out, *extra])
        assert rc == 2 and "model.arrays.B[3][1] is" in _one_line_error(err, command)
        assert not out.exists()


@pytest.mark.parametrize(
    "name, edit, needle",
    [
        ("plant", _scale("model", "omega_rad_s", 0, 1.01), "model.omega_rad_s[0] = "),
        ("plant", _scale("phi_tip", 0, -1.0), "phi_tip[0] = -2.0"),
        ("plant", _set("model", "n_modes", 3), "model.n_modes is 3, plant.n_modes is 2"),
        ("plant", _set("model", "n_elements", 41), "model.n_elements is 41, plant.n_elements is 40"),
        ("plant", _set("state_order", ["theta", "a_2", "a_1", "theta_dot", "a_1_dot", "a_2_dot"]), "state_order must"),
        ("plant", _set("units", "u", "mV"), "units.u must be 'V'"),
        ("plant", _scale("implementation", "sensors", "C_y", 2, 1, 2.0), "implementation.sensors.C_y[2][1] = "),
        ("plant", _scale("implementation", "estimator", "filter_a", 2.0), "implementation.estimator.filter_a = "),
        ("plant", _set("implementation", "initial_commands_V", [[1.0, 0.0, 0.0]] * 2), "initial_commands_V[0][0]"),
    ],
)
def test_every_entry_jaxflex_computes_must_agree_with_what_it_computes(files, tmp_path, name, edit, needle):
    with pytest.raises(ValueError) as exc:
        read_controller(_edited(files, tmp_path, name, edit))
    assert needle in str(exc.value), str(exc.value)


def test_the_writer_refuses_a_model_that_is_not_its_rigs(problem):
    rig = jf.Rig.from_table({"L": 1.0})
    with pytest.raises(ValueError, match=r"rig: the model was not built from this rig: model.arrays.omega\[0\] is "):
        write_controller("unused.json", problem, rig=rig)
    assert not pathlib.Path("unused.json").exists()


def test_simulate_refuses_a_slew_that_ends_after_the_horizon_as_montecarlo_does(files, tmp_path, capsys):
    # Before: simulate ran it (and said "passes the spec" with the joint barely moved); montecarlo refused it.
    path = _edited(files, tmp_path, "plant", _set("reference", "duration_s", 50.0))
    for command, extra in (("simulate", []), ("simulate", ["--t-final", "1.0"]), ("montecarlo", ["--samples", "2"])):
        rc, _, err = run_cli(capsys, [command, "--controller", path, "--out", tmp_path / "out", *extra])
        line = _one_line_error(err, command)
        assert rc == 2 and "the reference ends at t = 50 s" in line and "after the horizon t_final = 1" in line, line
        assert ("--t-final = 1 s" in line) == bool(extra) or command == "montecarlo"
    assert not (tmp_path / "out").exists()


# --- defect 8: duplicate keys, unknown keys, switching ----------------------------------------------------


@pytest.mark.parametrize(
    "old, new, needle",
    [
        ('"switching": "tanh"', '"switching": "sign", "switching": "tanh"', "key 'switching' appears twice in the top"),
        ('"saturate": false', '"saturate": true, "saturate": false', "key 'saturate' appears twice"),
        ('"lam": [', '"lam": [1.0], "lam": [', "key 'lam' appears twice in gains"),
        ('"kind": "quintic"', '"kind": "quintic", "kind": "zv"', "key 'kind' appears twice in reference"),
    ],
)
def test_a_key_named_twice_is_refused_naming_it_and_where(files, tmp_path, capsys, old, new, needle):
    # Before: the last one won, silently.
    compact = json.dumps(files["plant"][1])
    assert compact.count(old) == 1, old
    path = tmp_path / "dup.json"
    path.write_text(compact.replace(old, new))
    with pytest.raises(ValueError, match=needle):
        read_controller(path)
    rc, _, err = run_cli(capsys, ["simulate", "--controller", path, "--out", tmp_path / "out"])
    assert rc == 2 and needle in _one_line_error(err, "simulate")


@pytest.mark.parametrize(
    "edit, needle",
    [
        (_set("switchng", "sign"), "unknown key 'switchng'"),
        (_set("reference", "duration", 2.0), "unknown key reference.duration "),
        (_set("implementation", "delay", 3), "unknown key implementation.delay "),
        (_set("model", "arrays", "D", [[0.0]]), "unknown key model.arrays.D "),
        (_set("fields", "law.gains.lamda", [1.0]), "unknown key fields.law.gains.lamda "),
        (_set("plant", "Youngs_modulus", 1.0), "unknown key plant.Youngs_modulus"),
        (_set("implementation", "sensors", "noise", 1.0), "unknown key implementation.sensors.noise "),
    ],
)
def test_an_unknown_key_is_refused_naming_it(files, tmp_path, edit, needle):
    # Before: ignored (a misspelt key silently left the setting at what the file said elsewhere, or its default).
    with pytest.raises(ValueError) as exc:
        read_controller(_edited(files, tmp_path, "plant", edit))
    assert needle in str(exc.value), str(exc.value)


@pytest.mark.parametrize(
    "edit, needle",
    [
        (_delete("switching"), "controller.json lacks key 'switching'"),
        (_delete("saturate"), "controller.json lacks key 'saturate'"),
        (_delete("implementation"), "controller.json lacks key 'implementation'"),
        (_delete("reference", "t0_s"), "reference lacks key 't0_s'"),
        (_delete("implementation", "integrator"), "implementation lacks key 'integrator'"),
        (_delete("model", "n_elements"), "model lacks key 'n_elements'"),
    ],
)
def test_a_left_out_key_is_refused_not_defaulted(files, tmp_path, edit, needle):
    # Before: switching fell back to tanh, saturate to false, implementation to the continuous loop.
    with pytest.raises(ValueError) as exc:
        read_controller(_edited(files, tmp_path, "plant", edit))
    assert needle in str(exc.value), str(exc.value)


@pytest.mark.parametrize("value", ["", False, None, "TANH", 1, ["tanh"], "bogus"])
def test_switching_must_be_one_of_the_names(files, tmp_path, capsys, value):
    # Before: "" and false (anything falsy) silently meant tanh.
    path = _edited(files, tmp_path, "plant", _set("switching", value))
    with pytest.raises(ValueError, match=r"switching must be one of 'sign', 'tanh', 'sat', 'smooth' for the "):
        read_controller(path)


def test_another_switching_name_is_taken(files, tmp_path):
    loaded = read_controller(_edited(files, tmp_path, "plant", _set("switching", "sign")))
    assert loaded.controller.law.switching == "sign"


# --- defect 10: the JSON reader: bounded depth and size, regular files only ------------------------------


def test_a_deeply_nested_json_file_is_refused_not_a_recursion_error(tmp_path, capsys):
    # Before: RecursionError (a traceback) from json.loads.
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=r"is nested deeper than the 64 levels"):
        jf.io.read_json(path, f"file {path}")
    rc, _, err = run_cli(capsys, ["simulate", "--controller", path, "--out", tmp_path / "out"])
    assert rc == 2 and f"--controller {path} is nested deeper" in _one_line_error(err, "simulate")
    path.write_text('{"a": ' * 65 + "1" + "}" * 65)  # within Python's recursion limit, beyond the bound
    with pytest.raises(ValueError, match=r"is nested deeper than the 64 levels"):
        jf.io.read_json(path, "x")
    path.write_text('{"a": ' * 63 + "1" + "}" * 63)
    assert jf.io.read_json(path, "x")["a"]["a"]["a"]


def test_read_json_names_the_label_and_where(tmp_path):
    path = tmp_path / "a.json"
    path.write_text('{"a": [1, {"b": 1, "c": 2, "b": 3}]}')
    with pytest.raises(ValueError, match=r"^gains file X: key 'b' appears twice in a\[1\] "):
        jf.io.read_json(path, "gains file X")
    path.write_text('{"a": 1,}')
    with pytest.raises(ValueError, match=r"^gains file X is not JSON \(Expecting"):
        jf.io.read_json(path, "gains file X")
    path.write_text("1" * 5000)
    with pytest.raises(ValueError, match=r"^gains file X is not JSON \(Exceeds the limit"):
        jf.io.read_json(path, "gains file X")


def test_a_file_larger_than_the_bound_is_refused_before_it_is_read(tmp_path, capsys):
    big = tmp_path / "big.toml"
    with open(big, "wb") as fh:  # sparse: no disk used
        fh.truncate(jf.io.MAX_INPUT_BYTES + 1)
    rc, _, err = run_cli(capsys, ["tune", "--config", big, "--out", tmp_path / "out"])
    assert rc == 2 and f"config {big} is larger than {jf.io.MAX_INPUT_BYTES} bytes" in _one_line_error(err, "tune")
    with pytest.raises(ValueError, match="is larger than 10 bytes"):
        jf.io.read_bytes(big, "x", max_bytes=10)


@pytest.fixture()
def fifo(tmp_path):
    """A FIFO, and a writer that opens and closes it whenever a reader waits on it (until the test ends): a
    reader that blocks on it (the code before the fix) then reads an empty file instead of hanging the suite."""
    path = tmp_path / "in.fifo"
    os.mkfifo(path)
    done = threading.Event()

    def unblock():
        while not done.is_set():
            try:
                os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:  # ENXIO: no reader
                pass
            time.sleep(0.05)

    thread = threading.Thread(target=unblock, daemon=True)
    thread.start()
    yield path
    done.set()
    thread.join()


@pytest.mark.parametrize(
    "argv, label",
    [
        (["model", "--config", "FIFO"], "rig file FIFO"),
        (["tune", "--config", "FIFO", "--out", "OUT"], "config FIFO"),
        (["simulate", "--controller", "FIFO", "--out", "OUT"], "--controller FIFO"),
        (["montecarlo", "--controller", "FIFO", "--out", "OUT"], "--controller FIFO"),
        (["validate", "--controller", "FIFO", "--out", "OUT"], "--controller FIFO"),
    ],
)
def test_a_fifo_as_an_input_file_is_refused_at_once(tmp_path, capsys, fifo, argv, label):
    # Before: the open() waited for a writer for ever.
    argv = [str(fifo) if a == "FIFO" else str(tmp_path / "out") if a == "OUT" else a for a in argv]
    rc, _, err = run_cli(capsys, argv)
    line = _one_line_error(err, argv[0])
    assert rc == 2 and f"{label.replace('FIFO', str(fifo))} is a FIFO (named pipe), not a regular file" in line
    assert not (tmp_path / "out").exists()


def test_a_device_or_a_folder_as_an_input_file_is_refused(tmp_path, capsys):
    # Before: a device was read as a file (`--config /dev/zero` without end), a folder gave "Is a directory".
    out = tmp_path / "out"
    for argv, needle in (
        (["model", "--config", "/dev/null"], "rig file /dev/null is a character device, not a regular file"),
        (["simulate", "--controller", "/dev/null", "--out", out], "--controller /dev/null is a character device"),
        (["tune", "--config", tmp_path, "--out", out], f"config {tmp_path} is a folder, not a regular file"),
    ):
        rc, _, err = run_cli(capsys, argv)
        assert rc == 2 and needle in _one_line_error(err, argv[0])
    assert not out.exists()
    # (only once the above holds: before the fix this read never ended)
    with pytest.raises(ValueError, match=r"^config /dev/zero is a character device, not a regular file"):
        jf.io.read_text("/dev/zero", "config /dev/zero")


# --- defect 10: paths checked for length, --out "" ------------------------------------------------------


def test_an_output_name_too_long_is_refused_before_the_run_leaving_nothing(tmp_path, capsys):
    # Before: an OSError traceback; under a missing parent only after the whole run, leaving the parent behind.
    for out in (tmp_path / ("x" * 300), tmp_path / "missing" / ("x" * 300)):
        rc, _, err = run_cli(capsys, ["montecarlo", "--samples", "2", "--no-progress", "--out", out])
        line = _one_line_error(err, "montecarlo")
        assert rc == 2 and "--out " in line and "is 300 bytes long, more than the 255" in line
    deep = tmp_path.joinpath(*["d" * 200] * 25)  # each name fits, the whole does not
    rc, _, err = run_cli(capsys, ["montecarlo", "--samples", "2", "--out", deep])
    assert rc == 2 and "(PATH_MAX, less 256 for the files written in it)" in _one_line_error(err, "montecarlo")
    assert list(tmp_path.iterdir()) == []


def test_an_input_name_too_long_is_one_line(tmp_path, capsys):
    for argv in (["tune", "--config", tmp_path / ("c" * 300)], ["simulate", "--controller", tmp_path / ("c" * 300)]):
        rc, _, err = run_cli(capsys, [*argv, "--out", tmp_path / "out"])
        assert rc == 2 and "is 300 bytes long, more than the 255" in _one_line_error(err, argv[0])
    rc, _, err = run_cli(capsys, ["model", "--config", tmp_path / ("c" * 300)])
    assert rc == 2 and "rig file" in _one_line_error(err, "model")


@pytest.mark.parametrize(
    "argv, option",
    [
        (["tune", "--out", ""], "--out"),
        (["simulate", "--controller", "c.json", "--out", ""], "--out"),
        (["model", "--plot", ""], "--plot"),
        (["tune", "--config", "", "--out", "OUT"], "--config"),
        (["simulate", "--controller", "", "--out", "OUT"], "--controller"),
        (["model", "--config", ""], "rig file name"),
    ],
)
def test_an_empty_path_is_refused_naming_the_option(tmp_path, capsys, monkeypatch, argv, option):
    # Before: `--out ""` wrote into the current folder.
    monkeypatch.chdir(tmp_path)
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    rc, _, err = run_cli(capsys, argv)
    assert rc == 2 and f"{option} is empty" in _one_line_error(err, argv[0])
    assert list(tmp_path.iterdir()) == []


# --- defect 10: a closed pipe and a full disk (the command line's own handling, as a program) ------------


def _env() -> dict:
    env = {**os.environ, "MPLBACKEND": "Agg", "JAXFLEX_CACHE_DIR": ""}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    return env


def test_a_closed_pipe_ends_quietly_with_141():
    # `jaxflex model --json | true`: the reader is gone before the first write. Before: a BrokenPipeError traceback.
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxflex.cli", "model", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(),
    )  # fmt: skip
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=240) == 141 and err == "", err


def test_a_full_disk_on_stdout_is_one_line_and_exit_1(capsys, monkeypatch):
    # `jaxflex model --json > /dev/full` (in process: main's own handling; the pipe test runs the program).
    if not os.path.exists("/dev/full"):
        pytest.skip("needs /dev/full")
    with open("/dev/full", "w") as full:
        monkeypatch.setattr(sys, "stdout", full)
        rc = main(["model", "--json"])
    err = capsys.readouterr().err
    assert rc == 1 and err.strip().splitlines() == ["jaxflex model: error: standard output: No space left on device"]


def test_an_empty_path_argument_type_refuses_the_empty_string():
    import argparse

    from tuning.argtypes import path

    assert path("out") == pathlib.Path("out")
    with pytest.raises(argparse.ArgumentTypeError, match="must name a file or folder, got ''"):
        path("")
