"""``jaxflex validate --controller FILE``: a controller's implementation margins in the real-time loop.

For any ``controller.json`` (README, "The real-time loop"), each judged on the file's truth plant in
its sampled loop (a file tuned in the idealised continuous loop is judged sampled at its own dt, with
no delay and the exact state, and then as the periods and delays below say):

* **period**: the slew at sample periods from 0.25 to 32 ms (the estimator re-derived for each: a
  hub filter's coefficient, a Kalman gain), and the largest period for which every shorter one passes;
* **delay**: the same over computation delays of 0 to 64 samples;
* **margins**: the classical margins of the sampled loop broken at the motor input (gain, phase,
  delay margin; ``jf.loop_margins``, on the exact discretisation);
* **modes**: the slew on truth plants of 2 to 8 modes, one mode added at a time (the plant between
  samples integrated exactly: RK4 at the file's dt is unstable on the 8th mode's 13.4e3 rad/s);
* **sensors**: the slew against the encoder's resolution and the sensors' noise.

A row passes when the loop is stable (``jf.sampled_spectral_radius`` < 1) and the slew passes the
spec (done within the horizon, every commanded voltage within its limit). Writes ``validate.json``
and ``validate.png``.
"""

from __future__ import annotations

import math
import pathlib
import time
from typing import Any

import jax
import numpy as np

import jaxflex as jf

from .export import LoadedController, read_controller

PERIODS_S = (2.5e-4, 5e-4, 1e-3, 2e-3, 4e-3, 8e-3, 16e-3, 32e-3)
DELAYS = (0, 1, 2, 4, 8, 16, 32, 64)
MODES = (2, 3, 4, 5, 6, 7, 8)
ENCODER_COUNTS = (1024, 4096, 16384, 65536, 0)
NOISE_FACTORS = (0.0, 1.0, 3.0, 10.0)


def _retarget(loaded: LoadedController, period: float, delay: int) -> tuple[Any, jf.Sampled]:
    """The file's controller and implementation at another period and delay (its estimator re-derived)."""
    impl = loaded.implementation if loaded.sampled else jf.Sampled(period=loaded.dt, delay=0)
    impl = impl.replace(period=float(period), delay=int(delay))
    ctrl = loaded.controller
    if isinstance(ctrl, jf.OutputFeedback):
        est = ctrl.estimator
        if isinstance(est, jf.HubEstimator):
            est = est.replace(period=jax.numpy.asarray(period, est.period.dtype))
        elif isinstance(est, jf.Observer):
            est = jf.Observer.kalman(loaded.model, impl.sensors, period)
        ctrl = ctrl.replace(estimator=est, delay=int(delay))
    return ctrl, impl


def _step(loaded: LoadedController, period: float) -> float:
    """The integration step: the file's dt, or the period divided evenly into steps no longer than it."""
    n = max(1, math.ceil(period / loaded.dt - 1e-9))
    return period / n


def evaluate_row(loaded: LoadedController, plant: jf.Model, ctrl: Any, impl: jf.Sampled, dt: float) -> dict:
    """One row: the spectral radius of the sampled loop and, where it is stable, the slew's metrics."""
    n = loaded.model.n_modes
    radius = jf.sampled_spectral_radius(plant, ctrl, impl, design_modes=n)
    row: dict[str, Any] = {"spectral_radius": radius, "stable": bool(radius < 1.0)}
    t_final = loaded.t_final
    spec = jf.Spec().resolved(np.asarray(loaded.u_limit_V), t_final)
    if not radius < 1.0:
        return {**row, "slew_time_s": None, "peak_motor_V": None, "passed": False}
    limits = np.asarray(loaded.u_limit_V) if loaded.saturate else None
    m = jf.simulate(plant, ctrl, loaded.reference, t_final=t_final, dt=dt, u_limit=limits, implementation=impl,
                    record=jf.RunningMetrics(spec.settle_tol, 10.0, tip_tol_m=spec.recorder_tip_tol_m))  # fmt: skip
    m = jax.device_get(m)
    slew = float(m.slew_time_s)
    return {
        **row,
        "slew_time_s": slew if math.isfinite(slew) else None,
        "peak_motor_V": float(np.asarray(m.peak_voltage_V)[0]),
        "peak_pzt_V": float(np.max(np.asarray(m.peak_voltage_V)[1:], initial=0.0)),
        "passed": bool(spec.passed(m, t_final)),
    }


def _largest(rows: list[dict], key: str) -> Any:
    """The largest ``key`` of the leading run of passing rows (rows in increasing ``key``)."""
    best = None
    for r in rows:
        if not r["passed"]:
            break
        best = r[key]
    return best


