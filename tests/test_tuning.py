"""The tuning cost, the gradient tuner, its checkpoints and the ``jaxflex tune`` command."""

from __future__ import annotations

import itertools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
import tuning
from jaxflex.cli import main
from tuning.cost import aggregate, voltage_penalty

# Short horizons keep each compiled simulation small (500 RK4 steps).
T_SHORT = 0.5


@pytest.fixture(scope="module")
def problem():
    weights = tuning.CostWeights(effort=0.1, chatter=0.01, track=0.1)
    return tuning.default_problem(t_final=T_SHORT, dt=1e-3, weights=weights)


def test_penalty_zero_inside_limits_and_growing_outside():
    limits = jnp.array([10.0, 200.0, 200.0])
    t = jnp.linspace(0.0, 1.0, 101)[:, None]
    shape = jnp.sin(2 * jnp.pi * t)
    inside = shape * (limits * jnp.array([0.999, 0.5, 1.0]))[None, :]
    assert float(voltage_penalty(inside, limits)) == 0.0
    # The margin reserves 1% of each limit: 99.9% of the motor limit is then outside.
    assert float(voltage_penalty(inside, limits, margin=0.01)) > 0.0
    values = [float(voltage_penalty(shape * limits[None, :] * f, limits)) for f in (1.01, 1.1, 2.0, 10.0, 1e3)]
    assert values[0] > 0.0
    assert all(b > a for a, b in itertools.pairwise(values))
    # Quadratic in the log of the peak excess, summed over inputs.
    np.testing.assert_allclose(values[2], 3 * math.log(2.0) ** 2, rtol=1e-3)
    # C1 at the limit: the gradient vanishes as the peak approaches it from outside.
    g = jax.grad(lambda f: voltage_penalty(shape * limits[None, :] * f, limits))(1.0 + 1e-6)
    assert 0.0 < float(g) < 1e-4


def test_soft_settle_time_matches_settle_time_for_exponential_decay():
    t = jnp.linspace(0.0, 20.0, 20001)
    e = -jnp.exp(-0.5 * t)
    hard = float(jf.settle_time(t, 1.0 + e, jnp.asarray(1.0), 0.01))
    soft = float(tuning.soft_settle_time(t, e, tol=0.01, width=1.0))
    assert hard == pytest.approx(math.log(100) / 0.5, abs=2e-3)
    assert soft == pytest.approx(hard, rel=2e-3)


def test_cvar_is_mean_of_worst_tail():
    c = jnp.array([1.0, 5.0, 2.0, 4.0, 3.0])
    assert float(aggregate(c, "mean")) == pytest.approx(3.0)
    assert float(aggregate(c, "cvar", 0.6)) == pytest.approx(4.5)
    assert float(aggregate(c, "cvar", 0.0)) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="risk"):
        aggregate(c, "worst")


def test_cost_gradient_matches_central_differences(problem):
    space = tuning.gain_space(problem, jf.SMCGains(*_paper_for(problem)), tune_eps=True)

    @jax.jit
    def cost(theta):
        return tuning.evaluate(problem, space.gains(theta))["cost"]

    # A point where the penalty, settle, track, effort and chatter terms are all active.
    theta = space.initial() + jnp.asarray(np.linspace(-0.3, 0.2, space.n_params))
    terms = tuning.evaluate(problem, space.gains(theta))["terms"]
    for name in ("settle", "track", "voltage", "effort", "chatter"):
        assert float(terms[name]) > 0.0, name
    grad = np.asarray(jax.jit(jax.grad(cost))(theta))
    h = 1e-5
    fd = np.array(
        [(float(cost(theta.at[i].add(h))) - float(cost(theta.at[i].add(-h)))) / (2 * h) for i in range(theta.size)]
    )
    assert np.all(np.isfinite(grad))
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6 * scale)


def _paper_for(problem):
    g = jf.SMCGains.paper()
    return g.lam, g.k, problem.eps_for(g.k)


def test_tune_compiles_once_and_reduces_cost(problem):
    res = tuning.tune(problem, iterations=6, progress=False)
    costs = [h["cost"] for h in res.history]
    assert len(costs) == 6
    assert res.compilations == 1
    assert res.n_simulations == 6 and res.n_rejected == 0
    assert costs[-1] < 0.7 * costs[0]
    # The summary is re-simulated with jf.simulate at the problem's dt.
    assert res.summary["tuned"]["cost"] == pytest.approx(min(costs), rel=1e-9)
    assert res.summary["initial"]["peak_voltage_V"] == pytest.approx(res.history[0]["peak_voltage_V"], rel=1e-9)


