"""Sharded Monte Carlo on 4 (forced host) devices equals the single-device numbers.

Runs in a subprocess, because the device count is fixed when JAX starts. The CPU
concurrency-optimised scheduler is switched off there: with several host devices XLA
0.10's CPU runtime can deadlock on the FEM build otherwise (README, Monte Carlo section).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import json
    import jax
    import numpy as np
    from jax.sharding import NamedSharding

    import jaxflex as jf
    from tuning import montecarlo as mc
    from tuning.montecarlo import batch
    from tuning.problem import default_problem
    from tuning.sampling import Uncertainty, sample

    assert len(jax.devices()) == 4, jax.devices()
    problem = default_problem(t_final=0.5, dt=1e-3)
    gains = jf.SMCGains.create([10.0] * 3, [10.0, 0.1, 0.01], [0.1, 1e-3, 1e-4])
    ctrl = jf.DecoupledSMC.build(problem.model, gains)
    samples = sample(jax.random.key(11), 15, Uncertainty(relative={"J_m": 0.1}, patch_shift_m=0.0))
    one = mc.monte_carlo(ctrl, samples, problem, devices=1, batch_size=4, progress=False)
    four = mc.monte_carlo(ctrl, samples, problem, devices=4, batch_size=4, progress=False)
    # The default spreads too, with noise and a disturbance: their unstable samples amplify
    # any round-off difference.
    noisy = Uncertainty(disturbance_torque_Nm=0.02, noise_std=[1e-6, 1e-12, 1e-12, 1e-5, 1e-10, 1e-10])
    wide = sample(jax.random.key(11), 15, noisy)
    w1 = mc.monte_carlo(ctrl, wide, problem, uncertainty=noisy, devices=1, batch_size=4, progress=False)
    w4 = mc.monte_carlo(ctrl, wide, problem, uncertainty=noisy, devices=4, batch_size=4, progress=False)

    def compare(x, y):
        rel, identical = {}, True
        for k, a in x.per_sample.items():
            a, b = np.asarray(a, float), np.asarray(y.per_sample[k], float)
            assert np.array_equal(np.isnan(a), np.isnan(b)), k
            identical &= bool(np.array_equal(a, b, equal_nan=True))
            fin = np.isfinite(a)
            assert np.array_equal(a[~fin], b[~fin], equal_nan=True), k
            scale = np.maximum(np.abs(a[fin]), 1e-300)
            rel[k] = float(np.max(np.abs(a[fin] - b[fin]) / scale)) if fin.any() else 0.0
        return rel, identical

    rel, identical = compare(one, four)
    wide_rel, wide_identical = compare(w1, w4)

    # The batch itself: every output sharded over the 4 devices, a quarter each.
    cfg = batch.BatchConfig(engine="stream", t_final=0.5, dt=1e-3, tol=0.01, explode_m=10.0, save_every=1,
                            noisy=False, disturbed=False, saturate=False, unroll=1, n_elements=40, n_modes=2,
                            cross=True)
    shared = batch.Shared(ctrl, problem.reference, None, None)
    out = batch.run_batch(cfg, shared, batch.items_of(samples.take(slice(0, 8))), tuple(jax.devices()))
    shardings = []
    for a in jax.tree_util.tree_leaves(out):
        sh = a.sharding
        shardings.append({
            "named": isinstance(sh, NamedSharding),
            "n_devices": len(sh.device_set),
            "shard_rows": sorted(s.data.shape[0] for s in a.addressable_shards),
            "spec": str(getattr(sh, "spec", None)),
        })
    print("RESULT " + json.dumps({"rel": rel, "n_devices": [one.summary["n_devices"], four.summary["n_devices"]],
                                  "shardings": shardings, "pass": [one.pass_rate, four.pass_rate],
                                  "wide_rel": wide_rel, "identical": [identical, wide_identical],
                                  "diverged": int(one.per_sample["diverged"].sum()),
                                  "wide_diverged": int(w1.per_sample["diverged"].sum())}))
    """
)


def test_four_devices_give_the_single_device_numbers():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "")
        + " --xla_force_host_platform_device_count=4 --xla_cpu_enable_concurrency_optimized_scheduler=false"
    )
    env["JAX_PLATFORMS"] = "cpu"
    root = pathlib.Path(__file__).resolve().parent.parent
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, cwd=root, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
    res = json.loads(line[len("RESULT ") :])
    print(res)
    assert res["n_devices"] == [1, 4]
    assert res["diverged"] == 0 and res["wide_diverged"] > 0
    # Every device runs the same per-device program on the same per-device batch shape, so
    # the numbers are bit-identical, for the narrow and the default spreads alike.
    assert res["identical"] == [True, True], res
    for name, rel in [*res["rel"].items(), *res["wide_rel"].items()]:
        assert rel <= 1e-12, (name, rel)
    assert res["pass"][0] == res["pass"][1]
    for sh in res["shardings"]:
        assert sh["named"] and sh["n_devices"] == 4, sh
        assert sh["shard_rows"] == [2, 2, 2, 2], sh
        assert "samples" in sh["spec"], sh


def _montecarlo_cli(out: pathlib.Path, forced: int, host_devices: int | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={forced}"  # no scheduler workaround
    # 15 samples and the nominal plant, --batch-size 4: batches of 4 per device on 1 and on 4
    # devices, hence the same per-device program.
    argv = "-m jaxflex.cli montecarlo --samples 15 --seed 0 --t-final 0.5 --batch-size 4".split()
    if host_devices is not None:
        argv += ["--host-devices", str(host_devices)]
    root = pathlib.Path(__file__).resolve().parent.parent
    return subprocess.run(
        [sys.executable, *argv, "--out", str(out), "--no-progress"],
        env=env, cwd=root, capture_output=True, text=True, timeout=240,
    )  # fmt: skip


def test_forced_four_device_montecarlo_command_finishes_and_equals_one_device(tmp_path):
    """The README's command with 4 forced host devices, and with --host-devices 4: on jax 0.10
    it used to hang in the sharded FEM build; it must finish on 4 devices with the
    single-device numbers, bit for bit."""
    import numpy as np

    runs = {}
    for name, forced, host in (("one", 1, None), ("forced", 4, None), ("option", 1, 4)):
        proc = _montecarlo_cli(tmp_path / name, forced, host)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert "note:" not in proc.stderr, proc.stderr  # --host-devices took effect
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        assert summary["n_devices"] == (1 if name == "one" else 4)
        with np.load(tmp_path / name / "samples.npz") as z:
            runs[name] = {k: z[k] for k in z.files}
    for name in ("forced", "option"):
        assert runs["one"].keys() == runs[name].keys()
        for k in runs["one"]:
            assert np.array_equal(runs["one"][k], runs[name][k], equal_nan=True), (name, k)
