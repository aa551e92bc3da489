"""``jaxflex bench`` on tiny sizes: the agreement checks, the JSON it writes, never a time.

The baselines (numba, python-control) are an optional extra; the tests that need them skip
when they are absent, and the jaxflex rows are tested without them.
"""

import json

import numpy as np
import pytest

import jaxflex as jf
from jaxflex.cli import build_parser
from tuning import bench

TINY = bench.Sizes(
    t_final=0.01,
    dt=1e-4,
    batch_sizes=(2, 4),
    batch_t_final=0.005,
    grad_t_final=0.2,
    mc_samples=3,
    mc_t_final=0.2,
    tune_iterations=1,
    tune_t_final=0.2,
    repeats=1,
    slow_repeats=1,
    label="custom",
)

TOP_KEYS = {"date", "machine", "sizes", "baselines", "rows", "targets", "agreement", "all_agree", "wall_s"}
MACHINE_KEYS = {"cpu", "cores", "load_average", "versions", "jax_backend", "jax_devices", "x64"}
TIMING_KEYS = {"name", "median_s", "min_s", "runs_s"}


@pytest.fixture(scope="module")
def loop():
    return bench.paper_loop(TINY.t_final, TINY.dt)


@pytest.fixture(scope="module")
def jaxflex_only(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    rows = ("single", "batch", "gradient", "monte_carlo")
    results = bench.run_benchmarks(TINY, out, baselines=False, rows=rows, log=lambda line: None)
    return results, json.loads((out / "bench.json").read_text())


def test_json_keys_and_machine(jaxflex_only):
    results, written = jaxflex_only
    assert TOP_KEYS <= set(written)
    assert MACHINE_KEYS <= set(written["machine"])
    assert written["machine"]["cores"] >= 1
    assert written["machine"]["versions"]["jax"]
    assert set(written["rows"]) == {"single", "batch", "gradient", "monte_carlo"}
    assert written["baselines"] is False
    assert written["sizes"]["batch_sizes"] == list(TINY.batch_sizes)
    # The written file holds what the run returned (numbers round-trip through JSON).
    assert written["all_agree"] == results["all_agree"]
    assert len(written["agreement"]) == len(results["agreement"])


def test_jaxflex_rows_agree_without_baselines(jaxflex_only):
    results, _ = jaxflex_only
    single = results["rows"]["single"]
    names = [e["name"] for e in single["entries"]]
    assert names[0] == "jaxflex jit, final state"
    assert not any("numba" in n or "solve_ivp" in n or "python-control" in n for n in names)
    for e in single["entries"]:
        assert TIMING_KEYS <= set(e)
        assert len(e["runs_s"]) == TINY.repeats
        assert e["disagreement"] <= bench.AGREEMENT_RTOL
    assert single["n_steps"] == round(TINY.t_final / TINY.dt)
    assert results["rows"]["batch"]["n_steps"] == round(TINY.batch_t_final / TINY.dt)
    for batch, size in zip(results["rows"]["batch"]["batches"], TINY.batch_sizes):
        assert batch["batch"] == size
        assert batch["trajectory_steps"] == size * results["rows"]["batch"]["n_steps"]
        assert all(e["disagreement"] <= bench.AGREEMENT_RTOL for e in batch["entries"])
    assert results["all_agree"]
    assert all(c["ok"] for c in results["agreement"])


def test_gradient_row_matches_finite_differences(jaxflex_only):
    results, _ = jaxflex_only
    grad = results["rows"]["gradient"]
    assert grad["n_params"] == len(grad["gradient"]) == len(grad["fd_gradient"]) == len(grad["params"])
    assert np.all(np.isfinite(grad["gradient"]))
    assert np.any(np.asarray(grad["gradient"]) != 0.0)
    assert grad["gradient_disagreement"] <= bench.GRADIENT_RTOL
    assert grad["value_disagreement"] <= 1e-12
    names = [e["name"] for e in grad["entries"]]
    assert any(n.startswith("value_and_grad") for n in names)
    assert any(n.startswith("central differences") for n in names)
    # Only the gradient target is judged without baselines; its ratio is the measured one.
    (target,) = results["targets"]
    vg = next(e for e in grad["entries"] if e["name"].startswith("value_and_grad"))
    fwd = next(e for e in grad["entries"] if e["name"].startswith("forward simulation"))
    assert target["measured"] == pytest.approx(vg["median_s"] / fwd["median_s"])
    assert target["met"] == (target["measured"] <= bench.TARGETS["grad_vs_forward"])


def test_monte_carlo_row_checks_samples_against_simulate(jaxflex_only):
    results, _ = jaxflex_only
    mc = results["rows"]["monte_carlo"]
    assert mc["samples"] == TINY.mc_samples
    assert mc["checked_samples"] == [0, 1, 2]
    assert mc["disagreement"] <= bench.AGREEMENT_RTOL
    assert 0.0 <= mc["pass_rate"] <= 1.0


def test_table_lists_every_row_and_the_agreement(jaxflex_only):
    results, _ = jaxflex_only
    table = bench.format_table(results)
    for text in ("jaxflex jit, final state", "jaxflex vmap, one device", "value_and_grad", "tuning.monte_carlo"):
        assert text in table
    assert "agreement: all checks pass" in table


def test_agreement_check_fails_on_a_disagreeing_implementation():
    entry = {"name": "wrong", "median_s": 1.0, "min_s": 1.0, "runs_s": [1.0], "disagreement": 1e-3}
    rows = {"single": {"entries": [entry]}}
    (check,) = bench.agreement_checks(rows)
    assert not check["ok"]
    assert check["tolerance"] == bench.AGREEMENT_RTOL


def test_state_disagreement_is_relative_to_each_state_scale():
    x_ref = np.array([1.0, 1e-6])
    scale = np.array([2.0, 1e-3])
    assert bench.state_disagreement(x_ref, x_ref, scale) == 0.0
    assert bench.state_disagreement(x_ref + np.array([0.0, 1e-9]), x_ref, scale) == pytest.approx(1e-6)
    assert bench.state_disagreement(x_ref + np.array([2e-6, 0.0]), x_ref, scale) == pytest.approx(1e-6)


def test_numpy_rk4_reproduces_simulate(loop):
    x = bench.numpy_rk4(loop)
    x_ref = np.asarray(bench.jaxflex_final_state(loop)(*(np.asarray(g) for g in (loop.lam, loop.k, loop.eps))))
    np.testing.assert_allclose(x, x_ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(x_ref)))


