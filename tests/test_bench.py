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
from benchmarks import work_precision as wp
from jaxflex.cli import build_parser

TINY = bench.Sizes(
    t_final=0.01,
    dt=1e-4,
    batch_sizes=(2, 4),
    batch_t_final=0.005,
    grad_t_final=0.2,
    grad_slew_t_final=0.3,  # a slew must end within its horizon: 0.24 s here
    grad_pair_t_final=0.01,
    mc_samples=3,
    mc_t_final=0.2,
    tune_iterations=3,
    tune_t_final=0.3,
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
        "jaxflex simulate() call, save_every=100 (eager checks included)",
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
    jobs = {"default": grad, "paper": grad["paper_job"]}
    assert jobs["default"]["tuner_gradient"] == "reverse" and jobs["paper"]["tuner_gradient"] == "reverse"
    assert jobs["default"]["n_params"] == 4 and jobs["paper"]["n_params"] == 6
    assert jobs["default"]["n_steps"] == round(TINY.grad_slew_t_final / jobs["default"]["dt"])
    assert jobs["paper"]["n_steps"] == round(TINY.grad_t_final / jobs["paper"]["dt"])
    for job in jobs.values():
        assert job["n_params"] == len(job["gradient"]) == len(job["fd_gradient"]) == len(job["params"])
        assert np.all(np.isfinite(job["gradient"]))
        assert np.any(np.asarray(job["gradient"]) != 0.0)
        assert job["gradient_disagreement"] <= bench.GRADIENT_RTOL
        assert job["mode_disagreement"] <= 1e-10
        assert job["value_disagreement"] <= 1e-12
        names = [e["name"] for e in job["entries"]]
        assert names[2].startswith(f"value_and_grad of the cost, {job['tuner_gradient']} mode (the tuner's)")
        assert names[3].startswith("value_and_grad of the cost") and "(the other mode)" in names[3]
        assert f"central differences, {2 * job['n_params']} cost evaluations" in names
    # Without baselines only the gradient targets are judged: the two jobs (the final-state pair's
    # diffrax comparison needs the baselines).
    targets = gradient_row["targets"]
    assert len(targets) == 2
    for target, job in zip(targets, jobs.values()):
        vg = next(e for e in job["entries"] if e["name"].startswith("value_and_grad"))
        fwd = next(e for e in job["entries"] if e["name"].startswith("forward simulation"))
        assert target["measured"] == pytest.approx(vg["median_s"] / fwd["median_s"])
        assert target["met"] == (target["measured"] <= bench.TARGETS["grad_vs_forward"])
    pair = grad["like_for_like"]
    assert [e["name"] for e in pair["entries"]] == [
        "final-state quantity, jaxflex: forward",
        "final-state quantity, jaxflex: value_and_grad",
    ]
    assert pair["n_steps"] == round(TINY.grad_pair_t_final / TINY.dt)
    assert pair["value_disagreement"] <= 1e-12 and np.all(np.isfinite(pair["gradient"]))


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
            "tune": {"command": "jaxflex tune --out DIR --quiet", "wall_s": 10.0, "t_final": 10.0, "dt": 1e-3},
            # A run from before row 3 timed two jobs: its row 3 is the paper's job, reverse mode.
            "gradient": {"t_final": 40.0, "entries": [entry("value_and_grad of the cost", 2.0)]},
        },
    }
    vjp = "value_and_grad of the cost, reverse mode (the tuner's)"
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
            "tune": {"command": "jaxflex tune --out DIR --quiet", "wall_s": 9.0, "t_final": 10.0, "dt": 1e-3},
            "gradient": {
                "job": "default",
                "entries": [entry("value_and_grad of the cost, forward mode (the tuner's)", 0.1, "jaxflex")],
                "paper_job": {"t_final": 40.0, "entries": [entry(vjp, 1.6, "jaxflex")]},
            },
        },
    }
    comp = bench.compare_results(old, new)
    ratios = {(m["row"], m["batch"], m["name"]): m["ratio"] for m in comp["entries"]}
    assert ratios[("single", None, "jaxflex jit, final state")] == pytest.approx(1.2)
    assert ratios[("batch", 2, "jaxflex vmap, one device")] == pytest.approx(1.05)
    assert ratios[("batch", 4, "jaxflex vmap, one device")] == pytest.approx(0.5)
    assert ratios[("tune", None, "jaxflex tune --out DIR --quiet (T = 10 s, dt = 0.001 s)")] == pytest.approx(0.9)
    assert ratios[("gradient", None, f"paper's job (T = 40 s): {vjp}")] == pytest.approx(0.8)
    assert [e["name"] for e in comp["only_old"]] == [probe]
    assert [e["name"] for e in comp["only_new"]] == ["value_and_grad of the cost, forward mode (the tuner's)"]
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
    # A later run records settings an earlier one did not have: only the shared ones are compared.
    later = {**new, "sizes": {"label": "quick", "grad_pair_t_final": 0.5}}
    assert bench.compare_results(old, later)["sizes_match"]
    assert not bench.compare_results(old, {**later, "sizes": {"label": "full", "grad_pair_t_final": 0.5}})[
        "sizes_match"
    ]


