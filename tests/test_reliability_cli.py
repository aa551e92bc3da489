"""The command line never reports a silent wrong result, a raw exception or a crash (issue 14):
float32 models are right, Ctrl-C exits 130, ignored or misleading settings are refused, and every
message names the option, the file or the key and what to do."""

import json
import math
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from _cli import run_cli, subprocess_env

import jaxflex as jf
from jaxflex.cli import main

REPO = pathlib.Path(__file__).resolve().parents[1]
# A step: a slew must end within its horizon, and a 50 ms horizon keeps these runs tiny.
TINY = "[problem]\nreference = 'step'\nt_final = 0.05\ndt = 5e-4\n[tuner]\niterations = 1\n"


@pytest.fixture()
def tiny(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


# --- precision: a float32 model is right (x64 off) ---------------------------------------------


def test_the_model_is_right_with_x64_off():
    # Before: omega_1 = 88.79 rad/s (+4.6 %) with no warning: the FEM's float32 eigenproblem
    # drowned in the round-off of a Cholesky factor of K (spanning ~10 orders of magnitude).
    out = subprocess.run(
        [sys.executable, "-m", "jaxflex.cli", "model", "--json"],
        env=subprocess_env(JAXFLEX_ENABLE_X64="0"), capture_output=True, text=True, timeout=240, check=True,
    ).stdout  # fmt: skip
    report = json.loads(out)
    reference = jf.build_model(jf.LinkParams.paper())
    dec = jf.decouple(reference)
    np.testing.assert_allclose(report["omega_rad_s"], np.asarray(reference.omega), rtol=2e-6)
    for key, value in (("M", reference.M), ("K", reference.K), ("f", reference.f), ("G", dec.G), ("F", dec.F)):
        value = np.asarray(value)
        assert np.abs(np.asarray(report[key]) - value).max() < 1e-3 * np.abs(value).max(), key


# --- interrupts: exit 130, checkpoint kept ------------------------------------------------------


# `python -m jaxflex.cli` with Python's own SIGINT handler (KeyboardInterrupt) installed first: a suite
# started in the background of a non-interactive shell passes SIGINT on ignored, and Python then installs
# none. (A preexec_fn would run Python in a forked child of this multithreaded, JAX-loaded process.)
CLI_WITH_SIGINT = (
    "import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "runpy.run_module('jaxflex.cli', run_name='__main__', alter_sys=True)"
)


def test_ctrl_c_while_the_first_step_compiles_exits_130_and_keeps_the_checkpoint(tmp_path):
    # Before: "interrupted", then a segfault (exit 139) in most tries: the interpreter tore
    # itself down under XLA's still-running compilation thread.
    cfg = tmp_path / "long.toml"
    # Iterations enough that the run is still going whenever the signal lands (the 50 of a faster
    # build finished before a signal at 5 s).
    cfg.write_text("[problem]\nt_final = 10.0\ndt = 5e-4\n[tuner]\niterations = 100000\n")
    delays = (10.0, 14.0)  # after the header line: in the first step's compilation or the steps after it
    procs = []
    for i, _ in enumerate(delays):
        out = tmp_path / f"run{i}"
        argv = [sys.executable, "-c", CLI_WITH_SIGINT, "tune", "--config", cfg, "--out", out, "--quiet"]
        procs.append(
            subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=subprocess_env())
        )
    started = []
    for p in procs:
        assert p.stdout.readline().startswith("jaxflex tune:")  # printed just before tuning starts
        started.append(time.monotonic())
    for p, t0, delay in sorted(zip(procs, started, delays), key=lambda x: x[1] + x[2]):
        time.sleep(max(0.0, t0 + delay - time.monotonic()))
        p.send_signal(signal.SIGINT)
    for i, p in enumerate(procs):
        _, err = p.communicate(timeout=120)
        assert p.returncode == 130, (p.returncode, err[-2000:])
        assert err.rstrip().endswith("jaxflex tune: interrupted")
        ckpt = json.loads((tmp_path / f"run{i}" / "checkpoint.json").read_text())
        assert ckpt["format"] == "jaxflex-tune-checkpoint/2"


# --- settings that were ignored or misleading ---------------------------------------------------


