"""Monte Carlo robustness: engines against jaxflex.simulate, reproducibility, divergence, robust cost."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
import tuning
from jaxflex.cli import main
from tuning.cost import evaluate_batch_plants
from tuning.montecarlo import Spec, build_plants, monte_carlo, robust_cost, robust_evaluate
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


@pytest.fixture(scope="module")
def problem():
    return default_problem(t_final=2.0, dt=1e-3)


@pytest.fixture(scope="module")
def problem_sat():
    return default_problem(t_final=2.0, dt=1e-3, saturate=True)


@pytest.mark.parametrize("saturate", [False, True])
def test_stream_engine_matches_simulate(problem, problem_sat, saturate):
    pr = problem_sat if saturate else problem
    s = sample(jax.random.key(0), N, Uncertainty(relative={"E": 0.03, "d31": 0.02}, tip_deflection_m=1e-3))
    gains = jf.SMCGains.paper()
    a = monte_carlo(gains, s, pr, progress=False, engine="stream", batch_size=BATCH)
    b = monte_carlo(gains, s, pr, progress=False, engine="simulate", batch_size=BATCH)
    pa, pb = a.per_sample, b.per_sample
    np.testing.assert_array_equal(pa["diverged"], pb["diverged"])
    np.testing.assert_allclose(pa["peak_voltage_V"], pb["peak_voltage_V"], rtol=1e-9)
    np.testing.assert_allclose(pa["settle_time_s"], pb["settle_time_s"], rtol=1e-12)
    np.testing.assert_allclose(pa["max_modal_tip_m"], pb["max_modal_tip_m"], rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(pa["final_error_m"], pb["final_error_m"], rtol=1e-7, atol=1e-12)
    # The initial tip deflection is really there: mode 1's peak is at least the deflection.
    ok = ~pa["diverged"]
    assert ok.sum() >= 2
    assert np.all(pa["max_modal_tip_m"][ok, 0] >= np.abs(np.asarray(s.tip_deflection))[ok] * (1 - 1e-12))
    assert a.nominal["peak_voltage_V"][1] > 1e4  # the paper gains' PZT voltages (DESIGN.md)


def test_same_seed_same_numbers_and_summary(problem):
    gains = GAINS
    runs = [monte_carlo(gains, sample(jax.random.key(7), N, MILD), problem, progress=False) for _ in range(2)]
    for k in runs[0].per_sample:
        np.testing.assert_array_equal(runs[0].per_sample[k], runs[1].per_sample[k])
    assert runs[0].summary["stats"] == runs[1].summary["stats"]
    other = monte_carlo(gains, sample(jax.random.key(8), N, MILD), problem, progress=False)
    assert not np.array_equal(other.per_sample["peak_voltage_V"], runs[0].per_sample["peak_voltage_V"])


def test_forced_divergence_is_a_reported_failure(problem):
    s = sample(jax.random.key(2), N, MILD)
    # Sample 3: a beam 10^4 times stiffer, far beyond RK4's stability region at this dt.
    E = np.asarray(s.params.E).copy()
    E[3] *= 1e4
    s = dataclasses.replace(s, params=dataclasses.replace(s.params, E=jnp.asarray(E)))
    res = monte_carlo(GAINS, s, problem, progress=False, batch_size=BATCH, spec=Spec(u_limit_V=[1e9] * 3))
    assert res.per_sample["diverged"].tolist() == [i == 3 for i in range(N)]
    assert res.summary["failures"]["diverged"] == 1
    assert res.summary["failures"]["diverged_indices"] == [3]
    assert res.diverged_indices.tolist() == [3]
    assert not res.per_sample["passed"][3]
    assert 0 < res.per_sample["diverged_step"][3] < problem.n_steps
    assert np.all(np.isnan(res.per_sample["peak_voltage_V"][3]))
    for name, st in res.summary["stats"].items():
        # The input-gain error is a property of the plant: the diverged one has it too.
        assert st["n"] == (N if name == "input_gain_error" else N - 1), name
        assert all(np.isfinite(st[k]) for k in ("mean", "p5", "p50", "p95", "worst")), name
    # The others settle with these wide voltage limits and pass.
    assert res.summary["n_pass"] == N - 1 and res.pass_rate == pytest.approx((N - 1) / N)
    json.dumps(res.summary)  # JSON-ready


def test_spec_decides_pass_and_failure_counts(problem):
    s = sample(jax.random.key(3), N, MILD)
    gains = GAINS
    res = monte_carlo(gains, s, problem, progress=False)
    # Paper gains: the PZT voltages are far beyond 200 V on every sample.
    assert res.pass_rate == 0.0 and res.summary["failures"]["voltage"]["input2"] == N
    loose = monte_carlo(gains, s, problem, progress=False, spec=Spec(u_limit_V=[1e9] * 3))
    assert loose.pass_rate == 1.0
    tight = monte_carlo(gains, s, problem, progress=False, spec=Spec(u_limit_V=[1e9] * 3, settle_time_s=0.2))
    assert tight.pass_rate == 0.0 and tight.summary["failures"]["settle_time"] == N
    with pytest.raises(ValueError, match="settle_time_s"):
        monte_carlo(gains, s, problem, progress=False, spec=Spec(settle_time_s=99.0))


def test_noise_and_disturbance_change_the_response_reproducibly(problem):
    base = dataclasses.replace(MILD, disturbance_torque_Nm=0.05)
    gains = GAINS
    s = sample(jax.random.key(4), N, base)
    loose = Spec(u_limit_V=[1e12] * 3)
    quiet = monte_carlo(gains, s, problem, uncertainty=base, progress=False, spec=loose)
    # A constant joint torque leaves a joint offset of its own sign (boundary-layer SMC).
    err = quiet.per_sample["final_error_m"][:, 0]
    torque = np.asarray(s.disturbance_torque)
    assert np.mean(np.sign(err) == np.sign(torque)) > 0.9
    noisy_unc = dataclasses.replace(base, noise_std=[1e-6, 1e-12, 1e-12, 1e-5, 1e-10, 1e-10])
    n1 = monte_carlo(gains, s, problem, uncertainty=noisy_unc, progress=False, spec=loose)
    n2 = monte_carlo(gains, s, problem, uncertainty=noisy_unc, progress=False, spec=loose)
    np.testing.assert_array_equal(n1.per_sample["peak_voltage_V"], n2.per_sample["peak_voltage_V"])
    assert np.all(n1.per_sample["peak_voltage_V"][:, 0] != quiet.per_sample["peak_voltage_V"][:, 0])
    zero = monte_carlo(gains, s, problem, uncertainty=dataclasses.replace(base, noise_std=0.0), progress=False)
    np.testing.assert_array_equal(zero.per_sample["peak_voltage_V"], quiet.per_sample["peak_voltage_V"])
    with pytest.raises(ValueError, match='engine="stream"'):
        monte_carlo(gains, s, problem, uncertainty=noisy_unc, engine="simulate", progress=False)


def test_clear_errors(problem):
    s = sample(jax.random.key(0), N, MILD)
    fast = jf.SMCGains.create([10.0] * 3, [10.0, 0.1, 0.01], [1e-4, 1e-6, 1e-7])
    with pytest.raises(ValueError, match="stability limit"):
        monte_carlo(fast, s, problem, progress=False)
    with pytest.raises(ValueError, match="batch_size"):
        monte_carlo(jf.SMCGains.paper(), s, problem, batch_size=0, progress=False)
    with pytest.raises(ValueError, match="engine must be one of"):
        monte_carlo(jf.SMCGains.paper(), s, problem, engine="euler", progress=False)
    other = jf.LinkParams.paper().replace(E=7.5e10)
    with pytest.raises(ValueError, match="not build_model"):
        monte_carlo(jf.SMCGains.paper(), s, problem, nominal_params=other, progress=False)


def test_robust_evaluate_equals_the_vmapped_cost_and_its_gradient():
    pr = default_problem(t_final=0.1, dt=1e-3, saturate=True)
    plants = build_plants(sample(jax.random.key(5), 5, MILD).params)
    gains = jf.SMCGains.paper()
    ref = evaluate_batch_plants(pr, gains, plants, "cvar", 0.6)
    got = robust_evaluate(pr, gains, plants, "cvar", 0.6, chunk_size=2)
    np.testing.assert_allclose(got["plant_costs"], ref["plant_costs"], rtol=1e-12)
    np.testing.assert_allclose(got["cost"], ref["cost"], rtol=1e-12)
    np.testing.assert_allclose(got["peak_voltage_V"], ref["peak_voltage_V"], rtol=1e-12)
    assert bool(got["feasible"]) == bool(ref["feasible"])
    costs = np.asarray(ref["plant_costs"])
    np.testing.assert_allclose(got["cost"], np.sort(costs)[-2:].mean(), rtol=1e-12)  # CVaR_0.6 of 5: worst 2

    def ref_cost(g):
        return evaluate_batch_plants(pr, g, plants, "mean")["cost"]

    g_ref = jax.grad(ref_cost)(gains)
    g_rev = jax.grad(lambda g: robust_cost(g, pr, plants, chunk_size=2))(gains)
    g_fwd = jax.jacfwd(lambda g: robust_cost(g, pr, plants, chunk_size=2))(gains)
    for name in ("lam", "k"):
        np.testing.assert_allclose(getattr(g_rev, name), getattr(g_ref, name), rtol=1e-8)
        np.testing.assert_allclose(getattr(g_fwd, name), getattr(g_ref, name), rtol=1e-8)
    with pytest.raises(ValueError, match="risk must be one of"):
        robust_cost(gains, pr, plants, risk="max")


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


def _motor_part(problem):
    """C A B_motor G: the share of each decoupled channel that the motor carries."""
    m, dec = problem.model, problem.decoupling
    b = np.asarray(m.B).copy()
    b[:, 1:] = 0.0
    return np.asarray(m.C) @ np.asarray(m.A) @ b @ np.asarray(dec.G)


def test_input_gain_error_is_the_decoupling_mismatch(problem):
    # The motor column of B is proportional to k_m, so on a plant with k_m (1 + d) the
    # decoupled input gain is I + d * C A B_motor G exactly.
    s = sample(jax.random.key(5), N, Uncertainty(relative={"k_m": 0.05}, patch_shift_m=0.0))
    res = monte_carlo(GAINS, s, problem, progress=False, batch_size=BATCH)
    expected = np.abs(np.asarray(s.deviation["k_m"])) * np.max(np.abs(_motor_part(problem)))
    np.testing.assert_allclose(res.per_sample["input_gain_error"], expected, rtol=1e-6)
    assert res.nominal["input_gain_error"] < 1e-8
    # The motor and the PZTs cancel each other ~100-fold in the joint channel: a 1 % motor
    # constant error is already a >100 % error of a channel gain.
    assert np.max(np.abs(_motor_part(problem))) > 100
    st = res.summary["stats"]["input_gain_error"]
    assert st["n"] == N and st["worst"] == pytest.approx(expected.max(), rel=1e-6)
    # The error follows |d|: it spreads over the samples, the nominal one at zero.
    assert res.summary["stats"]["input_gain_error"]["p5"] < res.summary["stats"]["input_gain_error"]["p95"]


def test_screen_varies_one_source_at_a_time(problem):
    unc = Uncertainty(relative={"xi": 0.5, "k_m": 0.05}, patch_shift_m=1e-3)
    table = tuning.screen(GAINS, jax.random.key(2), N, problem, unc, progress=False, batch_size=BATCH)
    assert [r["source"] for r in table["rows"]] == ["xi", "k_m", "patch_shift_m"]
    rows = {r["source"]: r for r in table["rows"]}
    assert rows["xi"]["spread"] == 0.5 and rows["patch_shift_m"]["spread"] == 1e-3
    # Damping does not enter B: the decoupled input gain stays exact; k_m does.
    assert rows["xi"]["input_gain_error_worst"] < 1e-8
    assert rows["k_m"]["input_gain_error_worst"] > 0.5
    # The "all" row is the full study with the same key.
    full = monte_carlo(GAINS, sample(jax.random.key(2), N, unc), problem, progress=False, batch_size=BATCH)
    assert table["all"]["pass_rate"] == full.pass_rate
    assert table["all"]["diverged"] == full.summary["failures"]["diverged"]
    one = monte_carlo(GAINS, sample(jax.random.key(2), N, Uncertainty(relative={"k_m": 0.05}, patch_shift_m=0.0)),
                      problem, progress=False, batch_size=BATCH)  # fmt: skip
    assert rows["k_m"]["pass_rate"] == one.pass_rate
    with pytest.raises(ValueError, match="varies no parameter"):
        tuning.screen(GAINS, jax.random.key(2), N, problem, Uncertainty.none(), progress=False)


def test_build_plants_compiles_once_per_batch_shape():
    from tuning.montecarlo import _plant_builder

    a = sample(jax.random.key(0), 3, MILD).params
    b = sample(jax.random.key(1), 3, MILD).params
    pa = build_plants(a)
    fn = _plant_builder(40, 2, True)
    before = fn._cache_size()
    pb = build_plants(b)  # new parameters, same batch shape: no new compilation
    assert fn._cache_size() == before >= 1
    assert not np.array_equal(np.asarray(pa.A), np.asarray(pb.A))
    # A batched eigenproblem rounds differently from a single one (measured ~5e-11 relative
    # on the 10^6-sized stiffness entries).
    one = jf.build_model(jax.tree_util.tree_map(lambda x: x[1], a))
    np.testing.assert_allclose(np.asarray(pa.A[1]), np.asarray(one.A), rtol=1e-9, atol=0)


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