def test_compare_says_when_the_baselines_code_changed_between_the_runs():
    """The other libraries' spread is the noise of a pair only when their code is the same: the benchmark
    files' fingerprint and the baselines' library versions decide what the spread line says."""
    sha = bench.benchmarks_fingerprint()
    assert len(sha) == 64 and sha == bench.machine_info()["benchmarks_sha256"]

    def run(median, sha, numba="0.60.0"):
        entries = [{"name": "numba RK4 loop", "median_s": median, "min_s": median, "kind": "baseline"}]
        machine = {"benchmarks_sha256": sha, "versions": {"python": "3.11.7", "numba": numba}}
        return {"sizes": {"label": "quick"}, "machine": machine, "rows": {"single": {"entries": entries}}}

    same = bench.compare_results(run(1.0, sha), run(1.1, sha))
    assert same["baseline_code_same"] is True and same["baseline_versions_changed"] == []
    assert "moved by 1.10x to 1.10x (the same code in both runs): the noise of this pair" in bench.format_comparison(
        same
    )
    edited = bench.compare_results(run(1.0, "0" * 64), run(1.1, sha, numba="0.61.0"))
    assert edited["baseline_code_same"] is False
    assert edited["baseline_versions_changed"] == ["numba 0.60.0 -> 0.61.0"]
    text = bench.format_comparison(edited)
    changed = "but their code changed between the runs (the benchmark code (benchmarks/*.py), numba 0.60.0 -> 0.61.0)"
    assert changed in text
    assert "noise of this pair" not in text
    unknown = bench.compare_results({**run(1.0, sha), "machine": {}}, run(1.1, sha))
    assert unknown["baseline_code_same"] is None
    assert "the old run has no fingerprint" in bench.format_comparison(unknown)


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
    # Round-off only: a batch's matrix products sum in another order than one trajectory's mat-vecs
    # (1.3e-12 on an AMD EPYC host, below 1e-12 on an Intel Xeon), amplified by the switching layer.
    assert bench.state_disagreement(x_batch, x_one, scale) <= 1e-10
    assert bench.state_disagreement(x_one[0], x_one[1], scale) > 1e-3  # different gains, different states
    x_state_major = np.asarray(bench.jaxflex_simulate_batch(loop)(ctrls, loop.reference))
    assert bench.state_disagreement(x_state_major, x_one, scale) <= 1e-10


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
    has_diffrax = importlib.util.find_spec("diffrax") is not None
    assert any(n.startswith("diffrax RK4") for n in names) == has_diffrax
    assert {e["kind"] for e in entries if not e["name"].startswith("jaxflex")} == {"baseline"}
    ivp = next(e for e in entries if e["name"].startswith("scipy solve_ivp"))
    assert ivp["rhs_evaluations"] > 0
    for batch in results["rows"]["batch"]["batches"]:
        assert any(e["name"].startswith("numba RK4 loop, prange") for e in batch["entries"])
    assert results["all_agree"], [c for c in results["agreement"] if not c["ok"]]
    # The prange batch (compiled by the run) runs the one-trajectory code: bit-identical to it.
    loop = bench.paper_loop(TINY.batch_t_final, TINY.dt)
    kern = bench.numba_kernels(loop)
    lam, k, eps = bench.batch_gains(loop, 3, seed=2)
    batch = kern.rk4_batch(*bench._numba_args(loop, lam, k, eps), loop.dt, loop.n_steps)
    for i in range(3):
        one = kern.rk4_final(*bench._numba_args(loop, lam[i], k[i], eps[i]), loop.dt, loop.n_steps)
        np.testing.assert_array_equal(batch[i], one)
    kinds = {t["target"].split(":")[0] for t in results["targets"]}
    assert "row 1" in kinds
    # The tiny batches are below TARGET_BATCH: only the diffrax comparison (largest batch) is judged.
    assert (f"row 2 (batch {TINY.batch_sizes[-1]})" in kinds) == has_diffrax
    assert f"row 2 (batch {TINY.batch_sizes[0]})" not in kinds
    assert json.loads((tmp_path / "bench.json").read_text())["baselines"] is True