def test_sweep_refuses_a_tune_of_another_horizon(capsys, tmp_path, tiny):
    tuned = tmp_path / "tuned"
    tuned.mkdir()
    gains = {"lam": [1.0, 10.0, 10.0], "k": [0.01, 0.1, 0.01], "eps": [1e-5, 1e-4, 1e-5]}
    (tuned / "summary.json").write_text(json.dumps({"t_final": 10.0, "dt": 1e-3, "tuned": {"gains": gains}}))
    (tuned / "history.json").write_text(json.dumps({"history": []}))
    rc, _, err = run_cli(capsys, ["sweep", "--config", tiny, "--out", tmp_path / "out", "--tuned", tuned,
                               "--x", "lam_theta:0.05:3:2", "--y", "k_theta:0.002:0.05:2", "--quiet"])  # fmt: skip
    assert rc == 2
    assert "was tuned with a horizon of 10 s and the sweep's is 0.05 s" in err
    assert "problem.t_final = 10" in err and not (tmp_path / "out" / "comparison.json").exists()
    # A tune of another job (the main job's collocated SMC on a quintic slew) is named before the sweep runs;
    # so is a summary without tuned gains.
    for summary, message in (
        ({"structure": "collocated", "reference": "quintic"}, "tuned the collocated controller on a quintic"),
        ({"tuned": {}}, "summary.json holds no tuned SMC gains"),
    ):
        job = {"t_final": 0.05, "dt": 5e-4, "structure": "decoupled", "reference": "step", "tuned": {"gains": gains}}
        (tuned / "summary.json").write_text(json.dumps({**job, **summary}))
        argv = ["sweep", "--config", tiny, "--out", tmp_path / "out", "--tuned", tuned, *SWEEP_GRID]
        rc, out, err = run_cli(capsys, argv)
        assert rc == 2 and message in err, err
        assert "closed-loop simulations" not in out and not (tmp_path / "out" / "comparison.json").exists()


def test_sweep_with_a_baseline_needs_a_seed(capsys, tmp_path, tiny):
    rc, _, err = run_cli(capsys, ["sweep", "--config", tiny, "--out", tmp_path / "out", "--baseline", "cmaes",
                               "--seeds", "0", "--x", "lam_theta:0.05:3:2", "--y", "k_theta:0.002:0.05:2"])  # fmt: skip
    assert rc == 2 and "jaxflex sweep: error: --seeds must be >= 1 with --baseline cmaes" in err


def test_bench_refuses_zero_cpu_devices(capsys, tmp_path):
    rc, _, err = run_cli(capsys, ["bench", "--cpu-devices", "0", "--out", tmp_path / "b"])
    assert rc == 2 and "argument --cpu-devices: must be >= 1, got 0" in err


# --- messages that name the cause ---------------------------------------------------------------


def test_montecarlo_dt_is_judged_by_rk4_and_named(capsys, tmp_path):
    # Before: "problem.eps_rate must lie in (0, 695]" for --dt 0.002 (no such option; the paper's
    # gains are stable at 2 ms). Now 2 ms runs, and a step RK4 cannot take names --dt and the limit.
    rc, _, err = run_cli(capsys, ["montecarlo", "--dt", "0.004", "--out", tmp_path / "a", "--samples", "2",
                               "--t-final", "0.04", "--no-progress"])  # fmt: skip
    assert rc == 2
    assert "montecarlo: error: --dt = 0.004 s is too large: beyond RK4's stability limit with these gains" in err
    assert "the largest allowed is 0.00278 s" in err and "eps_rate" not in err
    rc, _out, err = run_cli(capsys, ["montecarlo", "--dt", "0.002", "--out", tmp_path / "b", "--samples", "2",
                                 "--t-final", "0.04", "--no-progress"])  # fmt: skip
    assert rc == 0, err
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["dt"] == 0.002


def test_reproduce_advises_a_dt_that_every_scenario_takes(capsys, tmp_path):
    # Before: "Use dt <= 0.005224 s" (the first scenario's limit), which a later scenario refused.
    rc, _, err = run_cli(capsys, ["reproduce", "--dt", "0.01", "--t-final", "0.5", "--out", tmp_path / "r"])
    assert rc == 2 and "in 11 of the 12 scenarios" in err
    advised = float(err.split("use dt = ")[1].split(" s")[0])
    assert advised == 0.0025 and "dt must stay <= 0.00278 s in every scenario" in err
    model = jf.build_model(jf.LinkParams.paper())
    from jaxflex import reproduce as rp

    for scenario in rp.paper_scenarios():
        jf.check_step_size(model, rp.controller(model, scenario), advised)  # every scenario takes it
    assert math.isclose(0.5 / advised, round(0.5 / advised))
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["montecarlo", "--seed", "9223372036854775808", "--out", "OUT"],
        ["montecarlo", "--seed", "-1", "--out", "OUT"],
        ["tune", "--robust", "2", "--seed", "9223372036854775808", "--out", "OUT"],
        ["tune", "--robust", "2", "--holdout-seed", "18446744073709551616", "--out", "OUT"],
    ],
)
def test_seeds_beyond_what_jax_takes_are_refused_by_argparse(capsys, tmp_path, argv):
    # Before: an OverflowError inside jax.random.key, after the model was built.
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    rc, _, err = run_cli(capsys, argv)
    option = next(a for a in argv if a.endswith("seed"))
    assert rc == 2 and f"argument {option}: must be from 0 to 9223372036854775807, got" in err