def validate(loaded: LoadedController, *, progress: bool = True) -> dict[str, Any]:
    """Every table of the module docstring for a read-back controller (``read_controller``)."""
    t0 = time.perf_counter()
    base_impl = loaded.implementation if loaded.sampled else jf.Sampled(period=loaded.dt, delay=0)
    period, delay = base_impl.period, base_impl.delay
    truth = loaded.truth() if loaded.sampled else loaded.model
    bar = jf.io.Progress(len(PERIODS_S) + len(DELAYS) + len(MODES) + len(ENCODER_COUNTS) + len(NOISE_FACTORS),
                         "validate") if progress else None  # fmt: skip

    def tick(what: str) -> None:
        if bar is not None:
            bar.update(1, info=what)

    out: dict[str, Any] = {
        "controller": loaded.structure,
        "loop": {
            "period_s": period,
            "delay_samples": delay,
            "truth_modes": truth.n_modes,
            "sensors": base_impl.sensors is not None,
        },
    }
    rows = []
    for T in PERIODS_S:
        ctrl, impl = _retarget(loaded, T, delay)
        rows.append({"period_s": T, **evaluate_row(loaded, truth, ctrl, impl, _step(loaded, T))})
        tick(f"period {T * 1e3:g} ms")
    out["period"] = {"rows": rows, "largest_passing_s": _largest(rows, "period_s")}
    rows = []
    for d in DELAYS:
        ctrl, impl = _retarget(loaded, period, d)
        rows.append({"delay_samples": d, **evaluate_row(loaded, truth, ctrl, impl, _step(loaded, period))})
        tick(f"delay {d}")
    out["delay"] = {"rows": rows, "largest_passing_samples": _largest(rows, "delay_samples")}
    ctrl, impl = _retarget(loaded, period, delay)
    out["margins"] = {k: _finite(v) for k, v in jf.loop_margins(truth, ctrl, impl, loaded.model.n_modes).items()}
    rows = []
    for n in MODES:
        plant = loaded.truth_with(n)
        exact = impl.replace(integrator="exact")
        rows.append({"truth_modes": n, **evaluate_row(loaded, plant, ctrl, exact, _step(loaded, period))})
        tick(f"{n} modes")
    out["modes"] = {"rows": rows, "integrator": "exact"}
    sensors = base_impl.sensors
    rows = []
    for counts in ENCODER_COUNTS:
        if sensors is None:
            break
        s_impl = impl.replace(sensors=sensors.replace(encoder_counts=int(counts)))
        rows.append({"encoder_counts": counts, **evaluate_row(loaded, truth, ctrl, s_impl, _step(loaded, period))})
        tick(f"encoder {counts or 'exact'}")
    out["encoder"] = {"rows": rows}
    rows = []
    for f in NOISE_FACTORS:
        if sensors is None:
            break
        noisy = sensors.replace(tach_std=sensors.tach_std * f, film_std=sensors.film_std * f)
        s_impl = impl.replace(sensors=noisy)
        rows.append({"noise_factor": f, "tach_std_rad_s": float(noisy.tach_std),
                     **evaluate_row(loaded, truth, ctrl, s_impl, _step(loaded, period))})  # fmt: skip
        tick(f"noise x{f:g}")
    out["noise"] = {"rows": rows}
    if bar is not None:
        bar.close()
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def _finite(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _fmt(v: Any, unit: str = "", digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f"{v:.{digits}g}{unit}"


def format_report(report: dict) -> str:
    """The tables of ``validate``'s report as text."""
    lines = []

    def table(title: str, key: str, rows: list[dict], show: Any) -> None:
        lines.append(title)
        lines.append(f"  {key:>14} {'radius':>10} {'stable':>7} {'slew [s]':>9} {'motor [V]':>10} {'passes':>7}")
        for r in rows:
            lines.append(
                f"  {show(r):>14} {r['spectral_radius']:>10.6f} {_fmt(r['stable']):>7} {_fmt(r['slew_time_s']):>9} "
                f"{_fmt(r['peak_motor_V']):>10} {_fmt(r['passed']):>7}"
            )

    loop = report["loop"]
    lines.append(
        f"jaxflex validate: {report['controller']} controller, sampled every {loop['period_s'] * 1e3:g} ms with "
        f"{loop['delay_samples']} sample(s) of delay, on a truth plant of {loop['truth_modes']} modes"
    )
    p = report["period"]
    table(
        "sample period (the estimator re-derived at each):",
        "period",
        p["rows"],
        lambda r: f"{r['period_s'] * 1e3:g} ms",
    )
    lines.append(f"  largest period that passes (every shorter one too): {_fmt(p['largest_passing_s'], ' s')}")
    d = report["delay"]
    table("computation delay:", "delay", d["rows"], lambda r: f"{r['delay_samples']} samples")
    lines.append(f"  largest delay that passes: {_fmt(d['largest_passing_samples'], ' samples')}")
    m = report["margins"]
    lines.append("margins of the sampled loop broken at the motor input:")
    gm_db = 20 * math.log10(m["gain_margin"]) if m["gain_margin"] else None
    lines.append(
        f"  gain margin {_fmt(m['gain_margin'])} ({_fmt(gm_db, ' dB', 3)}) "
        f"at {_fmt(m['phase_crossover_rad_s'], ' rad/s')}, phase margin {_fmt(m['phase_margin_deg'], ' deg', 3)} at "
        f"{_fmt(m['gain_crossover_rad_s'], ' rad/s')}, delay margin {_fmt(m['delay_margin_s'], ' s', 3)}"
    )
    table("truth plant's modes, one added at a time (exact between samples):", "modes", report["modes"]["rows"],
          lambda r: str(r["truth_modes"]))  # fmt: skip
    if report["encoder"]["rows"]:
        table("encoder resolution:", "counts", report["encoder"]["rows"],
              lambda r: str(r["encoder_counts"] or "exact"))  # fmt: skip
        table("sensor noise (tachometer and films, times the file's):", "noise", report["noise"]["rows"],
              lambda r: f"x{r['noise_factor']:g}")  # fmt: skip
    return "\n".join(lines)


def plot_report(report: dict, path: pathlib.Path) -> None:
    """Slew time and spectral radius per table, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("period", "period_s", "sample period [ms]", 1e3),
        ("delay", "delay_samples", "computation delay [samples]", 1.0),
        ("modes", "truth_modes", "truth plant's modes", 1.0),
        ("encoder", "encoder_counts", "encoder counts per rev (0: exact)", 1.0),
        ("noise", "noise_factor", "sensor noise [x the file's]", 1.0),
    ]
    panels = [p for p in panels if report[p[0]]["rows"]]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.3 * len(panels), 3.2), squeeze=False)
    for ax, (name, key, label, scale) in zip(axes[0], panels):
        rows = report[name]["rows"]
        x = np.arange(len(rows))
        slew = [np.nan if r["slew_time_s"] is None else r["slew_time_s"] for r in rows]
        colors = ["tab:green" if r["passed"] else ("tab:orange" if r["stable"] else "tab:red") for r in rows]
        ax.bar(x, np.nan_to_num(slew, nan=0.0), color=colors)
        for i, r in enumerate(rows):
            if r["slew_time_s"] is None:
                ax.text(i, 0.02, "unstable" if not r["stable"] else "not done", rotation=90, fontsize=7, va="bottom")
        ax.set_xticks(x, [f"{r[key] * scale:g}" for r in rows], fontsize=7)
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel("slew time [s]", fontsize=8)
        ax.set_title(name, fontsize=9)
    m = report["margins"]
    fig.suptitle(
        f"{report['controller']}: green passes, orange stable but fails, red unstable; margins at the motor: "
        f"GM {_fmt(m['gain_margin'], '', 3)}, PM {_fmt(m['phase_margin_deg'], ' deg', 3)}, "
        f"delay {_fmt(m['delay_margin_s'], ' s', 3)}",
        fontsize=9,
    )
    fig.tight_layout()
    jf.io.atomic_savefig(fig, path, dpi=100)
    plt.close(fig)


def _run_validate(args: Any) -> int:
    loaded = read_controller(args.controller)
    report = validate(loaded, progress=not args.quiet)
    report["controller_file"] = str(args.controller)
    out = pathlib.Path(args.out)
    print(format_report(report))
    jf.io.atomic_write_json(out / "validate.json", report)
    plot_report(report, out / "validate.png")
    print(f"wrote {out}/validate.json, validate.png ({report['wall_time_s']:.1f} s)")
    return 0


def register(subparsers) -> None:
    """Add the ``validate`` subcommand."""
    p = subparsers.add_parser(
        "validate",
        help="implementation margins of a controller.json in the real-time loop (period, delay, margins, modes, "
        "sensors)",
    )
    p.add_argument("--controller", required=True, help="controller.json written by jaxflex tune or compare")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_validate)


__all__ = ["format_report", "plot_report", "register", "validate"]
