"""Your own rig: the ``[plant]`` table (``jf.Rig``), its validation, the commands that read it,
the model pictures, and the second rig of the README checked against Euler–Bernoulli theory."""

import json
import pathlib

import jax
import numpy as np
import pytest

import jaxflex as jf
from jaxflex import cli
from tuning.config import problem_from_config, validate_config
from tuning.export import read_controller

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"
# beta_i L of a clamped-free Euler–Bernoulli beam (cos(bL) cosh(bL) = -1).
BETA_L = np.array([1.8751040687, 4.6940911330])


def _same_params(a: jf.LinkParams, b: jf.LinkParams) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_paper_rig_file_is_the_default_preset_and_what_to_toml_writes():
    rig = jf.Rig.from_toml(EXAMPLES / "paper_rig.toml")
    assert _same_params(rig.params, jf.LinkParams.paper())
    assert (rig.n_elements, rig.pzt_cross_stiffness) == (40, True)
    assert _same_params(jf.LinkParams.from_toml(EXAMPLES / "paper_rig.toml"), jf.LinkParams.paper())
    text = (EXAMPLES / "paper_rig.toml").read_text()
    body = text[text.index("[plant]") :]
    assert body == jf.Rig.paper().to_toml()[jf.Rig.paper().to_toml().index("[plant]") :]
    # every field commented with its unit
    for name, (unit, _, _) in jf.plant._rig.FIELDS.items():
        line = next(ln for ln in body.splitlines() if ln.startswith(f"{name} ="))
        assert f"[{unit}]" in line


@pytest.mark.parametrize("source", ["paper", "steel", "odd"])
def test_to_toml_from_toml_round_trip_is_exact(tmp_path, source):
    if source == "paper":
        rig = jf.Rig.paper(3, 60)
    elif source == "steel":
        rig = jf.Rig.from_toml(EXAMPLES / "steel_rig.toml")
    else:  # awkward floats, patches on both faces that overlap (allowed: opposite faces), no cross stiffness
        params = jf.LinkParams.paper().replace(
            E=1 / 3 * 2.1e11, xi=[0.0123456789, 0.1 + 0.2], r_s=[0.1, 0.11], r_e=[0.3, 0.2], sgn_zc=[1.0, -1.0]
        )
        rig = jf.Rig(params, 37, False)
    path = tmp_path / "rig.toml"
    text = rig.to_toml(path)
    assert path.read_text() == text
    back = jf.Rig.from_toml(path)
    assert _same_params(back.params, rig.params)
    assert (back.n_elements, back.pzt_cross_stiffness) == (rig.n_elements, rig.pzt_cross_stiffness)
    assert _same_params(jf.LinkParams.from_toml(path), rig.params)


def test_keys_left_out_keep_the_preset_and_scalars_fill_per_patch_fields():
    rig = jf.Rig.from_table({"L": 0.9, "d31": 2e-10, "xi": 0.02})
    p, paper = rig.params, jf.LinkParams.paper()
    assert float(p.L) == 0.9 and float(p.E) == float(paper.E)
    np.testing.assert_array_equal(p.d31, [2e-10, 2e-10])
    np.testing.assert_array_equal(p.xi, [0.02, 0.02])
    np.testing.assert_array_equal(p.r_s, paper.r_s)
    three = jf.Rig.from_table({"n_modes": 3})
    assert _same_params(three.params, jf.LinkParams.paper(3))
    # one patch for two modes: the uniform preset fields carry over
    one = jf.Rig.from_table({"r_s": [0.05], "r_e": [0.3]})
    assert one.n_patches == 1 and one.n_modes == 2
    assert one.model().f.shape == (3, 2)