def test_the_largest_seed_needs_an_explicit_holdout_seed(capsys, tmp_path):
    rc, _, err = run_cli(capsys, ["tune", "--robust", "2", "--seed", str(2**63 - 1), "--out", tmp_path / "o"])
    assert rc == 2 and "leaves no default --holdout-seed (seed + 1): give --holdout-seed" in err


def test_seed_zero_to_the_largest_runs(capsys, tmp_path):
    rc, _, err = run_cli(capsys, ["montecarlo", "--seed", str(2**63 - 1), "--out", tmp_path / "m", "--samples", "2",
                               "--t-final", "0.04", "--no-progress"])  # fmt: skip
    assert rc == 0, err


@pytest.fixture(scope="module")
def tune_dir(tmp_path_factory):
    """A finished tiny tune (1 iteration, 50 ms): its checkpoint is a real one."""
    root = tmp_path_factory.mktemp("tune")
    (root / "tiny.toml").write_text(TINY)
    assert main(["tune", "--config", str(root / "tiny.toml"), "--out", str(root / "out"), "--quiet"]) == 0
    return root


def _damaged(text: str):
    good = json.loads(text)
    fields = dict(good)
    del fields["opt_state"]
    bad_theta = {**good, "theta": {**good["theta"], "shape": [7], "data": [0.0] * 7}}
    return {
        "format only": (json.dumps({"format": good["format"]}), r"damaged .* \(key 'fingerprint' missing\)"),
        "a list": ("[]", r"is not a jaxflex tune checkpoint \(a JSON list, expected format"),
        "truncated": (text[: len(text) // 2], r"is not a jaxflex tune checkpoint \(unreadable or truncated: Expecting"),
        "not UTF-8": ('{"format": "\xff"}'.encode("latin-1"), r"unreadable or truncated: 'utf-8' codec"),
        "no opt_state": (json.dumps(fields), r"damaged .* \(key 'opt_state' missing\)"),
        "wrong theta": (json.dumps(bad_theta), r"damaged .* \(theta has shape \(7,\), this search space"),
    }


@pytest.mark.parametrize("case", ["format only", "a list", "truncated", "not UTF-8", "no opt_state", "wrong theta"])
def test_a_damaged_checkpoint_is_named_with_the_fix(capsys, tune_dir, tmp_path, case):
    # Before: KeyError 'fingerprint', AttributeError ('list' has no 'get'), "Expecting value: line 152
    # column 8", none naming the file.
    out = tmp_path / "out"
    out.mkdir()
    text, message = _damaged((tune_dir / "out" / "checkpoint.json").read_text())[case]
    path = out / "checkpoint.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    rc, _, err = run_cli(capsys, ["tune", "--config", tune_dir / "tiny.toml", "--out", out, "--resume", "--quiet"])
    assert rc == 2, err
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"jaxflex tune: error: {path} ") and "Traceback" not in err
    assert line.endswith("delete it, or start afresh with --overwrite (tuning.tune: overwrite=True)")
    import re

    assert re.search(message, line), line


def test_the_intact_checkpoint_still_resumes(capsys, tune_dir, tmp_path):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(tune_dir / "out", out)
    rc, _, err = run_cli(capsys, ["tune", "--config", tune_dir / "tiny.toml", "--out", out, "--resume", "--quiet"])
    assert rc == 0, err


def test_tune_eps_on_a_slew_job_says_it_changes_nothing(capsys, tune_dir, tmp_path):
    # The slew structures' spaces tune k/eps already; the flag (for the paper's job) was accepted silently.
    out = tmp_path / "out"
    rc, text, err = run_cli(capsys, ["tune", "--config", tune_dir / "tiny.toml", "--out", out, "--quiet", "--tune-eps"])
    assert rc == 0, err
    assert "note: --tune-eps changes nothing here: the collocated controller's space on a step reference" in text
    tuned = json.loads((out / "summary.json").read_text())["tuned"]
    assert tuned == json.loads((tune_dir / "out" / "summary.json").read_text())["tuned"]
    # The LQR has no switching rate at all.
    rc, text, err = run_cli(capsys, ["tune", "--config", tune_dir / "tiny.toml", "--out", tmp_path / "lqr", "--quiet",
                                  "--tune-eps", "--controller", "lqr"])  # fmt: skip
    assert rc == 0, err
    assert "note: --tune-eps changes nothing here: the lqr controller's space has no switching rate" in text


def test_tune_names_the_parameters_that_end_on_a_bound(capsys, tmp_path):
    # A search space bound that stops the search is named on screen and in summary.json: the paper
    # job's lambda starts on a tuner.lam_max of 0.5 and its gradient pushes every channel against it,
    # so the tuned point (the best of the run) has each lambda on the bound.
    cfg = tmp_path / "bounded.toml"
    cfg.write_text("[problem]\ncontroller = 'decoupled'\nreference = 'step'\nt_final = 0.05\ndt = 1e-3\n"
                   "[tuner]\niterations = 2\nlam_max = 0.5\n[initial]\nlam = [0.5, 0.5, 0.5]\n")  # fmt: skip
    rc, text, err = run_cli(capsys, ["tune", "--config", cfg, "--out", tmp_path / "o", "--quiet"])
    assert rc == 0, err
    at = json.loads((tmp_path / "o" / "summary.json").read_text())["at_bounds"]
    upper = [e for e in at if e["side"] == "upper"]
    assert [e["name"] for e in upper] == ["log_lam_theta", "log_lam_a1", "log_lam_a2"]
    for e in upper:
        assert e["natural"] == [pytest.approx(0.5, rel=1e-3), pytest.approx(0.5, rel=1e-14)]
        name = e["name"].removeprefix("log_")
        line = f"note: the tuned {name} = 0.5 ({e['name']} = -0.6931) is at its upper bound 0.5 (tuner.lam_max)"
        assert line in text
    assert text.count("note: the tuned") == len(at)


@pytest.mark.parametrize("command", ["tune", "sweep", "montecarlo"])
def test_a_config_that_is_not_utf8_is_named(capsys, tmp_path, command):
    cfg = tmp_path / "latin1.toml"
    cfg.write_bytes("# r\xe9glage\n[problem]\nt_final = 0.05\n".encode("latin-1"))
    rc, _, err = run_cli(capsys, [command, "--config", cfg, "--out", tmp_path / "out"])
    assert rc == 2 and "Traceback" not in err
    assert f"config {cfg} is not UTF-8 text (byte 0xe9 at offset 3)" in err


def test_a_gains_file_that_is_not_utf8_is_named(capsys, tmp_path):
    gains = tmp_path / "gains.json"
    gains.write_bytes('{"lam": [1, 1, 1], "note": "r\xe9glage"}'.encode("latin-1"))
    rc, _, err = run_cli(capsys, ["montecarlo", "--gains", gains, "--out", tmp_path / "out", "--samples", "2"])
    assert rc == 2 and f"--gains: {str(gains)!r} is not UTF-8 text (byte 0xe9" in err


def test_integer_options_say_what_they_expected(capsys, tmp_path):
    rc, _, err = run_cli(capsys, ["montecarlo", "--samples", "abc", "--out", tmp_path / "o"])
    assert rc == 2 and "argument --samples: expected an integer >= 1, got 'abc'" in err
    assert "_positive_int" not in err and "invalid" not in err


# --- property: every command ends with exit 0 or with exit 2 and a message naming the cause -----

from hypothesis import HealthCheck, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

# Values that no numeric option takes, and what a count takes that a float does not.
BAD = ["-1", "-0.5", "nan", "inf", "-inf", "1e400", "abc", "", "1,5", "0x10", "true"]
BAD_COUNT = [*BAD, "0", "1.5", "1e3", "-9223372036854775809"]
BAD_FLOAT = BAD  # for options >= 0; those > 0 also refuse "0", and a step "1e-300" (2e298 steps)
BAD_STEP = [*BAD, "0", "1e-300"]
# Per command: the base arguments of a tiny run and its options, each with values it refuses
# and valid values that keep the run tiny (the same shapes, so nothing new to compile).
MC_BASE = ["--samples", "2", "--t-final", "0.04", "--no-progress"]
SWEEP_GRID = ["--x", "lam_theta:0.05:3:2", "--y", "k_theta:0.002:0.05:2", "--quiet"]
OPTIONS = {
    "model": (
        [],
        {
            "--n-elements": ([*BAD_COUNT, "3", "401", "9223372036854775808"], ["40"]),
            "--n-modes": ([*BAD_COUNT, "5"], ["2"]),
        },
    ),
    "tune": (
        ["--config", "TINY", "--quiet"],
        {
            "--iterations": ([*BAD_COUNT[:-4], "1.5", "-3", "0"], ["1"]),  # 0: no step and nothing to resume
            "--robust": (BAD_COUNT, []),
            "--seed": ([*BAD_COUNT[:-4], "9223372036854775808", "-2"], ["3"]),  # without --robust: refused
            "--holdout-seed": (BAD_COUNT, ["5"]),  # without --robust: refused
            "--cvar-alpha": ([*BAD_FLOAT, "1", "0.5"], []),
            "--chunk-size": (BAD_COUNT, ["2"]),  # without --robust: refused
            "--scale": (BAD_FLOAT, ["1"]),  # without --robust: refused
            "--optimizer": (["sgd", "", "ADAM"], []),
        },
    ),
    "sweep": (
        ["--config", "TINY", *SWEEP_GRID],
        {
            "--x": (
                [
                    "lam_theta:0:3:2",
                    "lam_theta:3:1:2",
                    "bogus:1:2:2",
                    "lam_theta:1:2:1",
                    "lam_theta:1:2:x",
                    "lam_theta:nan:2:2",
                    "lam_theta:1:inf:2",
                    "lam_theta:1:2:2:log",
                    "lam_theta",
                ],
                [],
            ),
            "--seeds": ([*BAD_COUNT[:-4], "1.5"], []),
            "--chunk": (BAD_COUNT, ["32"]),
            "--baseline-budget": (["abc", "1.5", ""], ["5"]),
        },
    ),
    "montecarlo": (
        MC_BASE,
        {
            "--samples": (BAD_COUNT, []),
            "--seed": ([*BAD_COUNT[:-4], "9223372036854775808", "-2"], ["7"]),
            "--t-final": ([*BAD_STEP, "0.0415", "1e5"], []),
            "--dt": ([*BAD_STEP, "0.003", "0.0015", "2"], []),
            "--batch-size": (BAD_COUNT, []),
            "--tip-deflection-mm": (BAD_FLOAT, ["0.1"]),
            "--disturbance-nm": (BAD_FLOAT, ["0"]),
            "--max-modal-tip-mm": ([*BAD_FLOAT, "0"], []),
            "--tip-tol-mm": (BAD_FLOAT, []),
            "--settle-time": ([*BAD_FLOAT, "0", "100"], []),
            "--scale": (BAD_FLOAT, []),
            "--patch-shift-mm": (BAD_FLOAT, []),
            "--spread": (["E", "E=", "E=-1", "E=nan", "bogus=0.1", "=0.1", "E=abc", "E=inf"], []),
            "--noise-std": ([*BAD_FLOAT, "1 2"], []),
            "--screen": (BAD_COUNT, []),
            "--host-devices": (BAD_COUNT, []),
        },
    ),
    "reproduce": ([], {"--dt": ([*BAD_STEP, "0.01", "1"], []), "--t-final": ([*BAD_STEP, "1e-5"], [])}),
    "simulate": ([], {"--controller": (["missing.json"], [])}),
    "compare": (
        [],
        {
            "--rows": (["bogus", "decoupled:bogus", ":", ","], []),
            "--samples": (BAD_COUNT, []),
            "--iterations": (BAD_COUNT[:-4], []),
        },
    ),
    "bench": ([], {"--cpu-devices": (BAD_COUNT, []), "--rows": (["bogus", ","], [])}),
}
COMMANDS = sorted(OPTIONS)
REFUSED_ALONE = ("--seed", "--holdout-seed", "--chunk-size", "--scale")  # tune: only with --robust N
# What a message may call an option instead of its --name (a config key, a function argument).
ALIASES = {"--t-final": ("t_final",), "--dt": ("dt",), "--rows": ("rows", "row")}


def _cli_case(draw, command):
    base, options = OPTIONS[command]
    option = draw(st.sampled_from(sorted(options)))
    bad, good = options[option]
    valid = bool(good) and draw(st.integers(0, 4)) == 0 and option not in REFUSED_ALONE  # mostly invalid
    value = draw(st.sampled_from(good if valid else bad))
    return base, option, value, valid


# Config values: [problem] and [tuner] keys with values they refuse, an unknown key, a wrong type.
CONFIG_KEYS = {
    "problem.t_final": ["-1.0", "0.0", "nan", "inf", "1e6", '"0.05"', "[0.05]", "true", "0.0505"],
    "problem.dt": ["-1e-3", "0.0", "nan", "inf", "2.0", '"1e-3"', "[1e-3]", "0.007"],
    "tuner.iterations": ["-1", "1.5", '"1"', "nan", "true", "[1]"],
    "tuner.learning_rate": ["-0.1", "0.0", "nan", "inf", '"0.1"'],
    "problem.bogus_key": ["1.0"],
    "tuner.bogus_key": ["1"],
    "bogus_table.key": ["1"],
    "limits.u_limit": ["[-1.0, 200.0, 200.0]", "[10.0, nan, 200.0]", "[10.0]", "-inf", '"10"'],
}


@st.composite
def config_cases(draw):
    key = draw(st.sampled_from(sorted(CONFIG_KEYS)))
    value = draw(st.sampled_from(CONFIG_KEYS[key]))
    command = draw(st.sampled_from(["tune", "sweep"]))
    return command, key, value


def _check_outcome(rc, out, err, names, what):
    assert "Traceback" not in err and "Traceback" not in out, (what, err[-3000:])
    assert rc in (0, 2), (what, rc, err[-3000:])
    if rc == 2:
        line = [ln for ln in err.strip().splitlines() if ln.strip()][-1]
        assert ": error: " in line, (what, line)
        assert any(n in line for n in names), (what, line)
    else:
        # A run that ends well never reports a NaN as a number.
        for word in out.replace("(", " ").replace(")", " ").replace(",", " ").split():
            assert word.lower() not in ("nan", "-nan"), (what, out[-2000:])


@pytest.mark.parametrize("command", COMMANDS)
@settings(max_examples=10, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_every_command_ends_with_exit_0_or_a_message_naming_the_option(capsys, tmp_path_factory, command, data):
    base, option, value, valid = _cli_case(data.draw, command)
    tmp = tmp_path_factory.mktemp("case")
    (tmp / "tiny.toml").write_text(TINY)
    argv = [command, *[str(tmp / "tiny.toml") if a == "TINY" else a for a in base]]
    if command != "model":
        argv += ["--out", str(tmp / "out")]
    argv += [f"{option}={value}"] if value.startswith("-") or value == "" else [option, *value.split()]
    rc, out, err = run_cli(capsys, argv)
    _check_outcome(rc, out, err, (option, *ALIASES.get(option, ())), argv)
    if valid:
        assert rc == 0, (argv, err[-2000:])


@settings(max_examples=20, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
@given(case=config_cases())
def test_every_config_value_is_used_or_refused_by_name(capsys, tmp_path_factory, case):
    command, key, value = case
    tmp = tmp_path_factory.mktemp("cfg")
    table, name = key.split(".")
    lines = {"problem": ["reference = 'step'", "t_final = 0.05", "dt = 5e-4"], "tuner": ["iterations = 1"]}
    lines.setdefault(table, [])
    lines[table] = [ln for ln in lines[table] if not ln.startswith(f"{name} ")] + [f"{name} = {value}"]
    cfg = tmp / "cfg.toml"
    cfg.write_text("".join(f"[{t}]\n" + "\n".join(body) + "\n" for t, body in lines.items()))
    argv = [command, "--config", str(cfg), "--out", str(tmp / "out")]
    argv += SWEEP_GRID if command == "sweep" else ["--quiet"]
    rc, out, err = run_cli(capsys, argv)
    _check_outcome(rc, out, err, (key, name, f"[{table}]"), (argv, cfg.read_text()))


# --- property: a hand-edited controller.json is run or refused by name, the same way by every command ---

_ARRAYS = [("model", "arrays", "B"), ("model", "arrays", "M"), ("model", "arrays", "omega"),
           ("model", "arrays", "phi_tip"), ("model", "omega_rad_s"), ("phi_tip",),
           ("implementation", "sensors", "C_y")]  # fmt: skip
_GAIN_ENTRIES = [("fields", "law.gains.lam"), ("fields", "law.gains.k"), ("fields", "law.gains.eps"),
                 ("gains", "lam"), ("gains", "k"), ("fields", "estimator.cutoff")]  # fmt: skip
_GAIN_VALUES = [float("nan"), -5.0, 0.0, [5.0, 5.0], "5.0", None, float("inf")]
_UNKNOWN_IN = [(), ("reference",), ("implementation",), ("model",), ("model", "arrays"), ("fields",), ("gains",),
               ("implementation", "sensors"), ("implementation", "estimator"), ("plant",), ("units",)]  # fmt: skip
_WRONG_TYPES = {
    "dt": ["5e-4", [5e-4], True, {}],
    "t_final": ["0.05", None, [0.05]],
    "saturate": ["false", 0, None],
    "u_limit_V": ["10", [10, 200], {"motor": 10}],
    "structure": [3, "Collocated", None],
    "reference": [[], "step", None],
    "implementation": ["sampled", None, []],
    "model": [[], None],
    "fields": [None, []],
    "plant": [[], "paper", 1],
}
_DUPLICATES = {"switching": "sign", "dt": 1e-3, "t_final": 0.1, "saturate": True, "structure": "partial",
               "u_limit_V": [5, 100, 100], "reference": {}}  # fmt: skip
_DELETABLE = [
    ("switching",), ("saturate",), ("implementation",), ("plant",), ("fields",), ("reference", "kind"),
    ("model", "n_modes"), ("model", "arrays", "B"), ("implementation", "period_s"), ("implementation", "sensors"),
    ("implementation", "sensors", "tachometer"), ("fields", "law.gains.k"), ("gains", "eps"), ("units", "u"),
    ("implementation", "estimator", "filter_a"), ("law", "G"),
]  # fmt: skip


def _node(record, keys):
    for k in keys:
        record = record[k]
    return record


@st.composite
def controller_edits(draw):
    """An edit of a controller.json, as (kind, where, value): see ``_edited_text``."""
    kind = draw(st.sampled_from(["array", "gain", "duplicate", "unknown", "switching", "type", "horizon", "delete"]))
    if kind == "array":
        where = (draw(st.sampled_from(_ARRAYS)), draw(st.integers(0, 10**6)))
        return kind, where, draw(st.sampled_from([2, -1, 1.001]))
    if kind == "gain":
        return kind, draw(st.sampled_from(_GAIN_ENTRIES)), draw(st.sampled_from(_GAIN_VALUES))
    if kind == "duplicate":
        return kind, draw(st.sampled_from(sorted(_DUPLICATES))), draw(st.booleans())
    if kind == "unknown":
        return kind, draw(st.sampled_from(_UNKNOWN_IN)), draw(st.sampled_from(["bogus_key", "switchng", "lamda"]))
    if kind == "switching":
        return kind, (), draw(st.sampled_from(["", False, None, 0, "TANH", "bogus", ["tanh"]]))
    if kind == "type":
        key = draw(st.sampled_from(sorted(_WRONG_TYPES)))
        return kind, key, draw(st.sampled_from(_WRONG_TYPES[key]))
    if kind == "horizon":
        return kind, (), draw(st.sampled_from([50.0, 0.2, 1e6]))
    return kind, draw(st.sampled_from(_DELETABLE)), None


#: The edits a controller.json may take (the drawn ones are all refused: one valid edit, given below, is run by
#: both commands, and each other switching function would compile both once more).
_VALID_EDITS = (("switching", (), "sign"),)


def _edited_text(record, case) -> tuple[str, tuple[str, ...]]:
    """The text of ``record`` with the edit ``case`` applied, and the names a refusal of it may give."""
    kind, where, value = case
    if kind == "array":  # one non-zero entry scaled by ``value``
        keys, pick = where
        node = _node(record, keys[:-1])
        flat = np.asarray(node[keys[-1]], dtype=float)
        nonzero = np.flatnonzero(flat)
        flat.flat[nonzero[pick % nonzero.size]] *= value
        node[keys[-1]] = flat.tolist()
        return json.dumps(record), (".".join(keys),)
    if kind == "gain":
        section, key = where
        if isinstance(value, float) and key != "estimator.cutoff":
            value = [value]
        record[section][key] = value
        return json.dumps(record), (key.split(".")[-1], f"{section}.{key}")
    if kind == "duplicate":  # the key named twice: first with the file's own value or another one
        first = record[where] if value else _DUPLICATES[where]
        return "{" + f"{json.dumps(where)}: {json.dumps(first)}, " + json.dumps(record)[1:], (where,)
    if kind == "unknown":
        _node(record, where)[value] = 1.0
        return json.dumps(record), (value,)
    if kind == "switching":
        record["switching"] = value
        return json.dumps(record), ("switching",)
    if kind == "type":
        record[where] = value
        return json.dumps(record), (where,)
    if kind == "horizon":  # a slew of ``value`` s on the file's horizon
        y = record["reference"]["y_final_m"]
        record["reference"] = {"kind": "quintic", "y_start_m": [0.0] * len(y), "y_final_m": y, "duration_s": value,
                               "t0_s": 0.0}  # fmt: skip
        return json.dumps(record), ("reference", "duration", "t_final", "horizon")
    del _node(record, where[:-1])[where[-1]]
    return json.dumps(record), (where[-1], ".".join(where))


@example(case=("array", (("model", "arrays", "B"), 0), 2))  # (issue 27: simulate ran it, montecarlo the plant)
@example(case=("horizon", (), 50.0))  # (issue 27: "passes the spec" with the joint at 6.7e-5 m of its slew)
@example(case=("switching", (), ""))
@example(case=("switching", (), "sign"))  # (a valid edit: both run it)
@settings(max_examples=14, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
@given(case=controller_edits())
def test_a_hand_edited_controller_json_runs_or_is_refused_by_name_alike(capsys, tune_dir, tmp_path_factory, case):
    # simulate and montecarlo read one file through one set of checks: they run it or refuse it together
    # (before, a doubled entry of model.arrays.B ran in simulate and was replaced by the plant in montecarlo).
    tmp = tmp_path_factory.mktemp("edited")
    text, names = _edited_text(json.loads((tune_dir / "out" / "controller.json").read_text()), case)
    path = tmp / "controller.json"
    path.write_text(text)
    codes = {}
    for command, extra in (("simulate", []), ("montecarlo", ["--samples", "2", "--no-progress"])):
        argv = [command, "--controller", str(path), "--out", str(tmp / command), *extra]
        rc, out, err = run_cli(capsys, argv)
        _check_outcome(rc, out, err, (*names, "--controller"), (case, argv))
        codes[command] = rc
    assert codes["simulate"] == codes["montecarlo"] == (0 if case in _VALID_EDITS else 2), (case, codes)


# --- property: a [plant] table is built or refused naming its key ------------------------------------------

# Values for the plant keys (TOML), and patch layouts (r_s, r_e, sgn_zc): valid ones (the preset's, a bimorph:
# two patches at one place on opposite faces, three patches) and invalid ones (overlapping on one face, off the
# beam, reversed).
PLANT_VALUES = {
    "L": ["1e6", "0.0", "-1.0", "nan", "inf", '"1.1"', "[1.1]", "0.6", "2.5"],
    "E": ["-7e10", "0.0", "1e30", "7e10", "true"],
    "rho": ["0.0", "-1.0", "8000.0", "1e-30"],
    "I": ["0.0", "1e-12", "[1e-8]"],
    "J_m": ["0.0", "-0.004", "10.0"],
    "B_m": ["-1.0", "0.0", "1e6"],
    "k_m": ["0.0", "-1.0", "nan"],
    "xi": ["[0.01]", "[0.01, 0.01, 0.01]", "-0.1", "0.0", "2.0", "[0.01, nan]"],
    "n_modes": ["0", "5", "1", "2.5", "true", '"2"'],
    "n_elements": ["3", "401", "1.5", "-40"],
    "pzt_cross_stiffness": ["false", "1", '"yes"'],
    "t_c": ["0.0", "[5e-4, -5e-4]", "0.5"],
    "d31": ["0.0", "[1.75e-10]", "-1.75e-10"],
    "bogus_key": ["1.0"],
}
PATCHES = {
    "bimorph": ("[0.1, 0.1]", "[0.125, 0.125]", "[1, -1]"),
    "overlapping": ("[0.1, 0.11]", "[0.125, 0.135]", "[1, 1]"),
    "off the beam": ("[0.1, 1.0]", "[0.125, 1.2]", "[1, 1]"),
    "reversed": ("[0.125, 0.15]", "[0.1, 0.175]", "[1, 1]"),
    "three": ("[0.1, 0.3, 0.5]", "[0.125, 0.325, 0.525]", "[1, 1, 1]"),
}


@st.composite
def plant_tables(draw):
    """A [plant] table: one key's value, or a patch layout (``PATCHES``)."""
    if draw(st.integers(0, 3)) == 0:
        return "patches", draw(st.sampled_from(sorted(PATCHES)))
    key = draw(st.sampled_from(sorted(PLANT_VALUES)))
    return key, draw(st.sampled_from(PLANT_VALUES[key]))


@example(case=("patches", "bimorph"))  # (issue 27: refused with "cannot be decoupled", naming no key)
@example(case=("L", "1e6"))  # (the same, never naming L)
@example(case=("patches", "overlapping"))
@settings(max_examples=15, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
@given(case=plant_tables())
def test_every_plant_table_is_built_or_refused_naming_its_key(capsys, tmp_path_factory, case):
    key, value = case
    if key == "patches":
        r_s, r_e, sgn = PATCHES[value]
        body, names = f"r_s = {r_s}\nr_e = {r_e}\nsgn_zc = {sgn}\n", ("r_s", "r_e", "sgn_zc", "L")
    else:
        body, names = f"{key} = {value}\n", (key,)
    cfg = tmp_path_factory.mktemp("rig") / "rig.toml"
    cfg.write_text("[plant]\n" + body)
    rc, out, err = run_cli(capsys, ["model", "--config", str(cfg)])
    _check_outcome(rc, out, err, tuple(f"plant.{n}" for n in names), (case, body))
