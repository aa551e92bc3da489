"""``jaxflex reproduce``: the 11 figures, summary.json, and its numbers against direct simulations."""

from __future__ import annotations

import itertools
import json

import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
from jaxflex import cli
from jaxflex import reproduce as rp

T_FINAL, DT = 3.0, 1e-4
ENTRY_KEYS = {"gains", "eps", "dt", "switching", "settle_time_s", "reaching_time_s", "peak_voltage_V", "final_error"}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    summary = rp.reproduce(out, t_final=T_FINAL, dt=DT, progress=False)
    return out, summary


@pytest.fixture(scope="module")
def model():
    return jf.build_model(jf.LinkParams.paper())


def _paper_gains(lam_theta=10.0, k_theta=10.0):
    k = np.array([k_theta, 0.1, 0.01])
    return jf.SMCGains.create([lam_theta, 10.0, 10.0], k, k / 1000.0)


def _metrics(traj, band):
    return {
        "settle_time_s": float(jf.joint_settle_time(traj)),
        "reaching_time_s": float(jf.reaching_time(traj.t, traj.aux[:, 0], band)),
        "peak_voltage_V": np.asarray(jf.peak_voltage(traj)),
        "final_error": np.asarray(jf.final_error(traj)),
    }


def _assert_entry_matches(entry, direct):
    for key in ("settle_time_s", "reaching_time_s"):
        assert entry[key] == pytest.approx(direct[key], rel=1e-12, abs=0.0), key
    np.testing.assert_allclose(entry["peak_voltage_V"], direct["peak_voltage_V"], rtol=1e-10)
    np.testing.assert_allclose(entry["final_error"], direct["final_error"], rtol=1e-8, atol=1e-15)


def test_writes_eleven_figures_and_summary(run_dir):
    out, summary = run_dir
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(f"fig5_{i}.png" for i in range(1, 12))
    for name in pngs:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, name
    assert not list(out.glob(".*.tmp")), "temporary files left behind"
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["scenarios"].keys() == summary["scenarios"].keys()
    expected = {"joint_only", "pzt_controlled"}
    expected |= {f"k_theta={k:g}" for k in rp.K_THETA_SWEEP}
    expected |= {f"lambda_theta={lam:g}" for lam in rp.LAMBDA_THETA_SWEEP}
    assert expected <= set(on_disk["scenarios"])
    for name, entry in on_disk["scenarios"].items():
        assert ENTRY_KEYS <= set(entry), (name, ENTRY_KEYS - set(entry))
        assert set(entry["gains"]) == {"lambda", "k"}
        assert len(entry["peak_voltage_V"]) == 3 and len(entry["final_error"]) == 3
        assert entry["dt"] == DT


def test_pzt_controlled_equals_direct_simulate(run_dir, model):
    _, summary = run_dir
    L = float(model.length)
    y_ref = jnp.array([L * np.pi / 4, 1e-4, 1e-5])
    ctrl = jf.DecoupledSMC.build(model, _paper_gains(), "sign")
    traj = jf.simulate(model, ctrl, y_ref, t_final=T_FINAL, dt=DT)
    entry = summary["scenarios"]["pzt_controlled"]
    _assert_entry_matches(entry, _metrics(traj, 10.0 * DT))
    assert entry["switching"] == "sign"
    np.testing.assert_allclose(entry["eps"], [1e-2, 1e-4, 1e-5])
    # §5.2: the modal contributions reach their set-points 0.1 mm and 0.01 mm (within 1 %) ...
    assert abs(entry["final_error"][1]) < 1e-6 and abs(entry["final_error"][2]) < 1e-7
    # ... with commanded PZT voltages of 10^4-10^5 V, far beyond what a patch supports.
    assert 1e4 < min(entry["peak_voltage_V"][1:]) and max(entry["peak_voltage_V"][1:]) < 1e6


