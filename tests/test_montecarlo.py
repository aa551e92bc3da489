"""Monte Carlo robustness: engines against each other, reproducibility, divergence, any controller, robust cost."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_custom_controller import HubPD  # the PD law written in a test file

import jaxflex as jf
import tuning
from jaxflex.cli import main
from tuning.cost import evaluate_batch_plants
from tuning.montecarlo import build_plants, monte_carlo, robust_cost, robust_evaluate
from tuning.problem import default_problem
from tuning.sampling import Uncertainty, sample

# Short horizons keep the suite fast; the paper gains need dt <= 2.1 ms.
# A motor inertia spread leaves the modal cancellation nearly exact: no sample diverges.
MILD = Uncertainty(relative={"J_m": 0.1}, patch_shift_m=0.0)
N = 7  # with the nominal plant, 8 items: one compiled batch shape (batch_size=8) for every test
BATCH = 8
# A boundary layer of 10 ms (k/eps = 100 1/s) keeps the loop smooth at dt = 1 ms; the
# paper's 1 ms layer chatters there and never settles within 1 %.
GAINS = jf.SMCGains.create([10.0] * 3, [10.0, 0.1, 0.01], [0.1, 1e-3, 1e-4])
LOOSE = jf.Spec(u_limit_V=[1e9] * 3)


@pytest.fixture(scope="module")
def problem():
    return default_problem(t_final=2.0, dt=1e-3)


@pytest.fixture(scope="module")
def problem_sat():
    return default_problem(t_final=2.0, dt=1e-3, saturate=True)


@pytest.fixture(scope="module")
def ctrl(problem):
    return jf.DecoupledSMC.build(problem.model, GAINS)


CONDITIONS = {
    "plain": Uncertainty(relative={"E": 0.03, "d31": 0.02}, tip_deflection_m=1e-3),
    "noisy+disturbed": Uncertainty(
        relative={"E": 0.03, "d31": 0.02},
        tip_deflection_m=1e-3,
        disturbance_torque_Nm=0.02,
        noise_std=[1e-6, 1e-12, 1e-12, 1e-5, 1e-10, 1e-10],
    ),
}


@pytest.mark.parametrize(("saturate", "condition"), [(False, "plain"), (True, "plain"), (False, "noisy+disturbed")])
def test_stream_engine_matches_simulate(problem, problem_sat, saturate, condition):
    # The two engines are the same jf.simulate with two recorders: running metrics in the
    # carry, or the stored trajectory and jf.trajectory_metrics.
    pr = problem_sat if saturate else problem
    unc = CONDITIONS[condition]
    s = sample(jax.random.key(0), N, unc)
    kw = dict(uncertainty=unc, progress=False, batch_size=BATCH)
    a = monte_carlo(pr.controller, s, pr, engine="stream", **kw)
    b = monte_carlo(pr.controller, s, pr, engine="simulate", **kw)
    pa, pb = a.per_sample, b.per_sample
    np.testing.assert_array_equal(pa["diverged"], pb["diverged"])
    np.testing.assert_array_equal(pa["diverged_step"], pb["diverged_step"])
    np.testing.assert_allclose(pa["peak_voltage_V"], pb["peak_voltage_V"], rtol=1e-9)
    np.testing.assert_allclose(pa["settle_time_s"], pb["settle_time_s"], rtol=1e-12)
    np.testing.assert_allclose(pa["max_modal_tip_m"], pb["max_modal_tip_m"], rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(pa["final_error_m"], pb["final_error_m"], rtol=1e-7, atol=1e-12)
    np.testing.assert_array_equal(pa["input_gain_error"], pb["input_gain_error"])
    # The initial tip deflection is really there: mode 1's peak is at least the deflection.
    ok = ~pa["diverged"]
    assert ok.sum() >= 2
    assert np.all(pa["max_modal_tip_m"][ok, 0] >= np.abs(np.asarray(s.tip_deflection))[ok] * (1 - 1e-12))
    assert a.nominal["peak_voltage_V"][1] > 1e4  # the paper gains' PZT voltages (README)
    assert a.summary["engine"] == "stream" and b.summary["engine"] == "simulate"


def test_samples_are_jf_simulate_on_the_sampled_plants(problem, ctrl):
    # Per sample: jf.simulate on build_model(params) with the sample's x0, torque and noise.
    unc = CONDITIONS["noisy+disturbed"]
    s = sample(jax.random.key(1), N, unc)
    res = monte_carlo(ctrl, s, problem, uncertainty=unc, progress=False, batch_size=BATCH, spec=LOOSE)
    std = jnp.asarray(unc.noise_vector(problem.model.n_states))
    for i in (0, 4):
        params = jax.tree_util.tree_map(lambda a, i=i: a[i], s.params)
        plant = jf.build_model(params)
        x0 = jnp.zeros(plant.n_states).at[1].set(s.tip_deflection[i] / plant.phi_tip[0])
        m = jf.simulate(
            plant,
            ctrl,
            problem.reference,
            t_final=problem.t_final,
            dt=problem.dt,
            x0=x0,
            disturbance=jnp.zeros(3).at[0].set(s.disturbance_torque[i]),
            noise=jf.SensorNoise(s.noise_key[i], std),
            record=jf.RunningMetrics(problem.spec.settle_tol, 10.0),
        )
        ps = res.per_sample
        assert ps["diverged_step"][i] == int(m.diverged_step)
        if ps["diverged"][i]:
            continue
        # A batched eigenproblem rounds differently from a single one (~1e-11 on the model's
        # entries), which the modal responses carry to ~1e-9 relative.
        np.testing.assert_allclose(ps["peak_voltage_V"][i], np.asarray(m.peak_voltage_V), rtol=1e-8)
        np.testing.assert_allclose(ps["max_modal_tip_m"][i], np.asarray(m.max_modal_tip_m), rtol=1e-7)
        np.testing.assert_allclose(ps["final_error_m"][i], np.asarray(m.final_error_m), rtol=1e-5, atol=1e-12)
        assert ps["settle_time_s"][i] == pytest.approx(float(m.settle_time_s), abs=1e-12)
        assert ps["input_gain_error"][i] == pytest.approx(float(ctrl.input_gain_error(plant)), rel=1e-9)
    assert res.per_sample["diverged"][4] and not res.per_sample["diverged"][0]  # both kinds were compared
    # The metrics come back as jf.Metrics too.
    assert isinstance(res.metrics, jf.Metrics) and res.metrics.peak_voltage_V.shape == (N, 3)


def test_same_seed_same_numbers_and_summary(problem, ctrl):
    runs = [monte_carlo(ctrl, sample(jax.random.key(7), N, MILD), problem, progress=False) for _ in range(2)]
    for k in runs[0].per_sample:
        np.testing.assert_array_equal(runs[0].per_sample[k], runs[1].per_sample[k])
    assert runs[0].summary["stats"] == runs[1].summary["stats"]
    other = monte_carlo(ctrl, sample(jax.random.key(8), N, MILD), problem, progress=False)
    assert not np.array_equal(other.per_sample["peak_voltage_V"], runs[0].per_sample["peak_voltage_V"])
    assert runs[0].summary["gains"]["eps"] == pytest.approx([0.1, 1e-3, 1e-4], rel=1e-12)
    assert runs[0].summary["controller"] == "DecoupledSMC" and runs[0].summary["switching"] == "tanh"


def test_forced_divergence_is_a_reported_failure(problem, ctrl):
    s = sample(jax.random.key(2), N, MILD)
    # Sample 3: a beam 10^4 times stiffer, far beyond RK4's stability region at this dt.
    E = np.asarray(s.params.E).copy()
    E[3] *= 1e4
    s = dataclasses.replace(s, params=dataclasses.replace(s.params, E=jnp.asarray(E)))
    res = monte_carlo(ctrl, s, problem, progress=False, batch_size=BATCH, spec=LOOSE)
    assert res.per_sample["diverged"].tolist() == [i == 3 for i in range(N)]
    assert res.summary["failures"]["diverged"] == 1
    assert res.summary["failures"]["diverged_indices"] == [3]
    assert res.diverged_indices.tolist() == [3]
    assert not res.per_sample["passed"][3]
    assert 0 < res.per_sample["diverged_step"][3] < problem.n_steps
    assert np.all(np.isnan(res.per_sample["peak_voltage_V"][3]))
    assert np.isnan(res.metrics.settle_time_s[3]) and bool(res.metrics.diverged[3])
    for name, st in res.summary["stats"].items():
        # The input-gain error is a property of the plant: the diverged one has it too.
        assert st["n"] == (N if name == "input_gain_error" else N - 1), name
        assert all(np.isfinite(st[k]) for k in ("mean", "p5", "p50", "p95", "worst")), name
    # The others settle with these wide voltage limits and pass.
    assert res.summary["n_pass"] == N - 1 and res.pass_rate == pytest.approx((N - 1) / N)
    json.dumps(res.summary)  # JSON-ready


def test_spec_decides_pass_and_failure_counts(problem, ctrl):
    s = sample(jax.random.key(3), N, MILD)
    res = monte_carlo(ctrl, s, problem, progress=False)
    # Paper gains: the PZT voltages are far beyond 200 V on every sample.
    assert res.pass_rate == 0.0 and res.summary["failures"]["voltage"]["input2"] == N
    assert res.summary["u_limit_V"] == [10.0, 200.0, 200.0]  # the problem's limits
    loose = monte_carlo(ctrl, s, problem, progress=False, spec=LOOSE)
    assert loose.pass_rate == 1.0
    # The default spec is the problem's.
    assert monte_carlo(ctrl, s, problem.replace(spec=LOOSE), progress=False).pass_rate == 1.0
    tight = monte_carlo(ctrl, s, problem, progress=False, spec=jf.Spec(u_limit_V=[1e9] * 3, settle_time_s=0.2))
    assert tight.pass_rate == 0.0 and tight.summary["failures"]["settle_time"] == N
    # The spec's settling band is the metrics' band: a wider one settles earlier.
    wide = monte_carlo(ctrl, s, problem, progress=False, spec=jf.Spec(u_limit_V=[1e9] * 3, settle_tol=0.1))
    assert np.all(wide.per_sample["settle_time_s"] < loose.per_sample["settle_time_s"])
    assert wide.summary["spec"]["settle_tol"] == 0.1
    with pytest.raises(ValueError, match="settle_time_s"):
        monte_carlo(ctrl, s, problem, progress=False, spec=jf.Spec(settle_time_s=99.0))


def test_noise_and_disturbance_change_the_response_reproducibly(problem, ctrl):
    base = dataclasses.replace(MILD, disturbance_torque_Nm=0.05)
    s = sample(jax.random.key(4), N, base)
    loose = jf.Spec(u_limit_V=[1e12] * 3)
    quiet = monte_carlo(ctrl, s, problem, uncertainty=base, progress=False, spec=loose)
    # A constant joint torque leaves a joint offset of its own sign (boundary-layer SMC).
    err = quiet.per_sample["final_error_m"][:, 0]
    torque = np.asarray(s.disturbance_torque)
    assert np.mean(np.sign(err) == np.sign(torque)) > 0.9
    noisy_unc = dataclasses.replace(base, noise_std=[1e-6, 1e-12, 1e-12, 1e-5, 1e-10, 1e-10])
    n1 = monte_carlo(ctrl, s, problem, uncertainty=noisy_unc, progress=False, spec=loose)
    n2 = monte_carlo(ctrl, s, problem, uncertainty=noisy_unc, progress=False, spec=loose)
    np.testing.assert_array_equal(n1.per_sample["peak_voltage_V"], n2.per_sample["peak_voltage_V"])
    assert np.all(n1.per_sample["peak_voltage_V"][:, 0] != quiet.per_sample["peak_voltage_V"][:, 0])
    # The nominal plant rides along noiseless and undisturbed.
    for k in ("peak_voltage_V", "final_error_m"):
        np.testing.assert_array_equal(n1.nominal[k], quiet.nominal[k])
    zero = monte_carlo(ctrl, s, problem, uncertainty=dataclasses.replace(base, noise_std=0.0), progress=False)
    np.testing.assert_array_equal(zero.per_sample["peak_voltage_V"], quiet.per_sample["peak_voltage_V"])


def test_clear_errors(problem, ctrl):
    s = sample(jax.random.key(0), N, MILD)
    fast = jf.DecoupledSMC.build(problem.model, jf.SMCGains.create([10.0] * 3, [10.0, 0.1, 0.01], [1e-4, 1e-6, 1e-7]))
    with pytest.raises(ValueError, match="stability limit"):
        monte_carlo(fast, s, problem, progress=False)
    with pytest.raises(ValueError, match=r"controller must be a jf\.Controller, got jf\.SMCGains"):
        monte_carlo(GAINS, s, problem, progress=False)
    with pytest.raises(ValueError, match=r"must return u of shape \(3,\)"):
        monte_carlo(dataclasses.replace(HubPD.build(problem.model), n_inputs=2), s, problem, progress=False)
    with pytest.raises(ValueError, match="batch_size must be a positive integer, got 0"):
        monte_carlo(ctrl, s, problem, batch_size=0, progress=False)
    with pytest.raises(ValueError, match=r"engine must be one of \('stream', 'simulate'\), got 'euler'"):
        monte_carlo(ctrl, s, problem, engine="euler", progress=False)
    with pytest.raises(ValueError, match="save_every must be a positive integer dividing the 2000 steps, got 3"):
        monte_carlo(ctrl, s, problem, engine="simulate", save_every=3, progress=False)
    with pytest.raises(ValueError, match=r"explode_m must be a finite number > 0 \[m\], got inf"):
        monte_carlo(ctrl, s, problem, explode_m=float("inf"), progress=False)
    with pytest.raises(ValueError, match=r"devices must lie in \[1, 1\]"):
        monte_carlo(ctrl, s, problem, devices=2, progress=False)
    with pytest.raises(ValueError, match=r"samples must be tuning\.Samples"):
        monte_carlo(ctrl, s.params, problem, progress=False)
    other = jf.LinkParams.paper().replace(E=7.5e10)
    with pytest.raises(ValueError, match="not build_model"):
        monte_carlo(ctrl, s, problem, nominal_params=other, progress=False)


def test_robust_evaluate_equals_the_vmapped_cost_and_its_gradient():
    pr = default_problem(t_final=0.1, dt=1e-3, saturate=True)
    plants = build_plants(sample(jax.random.key(5), 5, MILD).params)
    ctrl = pr.controller
    ref = jax.jit(lambda c: evaluate_batch_plants(pr, c, plants, "cvar", 0.6))(ctrl)
    got = robust_evaluate(pr, ctrl, plants, "cvar", 0.6, chunk_size=2)
    assert isinstance(got, tuning.cost.Evaluation)
    np.testing.assert_allclose(got.plant_costs, ref.plant_costs, rtol=1e-12)
    np.testing.assert_allclose(got.cost, ref.cost, rtol=1e-12)
    np.testing.assert_allclose(got.metrics.peak_voltage_V, ref.metrics.peak_voltage_V, rtol=1e-12)
    assert bool(got.feasible) == bool(ref.feasible)
    costs = np.asarray(ref.plant_costs)
    np.testing.assert_allclose(got.cost, np.sort(costs)[-2:].mean(), rtol=1e-12)  # CVaR_0.6 of 5: worst 2
    # Another reference: a 1 mm set-point of mode 1 is one unit of vibration cost more.
    other = jf.Setpoint(jnp.array([1.1 * np.pi / 4, 1e-3, 0.0]))
    moved = robust_evaluate(pr, ctrl, plants, "cvar", 0.6, reference=other, chunk_size=2)
    assert float(moved.terms.vibration) > float(got.terms.vibration) + 0.5

    def ref_cost(g):
        return evaluate_batch_plants(pr, ctrl.replace(gains=g), plants, "mean").cost

    # Under jit: called op by op, each gradient would compile every operation on its own.
    g_ref = jax.jit(jax.grad(ref_cost))(ctrl.gains)
    g_rev = jax.jit(jax.grad(lambda g: robust_cost(ctrl.replace(gains=g), pr, plants, chunk_size=2)))(ctrl.gains)
    g_fwd = jax.jit(jax.jacfwd(lambda g: robust_cost(ctrl.replace(gains=g), pr, plants, chunk_size=2)))(ctrl.gains)
    for name in ("lam", "k"):
        np.testing.assert_allclose(getattr(g_rev, name), getattr(g_ref, name), rtol=1e-8)
        np.testing.assert_allclose(getattr(g_fwd, name), getattr(g_ref, name), rtol=1e-8)
    with pytest.raises(ValueError, match="risk must be one of"):
        robust_cost(ctrl, pr, plants, risk="max")
    with pytest.raises(ValueError, match=r"cvar_alpha must lie in \[0, 1\), got 1.0"):
        robust_evaluate(pr, ctrl, plants, "cvar", 1.0)
    with pytest.raises(ValueError, match="chunk_size must be a positive integer, got 0"):
        robust_evaluate(pr, ctrl, plants, chunk_size=0)
    with pytest.raises(ValueError, match=r"plants must be a jf\.Model with a leading batch axis"):
        robust_evaluate(pr, ctrl, pr.model)


def test_cli_writes_every_output(tmp_path, capsys):
    out = tmp_path / "mc"
    gains_file = tmp_path / "gains.json"
    g = GAINS
    gains_file.write_text(
        json.dumps({"tuned": {"gains": {k: np.asarray(getattr(g, k)).tolist() for k in ("lam", "k", "eps")}}})
    )
    args = ["montecarlo", "--samples", "7", "--seed", "3", "--out", str(out), "--t-final", "1.5", "--dt", "1e-3"]
    args += ["--batch-size", "8", "--gains", str(gains_file), "--scale", "0.3", "--no-progress", "--host-devices", "1"]
    assert main([*args, "--screen", "3"]) == 0
    screen = json.loads((out / "screen.json").read_text())
    assert [r["source"] for r in screen["rows"]] == [*tuning.DEFAULT_RELATIVE, "patch_shift_m"]
    assert screen["n"] == 3 and screen["rows"][0]["spread"] == pytest.approx(0.3 * tuning.DEFAULT_RELATIVE["E"])
    assert (out / "screen.png").stat().st_size > 10_000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_samples"] == 7 and summary["seed"] == 3
    assert set(summary["stats"]["peak_voltage_pzt1_V"]) == {"n", "mean", "p5", "p50", "p95", "worst"}
    np.testing.assert_allclose(summary["gains"]["eps"], [0.1, 1e-3, 1e-4], rtol=1e-12)
    with np.load(out / "samples.npz") as z:
        assert z["metric_peak_voltage_V"].shape == (7, 3)
        assert z["deviation_d31"].shape == (7, 2)
    lines = (out / "samples.csv").read_text().splitlines()
    assert len(lines) == 8 and lines[0].startswith("index,passed,diverged")
    assert "input_gain_error" in lines[0].split(",")
    for name in ("histograms.png", "scatter.png"):
        assert (out / name).stat().st_size > 10_000
    assert not list(out.glob(".*.tmp"))  # written atomically: no temporary file left
    text = capsys.readouterr().out
    assert "pass rate" in text and "one source of uncertainty at a time, 3 samples each" in text
    # Same seed, same numbers.
    args[args.index("--out") + 1] = str(tmp_path / "again")
    assert main(args) == 0
    again = json.loads((tmp_path / "again" / "summary.json").read_text())
    assert again["stats"] == summary["stats"]


def test_cli_bad_input_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"something": 1}))
    assert main(["montecarlo", "--samples", "4", "--out", str(tmp_path), "--gains", str(bad)]) == 2
    assert "holds no gains" in capsys.readouterr().err
    assert main(["montecarlo", "--samples", "4", "--out", str(tmp_path), "--dt", "-1"]) == 2
    assert "--dt" in capsys.readouterr().err
    # Refused before the study runs: nothing is written.
    none = tmp_path / "none"
    assert main(["montecarlo", "--samples", "4", "--out", str(none), "--uncertainty", "none", "--screen", "2"]) == 2
    assert "--screen: the uncertainty varies no parameter" in capsys.readouterr().err
    assert not none.exists()
    assert main(["montecarlo", "--samples", "4", "--out", str(none), "--spread", "xi=2"]) == 2
    assert "relative['xi'] = 2 must lie in [0, 1)" in capsys.readouterr().err
    fast = tmp_path / "fast.json"
    fast.write_text(json.dumps({"lam": [10.0] * 3, "k": [10.0, 0.1, 0.01], "eps": [1e-4, 1e-6, 1e-7]}))
    assert main(["montecarlo", "--samples", "4", "--out", str(none), "--gains", str(fast)]) == 2
    assert "beyond RK4's stability limit" in capsys.readouterr().err
    assert not none.exists()


def _motor_part(problem, ctrl):
    """C A B_motor G: the share of each decoupled channel that the motor carries."""
    m = problem.model
    b = np.asarray(m.B).copy()
    b[:, 1:] = 0.0
    return np.asarray(m.C) @ np.asarray(m.A) @ b @ np.asarray(ctrl.G)


def test_input_gain_error_is_the_decoupling_mismatch(problem, ctrl):
    # The motor column of B is proportional to k_m, so on a plant with k_m (1 + d) the
    # decoupled input gain is I + d * C A B_motor G exactly.
    s = sample(jax.random.key(5), N, Uncertainty(relative={"k_m": 0.05}, patch_shift_m=0.0))
    res = monte_carlo(ctrl, s, problem, progress=False, batch_size=BATCH)
    motor = _motor_part(problem, ctrl)
    expected = np.abs(np.asarray(s.deviation["k_m"])) * np.max(np.abs(motor))
    np.testing.assert_allclose(res.per_sample["input_gain_error"], expected, rtol=1e-6)
    assert res.nominal["input_gain_error"] < 1e-8
    # The motor and the PZTs cancel each other ~100-fold in the joint channel: a 1 % motor
    # constant error is already a >100 % error of a channel gain.
    assert np.max(np.abs(motor)) > 100
    st = res.summary["stats"]["input_gain_error"]
    assert st["n"] == N and st["worst"] == pytest.approx(expected.max(), rel=1e-6)
    # The error follows |d|: it spreads over the samples, the nominal one at zero.
    assert st["p5"] < st["p95"]


def test_screen_varies_one_source_at_a_time(problem, ctrl):
    unc = Uncertainty(relative={"xi": 0.5, "k_m": 0.05}, patch_shift_m=1e-3)
    table = tuning.screen(ctrl, jax.random.key(2), N, problem, unc, progress=False, batch_size=BATCH)
    assert [r["source"] for r in table["rows"]] == ["xi", "k_m", "patch_shift_m"]
    rows = {r["source"]: r for r in table["rows"]}
    assert rows["xi"]["spread"] == 0.5 and rows["patch_shift_m"]["spread"] == 1e-3
    # Damping does not enter B: the decoupled input gain stays exact; k_m does.
    assert rows["xi"]["input_gain_error_worst"] < 1e-8
    assert rows["k_m"]["input_gain_error_worst"] > 0.5
    # The "all" row is the full study with the same key.
    full = monte_carlo(ctrl, sample(jax.random.key(2), N, unc), problem, progress=False, batch_size=BATCH)
    assert table["all"]["pass_rate"] == full.pass_rate
    assert table["all"]["diverged"] == full.summary["failures"]["diverged"]
    one = monte_carlo(ctrl, sample(jax.random.key(2), N, Uncertainty(relative={"k_m": 0.05}, patch_shift_m=0.0)),
                      problem, progress=False, batch_size=BATCH)  # fmt: skip
    assert rows["k_m"]["pass_rate"] == one.pass_rate
    with pytest.raises(ValueError, match="varies no parameter"):
        tuning.screen(ctrl, jax.random.key(2), N, problem, Uncertainty.none(), progress=False)


def test_build_plants_compiles_once_per_batch_shape(monkeypatch):
    from tuning.montecarlo.robust import plant_builder

    # Count traces of build_model (a jitted function retraces exactly when it recompiles).
    traces = []
    real = jf.build_model
    monkeypatch.setattr(jf, "build_model", lambda *a, **k: traces.append(1) or real(*a, **k))
    plant_builder.cache_clear()
    a = sample(jax.random.key(0), 3, MILD).params
    b = sample(jax.random.key(1), 3, MILD).params
    pa = build_plants(a)
    pb = build_plants(b)  # new parameters, same batch shape: no new compilation
    assert len(traces) == 1
    plant_builder.cache_clear()
    assert not np.array_equal(np.asarray(pa.A), np.asarray(pb.A))
    # A batched eigenproblem rounds differently from a single one (measured ~5e-11 relative
    # on the 10^6-sized stiffness entries).
    one = jf.build_model(jax.tree_util.tree_map(lambda x: x[1], a))
    np.testing.assert_allclose(np.asarray(pa.A[1]), np.asarray(one.A), rtol=1e-9, atol=0)
    with pytest.raises(ValueError, match="params must hold a batch of parameter sets"):
        build_plants(jf.LinkParams.paper())


def test_robust_memory_bench_measures_one_step(tmp_path, capsys):
    out = tmp_path / "mem"
    args = ["robust-memory", "--plants", "3", "--chunk-size", "2", "--t-final", "0.05", "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "one robust tuning step: risk pass" in text and "peak RSS" in text
    (row,) = json.loads((out / "robust_memory.json").read_text())["rows"]
    assert row["plants"] == 3 and row["chunk_size"] == 2 and row["checkpoint"] is True
    assert row["peak_rss_MiB"] >= row["rss_before_step_MiB"] > 50
    assert row["grad_finite"] and 0.0 <= row["value"] <= 1.0  # a soft failure rate
    assert main(["robust-memory", "--t-final", "0.0105", "--dt", "1e-3", "--out", str(out)]) == 2
    assert "multiple of --dt" in capsys.readouterr().err
    for bad in ("inf", "nan", "-1"):
        assert main(["robust-memory", "--t-final", bad, "--out", str(out)]) == 2
        assert "--t-final must be a finite number > 0" in capsys.readouterr().err
    # A step the problem refuses is an input error before any child process runs (no robust_memory.json).
    assert main(["robust-memory", "--t-final", "2", "--dt", "1", "--out", str(tmp_path / "big-dt")]) == 2
    assert "--dt 1: problem.eps_rate must lie in (0, 1.39]" in capsys.readouterr().err
    assert not (tmp_path / "big-dt").exists()


def test_slew_time_percentiles_count_unfinished_and_diverged_samples_as_infinitely_late():
    from tuning.montecarlo.stats import slew_time_percentiles

    done = np.linspace(0.5, 0.7, 19)
    median = (done[9] + done[10]) / 2  # of 20 samples, one of them later than every finished one
    # One unfinished slew (inf) in 20 puts p95 on it: None, not the largest float.
    assert slew_time_percentiles({"slew_time_s": np.append(done, np.inf)}) == [pytest.approx(median), None]
    assert slew_time_percentiles({"slew_time_s": np.append(done, np.nan)}) == [pytest.approx(median), None]
    assert slew_time_percentiles({"slew_time_s": np.full(4, np.inf)}) == [None, None]
    p50, p95 = slew_time_percentiles({"slew_time_s": np.append(done, 0.8)})
    assert p50 == pytest.approx(median) and 0.7 < p95 < 0.8