@pytest.mark.parametrize(
    "table, message",
    [
        ({"Lenght": 1.0}, "unknown key plant.Lenght"),
        ({"E": "steel"}, "plant.E must be a number, got 'steel'"),
        ({"E": True}, "plant.E must be a number"),
        ({"E": -2e11}, "plant.E must be > 0"),
        ({"S": 0.0}, "plant.S must be > 0"),
        ({"W_c": [0.025, 0.0]}, "plant.W_c must be > 0"),
        ({"t_c": -1e-3}, "plant.t_c must be > 0"),
        ({"xi": [0.01, 1.5]}, "plant.xi must lie in [0, 1)"),
        ({"xi": [0.01, 0.01, 0.01], "n_modes": 2}, "plant.xi must be a number or a list of 2 values"),
        ({"r_e": [0.125, 1.3]}, "plant.r_s, plant.r_e: every PZT patch must lie on the beam"),
        ({"L": 0.15}, "every PZT patch must lie on the beam, 0 <= r_s < r_e <= L = 0.15 m"),
        ({"r_s": [0.2, 0.15], "r_e": [0.1, 0.175]}, "every PZT patch needs r_e > r_s"),
        ({"r_s": [0.10, 0.12], "r_e": [0.15, 0.17]}, "PZT patches 1 and 2 overlap on the same face"),
        ({"r_s": [0.1, 0.2, 0.3]}, "plant.r_s lists 3 patches; give plant.r_e for them too"),
        ({"r_s": [0.1, 0.2, 0.3], "r_e": [0.15, 0.25]}, "plant.r_e must be a number or a list of 3 values"),
        ({"sgn_zc": [1.0, 0.5]}, "plant.sgn_zc must be +1 or -1"),
        ({"n_modes": 5}, "plant.n_modes = 5 is out of range [1, 4]"),
        ({"n_elements": 401}, "plant.n_elements = 401 is out of range [4, 400]"),
        ({"n_modes": 3, "n_elements": 5}, "plant.n_elements = 5 is out of range [6, 400]"),
        ({"pzt_cross_stiffness": "yes"}, "plant.pzt_cross_stiffness must be true or false"),
        ({"k_m": float("nan")}, "plant.k_m must be finite"),
    ],
)
def test_invalid_plant_fields_are_refused_naming_them(table, message):
    with pytest.raises(ValueError) as exc:
        jf.Rig.from_table(table)
    assert message in str(exc.value)


def test_rig_file_errors_name_the_file(tmp_path):
    missing = tmp_path / "none.toml"
    with pytest.raises(ValueError, match=f"cannot read rig file {missing}"):
        jf.Rig.from_toml(missing)
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"[plant]\nL = \xff\n")
    with pytest.raises(ValueError, match=f"rig file {bad} is not UTF-8"):
        jf.Rig.from_toml(bad)
    bad.write_text("[plant\nL = 1")
    with pytest.raises(ValueError, match=f"rig file {bad} is not valid TOML"):
        jf.Rig.from_toml(bad)
    bad.write_text("[problem]\ndt = 1e-3\n")
    with pytest.raises(ValueError, match=f"rig file {bad} has no \\[plant\\] table"):
        jf.Rig.from_toml(bad)
    assert _same_params(jf.Rig.from_toml(bad, allow_missing=True).params, jf.LinkParams.paper())
    bad.write_text("[plant]\nE = -1.0\n")
    with pytest.raises(ValueError, match=f"rig file {bad}: plant.E must be > 0"):
        jf.Rig.from_toml(bad)


def test_second_rig_frequencies_match_euler_bernoulli():
    """The steel rig of the README: clamped-free omega_1, omega_2 (beam alone: omega excludes
    the PZT stiffness) against (beta_i L)^2 sqrt(E I / (rho S L^4))."""
    rig = jf.Rig.from_toml(EXAMPLES / "steel_rig.toml")
    p = rig.params
    assert float(p.L) == 0.6 and float(p.rho) == 7850.0 and float(p.E) == 2.0e11
    assert np.all(np.asarray(p.r_e) - np.asarray(p.r_s) > 0.025)  # longer patches than the paper's 25 mm
    assert np.all(np.asarray(p.r_e) <= 0.15)  # near the hub
    exact = BETA_L**2 * np.sqrt(float(p.E * p.I / (p.rho * p.S * p.L**4)))
    omega = np.asarray(rig.model().omega)
    np.testing.assert_allclose(omega, exact, rtol=5e-4)
    assert not np.allclose(omega, np.asarray(jf.Rig.paper().model().omega), rtol=0.1)  # a different rig