def test_state_major_probe_equals_vmap(loop):
    import jax

    lam, k, eps = bench.batch_gains(loop, 3, seed=1)
    assert not np.allclose(lam[0], lam[1])  # the batch really has different gains
    x_vmap = np.asarray(jax.vmap(bench.jaxflex_final_state(loop))(lam, k, eps))
    x_probe = np.asarray(bench.state_major_batch(loop)(lam, k, eps))
    scale = np.max(np.abs(x_vmap), axis=0)
    assert bench.state_disagreement(x_probe, x_vmap, scale) <= 1e-10


def test_solve_ivp_agrees_with_rk4(loop):
    pytest.importorskip("scipy")
    x, stats = bench.solve_ivp_final(loop)
    x_ref = bench.numpy_rk4(loop)
    traj = jf.simulate(loop.model, loop.decoupling, loop.gains(), loop.y_ref, t_final=loop.t_final, dt=loop.dt)
    scale = np.max(np.abs(np.asarray(traj.x)), axis=0)
    assert stats["nfev"] > 0
    assert bench.state_disagreement(x, x_ref, scale) <= bench.AGREEMENT_RTOL


def test_unstable_batch_is_refused(loop):
    lam, k, eps = bench.batch_gains(loop, 2)
    with pytest.raises(ValueError, match="batch gains need dt"):
        bench.check_batch_stable(loop, lam, k, eps / 100.0)


def test_sizes_are_validated():
    with pytest.raises(ValueError, match="batch sizes"):
        bench.run_benchmarks(bench.Sizes(batch_sizes=(0,)), None, baselines=False)
    with pytest.raises(ValueError, match="unknown rows"):
        bench.run_benchmarks(TINY, None, baselines=False, rows=("nope",))


def test_cli_registers_bench():
    args = build_parser().parse_args(["bench", "--quick", "--no-baselines", "--rows", "single", "--out", "x"])
    assert args.quick and args.no_baselines and args.rows == "single" and args.out == "x"
    assert args.func is bench._run_cli


def test_baselines_agree_with_jaxflex(tmp_path):
    pytest.importorskip("numba")
    pytest.importorskip("control")
    pytest.importorskip("scipy")
    results = bench.run_benchmarks(TINY, tmp_path, rows=("single", "batch"), log=lambda line: None)
    names = [e["name"] for e in results["rows"]["single"]["entries"]]
    for text in ("numba RK4 loop", "scipy solve_ivp", "numpy RK4 loop", "python-control"):
        assert any(n.startswith(text) for n in names), text
    ivp = next(e for e in results["rows"]["single"]["entries"] if e["name"].startswith("scipy solve_ivp"))
    assert ivp["rhs_evaluations"] > 0
    for batch in results["rows"]["batch"]["batches"]:
        assert any(e["name"].startswith("numba RK4 loop, prange") for e in batch["entries"])
    assert results["all_agree"], [c for c in results["agreement"] if not c["ok"]]
    kinds = {t["target"].split(":")[0] for t in results["targets"]}
    assert {"row 1", f"row 2 (batch {TINY.batch_sizes[0]})"} <= kinds
    assert json.loads((tmp_path / "bench.json").read_text())["baselines"] is True


def test_tune_row_runs_the_command(tmp_path):
    row = bench.row_tune(TINY, tmp_path)
    assert row["iterations"] == TINY.tune_iterations
    assert row["simulations"] >= row["iterations"]
    assert row["t_final"] == TINY.tune_t_final
    assert row["command"].startswith("jaxflex tune")
    assert not list(tmp_path.iterdir())  # the run's folder is removed afterwards