def test_joint_only_equals_direct_simulate(run_dir, model):
    """JointLinearisedSMC equals a decoupled SMC whose decoupling, rebuilt here from the model
    matrices, cancels C1 A^2 x on the motor only and leaves the PZTs at 0 V."""
    _, summary = run_dir
    c1a = model.C[0] @ model.A
    d_m = c1a @ model.B[:, 0]
    F = jnp.zeros((3, 6)).at[0].set(-(c1a @ model.A) / d_m)
    G = jnp.zeros((3, 3)).at[0, 0].set(1.0 / d_m)
    dec = jf.Decoupling(F=F, G=G, relative_degree=(1, 1, 1))
    L = float(model.length)
    y_ref = jnp.array([L * np.pi / 4, 0.0, 0.0])
    for name, switching, band in (("joint_only", "sign", 10.0 * DT), ("joint_only_tanh", "tanh", 10.0 / 1000)):
        ctrl = jf.DecoupledSMC.build(model, _paper_gains(), switching, decoupling=dec)
        traj = jf.simulate(model, ctrl, y_ref, t_final=T_FINAL, dt=DT)
        entry = summary["scenarios"][name]
        _assert_entry_matches(entry, _metrics(traj, band))
        assert entry["peak_voltage_V"][1:] == [0.0, 0.0]
        # The modes are left free: they ring at the tip by millimetres.
        assert entry["max_modal_tip_m"][0] > 1e-3


def test_sweeps_equal_direct_simulate_and_smc_theory(run_dir, model):
    _, summary = run_dir
    L = float(model.length)
    y_ref = jnp.array([L * np.pi / 4, 0.0, 0.0])
    settle = {}
    for k in rp.K_THETA_SWEEP:
        entry = summary["scenarios"][f"k_theta={k:g}"]
        if k == rp.K_THETA_SWEEP[-1]:
            ctrl = jf.JointLinearisedSMC.build(model, _paper_gains(k_theta=k), "sign")
            traj = jf.simulate(model, ctrl, y_ref, t_final=T_FINAL, dt=DT)
            _assert_entry_matches(entry, _metrics(traj, k * DT))
        # With sign switching on the double integrator, s' = -k sign(s): t_r = |s(0)| / k = lam L (pi/4) / k.
        assert entry["reaching_time_s"] == pytest.approx(10.0 * L * np.pi / 4 / k, abs=2 * DT)
        settle[k] = entry["settle_time_s"]
    ks = sorted(settle)
    assert all(settle[a] > settle[b] for a, b in itertools.pairwise(ks)), settle  # faster as k_theta grows
    for lam in rp.LAMBDA_THETA_SWEEP:
        entry = summary["scenarios"][f"lambda_theta={lam:g}"]
        assert entry["gains"]["lambda"][0] == lam
        assert entry["reaching_time_s"] == pytest.approx(lam * L * np.pi / 4 / 10.0, abs=2 * DT)


def test_joint_response_same_with_and_without_pzt_control(run_dir):
    # Both controllers make the joint output an exact double integrator, so theta is the same.
    _, summary = run_dir
    a, b = summary["scenarios"]["joint_only"], summary["scenarios"]["pzt_controlled"]
    assert a["settle_time_s"] == pytest.approx(b["settle_time_s"], abs=2 * DT)
    assert a["reaching_time_s"] == pytest.approx(b["reaching_time_s"], abs=2 * DT)


def test_out_existing_file_is_a_clear_error(tmp_path, capsys):
    target = tmp_path / "not_a_dir"
    target.write_text("x")
    with pytest.raises(ValueError, match=r"--out must be a directory.*not_a_dir"):
        rp.reproduce(target)
    assert cli.main(["reproduce", "--out", str(target)]) == 2
    assert "not_a_dir" in capsys.readouterr().err
    with pytest.raises(ValueError, match="dt must be a positive"):
        rp.reproduce(tmp_path / "out", dt=-1.0)
    assert not (tmp_path / "out").exists()


def test_joint_linearised_smc_makes_joint_a_double_integrator(model):
    """With sign switching the linearised loop keeps only v = -lambda e': y1'' = v exactly, PZTs at 0 V."""
    ctrl = jf.JointLinearisedSMC.build(model, _paper_gains(), "sign")
    jac = np.asarray(jf.closed_loop_jacobian(model, ctrl))
    c1a = np.asarray(model.C[0] @ model.A)
    np.testing.assert_allclose(c1a @ jac, -10.0 * c1a, atol=1e-8 * np.abs(c1a).max())
    u, s = ctrl(0.0, jnp.ones(6), jf.Setpoint(jnp.zeros(3)))
    assert np.asarray(u)[1:].tolist() == [0.0, 0.0] and np.shape(s) == (1,)
