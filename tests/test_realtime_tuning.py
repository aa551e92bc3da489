"""The real-time loop in tuning: the main job's problem, its space, controller.json, Monte Carlo on truth
plants, the margins of the sampled loop (against python-control) and jaxflex validate."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflex as jf
import tuning
from tuning import validate as validate_mod
from tuning.export import read_controller, simulate_loaded, write_controller
from tuning.structures import REALTIME_MIN_RATE, TRUTH_MODES, slew_problem, structure_space


@pytest.fixture(scope="module")
def problem():
    return slew_problem("collocated", "quintic", realtime=True)


def test_realtime_problem_runs_from_sensors_on_a_truth_plant(problem):
    assert problem.sampled and problem.truth.n_modes == TRUTH_MODES and problem.model.n_modes == 2
    ctrl = problem.controller
    assert isinstance(ctrl, jf.OutputFeedback) and isinstance(ctrl.estimator, jf.HubEstimator)
    assert ctrl.delay == problem.implementation.delay == 1
    assert problem.implementation.sensors.encoder_counts == 16384
    # the continuous law's tuned gains are unstable in this loop; the starting ones are not
    assert jf.sampled_spectral_radius(problem.truth, ctrl, problem.implementation, design_modes=2) < 1
    fast = ctrl.replace(law=ctrl.law.replace(gains=jf.SMCGains.create(12.1, 8.7, 8.7 / 12.1)))
    fast = fast.replace(estimator=ctrl.estimator.replace(cutoff=jnp.asarray(jnp.inf)))
    assert jf.sampled_spectral_radius(problem.truth, fast, problem.implementation, design_modes=2) > 1
    with pytest.raises(ValueError, match="the sampled loop is unstable on this 4-mode plant"):
        problem.check_loop(fast)


def test_realtime_space_bounds_and_tune(problem):
    space = structure_space(problem, tune_eps=True)
    names = space.names()
    assert "log_cutoff" in names and "log_T" in names
    lo, hi = np.exp(np.asarray(space.lo)), np.exp(np.asarray(space.hi))
    i = names.index("log_lam_theta")
    assert lo[i] == pytest.approx(REALTIME_MIN_RATE)
    # the upper bound is the sampled loop's own: the largest stable lambda = k/eps, below Nyquist
    assert hi[i] < np.pi / problem.implementation.period
    res = tuning.tune(problem, space=space, iterations=12, progress=False)
    assert res.gradient == "reverse"
    costs = [float(h["cost"]) for h in res.history]
    assert min(costs[1:]) < costs[0]
    assert res.summary["tuned"]["cost"] < res.summary["initial"]["cost"]
    assert jf.sampled_spectral_radius(problem.truth, res.controller, problem.implementation, design_modes=2) < 1


def test_controller_json_records_and_rebuilds_the_sampled_loop(problem, tmp_path):
    path = tmp_path / "controller.json"
    write_controller(path, problem, problem.controller, problem.reference)
    record = json.loads(path.read_text())
    impl = record["implementation"]
    assert impl["kind"] == "sampled" and impl["period_s"] == 1e-3 and impl["delay_samples"] == 1
    assert impl["truth_modes"] == TRUTH_MODES and impl["estimator"]["kind"] == "hub"
    assert np.asarray(impl["sensors"]["C_y"]).shape == (4, problem.model.n_states)
    loaded = read_controller(path)
    assert loaded.sampled and loaded.truth().n_modes == TRUTH_MODES
    ours = jf.simulate(problem.truth, problem.controller, problem.reference, t_final=problem.t_final,
                       dt=problem.dt, implementation=problem.implementation)  # fmt: skip
    again = simulate_loaded(loaded)
    np.testing.assert_array_equal(np.asarray(again.x), np.asarray(ours.x))
    bad = dict(record, implementation={**impl, "delay_samples": -1})
    path.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"implementation\.delay_samples must be an integer"):
        read_controller(path)


def test_monte_carlo_on_truth_plants(problem):
    samples = tuning.sample(jax.random.key(3), 6)
    res = tuning.monte_carlo(problem.controller, samples, problem, progress=False, batch_size=8)
    assert res.per_sample["max_modal_tip_m"].shape == (6, TRUTH_MODES)
    assert res.pass_rate == 1.0
    # each sample's sensors draw their own noise: the same plant with another key differs
    assert len({round(float(v), 12) for v in res.per_sample["final_error_m"][:, 0]}) > 1


@pytest.mark.parametrize("delay", [0, 1])
def test_loop_margins_agree_with_python_control(problem, delay):
    control = pytest.importorskip("control")
    impl = problem.implementation.replace(delay=delay)
    ctrl = problem.controller.replace(delay=delay)
    A, B, C = jf.loop_at_input(problem.truth, ctrl, impl, design_modes=2)
    sys = control.ss(A, B, -C, np.zeros((1, 1)), impl.period)
    ours = jf.loop_margins(problem.truth, ctrl, impl, design_modes=2)
    _, pm, _, _, wgc, _ = control.stability_margins(sys, method="frd")
    gm = control.stability_margins(sys, method="poly")[0]
    assert ours["phase_margin_deg"] == pytest.approx(pm, rel=1e-3)
    assert ours["delay_margin_s"] == pytest.approx(np.radians(pm) / wgc, rel=1e-3)
    assert ours["gain_margin"] == pytest.approx(gm, rel=1e-3)
    # closing the broken loop gives the sampled loop's own matrix
    M = np.asarray(jf.sampled_loop_matrix(problem.truth, ctrl, impl, design_modes=2))
    np.testing.assert_allclose(A + B @ C, M, rtol=0, atol=1e-12 * np.max(np.abs(M)))


def test_validate_report_on_a_small_grid(problem, tmp_path, monkeypatch):
    monkeypatch.setattr(validate_mod, "PERIODS_S", (1e-3, 4e-3))
    monkeypatch.setattr(validate_mod, "DELAYS", (0, 1))
    monkeypatch.setattr(validate_mod, "MODES", (2, 8))
    monkeypatch.setattr(validate_mod, "ENCODER_COUNTS", (64,))
    monkeypatch.setattr(validate_mod, "NOISE_FACTORS", (1.0,))
    path = tmp_path / "controller.json"
    write_controller(path, problem, problem.controller, problem.reference)
    report = validate_mod.validate(read_controller(path), progress=False)
    for table in ("period", "delay", "modes", "encoder", "noise"):
        for r in report[table]["rows"]:
            assert r["stable"] == (r["spectral_radius"] < 1)
            assert r["passed"] <= r["stable"] and (r["slew_time_s"] is None) >= (not r["stable"])
    assert report["period"]["rows"][0]["passed"] and report["period"]["largest_passing_s"] >= 1e-3
    assert report["modes"]["rows"][1]["truth_modes"] == 8 and report["modes"]["rows"][1]["stable"]
    m = report["margins"]
    assert m["gain_margin"] > 1 and 0 < m["phase_margin_deg"] < 90 and m["delay_margin_s"] > 1e-3
    text = validate_mod.format_report(report)
    assert "largest period that passes" in text and "delay margin" in text
    validate_mod.plot_report(report, tmp_path / "validate.png")
    assert (tmp_path / "validate.png").stat().st_size > 1000
    # the continuous law's gains, (all but) unfiltered: unstable at every period, so no period passes
    ctrl = problem.controller
    fast = ctrl.replace(law=ctrl.law.replace(gains=jf.SMCGains.create(12.1, 8.7, 8.7 / 12.1)))
    fast = fast.replace(estimator=ctrl.estimator.replace(cutoff=jnp.asarray(1e6)))
    write_controller(path, problem, fast, problem.reference)
    report = validate_mod.validate(read_controller(path), progress=False)
    assert not any(r["stable"] for r in report["period"]["rows"])
    assert report["period"]["largest_passing_s"] is None and report["delay"]["largest_passing_samples"] is None


def test_motor_electrics_reduce_to_the_current_driven_motor_and_round_trip(problem, tmp_path):
    truth, impl = problem.truth, problem.implementation.replace(integrator="exact")
    fast = jf.MotorElectrics.create(R=2.0, L=1e-7, k_t=2.0, k_b=0.0)  # torque per volt k_t / R = k_m, pole 2e7 1/s
    plant = jf.with_motor(truth, fast)
    assert plant.n_states == truth.n_states + 1 and jf.plant.has_motor(plant)
    motor = jf.plant.motor_of(plant)
    for f, v in (("R", 2.0), ("L", 1e-7), ("k_t", 2.0), ("k_b", 0.0)):
        assert float(getattr(motor, f)) == pytest.approx(v, rel=1e-9, abs=1e-12)
    assert jf.plant.motor_of(truth) is None and not jf.plant.has_motor(jf.truncate(plant, 2))
    # (the exact angle: a count of the encoder flipped by round-off would part the two runs)
    unquantised = impl.replace(sensors=impl.sensors.replace(encoder_counts=0))
    run = dict(t_final=0.3, dt=problem.dt, implementation=unquantised)
    a = jf.simulate(truth, problem.controller, problem.reference, **run)
    b = jf.simulate(plant, problem.controller, problem.reference, **run)
    scale = np.max(np.abs(np.asarray(a.x)), axis=0)
    # the electrical lag L / R = 5e-8 s: a relative error of order omega tau at the fastest mode
    lag = float(np.max(np.asarray(truth.omega))) * 1e-7 / 2.0
    assert np.max(np.abs(np.asarray(b.x)[:, :-1] - np.asarray(a.x)) / scale) < 5 * lag
    # the current settles at u_m / R: its state is i, in amperes
    np.testing.assert_allclose(np.asarray(b.x)[-1, -1], np.asarray(b.u)[-2, 0] / 2.0, rtol=1e-3, atol=1e-6)
    # back-EMF brakes the hub: the same law slews later on it
    slow = jf.with_motor(truth, jf.MotorElectrics.create(R=1.0, L=1e-3, k_t=1.0, k_b=0.5))
    m_emf = jf.simulate(slow, problem.controller, problem.reference, t_final=problem.t_final, dt=problem.dt,
                        implementation=impl, record=jf.RunningMetrics())  # fmt: skip
    m_ref = jf.simulate(truth, problem.controller, problem.reference, t_final=problem.t_final, dt=problem.dt,
                        implementation=impl, record=jf.RunningMetrics())  # fmt: skip
    assert float(m_emf.slew_time_s) > float(m_ref.slew_time_s)
    with pytest.raises(ValueError, match="motor electrics"):
        jf.simulate(plant, problem.controller.law, problem.reference, t_final=0.01, dt=problem.dt)
    # controller.json carries the motor; Monte Carlo's plants are built with it
    p = problem.replace(plant=slow, implementation=impl)
    path = tmp_path / "controller.json"
    write_controller(path, p, p.controller, p.reference)
    loaded = read_controller(path)
    assert float(loaded.motor.k_b) == pytest.approx(0.5) and loaded.truth().n_states == slow.n_states
    res = tuning.monte_carlo(p.controller, tuning.sample(jax.random.key(0), 2), p, progress=False, batch_size=4)
    # (the nominal plant of a Monte Carlo draws its own sensor noise: the same slew to a few samples)
    assert res.summary["nominal"]["slew_time_s"] == pytest.approx(float(m_emf.slew_time_s), abs=0.02)
    assert res.summary["nominal"]["slew_time_s"] > float(m_ref.slew_time_s) + 0.1


def test_the_tuned_result_holds_with_quantisation_on(problem):
    # the gradient sees the unquantised angle; the loop it tunes quantises: the two agree to a sample
    impl = problem.implementation
    exact = impl.replace(sensors=impl.sensors.replace(encoder_counts=0))
    coarse = impl.replace(sensors=impl.sensors.replace(encoder_counts=4096))
    runs = {}
    for name, im in (("16384", impl), ("exact", exact), ("4096", coarse)):
        runs[name] = jf.simulate(problem.truth, problem.controller, problem.reference, t_final=problem.t_final,
                                 dt=problem.dt, implementation=im, record=jf.RunningMetrics())  # fmt: skip
    slews = {k: float(v.slew_time_s) for k, v in runs.items()}
    assert np.isfinite(slews["16384"]) and abs(slews["16384"] - slews["exact"]) <= 1e-3
    assert abs(slews["4096"] - slews["exact"]) <= 2e-3
    g = jax.grad(lambda lam: tuning.evaluate(problem, problem.controller.replace(
        law=problem.controller.law.replace(gains=problem.controller.law.gains.__class__(
            lam, problem.controller.law.gains.k, problem.controller.law.gains.eps)))).cost)(
        problem.controller.law.gains.lam)  # fmt: skip
    assert np.all(np.isfinite(np.asarray(g))) and float(np.abs(g[0])) > 0


def test_simulate_batch_runs_the_sampled_loop_as_a_loop_of_simulate(problem):
    ctrl = problem.controller
    batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (3, *jnp.shape(a))), ctrl)
    gains = dataclasses.replace(batch.law.gains, lam=jnp.asarray([[5.0], [7.0], [9.0]]))
    batch = batch.replace(law=batch.law.replace(gains=gains))
    run = dict(t_final=0.2, dt=problem.dt, implementation=problem.implementation)
    trajs = jf.simulate_batch(problem.truth, batch, problem.reference, **run)
    for j in range(3):
        one = jax.tree_util.tree_map(lambda a, j=j: a[j], batch)
        ref = jf.simulate(problem.truth, one, problem.reference, **run)
        np.testing.assert_allclose(np.asarray(trajs.x[j]), np.asarray(ref.x), rtol=1e-12, atol=1e-15)
    assert not np.allclose(np.asarray(trajs.x[0]), np.asarray(trajs.x[2]))
    with pytest.raises(ValueError, match="carries a state"):
        jf.simulate_batch(problem.truth, batch, problem.reference, t_final=0.2, dt=problem.dt)


def test_compare_rows_run_in_the_real_loop_and_an_unstable_start_is_a_row(problem):
    from tuning import compare

    row = compare._row_problem("collocated", "quintic", None, problem.model, sampled=True)
    assert row.sampled and row.truth.n_modes == TRUTH_MODES
    paper = compare._row_problem("decoupled", "step", None, problem.model, sampled=True)
    assert not paper.sampled  # the paper's job keeps its loop
    cols = compare._loop_columns(row, row.controller)
    assert cols["loop"] == "sampled" and cols["spectral_radius"] < 1 and cols["delay_margin_s"] > 0
    assert compare._loop_columns(paper, paper.controller)["spectral_radius"] is None
    unstable = compare._row_problem("decoupled", "quintic", None, problem.model, sampled=True)
    with pytest.raises(ValueError, match="unstable"):
        unstable.check_loop()
    failed = {"name": "decoupled:quintic", "nominal": None, "montecarlo": {"pass_rate": 0.0},
              "loop_columns": compare._loop_columns(unstable, unstable.controller)}  # fmt: skip
    assert failed["loop_columns"]["spectral_radius"] > 1
    ok = {"name": "collocated:quintic", "montecarlo": {"pass_rate": 1.0, "slew_time_p50_s": 0.7,
          "slew_time_p95_s": 0.75}, "nominal": {"slew_time_s": 0.7, "peak_voltage_V": [9.0, 0.0, 0.0],
          "max_tip_m": 1.6e-3}, "loop_columns": cols}  # fmt: skip
    text = compare.format_rows([ok, failed], row.limits)
    assert "unstable" in text.splitlines()[2] and "delay margin" in text.splitlines()[0]


def test_an_output_feedback_built_for_another_loop_is_refused(problem, tmp_path):
    impl, ctrl, m = problem.implementation, problem.controller, problem.model
    run = dict(t_final=0.01, dt=problem.dt)
    no_tach = impl.replace(sensors=impl.sensors.replace(tachometer=False))
    with pytest.raises(ValueError, match="reads a tachometer"):
        jf.simulate(problem.truth, ctrl, problem.reference, implementation=no_tach, **run)
    with pytest.raises(ValueError, match=r"period = 0\.001 s but the loop samples every 0\.002 s"):
        jf.simulate(problem.truth, ctrl, problem.reference, implementation=impl.replace(period=2e-3), **run)
    obs = ctrl.replace(estimator=jf.Observer.kalman(m, impl.sensors, impl.period))
    few = impl.replace(sensors=jf.Sensors.create(films=()))
    with pytest.raises(ValueError, match="built for 4 measurements and the sensors give 2"):
        jf.simulate(problem.truth, obs.replace(estimator=obs.estimator), problem.reference, implementation=few, **run)
    # the design model's size comes from the estimator: no design_modes needed on a truth plant
    assert jf.sampled_spectral_radius(problem.truth, obs, impl) == pytest.approx(
        jf.sampled_spectral_radius(problem.truth, obs, impl, design_modes=2), rel=1e-12
    )
    # controller.json keeps the estimator's kind and rate, and refuses a period its fields disagree with
    diff = ctrl.replace(estimator=jf.HubEstimator.create(m, impl.period, rate="difference", cutoff=20.0))
    path = tmp_path / "controller.json"
    write_controller(path, problem.replace(controller=diff), diff, problem.reference)
    assert read_controller(path).controller.estimator.rate == "difference"
    record = json.loads(path.read_text())
    record["implementation"]["period_s"] = 2e-3
    path.write_text(json.dumps(record))
    with pytest.raises(ValueError, match="fields and implementation disagree"):
        read_controller(path)
    write_controller(path, problem.replace(controller=obs), obs, problem.reference)
    assert isinstance(read_controller(path).controller.estimator, jf.Observer)


def test_sensor_fields_are_checked_under_vmap_over_the_key(problem):
    impl = problem.implementation
    bad = impl.replace(sensors=impl.sensors.replace(films=jnp.asarray([[0.9, 1.5], [0.15, 0.175]])))
    keys = jnp.stack([impl.sensors.key_data, impl.sensors.key_data + 1])

    def run(key):
        i = bad.replace(sensors=bad.sensors.replace(key_data=key))
        return jf.simulate(problem.truth, problem.controller, problem.reference, t_final=0.01, dt=problem.dt,
                           implementation=i).x[-1]  # fmt: skip

    with pytest.raises(ValueError, match=r"sensors\.films\[0\]"):
        jax.vmap(run)(keys)