def test_tune_row_runs_the_command(tmp_path, monkeypatch):
    user_cache = tmp_path / "user-cache"
    monkeypatch.setenv("JAXFLEX_CACHE_DIR", str(user_cache))
    work = tmp_path / "work"
    row = bench.row_tune(TINY, work)
    assert row["iterations"] == TINY.tune_iterations
    assert row["simulations"] >= row["iterations"]
    assert row["t_final"] == TINY.tune_t_final
    assert row["command"].startswith("jaxflex tune")
    assert row["wall_cached_s"] > 0  # a second run, from the cache the first one filled
    # Where each run's time went: the tuner's steps and the command's parts, within the wall time.
    for key, wall in (("timing_s", "wall_s"), ("timing_cached_s", "wall_cached_s")):
        t = row[key]
        assert t["n_steps"] == TINY.tune_iterations and t["first_step"] > 0
        assert 0 < sum(v for k, v in t.items() if k != "n_steps") < row[wall]
    assert 0 < row["per_iteration_s"] < row["timing_cached_s"]["steps"]  # two steps after the first
    lines = bench._tune_lines(row)
    assert len(lines) == 3 and all(f"{TINY.tune_iterations - 1} more " in line for line in lines[1:])
    assert not user_cache.exists()  # a cache of its own: the user's is neither read nor written
    assert not list(work.iterdir())  # the run's folder (and its cache) is removed afterwards


# --------------------------------------------------------------------------------------
# The numba kernel, diffrax, the targets and the work-precision study


def _trajectory(loop):
    traj = jax.jit(lambda c, r: jf.simulate(loop.model, c, r, t_final=loop.t_final, dt=loop.dt).x)
    xs = np.asarray(traj(loop.controller, loop.reference))
    return xs, np.max(np.abs(xs), axis=0)


