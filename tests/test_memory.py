"""Bounded memory: one estimate (``tuning.memory``) that every command checks before it allocates.

The refusals are tried with ``tuning.memory.available_bytes`` replaced (8 GiB free): nothing is allocated.
"""

from __future__ import annotations

import json
import re

import jax
import numpy as np
import pytest

import jaxflex as jf
from jaxflex.cli import main
from tuning import memory
from tuning.config import load_config, problem_from_config, tuner_kwargs
from tuning.export import write_controller
from tuning.montecarlo import SampleStream, monte_carlo
from tuning.montecarlo.study import check_montecarlo, n_deviations
from tuning.problem import default_problem
from tuning.sampling import Uncertainty, sample
from tuning.structures import slew_problem, structure_space

GIB = 2**30


@pytest.fixture
def free_8gib(monkeypatch):
    monkeypatch.setattr(memory, "available_bytes", lambda: 8 * GIB)


def _err(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def _largest(err: str, param: str) -> float:
    match = re.search(rf"give {re.escape(param)} <= ([0-9.e+]+)", err)
    assert match, err
    return float(match.group(1))


def test_available_memory_is_the_least_of_meminfo_the_cgroup_and_the_machine(monkeypatch):
    files = {
        "/proc/meminfo": "MemTotal:  16000000 kB\nMemAvailable:  4096 kB\n",
        "/proc/self/cgroup": "0::/job/step\n",
        "/sys/fs/cgroup/job/step/memory.max": "max\n",  # the process's cgroup: no limit of its own
        "/sys/fs/cgroup/job/step/memory.current": "1000000\n",
        "/sys/fs/cgroup/job/memory.max": "3000000\n",  # its parent's limit holds
        "/sys/fs/cgroup/job/memory.current": "1000000\n",
        "/sys/fs/cgroup/job/memory.stat": "anon 900000\ninactive_file 20000\n",
    }
    monkeypatch.setattr(memory, "_read", files.get)
    assert memory._meminfo_available() == 4096 * 1024
    assert memory._cgroup_free() == 3000000 - 1000000 + 20000  # the limit less the use, the reclaimable cache free
    assert memory.available_bytes() == 2020000
    files["/sys/fs/cgroup/job/memory.max"] = "max\n"  # no cgroup limit: MemAvailable
    assert memory._cgroup_free() is None and memory.available_bytes() == 4096 * 1024
    files.update(
        {  # cgroup v1
            "/proc/self/cgroup": "4:memory:/job\n1:cpu:/\n",
            "/sys/fs/cgroup/memory/job/memory.limit_in_bytes": "2000000\n",
            "/sys/fs/cgroup/memory/job/memory.usage_in_bytes": "500000\n",
            "/sys/fs/cgroup/memory/memory.limit_in_bytes": "9223372036854771712\n",  # v1's "no limit"
            "/sys/fs/cgroup/memory/memory.usage_in_bytes": "5000000\n",
        }
    )
    assert memory._cgroup_free() == 1500000
    monkeypatch.setattr(memory, "_read", lambda path: None)  # nothing readable: the physical memory
    assert memory.available_bytes() == memory._physical()


def test_a_refusal_names_the_largest_size_that_fits_and_that_size_is_accepted(free_8gib):
    need = lambda k: k * GIB  # noqa: E731 (a run of k GiB; half of the 8 GiB free may be taken)
    refused = r"--units 9 needs about 9 GiB, more than half of this machine's 8 GiB: give --units <= 4$"
    with pytest.raises(ValueError, match=refused):
        memory.check(need, 9, subject="--units 9", param="--units")
    memory.check(need, 4, subject="--units 4", param="--units")
    with pytest.raises(ValueError, match=r"even --units = 1 needs 5 GiB: a smaller x"):
        memory.check(lambda k: (4 + k) * GIB, 3, subject="3", param="--units", also=lambda: "a smaller x")


@pytest.fixture(scope="module")
def main_job():
    """The default job's problem and tuner settings, as ``jaxflex tune`` builds them."""
    cfg = load_config(None)
    problem = problem_from_config(cfg)
    kwargs = tuner_kwargs(cfg)
    for key in ("free_lam", "free_k", "lam_bounds", "k_span", "tune_eps"):
        kwargs.pop(key, None)
    return problem, {**kwargs, "space": structure_space(problem, tune_eps=True)}


def test_tune_at_the_longest_documented_horizon_is_refused_with_the_longest_that_fits(
    free_8gib, tmp_path, capsys, main_job
):
    # problem.t_final = 1e4 s (the config's bound) at the job's dt: 2e7 steps, each kept by the reverse pass.
    config = tmp_path / "long.toml"
    config.write_text("[problem]\nt_final = 1e4\n")
    out = tmp_path / "tune"
    assert main(["tune", "--config", str(config), "--out", str(out)]) == 2
    err = _err(capsys)
    assert "problem.t_final = 10000 s" in err and "more than half of this machine's 8 GiB" in err
    longest = _largest(err, "problem.t_final")
    assert not out.exists()
    problem, kwargs = main_job
    memory.check_tune(problem.replace(t_final=longest), kwargs)  # the horizon offered is accepted
    with pytest.raises(ValueError, match=r"give problem\.t_final <="):
        memory.check_tune(problem.replace(t_final=2 * longest), kwargs)


def test_robust_tuning_on_more_plants_than_fit_is_refused_naming_robust(free_8gib, tmp_path, capsys, main_job):
    assert main(["tune", "--robust", "100000", "--out", str(tmp_path / "robust")]) == 2
    largest = int(_largest(_err(capsys), "--robust"))
    problem, kwargs = main_job
    memory.check_tune(problem, kwargs, robust=largest)
    with pytest.raises(ValueError, match=rf"give --robust <= {largest}$"):
        memory.check_tune(problem, kwargs, robust=largest + 1)


def test_a_billion_sample_monte_carlo_is_refused_up_front_with_the_largest_study_that_fits(free_8gib, tmp_path, capsys):
    out = tmp_path / "mc"
    assert main(["montecarlo", "--samples", "1000000000", "--t-final", "0.01", "--out", str(out)]) == 2
    err = _err(capsys)
    assert "--samples = 1000000000" in err and "bytes of results a sample" in err
    largest = int(_largest(err, "--samples"))
    assert not out.exists()
    # The study offered fits (its results and one batch of 1024: nothing of size samples x steps), one more does not.
    shape = memory.LoopShape.of(default_problem().model)
    n_dev = n_deviations(Uncertainty(), jf.LinkParams.paper())
    check_montecarlo(shape, 10, largest, 1024, n_deviations=n_dev)
    with pytest.raises(ValueError, match=rf"give the number of samples <= {largest}$"):
        check_montecarlo(shape, 10, largest + 1, 1024, n_deviations=n_dev)


@pytest.fixture(scope="module")
def controller_file(tmp_path_factory):
    """The main job's start as a controller.json (the real-time loop, dt = 0.5 ms, 1.5 s)."""
    problem = slew_problem("collocated", "quintic", realtime=True)
    path = tmp_path_factory.mktemp("controller") / "controller.json"
    write_controller(path, problem, problem.controller, problem.reference, rig=jf.Rig.paper())
    return path


@pytest.mark.parametrize(("key", "value", "steps"), [("dt", 1e-9, "1.5e+09"), ("t_final", 1e5, "2e+08")])
def test_montecarlo_refuses_at_once_a_controller_json_horizon_that_simulate_refuses(
    free_8gib, tmp_path, capsys, controller_file, key, value, steps
):
    record = json.loads(controller_file.read_text())
    record[key] = value
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(record))
    assert main(["simulate", "--controller", str(path), "--out", str(tmp_path / "sim")]) == 2
    assert f"stores {steps} samples" in _err(capsys)
    out = tmp_path / "mc"
    assert main(["montecarlo", "--controller", str(path), "--samples", "4", "--out", str(out)]) == 2
    err = _err(capsys)
    assert f"t_final of {path} = {record['t_final']:g} s at dt of {path} = {record['dt']:g} s" in err
    assert f"stores {steps} samples" in err and "give --t-final <=" in err
    assert not out.exists()


