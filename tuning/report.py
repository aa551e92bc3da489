"""Tables and figures of a tuning run and of a sweep (matplotlib, written atomically)."""

from __future__ import annotations

import math
import pathlib
from typing import Any

import numpy as np

import jaxflex as jf

from .cost import simulate_response
from .problem import TuningProblem
from .space import as_controller
from .sweep import SweepResult, axis_label


def _fmt_settle(s: float | None) -> str:
    return "not settled" if s is None else f"{s:.3f}"


def format_table(columns: dict[str, dict], limits: Any) -> str:
    """Side-by-side table of summaries (``tuning.summarize`` dicts), one column per entry."""
    names = list(columns)
    limits = np.asarray(limits, dtype=float)
    rows = [("", names)]
    n_in = limits.shape[0]
    for i in range(n_in):
        label = "motor" if i == 0 else f"PZT {i}"
        rows.append(
            (f"peak {label} [V] (limit {limits[i]:g})", [f"{c['peak_voltage_V'][i]:.4g}" for c in columns.values()])
        )
    rows.append(("settle time [s] (joint vs r(t), 1 %)", [_fmt_settle(c["settle_time_s"]) for c in columns.values()]))
    if all("slew_time_s" in c for c in columns.values()):
        rows.append(("slew time [s] (tip < 0.1 mm)", [_fmt_settle(c["slew_time_s"]) for c in columns.values()]))
        rows.append(("peak tip [mm]", [f"{c['max_tip_m'] * 1e3:.3g}" for c in columns.values()]))
    n_modes = len(next(iter(columns.values()))["max_modal_tip_m"])
    for i in range(n_modes):
        rows.append((f"peak mode {i + 1} tip [m]", [f"{c['max_modal_tip_m'][i]:.3g}" for c in columns.values()]))
    rows.append(("cost", [f"{c['cost']:.5g}" for c in columns.values()]))
    rows.append(("within limits", ["yes" if c["feasible"] else "NO" for c in columns.values()]))
    if all("gains" in c for c in columns.values()):
        rows.append(("lambda [1/s]", [" ".join(f"{x:.4g}" for x in c["gains"]["lam"]) for c in columns.values()]))
        rows.append(("k [m/s^2]", [" ".join(f"{x:.4g}" for x in c["gains"]["k"]) for c in columns.values()]))
    w0 = max(len(r[0]) for r in rows)
    widths = [max(len(r[1][j]) for r in rows) for j in range(len(names))]
    lines = []
    for label, cells in rows:
        lines.append(f"{label:<{w0}}  " + "  ".join(f"{c:>{w}}" for c, w in zip(cells, widths)))
    return "\n".join(lines)