def test_tuned_eps_starts_from_the_initial_gains_own_eps(problem):
    # With tune_eps the rate k/eps is a free parameter: a run continued from tuned gains
    # starts at their eps; without it eps follows the problem's rule (k / eps_rate).
    k = np.array([2.0, 0.1, 0.01])
    g = jf.SMCGains.create([10.0, 10.0, 10.0], k, k / np.array([700.0, 300.0, 500.0]))
    free = tuning.tune(problem, g, iterations=1, tune_eps=True, progress=False)
    np.testing.assert_allclose(free.initial_gains.eps, g.eps, rtol=1e-12)
    rule = tuning.tune(problem, g, iterations=1, progress=False)
    np.testing.assert_allclose(rule.initial_gains.eps, k / problem.eps_rate, rtol=1e-12)
    # Gains at the rate bound up to round-off (as a tuned result comes back) are accepted.
    edge = jf.SMCGains.create(g.lam, k, k / (problem.rate_limit() * (1 + 1e-13)) * (1 - 1e-13))
    assert float(np.max(np.asarray(edge.k) / np.asarray(edge.eps))) > problem.rate_limit()
    tuning.tune(problem, edge, iterations=1, tune_eps=True, progress=False)


def test_mask_fixes_gains(problem):
    res = tuning.tune(problem, iterations=2, free_lam=False, free_k=[True, False, False], progress=False)
    assert res.space.names() == ["log_k_theta"]
    g = res.history[-1]["gains"]
    assert g["lam"] == pytest.approx([10.0, 10.0, 10.0])
    assert g["k"][1:] == pytest.approx([0.1, 0.01])
    assert g["k"][0] != pytest.approx(10.0)


def test_non_finite_step_is_rejected_and_retried(problem):
    def fragile(prob, gains, plant=None):
        out = tuning.evaluate(prob, gains, plant)
        # A cost that is NaN once k_theta has dropped below 9 m/s^2 (a first full step gets there).
        out["cost"] = jnp.where(gains.k[0] < 9.0, jnp.nan, out["cost"])
        return out

    res = tuning.tune(problem, iterations=3, evaluate_fn=fragile, progress=False, max_retries=3)
    assert res.n_rejected >= 1
    assert res.compilations == 1
    assert all(math.isfinite(h["cost"]) for h in res.history)
    assert any(h.get("retried") for h in res.history)
    assert all(h["gains"]["k"][0] >= 9.0 for h in res.history)
    assert res.n_simulations == 3 + 2 * res.n_rejected or res.n_simulations > 3