def test_a_sweep_chunk_that_does_not_fit_is_refused_naming_chunk(free_8gib, tmp_path, capsys):
    config = tmp_path / "long.toml"
    config.write_text("[problem]\nt_final = 1e4\n")  # the paper's job: 1e7 steps at dt = 1 ms
    assert main(["sweep", "--config", str(config), "--out", str(tmp_path / "sweep"), "--chunk", "32"]) == 2
    err = _err(capsys)
    assert "--chunk 32 points over 10000000 steps" in err and "give --chunk <= 1" in err


def test_compare_refuses_a_held_out_study_that_does_not_fit_before_its_first_row(free_8gib, tmp_path, capsys):
    out = tmp_path / "compare"
    assert main(["compare", "--samples", "1000000000", "--rows", "lqr:quintic", "--out", str(out), "--quiet"]) == 2
    err = _err(capsys)
    assert "--samples = 1000000000" in err and "give --samples <=" in err
    assert not (out / "comparison.json").exists()


def test_the_estimate_bounds_what_xla_allocates_for_a_tuning_step():
    # The paper's job (reverse mode, the continuous loop) at 1000 steps: XLA's own buffer assignment.
    from tuning.space import gain_space
    from tuning.step import Stepper

    problem = default_problem(t_final=1.0)
    space = gain_space(problem, problem.controller)
    stepper = Stepper(problem, space)
    theta = space.initial()
    compiled = stepper._jit.lower(theta, stepper.init(theta), np.float64(1.0), None).compile()
    xla = compiled.memory_analysis().temp_size_in_bytes
    shape = memory.LoopShape.of(problem.truth)
    estimate = memory.tune_bytes(shape, problem.n_steps, mode=stepper.gradient, n_params=space.n_params, sampled=False)
    assert xla <= estimate <= 3 * xla


@pytest.mark.parametrize("n", [5, 2])
def test_a_streamed_study_equals_the_study_of_its_samples_drawn_at_once(n):
    # 5 in 3 batches of 2, 2 in 2 (the nominal plant alone in the last): one compiled shape, that of
    # tests/test_montecarlo_interrupt.py's studies (jaxflex montecarlo's default job at 2 s in batches of 2).
    problem = default_problem(t_final=2.0)
    ctrl = jf.DecoupledSMC.build(problem.model, jf.SMCGains.paper(), problem.switching)
    unc = Uncertainty()
    kw = dict(uncertainty=unc, batch_size=2, progress=False)
    at_once = monte_carlo(ctrl, sample(jax.random.key(5), n, unc), problem, **kw)
    streamed = monte_carlo(ctrl, SampleStream.create(jax.random.key(5), n, unc), problem, **kw)
    for got, want in ((streamed.per_sample, at_once.per_sample), (streamed.deviation, at_once.deviation)):
        assert sorted(got) == sorted(want)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    for key, want in at_once.nominal.items():
        np.testing.assert_array_equal(streamed.nominal[key], want, err_msg=key)
