"""``jaxflex bench`` on tiny sizes: the agreement checks, the JSON it writes, the before/after
comparison, never a time.

The baselines (numba, python-control) are an optional extra; the tests that need them skip
when they are absent, and the jaxflex rows are tested without them.
"""

import ast
import copy
import importlib.util
import json
import pathlib

import jax
import numpy as np
import pytest

import jaxflex as jf
from benchmarks import bench, memory_bench
from jaxflex.cli import build_parser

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
TIMING_KEYS = {"name", "kind", "median_s", "min_s", "runs_s"}
BENCH_DIR = pathlib.Path(bench.__file__).resolve().parent


@pytest.fixture(scope="module")
def loop():
    return bench.paper_loop(TINY.t_final, TINY.dt)


@pytest.fixture(scope="module")
def simulation_rows(tmp_path_factory):
    """Rows 1 and 2 (the core alone), without baselines; the results and the written bench.json."""
    out = tmp_path_factory.mktemp("bench")
    results = bench.run_benchmarks(TINY, out, baselines=False, rows=("single", "batch"), log=lambda line: None)
    return results, json.loads((out / "bench.json").read_text())


@pytest.fixture(scope="module")
def gradient_row():
    """Row 3 (tuning's cost through the tuner's space)."""
    return bench.run_benchmarks(TINY, None, baselines=False, rows=("gradient",), log=lambda line: None)


@pytest.fixture(scope="module")
def monte_carlo_row():
    """Row 4 (tuning.monte_carlo)."""
    return bench.run_benchmarks(TINY, None, baselines=False, rows=("monte_carlo",), log=lambda line: None)


def test_json_keys_and_machine(simulation_rows):
    results, written = simulation_rows
    assert TOP_KEYS <= set(written)
    assert MACHINE_KEYS <= set(written["machine"])
    assert written["machine"]["cores"] >= 1
    assert written["machine"]["versions"]["jax"]
    assert set(written["rows"]) == {"single", "batch"}
    assert written["baselines"] is False
    assert written["sizes"]["batch_sizes"] == list(TINY.batch_sizes)
    # The written file holds what the run returned (numbers round-trip through JSON).
    assert written["all_agree"] == results["all_agree"]
    assert len(written["agreement"]) == len(results["agreement"])


def test_jaxflex_rows_agree_without_baselines(simulation_rows):
    results, _ = simulation_rows
    single = results["rows"]["single"]
    names = [e["name"] for e in single["entries"]]
    assert names == [
        "jaxflex jit, final state",
        "jaxflex jit, every step stored",
        "jaxflex simulate() call (eager checks included)",
    ]
    for e in single["entries"]:
        assert TIMING_KEYS <= set(e)
        assert e["kind"] == "jaxflex"
        assert len(e["runs_s"]) == TINY.repeats
        assert e["disagreement"] <= bench.AGREEMENT_RTOL
    assert single["n_steps"] == round(TINY.t_final / TINY.dt)
    batch_row = results["rows"]["batch"]
    assert batch_row["n_steps"] == round(TINY.batch_t_final / TINY.dt)
    assert "removed" in batch_row["note"]
    for batch, size in zip(batch_row["batches"], TINY.batch_sizes):
        assert batch["batch"] == size
        assert batch["trajectory_steps"] == size * batch_row["n_steps"]
        assert not any("probe" in e["name"] for e in batch["entries"])
        assert all(e["disagreement"] <= bench.AGREEMENT_RTOL for e in batch["entries"])
    assert results["all_agree"]
    assert all(c["ok"] for c in results["agreement"])


def test_gradient_row_matches_finite_differences(gradient_row):
    grad = gradient_row["rows"]["gradient"]
    assert grad["n_params"] == len(grad["gradient"]) == len(grad["fd_gradient"]) == len(grad["params"])
    assert grad["n_steps"] == round(TINY.grad_t_final / grad["dt"])
    assert np.all(np.isfinite(grad["gradient"]))
    assert np.any(np.asarray(grad["gradient"]) != 0.0)
    assert grad["gradient_disagreement"] <= bench.GRADIENT_RTOL
    assert grad["value_disagreement"] <= 1e-12
    names = [e["name"] for e in grad["entries"]]
    assert any(n.startswith("value_and_grad") for n in names)
    assert f"central differences, {2 * grad['n_params']} cost evaluations" in names
    # Only the gradient target is judged without baselines; its ratio is the measured one.
    (target,) = gradient_row["targets"]
    vg = next(e for e in grad["entries"] if e["name"].startswith("value_and_grad"))
    fwd = next(e for e in grad["entries"] if e["name"].startswith("forward simulation"))
    assert target["measured"] == pytest.approx(vg["median_s"] / fwd["median_s"])
    assert target["met"] == (target["measured"] <= bench.TARGETS["grad_vs_forward"])


