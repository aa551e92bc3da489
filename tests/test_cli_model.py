"""`jaxflex model`: the default preset's frequencies, matrices and decoupling gains."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import jaxflex as jf
from jaxflex import _compile_cache, cli
from tuning.argtypes import non_negative_int, positive_int


def test_model_json_matches_the_api(capsys):
    assert cli.main(["model", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    model = jf.build_model(jf.LinkParams.paper())
    dec = jf.decouple(model)
    np.testing.assert_allclose(report["omega_rad_s"], np.asarray(model.omega), rtol=1e-12)
    for key, value in (("M", model.M), ("K", model.K), ("Kp", model.Kp), ("H", model.H), ("f", model.f)):
        np.testing.assert_allclose(report[key], np.asarray(value), rtol=1e-12)
    np.testing.assert_allclose(report["F"], np.asarray(dec.F), rtol=1e-12)
    np.testing.assert_allclose(report["G"], np.asarray(dec.G), rtol=1e-12)
    assert report["relative_degree"] == [1, 1, 1]


def test_model_table_and_options(capsys):
    assert cli.main(["model", "--n-modes", "3", "--diagonal-pzt-stiffness"]) == 0
    out = capsys.readouterr().out
    assert "mode 3: omega =" in out and "relative degrees: [1, 1, 1, 1]" in out


def test_console_script_reports_bad_input_with_exit_code_2():
    proc = subprocess.run(
        [sys.executable, "-m", "jaxflex.cli", "model", "--n-elements", "2"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert "--n-elements must lie in [4, 400] for 2 modes, got 2" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_count_options_refuse_bad_values_with_the_range(capsys):
    assert positive_int("3") == 3 and non_negative_int("0") == 0
    for argv, message in (
        (["montecarlo", "--samples", "0"], "argument --samples: must be >= 1, got 0"),
        (["robust-memory", "--plants", "x"], "argument --plants: expected an integer >= 1, got 'x'"),
        (["tune", "--iterations", "-1"], "argument --iterations: must be >= 0, got -1"),
    ):
        with pytest.raises(SystemExit) as exc:
            cli.main(argv)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


def test_every_command_refuses_an_output_path_that_cannot_be_a_folder(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for argv, message in (
        (["tune", "--out", str(afile)], f"--out {afile} exists and is not a folder"),
        (["montecarlo", "--out", str(afile / "sub")], f"--out {afile / 'sub'}: {afile} is not a folder"),
        (["compare", "--out", str(afile)], "exists and is not a folder"),
    ):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
    assert afile.read_text() == "x"


def test_the_output_folder_check_leaves_nothing_behind(tmp_path):
    assert jf.io.check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert list(tmp_path.iterdir()) == []


def test_an_output_folder_where_no_folder_can_be_made_is_refused_before_the_run(capsys):
    # /proc grants root every permission bit, yet nothing can be created there: the check tries.
    proc = pathlib.Path("/proc")
    if not proc.is_dir() or not os.access(proc, os.W_OK | os.X_OK):
        pytest.skip("needs a /proc whose permission bits allow writing (Linux, as root)")
    target = proc / "jaxflex-out"
    assert cli.main(["tune", "--out", str(target), "--iterations", "1"]) == 2
    err = capsys.readouterr().err
    assert f"--out {target}: cannot create a folder in /proc" in err and "Traceback" not in err


def test_written_files_get_the_umask_mode_not_0600(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        jf.io.atomic_write_json(tmp_path / "a.json", {"x": 1})
        assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
        os.umask(0o077)
        jf.io.atomic_write_text(tmp_path / "b.txt", "y")
        assert (tmp_path / "b.txt").stat().st_mode & 0o777 == 0o600
    finally:
        os.umask(old)


def test_the_cache_folder_is_pruned_oldest_first_to_its_bound(tmp_path, monkeypatch):
    for i, size in enumerate((400, 300, 200, 100)):  # written in this order: 0 oldest
        path = tmp_path / f"p{i}"
        path.write_bytes(b"x" * size)
        os.utime(path, (1e9 + i, 1e9 + i))
    assert _compile_cache.prune(tmp_path, 1000) == []
    assert _compile_cache.prune(tmp_path, 350) == [tmp_path / "p0", tmp_path / "p1"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p2", "p3"]
    assert _compile_cache.prune(tmp_path, 0) == [tmp_path / "p2", tmp_path / "p3"]
    # Used longest ago goes first: a program written early but loaded since (its access time) stays.
    for i, (atime, mtime) in enumerate(((5e9, 1e9), (2e9, 2e9), (1e9, 3e9))):
        path = tmp_path / f"q{i}"
        path.write_bytes(b"x" * 100)
        os.utime(path, (atime, mtime))
    assert _compile_cache.prune(tmp_path, 100) == [tmp_path / "q1", tmp_path / "q2"]
    assert [p.name for p in tmp_path.iterdir()] == ["q0"]
    (tmp_path / "q0").unlink()
    assert _compile_cache.max_bytes({}) == _compile_cache.MAX_BYTES
    assert _compile_cache.max_bytes({"JAXFLEX_CACHE_MAX_MB": "1.5"}) == 3 * 2**19
    for bad in ("-1", "nan", "lots"):
        with pytest.raises(ValueError, match=f"JAXFLEX_CACHE_MAX_MB must be a size in MiB >= 0, got '{bad}'"):
            _compile_cache.max_bytes({"JAXFLEX_CACHE_MAX_MB": bad})
    # From the program: one line, exit 2, before any computation.
    monkeypatch.setenv("JAXFLEX_CACHE_MAX_MB", "lots")
    monkeypatch.setenv("JAXFLEX_CACHE_DIR", str(tmp_path / "c"))
    proc = subprocess.run(
        [sys.executable, "-m", "jaxflex.cli", "model"], capture_output=True, text=True, env=dict(os.environ)
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip() == "jaxflex model: error: JAXFLEX_CACHE_MAX_MB must be a size in MiB >= 0, got 'lots'"


def _model_json(env_changes):
    env = {k: v for k, v in os.environ.items() if k not in ("JAXFLEX_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR")}
    env.update(env_changes)
    proc = subprocess.run(
        [sys.executable, "-m", "jaxflex.cli", "model", "--json"], capture_output=True, text=True, env=env
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_commands_keep_compiled_programs_in_the_cache_folder(tmp_path):
    # The default folder is under XDG_CACHE_HOME; a second run loads the model build's program
    # from it and prints the same numbers; JAXFLEX_CACHE_DIR="" keeps the cache off.
    xdg = tmp_path / "xdg"
    first = _model_json({"XDG_CACHE_HOME": str(xdg)})
    folder = xdg / "jaxflex" / "xla"
    entries = sorted(p.name for p in folder.iterdir())
    assert entries, "no compiled program was written"
    assert _model_json({"XDG_CACHE_HOME": str(xdg)}) == first
    # Every program is stored, so the second run finds all of its programs under the same keys and
    # writes none.
    assert _compile_cache.MIN_COMPILE_S == 0.0
    assert entries == sorted(p.name for p in folder.iterdir())
    entries = sorted(p.name for p in folder.iterdir())
    # Over its bound the folder loses the programs used longest ago, at the next command's start.
    size = sum(p.stat().st_size for p in folder.iterdir())
    junk = folder / "old-program"
    junk.write_bytes(b"0" * 2**20)
    os.utime(junk, (1e9, 1e9))
    limit_mb = (size + 1000) / 2**20
    assert _model_json({"XDG_CACHE_HOME": str(xdg), "JAXFLEX_CACHE_MAX_MB": f"{limit_mb:.6f}"}) == first
    assert not junk.exists() and set(entries) <= {p.name for p in folder.iterdir()}
    off = tmp_path / "off"
    assert _model_json({"XDG_CACHE_HOME": str(off), "JAXFLEX_CACHE_DIR": ""}) == first
    assert not off.exists()
    # The folder resolution itself; a folder JAX was given wins, one that cannot be made is skipped.
    assert _compile_cache.cache_dir({"JAXFLEX_CACHE_DIR": str(tmp_path / "c")}) == tmp_path / "c"
    assert _compile_cache.cache_dir({"JAXFLEX_CACHE_DIR": " "}) is None
    assert _compile_cache.cache_dir({"XDG_CACHE_HOME": "/x"}) == pathlib.Path("/x/jaxflex/xla")
    assert _compile_cache.enable({"JAX_COMPILATION_CACHE_DIR": "/given"}) == "/given"
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert _compile_cache.enable({"JAXFLEX_CACHE_DIR": str(blocker / "xla")}) is None