def test_resume_continues_from_checkpoint(problem, tmp_path):
    full = tuning.tune(problem, iterations=5, progress=False)
    ckpt = tmp_path / "checkpoint.json"

    def interrupt(rec):
        if rec["iteration"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tuning.tune(problem, iterations=5, checkpoint_path=ckpt, checkpoint_every=100, callback=interrupt,
                    progress=False)  # fmt: skip
    saved = json.loads(ckpt.read_text())
    assert saved["iteration"] == 3 and len(saved["history"]) == 3
    resumed = tuning.tune(problem, iterations=5, checkpoint_path=ckpt, resume=True, progress=False)
    assert [h["iteration"] for h in resumed.history] == list(range(5))
    np.testing.assert_allclose([h["cost"] for h in resumed.history], [h["cost"] for h in full.history], rtol=1e-10)
    assert resumed.summary["iterations"] == 5
    # A checkpoint of another problem is refused.
    with pytest.raises(ValueError, match="different problem"):
        tuning.tune(problem.replace(u_limit=(10.0, 150.0, 150.0)), iterations=6, checkpoint_path=ckpt, resume=True,
                    progress=False)  # fmt: skip


def test_pass_risk_is_the_soft_failure_rate(problem):
    params = jf.LinkParams.paper()
    batch = [params.replace(E=params.E * f) for f in (0.97, 1.0, 1.03)]
    plants = jax.vmap(lambda p: jf.build_model(p))(jax.tree_util.tree_map(lambda *a: jnp.stack(a), *batch))
    # Gains that settle a short slew well inside the limits on the nominal plant.
    # An 86 um move with k_theta = 0.01 m/s^2 (PZT 2 at ~108 V) settles within the 0.5 s.
    g = jf.SMCGains.create([20.0, 10.0, 10.0], [0.01, 0.1, 0.01], [0.01 / 1000, 1e-4, 1e-5])
    short = problem.replace(y_ref=np.asarray(problem.y_ref) * 1e-4)
    res = tuning.evaluate_batch_plants(short, g, plants, "pass")
    w = short.weights
    per = jax.vmap(lambda p: tuning.evaluate(short, g, p))(plants)
    margin = np.maximum.reduce(
        [
            np.max(np.log(np.asarray(per["peak_voltage_V"]) / short.limits[None, :]), axis=1),
            np.log(np.abs(np.asarray(per["final_error"])[:, 0]) / (w.settle_tol * short.slew)),
            np.max(np.log(np.asarray(per["max_modal_tip_m"]) / w.pass_modal_tip_m), axis=1),
        ]
    )
    np.testing.assert_allclose(per["pass_margin"], margin, rtol=1e-12)
    soft = 1.0 / (1.0 + np.exp(-margin / w.pass_temperature))
    np.testing.assert_allclose(res["cost"], soft.mean(), rtol=1e-12)
    # The nominal plant passes, its voltage 0.62 in log units inside the limit (108 V of
    # 200 V): its soft failure is ~0.2 %.
    assert per["pass_margin"][1] == pytest.approx(np.log(107.56 / 200.0), abs=1e-3) and soft[1] < 3e-3
    # It has a gradient.
    grad = jax.grad(lambda gg: tuning.evaluate_batch_plants(short, gg, plants, "pass")["cost"])(g)
    # The binding criterion is PZT 2's peak, set by k_theta at the start: a larger k_theta
    # fails more often, and lambda does not enter.
    assert float(grad.k[0]) > 0 and np.all(np.asarray(grad.lam) == 0)
    with pytest.raises(ValueError, match="aggregates pass margins"):
        aggregate(jnp.ones(3), "pass")


def test_pass_risk_counts_a_diverged_plant_as_a_failure_with_zero_gradient(problem):
    from tuning.montecarlo import robust_evaluate

    params = jf.LinkParams.paper()
    # Plant 0: a beam 10^4 times stiffer, far outside RK4's stability region: it diverges.
    batch = [params.replace(E=params.E * f) for f in (1e4, 1.0, 1.03)]
    plants = jax.vmap(lambda p: jf.build_model(p))(jax.tree_util.tree_map(lambda *a: jnp.stack(a), *batch))
    healthy = jax.tree_util.tree_map(lambda a: a[1:], plants)
    g = jf.SMCGains.create([20.0, 10.0, 10.0], [0.01, 0.1, 0.01], [0.01 / 1000, 1e-4, 1e-5])
    short = problem.replace(y_ref=np.asarray(problem.y_ref) * 1e-4)

    def cost(gg, pl, chunked=False):
        if chunked:
            return robust_evaluate(short, gg, pl, "pass", chunk_size=2)["cost"]
        return tuning.evaluate_batch_plants(short, gg, pl, "pass")["cost"]

    per = tuning.evaluate_batch_plants(short, g, plants, "mean")
    assert not np.isfinite(per["plant_costs"][0]) and np.all(np.isfinite(per["plant_costs"][1:]))
    value, grad = jax.value_and_grad(cost)(g, plants)
    ok_value, ok_grad = jax.value_and_grad(cost)(g, healthy)
    # One failure out of three; the diverged plant adds nothing to the gradient.
    np.testing.assert_allclose(value, (1.0 + 2.0 * ok_value) / 3.0, rtol=1e-12)
    np.testing.assert_allclose(grad.k, 2.0 / 3.0 * np.asarray(ok_grad.k), rtol=1e-9)
    assert float(grad.k[0]) > 0
    # The chunked, checkpointed cost of the tuner agrees, in reverse and in forward mode.
    c_value, c_grad = jax.value_and_grad(lambda gg: cost(gg, plants, True))(g)
    np.testing.assert_allclose(c_value, value, rtol=1e-12)
    np.testing.assert_allclose(c_grad.k, grad.k, rtol=1e-9)
    fwd = jax.jacfwd(lambda gg: cost(gg, plants, True))(g)
    np.testing.assert_allclose(fwd.k, grad.k, rtol=1e-9)
    res = tuning.tune(short, g, iterations=2, plants=plants, risk="pass", chunk_size=2, progress=False)
    assert res.n_rejected == 0 and len(res.history) == 2


def test_robust_tuning_over_a_batch_of_plants(problem):
    params = jf.LinkParams.paper()
    batch = [params.replace(E=params.E * f) for f in (0.98, 1.0, 1.02)]
    plants = jax.vmap(lambda p: jf.build_model(p))(jax.tree_util.tree_map(lambda *a: jnp.stack(a), *batch))
    g = jf.SMCGains(*_paper_for(problem))
    mean = tuning.evaluate_batch_plants(problem, g, plants, "mean")
    cvar = tuning.evaluate_batch_plants(problem, g, plants, "cvar", 0.6)
    assert mean["plant_costs"].shape == (3,)
    assert float(cvar["cost"]) >= float(mean["cost"])
    # A mismatched plant excites the modes that the nominal one leaves at rest.
    assert float(jnp.max(mean["max_modal_tip_m"])) > 1e-12
    res = tuning.tune(problem, iterations=2, plants=plants, risk="cvar", cvar_alpha=0.5, progress=False)
    assert res.compilations == 1 and len(res.history) == 2


def test_lbfgs_option_counts_line_search_simulations(problem):
    res = tuning.tune(problem, iterations=3, optimizer="lbfgs", progress=False)
    assert res.history[-1]["cost"] < res.history[0]["cost"]
    assert res.n_simulations >= 3
    assert res.compilations == 1


def test_bad_settings_name_the_parameter(problem):
    with pytest.raises(ValueError, match=r"tuner\.optimizer"):
        tuning.tune(problem, iterations=1, optimizer="sgd", progress=False)
    with pytest.raises(ValueError, match="free_lam"):
        tuning.tune(problem, iterations=1, free_lam=[True, False], progress=False)
    with pytest.raises(ValueError, match=r"problem\.eps_rate"):
        problem.replace(eps_rate=5000.0).validate()
    with pytest.raises(ValueError, match="risk='pass' aggregates over a batch of plants"):
        tuning.tune(problem, iterations=1, risk="pass", progress=False)
    with pytest.raises(ValueError, match=r"cost\.pass_temperature must lie in \(0, 10\]"):
        tuning.CostWeights(pass_temperature=0.0).validate()


def _write(tmp_path, text):
    path = tmp_path / "job.toml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[cost]\nw_settle = 1.0\nw_bogus = 2.0\n", "cost.w_bogus"),
        ("[limits]\nmotor_V = -10.0\n", "limits.motor_V"),
        ("[limits]\npzt_V = [200.0, -1.0]\n", "limits.pzt_V[1]"),
        ("[tuner]\niterations = 'many'\n", "tuner.iterations"),
        ("[nonsense]\nx = 1\n", "[nonsense]"),
        ("[problem]\ndt = 0.3\n", "problem.dt"),
    ],
)
def test_config_errors_exit_2_naming_the_key(tmp_path, capsys, text, needle):
    out = tmp_path / "out"
    assert main(["tune", "--config", _write(tmp_path, text), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()  # refused before any computation


def test_cli_tune_writes_summary_and_resumes(tmp_path, capsys):
    cfg = _write(tmp_path, "[problem]\nt_final = 0.5\n[tuner]\niterations = 3\ncheckpoint_every = 1\n")
    out = tmp_path / "run"
    assert main(["tune", "--config", cfg, "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "paper gains" in text and "tuned" in text and "peak PZT 2" in text
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"initial", "tuned", "dt", "t_final", "switching", "u_limit_V", "iterations", "wall_time_s"}
    for key in ("initial", "tuned"):
        assert set(summary[key]) == {"gains", "peak_voltage_V", "settle_time_s", "max_modal_tip_m", "final_error",
                                     "cost"}  # fmt: skip
        assert set(summary[key]["gains"]) == {"lam", "k", "eps"}
        assert len(summary[key]["peak_voltage_V"]) == 3
    assert summary["u_limit_V"] == [10.0, 200.0, 200.0]
    assert summary["iterations"] == 3 and summary["dt"] == 1e-3 and summary["t_final"] == 0.5
    assert summary["tuned"]["cost"] < summary["initial"]["cost"]
    for name in ("history.json", "response.png", "cost_history.png", "checkpoint.json"):
        assert (out / name).stat().st_size > 0
    assert main(["tune", "--config", cfg, "--out", str(out), "--quiet", "--resume", "--iterations", "5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    history = json.loads((out / "history.json").read_text())["history"]
    assert summary["iterations"] == 5 and len(history) == 5


def test_cli_tune_robust_reports_held_out_pass_rates(tmp_path, capsys):
    cfg = _write(tmp_path, "[problem]\nt_final = 0.3\n[tuner]\niterations = 2\n")
    out = tmp_path / "robust"
    args = ["tune", "--config", cfg, "--out", str(out), "--quiet", "--robust", "4", "--seed", "3"]
    args += ["--uncertainty", "structural", "--spread", "d31=0.02"]
    assert main([*args, "--holdout", "6", "--risk", "cvar", "--cvar-alpha", "0.5", "--chunk-size", "2"]) == 0
    text = capsys.readouterr().out
    assert "held-out plants (seed 4)" in text and "robust-tuned" in text and "nominal-tuned" in text
    summary = json.loads((out / "summary.json").read_text())
    # The plain run's keys stay; the robust ones are added.
    assert {"initial", "tuned", "dt", "t_final", "iterations", "wall_time_s"} <= set(summary)
    assert summary["robust"]["n_train"] == 4 and summary["robust"]["seed"] == 3
    assert summary["robust"]["risk"] == "cvar" and summary["robust"]["cvar_alpha"] == 0.5
    assert summary["robust"]["saturate"] is True
    unc = summary["robust"]["uncertainty"]
    assert unc["preset"] == "structural" and unc["patch_shift_m"] == 0.0
    assert set(unc["relative"]) == {"E", "rho", "J_m", "B_m", "xi", "d31"} and unc["relative"]["d31"] == 0.02
    hold = summary["holdout"]
    assert hold["n_samples"] == 6 and hold["seed"] == 4 and hold["saturate"] is True
    for name in ("start gains", "nominal-tuned", "robust-tuned"):
        rate = summary["holdout_pass_rate"][name]
        assert rate == hold[name]["pass_rate"] and 0.0 <= rate <= 1.0
        assert hold[name]["n_pass"] == round(rate * 6)
    # The paper gains ask the PZTs for 10^4 V and more: no held-out plant passes.
    assert hold["start gains"]["pass_rate"] == 0.0 and hold["start gains"]["over_voltage"]["input2"] == 6
    assert hold["start gains"]["over_any_voltage"] == 6
    assert set(summary["nominal_tuned"]) == set(summary["tuned"])
    # The robust job starts from the nominal-tuned gains and returns the best gains it has
    # seen on the training plants: those of the lowest-cost iterate, the start included.
    robust_history = json.loads((out / "history.json").read_text())["history"]
    assert robust_history[0]["gains"] == summary["nominal_tuned"]["gains"]
    best = min(robust_history, key=lambda h: h["cost"])
    assert summary["tuned"]["gains"] == best["gains"]
    for name in ("history.json", "response.png", "cost_history.png", "checkpoint.json", "checkpoint_nominal.json"):
        assert (out / name).stat().st_size > 0


def test_cli_tune_robust_default_risk_is_the_soft_failure_rate(tmp_path, capsys):
    cfg = _write(tmp_path, "[problem]\nt_final = 0.3\n[tuner]\niterations = 1\n")
    out = tmp_path / "robust"
    args = ["tune", "--config", cfg, "--out", str(out), "--quiet", "--robust", "2", "--holdout", "2"]
    assert main(args) == 0
    assert "risk pass" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robust"]["risk"] == "pass" and summary["robust"]["cvar_alpha"] is None
    # Its training cost is a failure rate: between 0 and 1.
    assert 0.0 <= summary["robust"]["final_training_cost"] <= 1.0


def test_cli_tune_robust_options_are_checked(tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["tune", "--out", str(out), "--risk", "cvar"]) == 2
    assert "only apply with --robust" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--robust", "2", "--cvar-alpha", "0.5"]) == 2
    assert "--cvar-alpha needs --risk cvar" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--robust", "2", "--risk", "cvar", "--cvar-alpha", "1.5"]) == 2
    assert "--cvar-alpha must lie in [0, 1)" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--robust", "2", "--holdout-seed", "0"]) == 2
    assert "--holdout-seed must differ" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--uncertainty", "structural"]) == 2
    assert "--uncertainty only apply with --robust" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--robust", "2", "--spread", "d31"]) == 2
    assert "--spread expects NAME=VALUE" in capsys.readouterr().err
    assert main(["tune", "--out", str(out), "--robust", "2", "--spread", "Young=0.1"]) == 2
    assert "unknown or fixed field 'Young'" in capsys.readouterr().err
    assert not out.exists()
