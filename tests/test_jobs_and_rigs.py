"""A slew passes only when it reaches its target; every structure x reference tunes from the CLI;
a rig is refused only by the jobs that cannot use it, naming the parameter (README, Reliability)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _cli import last_line, run_cli

import jaxflex as jf
from tuning.compare import ROWS
from tuning.export import write_controller
from tuning.structures import slew_problem

# --- 1. a slew cut short by the horizon is never a pass -----------------------------------------


@pytest.fixture(scope="module")
def short_job():
    """The main job on a 0.3 s horizon with a 0.2 s slew (a slew must end within its horizon)."""
    return slew_problem("collocated", "quintic", t_final=0.3, duration_s=0.2)


def test_a_slew_cut_short_by_the_horizon_is_not_done(short_job):
    p = short_job
    long_slew = jf.QuinticSlew.create(p.reference.stop, 50.0)  # ends at 50 s, on a 0.3 s horizon
    run = dict(t_final=p.t_final, dt=p.dt)
    traj = jf.simulate(p.model, p.controller, long_slew, **run)
    assert np.all(np.asarray(traj.r_final) == np.asarray(p.reference.stop))  # the target is r(inf), not r(t_final)
    m = jf.trajectory_metrics(traj)
    # The joint tracks the slow slew closely, so against r(t_final) it looked settled and passed.
    assert abs(float(traj.y[-1, 0] - traj.r[-1, 0])) < 0.01 * abs(float(traj.r[-1, 0]))
    spec = p.spec.resolved(p.limits, p.t_final)
    assert float(m.slew_time_s) == np.inf and not bool(spec.passed(m, p.t_final))
    running = jf.simulate(p.model, p.controller, long_slew, record=jf.RunningMetrics(), **run)
    assert float(running.slew_time_s) == np.inf

    # Under a trace (a swept or tuned duration) the same: not done.
    def slew_time_of(duration):
        ref = jf.QuinticSlew.create(p.reference.stop, duration)
        return jf.simulate(p.model, p.controller, ref, record=jf.RunningMetrics(), **run).slew_time_s

    traced = jax.jit(slew_time_of)
    assert float(traced(50.0)) == np.inf and np.isfinite(float(traced(0.2)))
    # A slew that ends within the horizon is measured as before.
    ok = jf.trajectory_metrics(jf.simulate(p.model, p.controller, p.reference, **run))
    assert np.isfinite(float(ok.slew_time_s))


def test_a_tuning_problem_whose_slew_ends_after_its_horizon_is_refused_naming_both(short_job):
    with pytest.raises(ValueError, match=r"ends at t = 50 s .*duration 50 s.*horizon t_final = 0\.3 s"):
        short_job.replace(reference=jf.QuinticSlew.create(short_job.reference.stop, 50.0)).validate()
    with pytest.raises(ValueError, match=r"duration 0\.8 s.*horizon t_final = 0\.3 s"):
        slew_problem("collocated", "quintic", t_final=0.3, duration_s=0.8)
    # The tuner's duration ends within the horizon too.
    from tuning.structures import structure_space

    space = structure_space(short_job)
    i = space.names().index("log_T")
    assert float(np.exp(space.hi[i])) <= short_job.t_final


def test_a_controller_file_whose_slew_ends_after_its_horizon_is_refused_by_simulate_and_montecarlo(
    capsys, tmp_path, short_job
):
    path = tmp_path / "controller.json"
    write_controller(path, short_job.replace(implementation=jf.Continuous()))
    record = json.loads(path.read_text())
    record["reference"]["duration_s"] = 50.0
    path.write_text(json.dumps(record))
    for argv in (["simulate"], ["montecarlo", "--samples", "2", "--no-progress"]):
        rc, out, err = run_cli(capsys, [*argv, "--controller", path, "--out", tmp_path / argv[0]])
        assert rc == 2 and "Traceback" not in err, (argv, err[-2000:])
        line = last_line(err)
        assert "duration" in line and "t_final" in line and "50" in line, line
        assert "passes the spec" not in out


# --- 2. every structure x reference of compare's table tunes from `jaxflex tune` ----------------

STEP_CFG = "[problem]\nt_final = 0.05\ndt = 1e-3\n[tuner]\niterations = 2\n"
SLEW_CFG = "[problem]\nt_final = 0.3\ndt = 5e-4\nduration_s = 0.2\n[tuner]\niterations = 2\n"


@pytest.mark.parametrize("structure,reference", ROWS, ids=[f"{s}-{r}" for s, r in ROWS])
def test_every_structure_and_reference_tunes_from_the_cli(capsys, tmp_path, structure, reference):
    cfg = tmp_path / "job.toml"
    cfg.write_text(STEP_CFG if reference == "step" else SLEW_CFG)
    out = tmp_path / "out"
    argv = [
        "tune",
        "--config",
        cfg,
        "--controller",
        structure,
        "--reference",
        reference,
        "--out",
        out,
        "--quiet",
        "--no-plots",
    ]
    paper = reference == "step" and structure in ("decoupled", "joint")
    if not paper:  # the paper's job runs in its continuous loop; the others in the idealised one here
        argv += ["--implementation", "continuous"]
    rc, _, err = run_cli(capsys, argv)
    assert rc == 0, err[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["iterations"] == 2
    history = json.loads((out / "history.json").read_text())
    costs = [h["cost"] for h in (history["history"] if isinstance(history, dict) else history)]
    assert len(costs) == 2 and np.all(np.isfinite(costs))
    record = json.loads((out / "controller.json").read_text())
    assert record["structure"] == structure and record["reference"]["kind"] == reference


# --- 3. a rig is refused only by the jobs that cannot use it, naming the parameter --------------

BIMORPH = "[plant]\nr_s = [0.1, 0.1]\nr_e = [0.125, 0.125]\nsgn_zc = [1, -1]\n"


def test_a_bimorph_is_modelled_and_tuned_by_the_jobs_that_never_decouple(capsys, tmp_path):
    rig = tmp_path / "bimorph.toml"
    rig.write_text(BIMORPH)
    rc, out, err = run_cli(capsys, ["model", "--config", rig])
    assert rc == 0, err
    assert "no full decoupling" in out and "r_s, r_e" in out and "sgn_zc" in out
    rc, out, err = run_cli(capsys, ["model", "--config", rig, "--json"])
    report = json.loads(out)
    assert "F" not in report and "sgn_zc" in report["decoupling_error"] and len(report["omega_rad_s"]) == 2
    job = tmp_path / "job.toml"
    job.write_text(BIMORPH + "[problem]\nreference = 'step'\nt_final = 0.05\ndt = 5e-4\n[tuner]\niterations = 1\n")
    rc, _, err = run_cli(capsys, ["tune", "--config", job, "--out", tmp_path / "collocated", "--quiet"])
    assert rc == 0, err[-3000:]
    # The decoupled SMC needs the decoupling: refused, naming the patches' parameters.
    rc, _, err = run_cli(capsys, ["tune", "--config", job, "--controller", "decoupled", "--out", tmp_path / "dec"])
    assert rc == 2 and "Traceback" not in err
    line = last_line(err)
    assert "cannot be decoupled" in line and "r_s, r_e" in line and "sgn_zc" in line, line


def test_a_rig_beyond_the_sampled_loop_is_refused_naming_its_length(capsys, tmp_path):
    rig = tmp_path / "long.toml"
    rig.write_text("[plant]\nL = 1e6\n")
    rc, out, err = run_cli(capsys, ["model", "--config", rig])
    assert rc == 0 and "L = 1e+06 m" in out, err
    rc, _, err = run_cli(capsys, ["tune", "--config", rig, "--out", tmp_path / "out", "--quiet"])
    assert rc == 2 and "Traceback" not in err
    line = last_line(err)
    assert "L = 1e+06 m" in line and "[plant]" in line and "cannot be decoupled" not in line, line


def test_decoupling_errors_name_the_rig_parameters():
    rig = jf.Rig.from_table({"r_s": [0.1, 0.1], "r_e": [0.125, 0.125], "sgn_zc": [1, -1]})
    with pytest.raises(jf.DecouplingError, match=r"r_s, r_e \(and signs sgn_zc\) on the beam of L = 1\.1 m"):
        jf.decouple(rig.model())
    model = jf.build_model(jf.LinkParams.paper())
    assert np.all(np.isfinite(np.asarray(jf.decouple(model).G)))  # the paper's rig decouples
    assert jnp.result_type(model.A) == jnp.float64