def test_numba_kernel_is_straight_line_and_equals_simulate(loop):
    pytest.importorskip("numba")
    kern = bench.numba_kernels(loop)
    assert kern.rk4_blocks.targetoptions.get("fastmath") is False
    # The time loop: local scalars only (no array read, no allocation), the one store per block.
    body = kern.source.split("for _ in range(every):", 1)[1]
    assert "np." not in kern.source
    assert all(line.strip().startswith("out[b + 1, ") for line in body.splitlines() if "[" in line)
    assert body.count("math.tanh(") == 4 * loop.C.shape[0]  # the controller at each of the 4 stages
    xs, scale = _trajectory(loop)
    args = bench._numba_args(loop)
    assert bench.state_disagreement(kern.rk4_final(*args, loop.dt, loop.n_steps), xs[-1], scale) <= 1e-12
    stored = kern.rk4_store(*args, loop.dt, loop.n_steps, 10)
    assert stored.shape == (loop.n_steps // 10 + 1, xs.shape[1])
    assert bench.state_disagreement(stored, xs[::10], scale) <= 1e-12


def test_diffrax_rk4_equals_jaxflex(loop):
    pytest.importorskip("diffrax")
    xs, scale = _trajectory(loop)
    x = np.asarray(bench.diffrax_rk4_final(loop)(loop.controller))
    assert bench.state_disagreement(x, xs[-1], scale) <= 1e-10


def _e(name, median):
    return {"name": name, "median_s": median, "min_s": median, "runs_s": [median]}


def test_targets_judge_the_ratios_of_synthetic_entries():
    rows = {
        "single": {
            "entries": [
                _e("jaxflex jit, final state", 1.1),
                _e("numba RK4 loop (allocation-free, scalar, no fastmath)", 1.0),
                _e("diffrax RK4 (ConstantStepSize, same dt), final state", 2.0),
            ]
        },
        "batch": {
            "batches": [
                {"batch": 64, "entries": [_e("jaxflex vmap, one device", 1.0), _e("numba RK4 loop, prange", 1.0)]},
                {
                    "batch": 512,
                    "entries": [
                        _e("jaxflex vmap, one device", 1.0),
                        _e("jaxflex vmap, sharded over 2 CPU devices", 0.4),
                        _e("numba RK4 loop, prange over 2 threads", 1.0),
                        _e("diffrax RK4 (ConstantStepSize) vmap, one device", 0.8),
                    ],
                },
            ]
        },
        "gradient": {
            "tuner_gradient": "forward",
            "entries": [_e("forward simulation (jaxflex.simulate)", 1.0), _e("value_and_grad of the cost", 2.5)],
            "paper_job": {
                "tuner_gradient": "reverse",
                "entries": [_e("forward simulation (jaxflex.simulate)", 2.0), _e("value_and_grad of the cost", 3.0)],
            },
            "like_for_like": {
                "entries": [
                    _e("final-state quantity, jaxflex: forward", 1.0),
                    _e("final-state quantity, jaxflex: value_and_grad", 1.5),
                    _e("final-state quantity, diffrax RK4: value_and_grad (RecursiveCheckpointAdjoint)", 3.0),
                ]
            },
        },
        "precision": {
            "equal_accuracy": [
                {"accuracy": 1e-6, "ratio_to_jaxflex": {wp.RK45: 40.0, wp.DOP853: 20.0, wp.DIFFRAX_TSIT5: None}}
            ]
        },
    }
    got = {t["target"]: (t["measured"], t["met"]) for t in bench.evaluate_targets(rows)}
    assert got == {
        "row 1: jaxflex jit / numba loop time <= 1.2": (pytest.approx(1.1), True),
        "row 1: jaxflex jit / diffrax RK4 (same dt) time < 1": (pytest.approx(0.55), True),
        "row 2 (batch 512): jaxflex vmap, one device / numba prange <= 0.5": (1.0, False),
        "row 2 (batch 512): jaxflex vmap, sharded over 2 CPU devices / numba prange <= 0.5": (0.4, True),
        "row 2 (batch 512): jaxflex vmap / diffrax RK4 vmap (one device) < 1": (1.25, False),
        "row 3 (default job): value_and_grad (forward mode, the tuner's) / forward simulation <= 2": (2.5, False),
        "row 3 (paper's job): value_and_grad (reverse mode, the tuner's) / forward simulation <= 2": (1.5, True),
        "row 3 (final-state quantity): jaxflex / diffrax RK4 value_and_grad < 1": (0.5, True),
        f"precision (max error 1e-06): {wp.RK45} / jaxflex time >= 30 (goal)": (40.0, True),
        f"precision (max error 1e-06): {wp.DOP853} / jaxflex time >= 30 (goal)": (20.0, False),
        f"precision (max error 1e-06): {wp.DIFFRAX_TSIT5} / jaxflex time > 1": (None, False),
    }


def test_cost_at_interpolates_in_log_log_and_caps_at_the_cheapest_point():
    p1 = {"setting": 1e-3, "time_s": 1.0, "max_error": 1e-4}
    p2 = {"setting": 1e-4, "time_s": 10.0, "max_error": 1e-8}
    cost = wp.cost_at([p1, p2], 1e-6)
    assert cost["interpolated_s"] == pytest.approx(10**0.5) and not cost["bounded"]
    assert cost["cheapest_setting"] == 1e-4 and cost["between"] == [1e-3, 1e-4]
    coarse = wp.cost_at([p1, p2], 1e-3)
    assert coarse["bounded"] and coarse["interpolated_s"] == 1.0  # the coarsest point already reaches it
    assert wp.cost_at([p1, p2], 1e-9) is None
    # A point that is cheaper and accurate enough (timing noise, or a flat adaptive curve) caps the interpolation.
    p3 = {"setting": 5e-4, "time_s": 0.5, "max_error": 1e-7}
    assert wp.cost_at([p1, p2, p3], 1e-6)["interpolated_s"] == 0.5
    records = wp.equal_accuracy({wp.JAXFLEX: {"points": [p1, p2]}, wp.RK45: {"points": [p3]}}, (1e-6,))
    assert records[0]["ratio_to_jaxflex"] == {wp.JAXFLEX: 1.0, wp.RK45: pytest.approx(0.5 / 10**0.5)}


PRECISION = wp.Settings(dts=(4e-3, 2e-3, 1e-3, 5e-4), rtols=(1e-5, 1e-9), control_rtols=(), repeats=1, slow_repeats=1)


@pytest.fixture(scope="module")
def precision():
    """The work-precision study on 0.1 s: jaxflex, and numba and solve_ivp when installed."""
    have = all(importlib.util.find_spec(m) is not None for m in ("scipy", "numba", "control"))
    loop = bench.paper_loop(0.1, 1e-4)
    return wp.run(loop, PRECISION, baselines=have, simulators=(wp.JAXFLEX, wp.NUMBA, wp.RK45, wp.DOP853)), have


def test_work_precision_rk4_errors_fall_at_fourth_order(precision):
    result, have = precision
    assert [r["setting"] for r in result["refused_dts"]] == [4e-3]  # beyond RK4's limit, 2.78 ms
    assert result["max_stable_dt"] == pytest.approx(2.78e-3)
    jx = result["simulators"][wp.JAXFLEX]
    errors = [p["max_error"] for p in jx["points"]]
    assert [p["setting"] for p in jx["points"]] == [2e-3, 1e-3, 5e-4]
    assert errors == sorted(errors, reverse=True) and errors[-1] < 1e-6
    assert len(jx["order"]) == 2 and all(3.6 < o < 4.8 for o in jx["order"]), jx["order"]
    assert [r["accuracy"] for r in result["equal_accuracy"]] == list(wp.ACCURACIES)
    assert result["equal_accuracy"][0]["ratio_to_jaxflex"][wp.JAXFLEX] == 1.0
    if not have:
        return
    # The same arithmetic: numba's errors are jaxflex's.
    nb = result["simulators"][wp.NUMBA]
    np.testing.assert_allclose([p["max_error"] for p in nb["points"]], errors, rtol=1e-3)
    check = result["reference"]["check"]
    assert check["disagreement"] <= wp.REFERENCE_TOLERANCE
    for name in (wp.RK45, wp.DOP853):
        loose, tight = result["simulators"][name]["points"]
        assert tight["max_error"] < loose["max_error"] and tight["nfev"] >= loose["nfev"]


def test_work_precision_table_and_plot(precision, tmp_path):
    result, have = precision
    text = "\n".join(wp.format_lines(result))
    assert wp.JAXFLEX in text and "order (log2 error ratio per halving of dt)" in text
    assert "dt 0.004 (beyond RK4's stability limit" in text
    assert ("at 1e-06: scipy solve_ivp RK45 needs" in text) == have
    path = wp.plot(result, tmp_path / "work_precision.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