def test_config_plant_sets_the_model_and_the_list_lengths():
    cfg = validate_config({"plant": {"L": 0.6, "E": 2.0e11, "rho": 7850.0, "S": 3e-4, "I": 2.5e-9}})
    problem = problem_from_config(cfg)
    assert float(problem.model.length) == 0.6
    np.testing.assert_allclose(problem.model.omega, cfg["rig"].model().omega, rtol=1e-12)
    three = validate_config({"plant": {"n_modes": 3}, "limits": {"pzt_V": [100.0, 100.0, 50.0]}})
    assert three["limits"]["pzt_V"] == [100.0, 100.0, 50.0]
    with pytest.raises(ValueError, match=r"limits.pzt_V must be a list of 3 values"):
        validate_config({"plant": {"n_modes": 3}, "limits": {"pzt_V": [100.0, 100.0]}})
    with pytest.raises(ValueError, match=r"config: plant\.L must be > 0"):
        validate_config({"plant": {"L": -1.0}})
    with pytest.raises(ValueError, match="give the number of beam elements once"):
        validate_config({"plant": {"n_elements": 30}, "problem": {"n_elements": 30}})
    assert validate_config({"problem": {"n_elements": 30}})["rig"].n_elements == 30


def test_config_refuses_settings_it_would_ignore():
    """initial.eps without eps_rule = 'fixed'; a starting lambda the bounds would clip; the paper
    job's gain-space bounds on a slew job."""
    with pytest.raises(ValueError, match=r"initial\.eps is used only with problem\.eps_rule = 'fixed'"):
        validate_config({"initial": {"eps": [0.01, 1e-4, 1e-5]}})
    cfg = validate_config({"tuner": {"lam_min": 100.0}})
    with pytest.raises(ValueError, match=r"lies outside \[tuner.lam_min, tuner.lam_max\] = \[100, 1e\+09\]"):
        problem_from_config(cfg, "decoupled", "step")
    with pytest.raises(ValueError, match=r"tuner\.lam_min bound the paper job's gain space"):
        problem_from_config(cfg, "collocated", "quintic")
    # The slew jobs tune k/eps themselves: the paper's eps rule is not theirs; the LQR has no switching.
    for key, value in (("eps_rule", "courant"), ("eps_courant", 0.1), ("eps_rate", 5.0)):
        with pytest.raises(ValueError, match=rf"problem\.{key} tie the paper job's eps to k"):
            problem_from_config(validate_config({"problem": {key: value}}), "collocated", "quintic")
    assert problem_from_config(validate_config({"problem": {"eps_rate": 5.0}}), "decoupled", "step").eps_rate == 5.0
    with pytest.raises(ValueError, match=r"problem\.switching is the sliding mode controllers'"):
        problem_from_config(validate_config({"problem": {"switching": "sign"}}), "lqr", "quintic")
    with pytest.raises(ValueError, match=r"problem\.duration_s is the duration of a slew reference"):
        problem_from_config(validate_config({"problem": {"duration_s": 0.8}}), "decoupled", "step")
    fixed = validate_config({"problem": {"eps_rule": "fixed"}, "initial": {"eps": [0.01, 1e-4, 1e-5]}})
    gains = problem_from_config(fixed, "decoupled", "step").controller.gains
    np.testing.assert_array_equal(gains.eps, [0.01, 1e-4, 1e-5])


def _write(path: pathlib.Path, text: str) -> pathlib.Path:
    path.write_text(text)
    return path


def test_model_command_prints_the_rig_of_a_config_and_draws_it(tmp_path, capsys):
    cfg = _write(tmp_path / "rig.toml", "[plant]\nL = 0.8\nn_elements = 30\n\n[tuner]\niterations = 3\n")
    assert cli.main(["model", "--config", str(cfg), "--json"]) == 0
    out = capsys.readouterr()
    report = json.loads(out.out)
    # The other tables are not the model's to check: said once, on stderr (the JSON stays clean).
    note = f"jaxflex model: note: reads only [plant] of {cfg}; [tuner] not checked here (jaxflex tune checks them)"
    assert out.err == note + "\n"
    model = jf.build_model(jf.LinkParams.paper().replace(L=0.8), 30)
    np.testing.assert_allclose(report["omega_rad_s"], np.asarray(model.omega), rtol=1e-12)
    np.testing.assert_allclose(report["M"], np.asarray(model.M), rtol=1e-12)
    assert report["plant"]["L"] == 0.8 and report["n_elements"] == 30
    # pictures
    figs = tmp_path / "figs"
    assert cli.main(["model", "--config", str(EXAMPLES / "steel_rig.toml"), "--plot", str(figs)]) == 0
    assert "note" not in capsys.readouterr().err  # a rig-only file
    for name in ("mode_shapes.png", "poles.png", "bode.png"):
        data = (figs / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    # exit 2 naming the field, before any computation; no mixing with the preset options
    bad = _write(tmp_path / "bad.toml", "[plant]\nW_c = [0.025, -0.01]\n")
    assert cli.main(["model", "--config", str(bad)]) == 2
    assert "plant.W_c must be > 0" in capsys.readouterr().err
    assert cli.main(["model", "--config", str(cfg), "--n-modes", "3"]) == 2
    assert "--n-modes with --config" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["tune"],
        ["sweep"],
        ["compare"],
        ["montecarlo", "--samples", "2"],
        ["simulate", "--controller", "CONTROLLER"],
        ["model"],
    ],
)
def test_every_model_building_command_refuses_an_invalid_plant_with_exit_2(tmp_path, capsys, argv):
    bad = _write(tmp_path / "bad.toml", "[plant]\nr_s = [0.10, 0.12]\nr_e = [0.15, 0.17]\n")
    controller = tmp_path / "controller.json"
    controller.write_text("{}")  # never read: the config fails first
    argv = [str(controller) if a == "CONTROLLER" else a for a in argv]
    out = [] if argv[0] == "model" else ["--out", str(tmp_path / "out")]
    assert cli.main([*argv, "--config", str(bad), *out]) == 2
    err = capsys.readouterr().err
    assert "plant.r_s, plant.r_e: PZT patches 1 and 2 overlap on the same face" in err
    assert not (tmp_path / "out").exists()


