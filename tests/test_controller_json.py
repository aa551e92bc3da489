"""``controller.json`` read back (``tuning.export.read_controller``, ``jaxflex simulate --controller``):
bad input is refused with a ValueError (exit 2 from the CLI) that names the field, its value and the
valid range; nothing is stretched, converted from a string or silently preferred over another section.

Kept short: one nominal model, files written once per structure, no simulation.
"""

from __future__ import annotations

import copy
import json

import pytest

from jaxflex.cli import main
from tuning.export import read_controller, write_controller
from tuning.structures import build_structure, slew_problem

COUNT = r"u_limit_V must give exactly one limit \[V\] per input of the rig, 3 \(motor, pzt1, pzt2\)"
T_FINAL = "--t-final must be > 0, at most 100000 s (the longest horizon accepted) and a multiple of dt = 0.0005 s"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A controller.json per structure (collocated: the main job; decoupled; lqr), as path and record."""
    problem = slew_problem("collocated", "quintic", t_final=0.5, duration_s=0.4)
    root = tmp_path_factory.mktemp("controllers")
    out = {}
    for name in ("collocated", "decoupled", "lqr"):
        p = problem.replace(controller=build_structure(name, problem.model, None, "tanh", dt=problem.dt))
        path = root / f"{name}.json"
        write_controller(path, p)
        out[name] = (path, json.loads(path.read_text()))
    return out


def _edited(files, tmp_path, edit, structure="collocated"):
    """A copy of ``structure``'s file with ``edit(record)`` applied."""
    record = copy.deepcopy(files[structure][1])
    edit(record)
    path = tmp_path / "controller.json"
    path.write_text(json.dumps(record))
    return path


def _set(*keys_value):
    """An edit setting record[k1][k2]... = value."""
    *keys, value = keys_value

    def edit(record):
        node = record
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value

    return edit


def _cli(argv):
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:
        return exc.code


@pytest.mark.parametrize("structure", ["collocated", "decoupled", "lqr"])
def test_files_jaxflex_writes_read_back(files, structure):
    """The checks below accept every file the writer produces (gains, law and fields agree)."""
    path, record = files[structure]
    loaded = read_controller(path)
    assert loaded.u_limit_V == tuple(record["u_limit_V"]) and len(loaded.u_limit_V) == 3
    assert (loaded.dt, loaded.t_final, loaded.saturate) == (record["dt"], record["t_final"], False)


# --- defect 1: u_limit_V, exactly one limit per input ---------------------------------------


@pytest.mark.parametrize("limits", [[10], [10, 200], [10, 200, 200, 200, 200], [], 10])
def test_u_limit_needs_exactly_one_value_per_input(files, tmp_path, limits):
    path = _edited(files, tmp_path, _set("u_limit_V", limits))
    with pytest.raises(ValueError, match=COUNT):
        read_controller(path)


@pytest.mark.parametrize("bad", [-1, 0, "200", True, None, float("inf"), float("nan")])
def test_u_limit_entries_must_be_finite_positive_numbers(files, tmp_path, bad):
    path = _edited(files, tmp_path, _set("u_limit_V", [10.0, bad, 200.0]))
    with pytest.raises(ValueError, match=r"u_limit_V\[1\] \(pzt1\) must be a (finite|JSON) number in \(0, inf\) V"):
        read_controller(path)


@pytest.mark.parametrize("limits", [[10], [10] * 5])
def test_simulate_refuses_a_wrong_limit_count_with_exit_2(files, tmp_path, capsys, limits):
    path = _edited(files, tmp_path, _set("u_limit_V", limits))
    out = tmp_path / "out"
    assert _cli(["simulate", "--controller", path, "--out", out]) == 2
    err = capsys.readouterr().err
    assert "u_limit_V must give exactly one limit" in err and "motor, pzt1, pzt2" in err
    assert "broadcast" not in err and "Traceback" not in err
    assert not out.exists()


