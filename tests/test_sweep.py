"""Batched sweeps, the gradient-free baseline and the ``jaxflex sweep`` command."""

from __future__ import annotations

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
import tuning
from jaxflex.cli import main
from tuning.baseline import search
from tuning.sweep import leaf_names, parse_name, sweep


@pytest.fixture(scope="module")
def problem():
    return tuning.default_problem(t_final=0.5, dt=1e-3)


@pytest.fixture(scope="module")
def base(problem):
    return problem.controller  # the paper's gains, eps = k / 1000


def test_grid_sweep_equals_one_by_one_evaluation(problem, base, monkeypatch):
    checked = []
    check = jf.check_step_size

    def spy(plant, controller, dt, u_limit=None, *, batch=False):
        checked.append((np.shape(controller.gains.lam), batch))
        return check(plant, controller, dt, u_limit, batch=batch)

    monkeypatch.setattr(jf, "check_step_size", spy)
    lam = [2.0, 10.0, 30.0]
    k = [0.01, 1.0]
    res = sweep(problem, base, ("lam_theta", lam), ("k_theta", k), chunk=4)  # 6 points: a padded last chunk
    # The one RK4 check of the core, over the whole batch at once.
    assert checked == [((6, 3), True)]
    assert res.cost.shape == (2, 3) and res.peak_voltage_V.shape == (2, 3, 3)
    assert res.metrics.settle_time_s.shape == (2, 3) and res.gains.lam.shape == (6, 3)
    # Only the swept gains are batched; the decoupling is shared.
    assert res.controllers.feedback.shape == base.feedback.shape
    for iy, kv in enumerate(k):
        for ix, lv in enumerate(lam):
            kk = base.gains.k.at[0].set(kv)
            ctrl = base.replace(gains=jf.SMCGains(base.gains.lam.at[0].set(lv), kk, problem.eps_for(kk)))
            one = tuning.evaluate(problem, ctrl)
            np.testing.assert_allclose(res.cost[iy, ix], float(one.cost), rtol=1e-10)
            np.testing.assert_allclose(res.peak_voltage_V[iy, ix], np.asarray(one.metrics.peak_voltage_V), rtol=1e-10)
            np.testing.assert_allclose(res.controller(3 * iy + ix).gains.eps, ctrl.gains.eps, rtol=1e-15)
    # PZT voltage follows the joint's switching gain: only k_theta = 0.01 is within the limits.
    assert res.feasible[0].all() and not res.feasible[1].any()
    i = res.best("cost")
    assert res.point(i)["feasible"] and res.point(i)["gains"]["k"][0] == pytest.approx(0.01)
    assert set(res.point(i)) == {"gains", "cost", "peak_voltage_V", "settle_time_s", "max_modal_tip_m", "feasible"}


def test_batch_sweep_and_errors(problem, base):
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a] * 3), base.gains)
    res = sweep(problem, batch)  # a batch of gain sets of the problem's controller
    assert res.cost.shape == (3,)
    assert np.ptp(res.cost) == 0.0
    names = list(leaf_names(base))
    assert names == [f"{g}_{c}" for g in ("lam", "k", "eps") for c in ("theta", "a1", "a2")]
    assert parse_name("k_a1", base) == (("gains", "k"), 1)
    with pytest.raises(ValueError, match=r"sweep leaf name must be one of \['lam_theta', .*\], got 'mu_theta'"):
        parse_name("mu_theta", base)
    # Beyond RK4's limit: the core's check names the rate and the dt to use.
    with pytest.raises(ValueError, match=r"beyond RK4's stability limit: the fastest rate .* is 5000 1/s"):
        sweep(problem, base, ("lam_theta", [1.0, 5000.0]), ("k_theta", [0.1]))
    with pytest.raises(ValueError, match=r"sweep gains\.lam must all be finite and > 0, got \[-1\.0\]"):
        sweep(problem, base, ("lam_theta", [-1.0]), ("k_theta", [0.1]))
    with pytest.raises(ValueError, match="the two sweep axes must be different leaves"):
        sweep(problem, base, ("lam_theta", [1.0]), ("lam_theta", [2.0]))
    with pytest.raises(ValueError, match="give both sweep axes"):
        sweep(problem, base, ("lam_theta", [1.0]))
    with pytest.raises(ValueError, match="base must be one controller"):
        sweep(problem, batch, ("lam_theta", [1.0]), ("k_theta", [0.1]))
    with pytest.raises(ValueError, match="needs leaves with a leading batch axis"):
        sweep(problem, base)