def test_tune_montecarlo_and_simulate_on_a_rig_from_a_file(tmp_path, capsys):
    """`jaxflex tune --config my_rig.toml` tunes for that rig; controller.json carries the rig;
    Monte Carlo spreads its plants around it; simulate runs the controller on another rig."""
    rig_file = EXAMPLES / "steel_rig.toml"
    cfg = _write(
        tmp_path / "my_rig.toml",
        rig_file.read_text() + "\n[problem]\nt_final = 0.6\nduration_s = 0.5\n\n[tuner]\niterations = 2\n",
    )
    out = tmp_path / "tune"
    assert cli.main(["tune", "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    assert "rig of" in capsys.readouterr().out
    record = json.loads((out / "controller.json").read_text())
    assert record["plant"]["L"] == 0.6 and record["plant"]["E"] == 2.0e11
    loaded = read_controller(out / "controller.json")
    steel = jf.Rig.from_toml(rig_file)
    np.testing.assert_allclose(loaded.model.omega, steel.model().omega, rtol=1e-12)
    assert _same_params(loaded.rig.params, steel.params)

    mc = tmp_path / "mc"
    argv = ["montecarlo", "--controller", str(out / "controller.json"), "--samples", "4", "--out", str(mc)]
    assert cli.main([*argv, "--no-progress"]) == 0
    summary = json.loads((mc / "summary.json").read_text())
    # monte_carlo checks that the model is build_model(nominal_params): exit 0 means the plants
    # were drawn around the steel rig, not the preset.
    assert summary["plant"]["L"] == 0.6 and summary["n_samples"] == 4
    assert summary["plant_source"] == str(out / "controller.json")
    capsys.readouterr()

    other = _write(tmp_path / "other.toml", rig_file.read_text().replace("L = 0.6", "L = 0.62"))
    sim = tmp_path / "sim"
    assert cli.main(["simulate", "--controller", str(out / "controller.json"), "--config", str(other),
                     "--out", str(sim)]) == 0  # fmt: skip
    assert "on the rig of" in capsys.readouterr().out
    s = json.loads((sim / "summary.json").read_text())
    assert (sim / "closed_loop_bode.png").stat().st_size > 10_000
    assert s["closed_loop"]["collocated"]["poles_real_max_per_s"] < 0  # the linearised loop is stable
    one_mode = _write(tmp_path / "one.toml", "[plant]\nn_modes = 1\n")
    assert cli.main(["simulate", "--controller", str(out / "controller.json"), "--config", str(one_mode),
                     "--out", str(sim)]) == 2  # fmt: skip
    assert "its rig has 1 modes" in capsys.readouterr().err


def test_a_controller_file_that_is_not_utf8_is_named(tmp_path, capsys):
    bad = tmp_path / "controller.json"
    bad.write_bytes(b'{"format": "\xff"}')
    assert cli.main(["simulate", "--controller", str(bad), "--out", str(tmp_path / "out")]) == 2
    assert f"--controller {bad}: not UTF-8 text" in capsys.readouterr().err