def test_monte_carlo_row_checks_samples_against_simulate(monte_carlo_row):
    mc = monte_carlo_row["rows"]["monte_carlo"]
    assert mc["samples"] == TINY.mc_samples
    assert mc["checked_samples"] == [0, 1, 2]
    assert mc["disagreement"] <= bench.AGREEMENT_RTOL
    assert 0.0 <= mc["pass_rate"] <= 1.0
    assert monte_carlo_row["all_agree"], [c for c in monte_carlo_row["agreement"] if not c["ok"]]


def test_table_lists_every_row_and_the_agreement(simulation_rows, gradient_row, monte_carlo_row):
    results, _ = simulation_rows
    merged = {**results, "rows": {**results["rows"], **gradient_row["rows"], **monte_carlo_row["rows"]}}
    merged["targets"] = bench.evaluate_targets(merged["rows"])
    merged["agreement"] = bench.agreement_checks(merged["rows"])
    table = bench.format_table(merged)
    for text in ("jaxflex jit, final state", "jaxflex vmap, one device", "value_and_grad", "tuning.monte_carlo"):
        assert text in table
    assert "probe" not in table.replace("'probe: state-major", "")  # only the note names the removed probe
    assert "agreement: all checks pass" in table


def test_agreement_check_fails_on_a_disagreeing_implementation():
    entry = {"name": "wrong", "median_s": 1.0, "min_s": 1.0, "runs_s": [1.0], "disagreement": 1e-3}
    rows = {"single": {"entries": [entry]}}
    (check,) = bench.agreement_checks(rows)
    assert not check["ok"]
    assert check["tolerance"] == bench.AGREEMENT_RTOL


def test_failed_agreement_exits_1_and_compare_writes_the_ratios(simulation_rows, tmp_path, monkeypatch, capsys):
    results, written = simulation_rows
    old_file = tmp_path / "old.json"
    old_file.write_text(json.dumps(written))
    bad = copy.deepcopy(results)
    bad["agreement"][0] = {**bad["agreement"][0], "disagreement": 1.0, "ok": False}
    bad["all_agree"] = False
    monkeypatch.setattr(bench, "run_benchmarks", lambda *args, **kwargs: copy.deepcopy(bad))
    out = tmp_path / "new"
    out.mkdir()
    argv = ["--no-baselines", "--rows", "single,batch", "--out", str(out), "--compare", str(old_file)]
    assert bench.main([*argv, "--cpu-devices", "1"]) == 1
    captured = capsys.readouterr()
    assert "implementations disagree" in captured.err
    assert "new/old" in captured.out
    comparison = json.loads((out / "bench.json").read_text())["comparison"]
    assert comparison["old_file"] == str(old_file)
    # The same entries on both sides: every one matched, ratio 1.
    assert len(comparison["entries"]) == sum(len(e) for e in _entries(results)) and not comparison["only_old"]
    assert all(m["ratio"] == pytest.approx(1.0) for m in comparison["entries"])
    assert not comparison["slower"]
    assert (out / "comparison.md").read_text().count("| 1.00× | 1.00× |") == len(comparison["entries"])


def _entries(results):
    yield results["rows"]["single"]["entries"]
    for b in results["rows"]["batch"]["batches"]:
        yield b["entries"]


def test_compare_an_unreadable_file_is_an_input_error(tmp_path, capsys):
    assert bench.main(["--out", str(tmp_path), "--compare", str(tmp_path / "missing.json")]) == 2
    assert "cannot read --compare" in capsys.readouterr().err