def test_cmaes_baseline_improves_and_counts_simulations(problem, base):
    space = tuning.gain_space(problem, base, free_lam=[True, False, False], free_k=[True, False, False])
    start_ctrl, start_ref = space.unflatten(space.initial())
    start = float(tuning.evaluate(problem, start_ctrl, None, start_ref).cost)
    res = search(problem, space, budget=60, seed=0, target=None)
    assert res.n_simulations <= 60 and res.n_simulations % 6 == 0  # popsize 4 + 3 ln 2 = 6
    assert res.cost < 0.5 * start
    assert float(tuning.evaluate(problem, res.controller).cost) == pytest.approx(res.cost, rel=1e-9)
    assert res.gains.lam[1] == 10.0 and res.theta.shape == (2,)
    assert [t["simulations"] for t in res.best_so_far] == sorted(t["simulations"] for t in res.best_so_far)
    hit = search(problem, space, budget=60, seed=0, target=start)
    assert hit.simulations_to_target is not None and hit.simulations_to_target <= 6
    rnd = search(problem, space, method="random", budget=32, seed=1)
    assert rnd.n_simulations == 32 and np.isfinite(rnd.cost)
    with pytest.raises(ValueError, match=r"baseline method must be one of \('cmaes', 'random'\), got 'grid'"):
        search(problem, space, method="grid")


def test_cli_sweep_writes_maps_and_numbers(tmp_path, capsys):
    cfg = tmp_path / "job.toml"
    cfg.write_text("[problem]\ncontroller = 'decoupled'\nreference = 'step'\nt_final = 0.5\n[tuner]\niterations = 2\n")
    tuned = tmp_path / "tune"
    assert main(["tune", "--config", str(cfg), "--out", str(tuned), "--quiet"]) == 0
    out = tmp_path / "sweep"
    args = ["sweep", "--config", str(cfg), "--out", str(out), "--x", "lam_theta:1:20:3", "--y", "k_theta:0.01:10:3"]
    assert main([*args, "--tuned", str(tuned), "--baseline", "random", "--baseline-budget", "32", "--seeds", "1",
                 "--quiet"]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "grid best" in text and "tuned" in text
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert len(rows) == 9
    assert list(rows[0]) == ["lam_theta", "k_theta", "cost", "settle_time_s", "feasible", "peak_motor_V",
                             "peak_pzt1_V", "peak_pzt2_V", "max_mode1_tip_m", "max_mode2_tip_m"]  # fmt: skip
    assert float(rows[1]["lam_theta"]) == pytest.approx(np.sqrt(20.0)) and float(rows[1]["k_theta"]) == 0.01
    comp = json.loads((out / "comparison.json").read_text())
    assert comp["grid_points"] == 9 and "gradient_simulations_to_target" in comp
    assert set(comp["columns"]) == {"paper gains", "grid best", "tuned"}
    assert set(comp["grid_best_cost"]) == {"gains", "cost", "peak_voltage_V", "settle_time_s", "max_modal_tip_m",
                                           "feasible"}  # fmt: skip
    assert comp["baseline"]["runs"][0]["n_simulations"] <= 32
    assert (out / "sweep.png").stat().st_size > 0
    assert main([*args, "--format", "npz", "--quiet"]) == 0
    data = np.load(out / "sweep.npz")
    assert data["cost"].shape == (9,)
    assert main([*args[:-1], "bogus:1:2:3"]) == 2
    assert "sweep leaf name must be one of" in capsys.readouterr().err
