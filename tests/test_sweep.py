"""Batched sweeps, the gradient-free baseline and the ``jaxflex sweep`` command."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import jaxflex as jf
import tuning
from jaxflex.cli import main
from tuning.baseline import search
from tuning.sweep import parse_gain_name, sweep


@pytest.fixture(scope="module")
def problem():
    return tuning.default_problem(t_final=0.5, dt=1e-3)


@pytest.fixture(scope="module")
def base(problem):
    g = jf.SMCGains.paper()
    return jf.SMCGains(g.lam, g.k, problem.eps_for(g.k))


def test_grid_sweep_equals_one_by_one_evaluation(problem, base):
    lam = [2.0, 10.0, 30.0]
    k = [0.01, 1.0]
    res = sweep(problem, base, ("lam_theta", lam), ("k_theta", k), chunk=4)  # 6 points: a padded last chunk
    assert res.cost.shape == (2, 3) and res.peak_voltage_V.shape == (2, 3, 3)
    for iy, kv in enumerate(k):
        for ix, lv in enumerate(lam):
            g = jf.SMCGains(base.lam.at[0].set(lv), base.k.at[0].set(kv), problem.eps_for(base.k.at[0].set(kv)))
            one = tuning.evaluate(problem, g)
            np.testing.assert_allclose(res.cost[iy, ix], float(one["cost"]), rtol=1e-10)
            np.testing.assert_allclose(res.peak_voltage_V[iy, ix], np.asarray(one["peak_voltage_V"]), rtol=1e-10)
    # PZT voltage follows the joint's switching gain: only k_theta = 0.01 is within the limits.
    assert res.feasible[0].all() and not res.feasible[1].any()
    i = res.best("cost")
    assert res.point(i)["feasible"] and res.point(i)["gains"]["k"][0] == pytest.approx(0.01)


def test_batch_sweep_and_errors(problem, base):
    batch = jf.SMCGains(*(np.stack([np.asarray(getattr(base, n))] * 3) for n in ("lam", "k", "eps")))
    res = sweep(problem, batch)
    assert res.cost.shape == (3,)
    assert np.ptp(res.cost) == 0.0
    with pytest.raises(ValueError, match="gain name"):
        parse_gain_name("mu_theta", 3)
    with pytest.raises(ValueError, match="RK4"):
        sweep(problem, base, ("lam_theta", [1.0, 5000.0]), ("k_theta", [0.1]))


def test_cmaes_baseline_improves_and_counts_simulations(problem, base):
    space = tuning.gain_space(problem, base, free_lam=[True, False, False], free_k=[True, False, False])
    start = float(tuning.evaluate(problem, space.gains(space.initial()))["cost"])
    res = search(problem, space, budget=60, seed=0, target=None)
    assert res.n_simulations <= 60 and res.n_simulations % 6 == 0  # popsize 4 + 3 ln 2 = 6
    assert res.cost < 0.5 * start
    assert [t["simulations"] for t in res.best_so_far] == sorted(t["simulations"] for t in res.best_so_far)
    hit = search(problem, space, budget=60, seed=0, target=start)
    assert hit.simulations_to_target is not None and hit.simulations_to_target <= 6
    rnd = search(problem, space, method="random", budget=32, seed=1)
    assert rnd.n_simulations == 32 and np.isfinite(rnd.cost)


def test_cli_sweep_writes_maps_and_numbers(tmp_path, capsys):
    cfg = tmp_path / "job.toml"
    cfg.write_text("[problem]\nt_final = 0.5\n[tuner]\niterations = 2\n")
    tuned = tmp_path / "tune"
    assert main(["tune", "--config", str(cfg), "--out", str(tuned), "--quiet"]) == 0
    out = tmp_path / "sweep"
    args = ["sweep", "--config", str(cfg), "--out", str(out), "--x", "lam_theta:1:20:3", "--y", "k_theta:0.01:10:3"]
    assert main([*args, "--tuned", str(tuned), "--baseline", "random", "--baseline-budget", "32", "--seeds", "1",
                 "--quiet"]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "grid best" in text and "tuned" in text
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert len(rows) == 9 and {"lam_theta", "k_theta", "cost", "peak_pzt2_V", "feasible"} <= set(rows[0])
    comp = json.loads((out / "comparison.json").read_text())
    assert comp["grid_points"] == 9 and "gradient_simulations_to_target" in comp
    assert comp["baseline"]["runs"][0]["n_simulations"] <= 32
    assert (out / "sweep.png").stat().st_size > 0
    assert main([*args, "--format", "npz", "--quiet"]) == 0
    data = np.load(out / "sweep.npz")
    assert data["cost"].shape == (9,)
    assert main([*args[:-1], "bogus:1:2:3"]) == 2