def test_compare_matches_entries_by_row_batch_and_name():
    def entry(name, median, kind=None):
        e = {"name": name, "median_s": median}
        return e if kind is None else {**e, "kind": kind}

    probe = "probe: state-major batched RK4, one device (not jaxflex API)"
    old = {
        "sizes": {"label": "quick"},
        "rows": {
            "single": {"entries": [entry("jaxflex jit, final state", 1.0), entry("numba RK4 loop", 2.0)]},
            "batch": {
                "batches": [
                    {"batch": 2, "entries": [entry("jaxflex vmap, one device", 1.0), entry(probe, 1.0)]},
                    {"batch": 4, "entries": [entry("jaxflex vmap, one device", 2.0)]},
                ]
            },
            "tune": {"command": "jaxflex tune --out DIR --quiet", "wall_s": 10.0},
        },
    }
    new = {
        "sizes": {"label": "quick"},
        "rows": {
            "single": {
                "entries": [entry("jaxflex jit, final state", 1.2, "jaxflex"), entry("numba RK4 loop", 3.0, "baseline")]
            },
            "batch": {
                "batches": [
                    {"batch": 2, "entries": [entry("jaxflex vmap, one device", 1.05, "jaxflex")]},
                    {"batch": 4, "entries": [entry("jaxflex vmap, one device", 1.0, "jaxflex")]},
                ]
            },
            "tune": {"command": "jaxflex tune --out DIR --quiet", "wall_s": 9.0},
        },
    }
    comp = bench.compare_results(old, new)
    ratios = {(m["row"], m["batch"], m["name"]): m["ratio"] for m in comp["entries"]}
    assert ratios[("single", None, "jaxflex jit, final state")] == pytest.approx(1.2)
    assert ratios[("batch", 2, "jaxflex vmap, one device")] == pytest.approx(1.05)
    assert ratios[("batch", 4, "jaxflex vmap, one device")] == pytest.approx(0.5)
    assert ratios[("tune", None, "jaxflex tune --out DIR --quiet")] == pytest.approx(0.9)
    assert [e["name"] for e in comp["only_old"]] == [probe] and not comp["only_new"]
    # Only jaxflex entries are judged: numba 1.5x slower is another library's loop.
    assert [m["name"] for m in comp["slower"]] == ["jaxflex jit, final state"]
    assert comp["max_jaxflex_ratio"] == pytest.approx(1.2) and comp["sizes_match"]
    assert comp["baseline_ratio_range"] == pytest.approx([1.5, 1.5])
    text = bench.format_comparison(comp)
    assert "1.20x    1.20x <-- slower" in text and "(gone)" in text
    assert "moved by 1.50x to 1.50x" in text
    assert "more than 10% slower than before: jaxflex jit, final state (1.20x)" in text
    md = bench.comparison_markdown(comp).splitlines()
    assert "| 1 | jaxflex jit, final state | 1.00 s | 1.20 s | 1.20× | 1.20× |" in md
    assert f"| 2 | B = 2: {probe} | 1.00 s | removed | | |" in md
    assert not bench.compare_results(old, {**new, "sizes": {"label": "full"}})["sizes_match"]
    sizes = {"batch_sizes": (2, 4)}  # a run's tuple reads back from its bench.json as a list
    assert bench.compare_results({**old, "sizes": {"batch_sizes": [2, 4]}}, {**new, "sizes": sizes})["sizes_match"]
    assert "different sizes" in bench.format_comparison(bench.compare_results(old, {**new, "sizes": {}}))


def test_state_disagreement_is_relative_to_each_state_scale():
    x_ref = np.array([1.0, 1e-6])
    scale = np.array([2.0, 1e-3])
    assert bench.state_disagreement(x_ref, x_ref, scale) == 0.0
    assert bench.state_disagreement(x_ref + np.array([0.0, 1e-9]), x_ref, scale) == pytest.approx(1e-6)
    assert bench.state_disagreement(x_ref + np.array([2e-6, 0.0]), x_ref, scale) == pytest.approx(1e-6)


def test_loop_arrays_are_the_controllers(loop):
    ctrl = loop.controller
    np.testing.assert_array_equal(np.vstack([loop.C, loop.CA, loop.F]), np.asarray(ctrl.feedback))
    np.testing.assert_array_equal(loop.G, np.asarray(ctrl.G))
    np.testing.assert_array_equal(loop.k, np.asarray(ctrl.gains.k))
    np.testing.assert_array_equal(loop.y_ref, np.asarray(loop.reference.y))


def test_numpy_rk4_reproduces_simulate(loop):
    x = bench.numpy_rk4(loop)
    x_ref = np.asarray(bench.jaxflex_final_state(loop)(loop.controller, loop.reference))
    np.testing.assert_allclose(x, x_ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(x_ref)))