def plot_response(
    problem: TuningProblem, responses: dict[str, Any], path: str | pathlib.Path, *, every: int | None = None
) -> None:
    """Angle, modal tip contributions and the commanded voltages (limits dashed) per column.

    ``responses`` maps a title to a controller, a ``jf.SMCGains`` (the problem's controller
    with those gains) or a ``(controller, reference)`` pair.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    every = every or max(1, problem.n_steps // 4000)
    limits = problem.limits
    n_in = limits.shape[0]
    fig, axes = plt.subplots(2 + n_in, len(responses), figsize=(5.5 * len(responses), 2.0 * (2 + n_in)), squeeze=False)
    for col, (title, entry) in enumerate(responses.items()):
        controller, reference = entry if isinstance(entry, tuple) else (entry, None)
        traj = simulate_response(problem, as_controller(problem, controller), reference=reference)
        t = np.asarray(traj.t)[::every]
        y = np.asarray(traj.y)[::every]
        u = np.asarray(traj.u)[::every]
        theta = np.degrees(y[:, 0] / float(np.asarray(problem.model.length)))
        target = math.degrees(float(np.asarray(traj.r)[-1, 0]) / float(np.asarray(problem.model.length)))
        ax = axes[0, col]
        ax.plot(t, theta)
        ax.axhline(target, color="k", lw=0.6, ls=":")
        ax.set_ylabel("joint angle [deg]")
        ax.set_title(title)
        ax = axes[1, col]
        for i in range(1, y.shape[1]):
            ax.plot(t, y[:, i] * 1e3, label=f"mode {i}")
        ax.set_ylabel("modal tip [mm]")
        ax.legend(fontsize=7)
        for i in range(n_in):
            ax = axes[2 + i, col]
            ax.plot(t, u[:, i])
            for sgn in (1, -1):
                ax.axhline(sgn * limits[i], color="r", lw=0.8, ls="--")
            ax.set_ylabel(("motor" if i == 0 else f"PZT {i}") + " [V]")
        axes[-1, col].set_xlabel("t [s]")
    fig.tight_layout()
    jf.io.atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def plot_trajectory(
    trajectories: dict[str, Any], path: str | pathlib.Path, limits: Any, length: float, *, max_points: int = 4000
) -> None:
    """Responses overlaid: joint angle, tip deflection w(L) and every commanded voltage (limits dashed).

    ``trajectories`` maps a label to a ``jf.Trajectory``; the figure is written atomically.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    limits = np.asarray(limits, dtype=float)
    n_in = limits.shape[0]
    fig, axes = plt.subplots(2 + n_in, 1, figsize=(8.0, 2.0 * (2 + n_in)), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for label, traj in trajectories.items():
        t = np.asarray(traj.t)
        every = max(1, t.size // max_points)
        t = t[::every]
        y = np.asarray(traj.y)[::every]
        u = np.asarray(traj.u)[::every]
        axes[0].plot(t, np.degrees(y[:, 0] / length), label=label)
        axes[1].plot(t, np.sum(y[:, 1:], axis=1) * 1e3, label=label)
        for i in range(n_in):
            axes[2 + i].plot(t, u[:, i], label=label)
    axes[0].set_ylabel("joint angle [deg]")
    axes[0].legend(fontsize=7)
    axes[1].set_ylabel("tip deflection [mm]")
    for sgn in (1, -1):
        axes[1].axhline(sgn * 0.1, color="k", lw=0.6, ls=":")
    for i in range(n_in):
        ax = axes[2 + i]
        for sgn in (1, -1):
            ax.axhline(sgn * limits[i], color="r", lw=0.8, ls="--")
        ax.set_ylabel(("motor" if i == 0 else f"PZT {i}") + " [V]")
        ax.set_ylim(-1.3 * limits[i], 1.3 * limits[i])
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    jf.io.atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def _number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)


def _plottable(history: Any, n_inputs: int) -> list[dict]:
    """The records of ``history`` that can be drawn: objects with a numeric iteration, a finite
    positive cost and one finite peak voltage per input (anything else, a string included, is left out)."""
    out = []
    for h in history if hasattr(history, "__iter__") and not isinstance(history, (str, bytes, dict)) else ():
        if not isinstance(h, dict) or not _number(h.get("iteration")) or not _number(h.get("cost")):
            continue
        v = h.get("peak_voltage_V")
        if h["cost"] > 0 and isinstance(v, (list, tuple)) and len(v) == n_inputs and all(_number(x) for x in v):
            out.append(h)
    return out


def plot_history(history: list[dict], path: str | pathlib.Path, limits: Any) -> None:
    """Cost and peak voltage / limit per iteration (records that cannot be drawn are left out)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    limits = np.asarray(limits, dtype=float).ravel()
    history = _plottable(history, limits.size)
    it = [h["iteration"] for h in history]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
    a1.semilogy(it, [h["cost"] for h in history])
    a1.set_xlabel("iteration")
    a1.set_ylabel("cost")
    a1.set_title("cost")
    ratio = np.asarray([h["peak_voltage_V"] for h in history], dtype=float).reshape(-1, limits.size) / limits
    for i in range(ratio.shape[1]):
        a2.semilogy(it, ratio[:, i], label="motor" if i == 0 else f"PZT {i}")
    a2.axhline(1.0, color="r", ls="--", lw=0.8)
    a2.set_xlabel("iteration")
    a2.set_ylabel("peak |u| / limit")
    a2.legend(fontsize=7)
    fig.tight_layout()
    jf.io.atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def plot_sweep(
    res: SweepResult, path: str | pathlib.Path, *, marks: dict[str, tuple[float, float]] | None = None
) -> None:
    """Heat maps of cost and settle time over the grid; feasible region outlined; points marked."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    X, Y = np.meshgrid(res.x_values, res.y_values)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    panels = (
        ("log10 cost", np.log10(np.maximum(res.cost, 1e-300))),
        ("settle time [s]", np.where(np.isfinite(res.settle_time_s), res.settle_time_s, np.nan)),
    )
    for ax, (title, z) in zip(axes, panels):
        mesh = ax.pcolormesh(X, Y, z, shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label=title)
        if np.any(res.feasible) and not np.all(res.feasible):
            ax.contour(X, Y, res.feasible.astype(float), levels=[0.5], colors="w", linewidths=1.5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(axis_label(res.x_name))
        ax.set_ylabel(axis_label(res.y_name))
        ax.set_title(title + " (white: voltage limits boundary)")
        for (label, (mx, my)), style in zip((marks or {}).items(), ("r*", "wo", "m^", "cs")):
            ax.plot([mx], [my], style, ms=10, mec="k", label=label)
        if marks:
            ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    jf.io.atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def closed_loop_bode(controllers: dict[str, Any], plant: jf.Model, path: pathlib.Path) -> dict[str, Any]:
    """Bode plot of each controller's closed loop on ``plant`` from the joint reference to the
    joint and the tip (``jf.closed_loop_statespace``: exact for a law linear in the state, the
    linearisation at zero error for a SMC); returns the closed-loop poles and bandwidth."""
    systems, report = {}, {}
    for name, ctrl in controllers.items():
        linear = isinstance(ctrl, jf.LQR)
        ss = jf.closed_loop_statespace(plant, ctrl)
        label = name if linear else f"{name} (linearised at e = 0)"
        systems[label] = ss
        h = np.abs(jf.frequency_response(ss, omega := jf.plots.default_frequencies(ss))[0, 0])
        below = np.nonzero(h < h[0] / np.sqrt(2.0))[0]  # -3 dB from the low-frequency gain
        poles = ss.poles
        report[name] = {
            "linearised": not linear,
            "poles_real_max_per_s": float(np.max(poles.real)),
            "bandwidth_joint_rad_s": float(omega[below[0]]) if below.size else None,
        }
    first = next(iter(systems.values()))
    jf.plots.plot_bode(systems, path, inputs=(0,), outputs=(0, first.C.shape[0] - 1),
                       title="closed loop: joint reference r_joint [m] to joint and tip [m]")  # fmt: skip
    return report