def test_montecarlo_refuses_a_wrong_limit_count_with_exit_2(files, tmp_path, capsys):
    path = _edited(files, tmp_path, _set("u_limit_V", [10]))
    out = tmp_path / "mc"
    assert _cli(["montecarlo", "--controller", path, "--samples", "2", "--out", out, "--no-progress"]) == 2
    assert "u_limit_V must give exactly one limit" in capsys.readouterr().err
    assert not out.exists()


# --- defect 2: numeric fields are JSON numbers, finite and in range ---------------------------


@pytest.mark.parametrize(
    "edit, needle",
    [
        (_set("dt", "0.0005"), r"dt must be a JSON number in \(0, 1\] s, got '0.0005' \(a string\)"),
        (_set("dt", True), r"dt must be a JSON number in \(0, 1\] s, got True"),
        (_set("dt", 0.0), r"dt must be a finite number in \(0, 1\] s, got 0.0"),
        (_set("dt", -5e-4), r"dt must be a finite number in \(0, 1\] s, got -0.0005"),
        (_set("dt", 2.0), r"dt must be a finite number in \(0, 1\] s, got 2.0"),
        (_set("dt", float("nan")), r"dt must be a finite number in \(0, 1\] s, got nan"),
        (_set("t_final", "0.5"), r"t_final must be a JSON number in \(0, 100000\] s, got '0.5'"),
        (_set("t_final", float("inf")), r"t_final must be a finite number in \(0, 100000\] s, got inf"),
        (_set("t_final", 1e6), r"t_final must be a finite number in \(0, 100000\] s, got 1000000.0"),
        (_set("t_final", 0.50001), r"t_final = 0.50001 s must be a multiple of dt"),
        (_set("saturate", "false"), r"saturate must be true or false, got 'false' \(a string\)"),
        (_set("gains", "k", ["2.9"]), r"gains.k\[0\] must be a JSON number, got '2.9' \(a string\)"),
        (_set("fields", "friction", "0.0679"), r"fields.friction must be a JSON number, got '0.0679'"),
        (_set("fields", "gains.lam", [True]), r"fields.gains.lam\[0\] must be a JSON number, got True"),
        (_set("fields", "inertia", float("nan")), r"fields.inertia must be a finite number, got nan"),
        (_set("reference", "duration_s", "0.7"), r"reference.duration_s must be a JSON number, got '0.7'"),
        (_set("reference", "y_final_m", [0.8, "0", 0]), r"reference.y_final_m\[1\] must be a JSON number"),
        (_set("model", "arrays", "phi_tip", ["2", 2.0]), r"model.arrays.phi_tip\[0\] must be a JSON number"),
        (_set("model", "arrays", "A", [[0.0, 1.0], [2.0]]), r"model.arrays.A must be a rectangular array"),
        (_set("fields", [1, 2]), r"fields must be a JSON object, got \[1, 2\]"),
    ],
)
def test_numeric_fields_must_be_finite_json_numbers_in_range(files, tmp_path, edit, needle):
    path = _edited(files, tmp_path, edit)
    with pytest.raises(ValueError, match=needle):
        read_controller(path)


def test_simulate_refuses_a_string_dt_with_exit_2(files, tmp_path, capsys):
    path = _edited(files, tmp_path, _set("dt", "0.0005"))
    assert _cli(["simulate", "--controller", path, "--out", tmp_path / "out"]) == 2
    assert "dt must be a JSON number in (0, 1] s, got '0.0005' (a string)" in capsys.readouterr().err


# --- defect 3: gains (and law) agree with fields, what jaxflex runs ---------------------------


@pytest.mark.parametrize(
    "structure, key, index, factor",
    [
        ("collocated", "lam", 0, 1.5),
        ("collocated", "eps", 0, 1 + 1e-9),
        ("decoupled", "k", 2, 0.5),
        ("decoupled", "lam", 1, -1.0),
    ],
)
def test_gains_that_disagree_with_fields_are_refused(files, tmp_path, structure, key, index, factor):
    def edit(record):
        record["gains"][key][index] *= factor

    path = _edited(files, tmp_path, edit, structure)
    with pytest.raises(ValueError, match=rf"gains.{key}\[{index}\] = .* disagrees with fields.gains.{key}\[{index}\]"):
        read_controller(path)