def test_vmap_over_controllers_equals_one_at_a_time(loop):
    lam, k, eps = bench.batch_gains(loop, 3, seed=1)
    assert not np.allclose(lam[0], lam[1])  # the batch really has different gains
    ctrls = bench.batch_controllers(loop, lam, k, eps)
    assert ctrls.feedback.shape == loop.controller.feedback.shape  # one [C; CA; F] for the batch
    x_batch = np.asarray(bench.jaxflex_batch(loop)(ctrls, loop.reference))
    single = jax.jit(bench.jaxflex_final_state(loop))
    x_one = np.stack(
        [np.asarray(single(bench.batch_controllers(loop, lam[i], k[i], eps[i]), loop.reference)) for i in range(3)]
    )
    scale = np.max(np.abs(x_one), axis=0)
    assert bench.state_disagreement(x_batch, x_one, scale) <= 1e-12
    assert bench.state_disagreement(x_one[0], x_one[1], scale) > 1e-3  # different gains, different states


def test_solve_ivp_agrees_with_rk4(loop):
    pytest.importorskip("scipy")
    x, stats = bench.solve_ivp_final(loop)
    x_ref = bench.numpy_rk4(loop)
    simulate = jax.jit(lambda c, r: jf.simulate(loop.model, c, r, t_final=loop.t_final, dt=loop.dt).x)
    scale = np.max(np.abs(np.asarray(simulate(loop.controller, loop.reference))), axis=0)
    assert stats["nfev"] > 0
    assert bench.state_disagreement(x, x_ref, scale) <= bench.AGREEMENT_RTOL


def test_unstable_batch_is_refused(loop):
    lam, k, eps = bench.batch_gains(loop, 2)
    bench.check_batch_stable(loop, lam, k, eps)
    with pytest.raises(ValueError, match="batch gains need dt"):
        bench.check_batch_stable(loop, lam, k, eps / 100.0)


def test_sizes_are_validated():
    with pytest.raises(ValueError, match="batch sizes"):
        bench.run_benchmarks(bench.Sizes(batch_sizes=(0,)), None, baselines=False)
    with pytest.raises(ValueError, match="unknown rows"):
        bench.run_benchmarks(TINY, None, baselines=False, rows=("nope",))


def test_cli_registers_bench_and_robust_memory():
    args = build_parser().parse_args(
        ["bench", "--quick", "--no-baselines", "--rows", "single", "--out", "x", "--compare", "old.json"]
    )
    assert args.quick and args.no_baselines and args.rows == "single" and args.out == "x"
    assert args.compare == "old.json"
    assert args.func is bench._run_cli
    args = build_parser().parse_args(["robust-memory", "--out", "x"])
    assert args.func is memory_bench.run


def _imports(path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            yield node.level, node.module or "", [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield 0, a.name, []


def test_benchmarks_use_public_names_and_no_loop_of_their_own():
    files = sorted(BENCH_DIR.glob("*.py"))
    assert {f.name for f in files} >= {"bench.py", "memory_bench.py", "_robust_memory_child.py"}
    for path in files:
        for level, module, names in _imports(path):
            assert level == 0, f"{path.name}: relative import from {module}"
            top = module.split(".")[0]
            if top in ("jaxflex", "tuning"):
                assert not any(part.startswith("_") for part in module.split(".")), f"{path.name}: {module}"
                assert not any(n.startswith("_") for n in names), f"{path.name}: from {module} import {names}"
        # jaxflex.simulate is the one JAX RK4 loop: no scan of the benchmarks' own.
        assert "lax.scan" not in path.read_text(), path.name


def test_robust_memory_child_is_a_module():
    assert importlib.util.find_spec(memory_bench.CHILD_MODULE) is not None
    cmd = memory_bench.child_command({"plants": 1})
    assert cmd[1:3] == ["-m", memory_bench.CHILD_MODULE] and json.loads(cmd[3]) == {"plants": 1}
    from benchmarks import _robust_memory_child as child

    assert child.main([json.dumps({"plants": 1})]) == 2  # an incomplete configuration is refused
    assert child.main([]) == 2


def test_baselines_agree_with_jaxflex(tmp_path):
    pytest.importorskip("numba")
    pytest.importorskip("control")
    pytest.importorskip("scipy")
    results = bench.run_benchmarks(TINY, tmp_path, rows=("single", "batch"), log=lambda line: None)
    entries = results["rows"]["single"]["entries"]
    names = [e["name"] for e in entries]
    for text in ("numba RK4 loop", "scipy solve_ivp", "numpy RK4 loop", "python-control"):
        assert any(n.startswith(text) for n in names), text
    assert {e["kind"] for e in entries if not e["name"].startswith("jaxflex")} == {"baseline"}
    ivp = next(e for e in entries if e["name"].startswith("scipy solve_ivp"))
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