def test_gains_within_the_tolerance_or_absent_are_accepted(files, tmp_path):
    def nudge(record):
        record["gains"]["lam"][0] *= 1 + 1e-14

    read_controller(_edited(files, tmp_path, nudge))
    read_controller(_edited(files, tmp_path, _set("gains", None)))


@pytest.mark.parametrize(
    "edit, needle",
    [
        (_set("gains", "lam", [1.0, 2.0]), r"gains.lam has shape \(2,\) but fields.gains.lam, .* has \(1,\)"),
        (lambda r: r["gains"].pop("eps"), r"gains lacks 'eps'"),
        (_set("gains", "lambda", [1.0]), r"gains has unknown key 'lambda'"),
        (_set("gains", [1.0]), r"gains must be a JSON object with lam, k and eps"),
    ],
)
def test_malformed_gains_are_refused(files, tmp_path, edit, needle):
    with pytest.raises(ValueError, match=needle):
        read_controller(_edited(files, tmp_path, edit))


def test_gains_for_a_structure_without_them_are_refused(files, tmp_path):
    path = _edited(files, tmp_path, _set("gains", {"lam": [1.0], "k": [1.0], "eps": [1.0]}), "lqr")
    with pytest.raises(ValueError, match=r"gains must be null for the lqr structure"):
        read_controller(path)


@pytest.mark.parametrize(
    "structure, edit, needle",
    [
        ("collocated", lambda r: r["law"]["F"][0].__setitem__(3, 0.07), r"law.F\[0\]\[3\] = 0.07 disagrees"),
        ("collocated", lambda r: r["law"]["G"][1].__setitem__(0, 1e-3), r"law.G\[1\]\[0\] = 0.001 disagrees"),
        ("lqr", lambda r: r["law"].__setitem__("length_m", 1.2), r"law.length_m = 1.2 disagrees"),
        ("lqr", lambda r: r["law"]["K"][0].__setitem__(0, r["law"]["K"][0][0] * 2), r"law.K\[0\]\[0\] = .* disagrees"),
        ("lqr", lambda r: r["law"].pop("feedforward"), r"law lacks 'feedforward'"),
    ],
)
def test_a_law_that_disagrees_with_fields_is_refused(files, tmp_path, structure, edit, needle):
    with pytest.raises(ValueError, match=needle):
        read_controller(_edited(files, tmp_path, edit, structure))


def test_simulate_refuses_disagreeing_gains_with_exit_2(files, tmp_path, capsys):
    path = _edited(files, tmp_path, _set("gains", "lam", [7.0]))
    assert _cli(["simulate", "--controller", path, "--out", tmp_path / "out"]) == 2
    err = capsys.readouterr().err
    assert "gains.lam[0] = 7.0 disagrees with fields.gains.lam[0]" in err and "1e-12" in err


# --- defect 4: simulate --t-final inf --------------------------------------------------------


@pytest.mark.parametrize("value", ["inf", "-inf", "1e400", "nan", "0", "-1", "1e6", "0.50001"])
def test_simulate_refuses_a_bad_t_final_with_exit_2(files, tmp_path, capsys, value):
    path, _ = files["collocated"]
    out = tmp_path / "out"
    assert _cli(["simulate", "--controller", path, "--out", out, f"--t-final={value}"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "OverflowError" not in err
    assert T_FINAL in err
    assert not out.exists()


def test_simulate_refuses_a_horizon_whose_trajectory_would_not_fit_in_memory(files, tmp_path, capsys, monkeypatch):
    # 8 GiB free: a 1e5 s run at the file's dt stores 2e8 samples (~30 GiB with its working copies).
    from tuning import memory

    monkeypatch.setattr(memory, "available_bytes", lambda: 8 * 2**30)
    out = tmp_path / "sim"
    argv = ["simulate", "--controller", files["collocated"][0], "--out", out, "--t-final", "1e5"]
    assert _cli(argv) == 2
    err = capsys.readouterr().err
    assert "more than half of this machine's 8 GiB: give --t-final <=" in err and "Traceback" not in err
    assert not out.exists()
