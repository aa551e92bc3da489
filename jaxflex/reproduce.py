"""Redraw the simulations of the paper's section 5 (``jaxflex reproduce``).

The paper (§5.1 "Joint angle control", §5.2 "Piezoelectric actuators control") shows
eleven figures of one 45° slew of the default preset under first-order sliding mode
control. This module runs the same scenarios with jaxflex's public API and writes

- ``fig5_1.png`` … ``fig5_11.png``: one PNG per figure, the paper's caption as title,
  axes in degrees, millimetres, volts and seconds;
- ``summary.json``: per scenario the gains, ε, dt, switching, the settle time, the
  reaching time, the peak commanded voltages and the final error per output.

Choices the paper leaves open, and what jaxflex does:

**Units of the set-point and the gains.** jaxflex's outputs are y = [L·θ, φ₁(L)a₁,
φ₂(L)a₂] in metres (README, Model notes 10), so the 45° set-point is y_ref[0] = L·π/4 and
k_θ = 10 means 10 m/s² of tip arc. The paper's θ̈ = v_m drops the factor L (1.1 m).

**"Only the joint angle is controlled"** (figures 5.1–5.7). The full decoupling needs
all three inputs; with the PZT channels off it no longer decouples. jaxflex builds the
SISO controller the paper describes from the public model matrices: input-output
linearisation of the joint output alone on the motor input,

    u_m = (v_m - C₁A²x) / (C₁AB₁),   u_p¹ = u_p² = 0,

which makes ÿ₁ = v_m exactly (C₁B = 0) and leaves the modes uncontrolled, excited by
the slew through the inertial coupling and damped only by their own ξ. That is
``jaxflex.JointLinearisedSMC``, a controller of its own: its PZT commands are exactly
0 V, and it exposes the joint's sliding surface only.

**Figures 5.1–5.5** use that joint-only controller (the paper's §5.1 is a SISO study);
figures 5.8–5.11 use the full decoupling with the modal set-points 0.1 mm and 0.01 mm.

**Reaching time.** The issue of "the first zero of s_θ" is that, with ``sign``
switching integrated by RK4, s never crosses zero exactly: once |s| < k·dt/2 the four
RK4 stages see alternating signs, their weighted sum is zero and s freezes at a small
value inside the band (a fixed point of the discrete loop). The reaching time is thus
the first time |s_θ| <= k_θ·dt (``jaxflex.reaching_time``); for smooth switchings
(``tanh``) it is the first time |s_θ| <= ε_θ, the edge of the boundary layer.

**Commanded voltage of ``sign``.** Because of that fixed point, the commands stored
at the end of each step show one side of the chatter only: u_eq + G·(−k·sign(s*)).
Inside each step the command switches over u_eq ± Σ_j |G_ij| k_j (the channels j that
have reached their surface; :func:`sign_switching_range`). The figures shade that range, and ``summary.json``
states it as ``sign_chatter_halfwidth_V``; ``peak_voltage_V`` is the peak of the
stored commands, as ``jaxflex.peak_voltage`` measures it.

Every number in the summary comes from one ``jaxflex.simulate`` call per scenario,
measured with ``jaxflex.joint_settle_time``, ``jaxflex.reaching_time``,
``jaxflex.peak_voltage`` and ``jaxflex.final_error``. Each run is a few tens of
milliseconds after one compilation per switching kind, so a Python loop is faster to
write and to read than a ``vmap`` batch, and the whole command takes seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys
import textwrap
import time
from typing import Any

import jax.numpy as jnp
import numpy as np

import jaxflex as jf

PAPER = (
    "Active Vibration Reducing of a One-link Manipulator Using the State Feedback Decoupling "
    "and the First Order Sliding Mode Control, section 5"
)

CAPTIONS = {
    "fig5_1": "Figure 5.1: Joint angle sliding mode control evaluation of the parameter k_θ (λ_θ=10)",
    "fig5_2": "Figure 5.2: Joint angle sliding mode control evaluation of the parameter λ_θ (k_θ=10)",
    "fig5_3": (
        "Figure 5.3: Joint angle sliding mode control evaluation of the control signal sent to the "
        "servomotor (k_θ=10 and λ_θ=10)"
    ),
    "fig5_4": "Figure 5.4: Sliding surface s(t)",
    "fig5_5": "Figure 5.5: The phase plane e(t) and ė(t)",
    "fig5_6": (
        "Figure 5.6: First mode contribution to the tip displacement "
        "(only joint angle is controlled with k_θ=10 and λ_θ=10)"
    ),
    "fig5_7": (
        "Figure 5.7: Second mode contribution to the tip displacement "
        "(only joint angle is controlled with k_θ=10 and λ_θ=10)"
    ),
    "fig5_8": (
        "Figure 5.8: First mode contribution to the tip displacement (PZT is controlled with k_a1=0.1 and λ_a1=10)"
    ),
    "fig5_9": (
        "Figure 5.9: Second mode contribution to the tip displacement (PZT is controlled with k_a2=0.01 and λ_a2=10)"
    ),
    "fig5_10": "Figure 5.10: Control signal sent to the 1st PZT",
    "fig5_11": "Figure 5.11: Control signal sent to the 2nd PZT",
}

SETPOINT_DEG = 45.0
"""Joint set-point of §5.1 [deg]."""
MODAL_SETPOINTS_M = (1e-4, 1e-5)
"""Modal tip set-points of §5.2 [m]: 0.1 mm and 0.01 mm."""
K_THETA_SWEEP = (5.0, 10.0, 20.0, 40.0)
"""k_θ of figure 5.1 [m/s² of tip arc] at λ_θ = 10 (the paper does not list its values)."""
LAMBDA_THETA_SWEEP = (2.0, 5.0, 10.0, 20.0)
"""λ_θ of figure 5.2 [1/s] at k_θ = 10."""
T_FINAL = 3.0
"""Horizon [s]: every scenario of the sweeps settles within it."""
DT = 1e-4
"""RK4 step [s]."""
EPS_RATE = 1000.0
"""ε = k / EPS_RATE for the smoothed (tanh) runs, as ``SMCGains.paper``."""

_CONTROLLERS = ("joint_only", "decoupled")


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One closed-loop run of section 5.

    Attributes:
        name: key in ``summary.json``.
        controller: ``"joint_only"`` (motor channel only, PZTs at 0 V) or ``"decoupled"``
            (the full decoupling, all three channels under SMC).
        lam: λ per channel [joint, mode 1, mode 2] [1/s].
        k: k per channel [m/s²].
        switching: ``"sign"`` (the paper) or a smooth switching of ``jaxflex.SWITCHING``.
        modal_setpoints: modal tip set-points [m] (the joint set-point is 45°).
    """

    name: str
    controller: str
    lam: tuple[float, ...]
    k: tuple[float, ...]
    switching: str = "sign"
    modal_setpoints: tuple[float, ...] = (0.0, 0.0)

    def gains(self) -> jf.SMCGains:
        """``SMCGains`` of this scenario, ε = k / EPS_RATE."""
        k = np.asarray(self.k, dtype=float)
        return jf.SMCGains.create(np.asarray(self.lam, dtype=float), k, k / EPS_RATE)

    def y_ref(self, length: float) -> jnp.ndarray:
        """Set-point in output units [m]: [L·π/4, 0.1 mm or 0, 0.01 mm or 0]."""
        return jnp.array([length * np.deg2rad(SETPOINT_DEG), *self.modal_setpoints])


def paper_scenarios() -> list[Scenario]:
    """The scenarios of section 5: the two sweeps, joint-only and PZT-controlled, sign and tanh."""
    lam0, k0 = (10.0, 10.0, 10.0), (10.0, 0.1, 0.01)
    out = [
        Scenario("joint_only", "joint_only", lam0, k0),
        Scenario("joint_only_tanh", "joint_only", lam0, k0, switching="tanh"),
        Scenario("pzt_controlled", "decoupled", lam0, k0, modal_setpoints=MODAL_SETPOINTS_M),
        Scenario("pzt_controlled_tanh", "decoupled", lam0, k0, switching="tanh", modal_setpoints=MODAL_SETPOINTS_M),
    ]
    out += [Scenario(f"k_theta={k:g}", "joint_only", lam0, (k, *k0[1:])) for k in K_THETA_SWEEP]
    out += [Scenario(f"lambda_theta={lam:g}", "joint_only", (lam, *lam0[1:]), k0) for lam in LAMBDA_THETA_SWEEP]
    return out


def controller(model: jf.Model, scenario: Scenario) -> jf.Controller:
    """The controller of a scenario: ``jf.JointLinearisedSMC`` (``"joint_only"``) or
    ``jf.DecoupledSMC`` (``"decoupled"``), with the scenario's gains and switching."""
    if scenario.controller == "joint_only":
        return jf.JointLinearisedSMC.build(model, scenario.gains(), scenario.switching)
    if scenario.controller == "decoupled":
        return jf.DecoupledSMC.build(model, scenario.gains(), scenario.switching)
    raise ValueError(f"controller must be one of {_CONTROLLERS}, got {scenario.controller!r}")


def input_gain(model: jf.Model, scenario: Scenario) -> np.ndarray:
    """dU/dv [V per m/s²]: how each input's command moves with each controlled channel's v."""
    if scenario.controller == "joint_only":
        ctrl = jf.JointLinearisedSMC.build(model, scenario.gains(), scenario.switching)
        return np.asarray(ctrl.motor_gain, dtype=float) * np.eye(model.n_inputs, 1)
    return np.asarray(jf.decouple(model).G, dtype=float)


def reaching_band(scenario: Scenario, dt: float) -> float:
    """|s_θ| below which the joint surface counts as reached [m/s]: k_θ·dt (sign) or ε_θ."""
    k = float(scenario.k[0])
    return k * dt if scenario.switching == "sign" else k / EPS_RATE


def run(model: jf.Model, scenario: Scenario, *, t_final: float = T_FINAL, dt: float = DT) -> jf.Trajectory:
    """One ``jaxflex.simulate`` call for ``scenario`` (every step stored)."""
    return jf.simulate(model, controller(model, scenario), scenario.y_ref(float(model.length)), t_final=t_final, dt=dt)


def _reaching_times(scenario: Scenario, traj: jf.Trajectory, dt: float) -> np.ndarray:
    """First time |s_i| is inside the band, per controlled channel (the joint only for joint_only)."""
    k = np.asarray(scenario.k, dtype=float)[: np.shape(traj.aux)[1]]
    band = k * dt if scenario.switching == "sign" else k / EPS_RATE
    return np.array([float(jf.reaching_time(traj.t, traj.aux[:, i], band[i])) for i in range(k.size)])


def sign_switching_range(
    model: jf.Model, scenario: Scenario, traj: jf.Trajectory, dt: float = DT
) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest command [V] a ``sign`` run switches over within each step.

    Once channel j has reached its surface (|s_j| <= k_j·dt), its switching term
    −k_j·sign(s_j) flips between the RK4 stages, so input i sweeps u_eq,i ± Σ_j |G_ij| k_j
    over the reached channels; before that the term is constant and the stored command
    is the command. Returns (lower, upper), each of shape (n_samples, n_inputs).
    """
    G = input_gain(model, scenario)
    k = np.asarray(scenario.k, dtype=float)[: G.shape[1]]
    t = np.asarray(traj.t)
    reached = t[:, None] >= _reaching_times(scenario, traj, dt)[None, :]  # (n_samples, n_channels)
    w = -k[None, :] * np.sign(np.asarray(traj.aux))  # switching term of each stored sample
    centre = np.asarray(traj.u) - (reached * w) @ G.T
    half = (reached * k[None, :]) @ np.abs(G).T
    return centre - half, centre + half


def summarize(model: jf.Model, scenario: Scenario, traj: jf.Trajectory, *, t_final: float, dt: float) -> dict:
    """The ``summary.json`` entry of one scenario, measured on ``traj``."""
    gains = scenario.gains()
    entry = {
        "controller": scenario.controller,
        "controlled_channels": ["joint"] if scenario.controller == "joint_only" else ["joint", "mode1", "mode2"],
        "gains": {"lambda": np.asarray(gains.lam).tolist(), "k": np.asarray(gains.k).tolist()},
        "eps": np.asarray(gains.eps).tolist(),
        "eps_used": scenario.switching != "sign",
        "dt": dt,
        "t_final_s": t_final,
        "switching": scenario.switching,
        "y_ref_m": np.asarray(scenario.y_ref(float(model.length))).tolist(),
        "settle_time_s": float(jf.joint_settle_time(traj)),
        "reaching_time_s": float(jf.reaching_time(traj.t, traj.aux[:, 0], reaching_band(scenario, dt))),
        "reaching_band": reaching_band(scenario, dt),
        "reaching_time_per_channel_s": _reaching_times(scenario, traj, dt).tolist(),
        "peak_voltage_V": np.asarray(jf.peak_voltage(traj)).tolist(),
        "final_error": np.asarray(jf.final_error(traj)).tolist(),
        "max_modal_tip_m": np.asarray(jf.max_modal_tip(traj)).tolist(),
        "final_voltage_V": np.asarray(traj.u[-1]).tolist(),
    }
    if scenario.switching == "sign":
        g_abs = np.abs(input_gain(model, scenario))
        entry["sign_chatter_halfwidth_V"] = (g_abs @ np.asarray(scenario.k, dtype=float)[: g_abs.shape[1]]).tolist()
    return entry


# --------------------------------------------------------------------------- figures


def _figure(ncols: int = 1, width: float = 7.5, height: float = 4.4):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained", dpi=110)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return fig, axes


def _title(fig, key: str, note: str = "") -> None:
    text = textwrap.fill(CAPTIONS[key], 78)
    if note:
        text += "\n" + note
    fig.suptitle(text, fontsize=10)


def _np(traj: jf.Trajectory) -> dict[str, np.ndarray]:
    return {f: np.asarray(getattr(traj, f)) for f in ("t", "x", "y", "u", "aux")}


def _sweep_figure(key, runs, names, labels, length, note):
    fig, (ax,) = _figure()
    for name, label in zip(names, labels):
        r = runs[name]
        ax.plot(r["t"], np.rad2deg(r["y"][:, 0] / length), label=label)
    ax.axhline(SETPOINT_DEG, color="k", ls="--", lw=0.8, label="set-point 45°")
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("joint angle θ [deg]")
    ax.legend(loc="lower right")
    _title(fig, key, note)
    return fig


def _zoom_window(t: np.ndarray, centre: float, half: float) -> tuple[float, float]:
    lo, hi = max(float(t[0]), centre - half), min(float(t[-1]), centre + half)
    return (lo, hi) if hi > lo else (float(t[0]), float(t[-1]))


def _voltage_figure(key, model, scenario, traj, sign, smooth, channel, zoom, note):
    """Commanded voltage of one input: sign (stored samples, shaded switching range) and tanh."""
    fig, axes = _figure(2, width=10.0)
    t = sign["t"]
    lower, upper = sign_switching_range(model, scenario, traj, float(t[1] - t[0]))
    for ax, window in zip(axes, [(float(t[0]), float(t[-1])), zoom]):
        sl = (t >= window[0]) & (t <= window[1])
        u = sign["u"][sl, channel]
        ax.fill_between(
            t[sl], lower[sl, channel], upper[sl, channel], color="C0", alpha=0.25, lw=0,
            label="sign: range switched within each step",
        )  # fmt: skip
        ax.plot(t[sl], u, color="C0", lw=1.2, label="sign (paper), end of each step")
        ax.plot(smooth["t"][sl], smooth["u"][sl, channel], color="C3", lw=1.0, ls="--", label="tanh, ε = k/1000")
        ax.set_xlim(*window)
        ax.set_xlabel("time t [s]")
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4), useMathText=True)
    axes[0].set_ylabel(["motor voltage u_m [V]", "PZT 1 voltage u_p¹ [V]", "PZT 2 voltage u_p² [V]"][channel])
    axes[1].set_title(f"zoom {zoom[0]:.3g}–{zoom[1]:.3g} s", fontsize=9)
    axes[0].set_title("whole slew", fontsize=9)
    axes[0].legend(loc="best", fontsize=8)
    _title(fig, key, note)
    return fig


def _modal_figure(key, runs, mode, series, note, zoom, zoom_names=None):
    """Modal tip contribution [mm]: whole slew, and a zoom showing only ``zoom_names``."""
    fig, axes = _figure(2, width=10.0)
    for ax, window in zip(axes, [None, zoom]):
        for name, style in series:
            if window and zoom_names is not None and name not in zoom_names:
                continue
            r = runs[name]
            sl = slice(None) if window is None else (r["t"] >= window[0]) & (r["t"] <= window[1])
            ax.plot(r["t"][sl], 1e3 * r["y"][sl, mode], **style)
        ax.set_xlabel("time t [s]")
        if window:
            ax.set_xlim(*window)
            ax.set_title(f"zoom {window[0]:.3g}–{window[1]:.3g} s", fontsize=9)
        else:
            ax.set_title("whole slew", fontsize=9)
    axes[0].set_ylabel(f"mode {mode} contribution φ{mode}(L)·a{mode} to the tip [mm]")
    axes[0].legend(loc="best", fontsize=8)
    if zoom_names is not None:
        axes[1].legend(loc="best", fontsize=8)
    _title(fig, key, note)
    return fig


def figures(model: jf.Model, trajs: dict[str, jf.Trajectory], scenarios: dict[str, Scenario]) -> dict[str, Any]:
    """The eleven matplotlib figures of section 5, keyed ``fig5_1`` … ``fig5_11``."""
    length = float(model.length)
    runs = {name: _np(tr) for name, tr in trajs.items()}
    figs: dict[str, Any] = {}
    units = "jaxflex: k_θ in m/s² of tip arc (y₁ = L·θ), λ in 1/s, sign switching, dt = {dt:g} s"
    dt = float(runs["joint_only"]["t"][1] - runs["joint_only"]["t"][0])
    note = units.format(dt=dt)

    names = [f"k_theta={k:g}" for k in K_THETA_SWEEP]
    figs["fig5_1"] = _sweep_figure("fig5_1", runs, names, [f"k_θ = {k:g} m/s²" for k in K_THETA_SWEEP], length, note)
    names = [f"lambda_theta={lam:g}" for lam in LAMBDA_THETA_SWEEP]
    labels = [f"λ_θ = {lam:g} 1/s" for lam in LAMBDA_THETA_SWEEP]
    figs["fig5_2"] = _sweep_figure("fig5_2", runs, names, labels, length, note)

    j_sign, j_tanh = runs["joint_only"], runs["joint_only_tanh"]
    t_reach = float(jf.reaching_time(trajs["joint_only"].t, trajs["joint_only"].aux[:, 0], 10.0 * dt))
    centre = t_reach if np.isfinite(t_reach) else float(j_sign["t"][-1]) / 2
    zoom = _zoom_window(j_sign["t"], centre, 0.05)
    figs["fig5_3"] = _voltage_figure(
        "fig5_3", model, scenarios["joint_only"], trajs["joint_only"], j_sign, j_tanh, 0, zoom,
        "joint only controlled (PZTs at 0 V); " + note,
    )  # fmt: skip

    fig, axes = _figure(2, width=10.0)
    band = 10.0 * dt
    zoom_s = _zoom_window(j_sign["t"], centre + 0.004, 0.006)
    for ax, window in zip(axes, [None, zoom_s]):
        ax.plot(j_sign["t"], j_sign["aux"][:, 0], color="C0", label="s_θ, sign (paper)")
        ax.plot(j_tanh["t"], j_tanh["aux"][:, 0], color="C3", ls="--", label="s_θ, tanh, ε = k/1000")
        ax.set_xlabel("time t [s]")
        if window:
            ax.set_xlim(*window)
            ax.set_ylim(-6 * band, 3 * band)
            ax.axhspan(-band, band, color="0.6", alpha=0.3, label="|s| ≤ k_θ·dt")
            ax.set_title(f"zoom {window[0]:.3g}–{window[1]:.3g} s", fontsize=9)
        else:
            ax.set_title("whole slew", fontsize=9)
        ax.axvline(t_reach, color="k", lw=0.8, ls=":", label=f"reaching time {t_reach:.3f} s")
    axes[0].set_ylabel("sliding surface s_θ = λ_θ e + ė [m/s]")
    axes[1].legend(loc="lower right", fontsize=8)
    axes[0].legend(loc="lower right", fontsize=8)
    _title(fig, "fig5_4", "k_θ = λ_θ = 10; " + note)
    figs["fig5_4"] = fig

    fig, (ax,) = _figure(width=7.0, height=5.0)
    e_deg = np.rad2deg(j_sign["y"][:, 0] / length) - SETPOINT_DEG
    e_dot_deg = np.rad2deg(j_sign["x"][:, 3])
    ax.plot(e_deg, e_dot_deg, color="C0", label="(e, ė), sign (paper)")
    lam = 10.0
    e_line = np.linspace(e_deg.min(), 0.0, 50)
    ax.plot(e_line, -lam * e_line, color="k", ls="--", lw=0.8, label="sliding line ė = −λ_θ e")
    ax.plot(e_deg[0], e_dot_deg[0], "o", color="C2", label="start (e = −45°, ė = 0)")
    ax.plot(e_deg[-1], e_dot_deg[-1], "s", color="C3", label="end")
    ax.set_xlabel("joint error e = θ − θ_d [deg]")
    ax.set_ylabel("joint error rate ė [deg/s]")
    ax.legend(loc="upper right", fontsize=8)
    _title(fig, "fig5_5", "k_θ = λ_θ = 10; " + note)
    figs["fig5_5"] = fig

    joint_style = {"color": "C0", "lw": 1.0, "label": "only the joint controlled (sign)"}
    zoom_modes = _zoom_window(j_sign["t"], 0.05, 0.05)
    for key, mode in (("fig5_6", 1), ("fig5_7", 2)):
        figs[key] = _modal_figure(
            key, runs, mode, [("joint_only", joint_style)], "PZTs at 0 V; " + note, zoom_modes
        )  # fmt: skip

    p_sign, p_tanh = runs["pzt_controlled"], runs["pzt_controlled_tanh"]
    zoom_pzt = _zoom_window(p_sign["t"], 0.025, 0.025)
    zoom_settle = _zoom_window(p_sign["t"], 0.3, 0.3)
    for key, mode in (("fig5_8", 1), ("fig5_9", 2)):
        target = 1e3 * MODAL_SETPOINTS_M[mode - 1]
        figs[key] = _modal_figure(
            key,
            {**runs, "_ref": {"t": p_sign["t"], "y": np.full_like(p_sign["y"], MODAL_SETPOINTS_M[mode - 1])}},
            mode,
            [
                (
                    "joint_only",
                    {"color": "0.7", "lw": 0.8, "label": f"only the joint controlled (fig. 5.{5 + mode})"},
                ),
                ("pzt_controlled", {"color": "C0", "label": "PZTs controlled, sign (paper)"}),
                ("pzt_controlled_tanh", {"color": "C3", "ls": "--", "label": "PZTs controlled, tanh"}),
                ("_ref", {"color": "k", "ls": ":", "lw": 0.8, "label": f"set-point {target:g} mm"}),
            ],
            "λ = 10, k = [10, 0.1, 0.01] m/s²; " + note,
            zoom_settle,
            zoom_names=("pzt_controlled", "pzt_controlled_tanh", "_ref"),
        )
    for key, ch in (("fig5_10", 1), ("fig5_11", 2)):
        figs[key] = _voltage_figure(
            key, model, scenarios["pzt_controlled"], trajs["pzt_controlled"], p_sign, p_tanh, ch, zoom_pzt,
            "real PZT patches take about ±200 V; " + note,
        )  # fmt: skip
    return figs


# --------------------------------------------------------------------------- driver


def _check_out(out: str | os.PathLike) -> pathlib.Path:
    path = pathlib.Path(out)
    if path.exists() and not path.is_dir():
        raise ValueError(f"--out must be a directory (it is created if missing), got the existing file {str(path)!r}")
    return path


def _check_dt(model: jf.Model, scenarios: dict[str, Scenario], t_final: float, dt: float) -> None:
    """Refuse, before any run, a dt that RK4 cannot take in some scenario, and advise one that every
    scenario accepts (not the first failing scenario's limit, which a later scenario refuses)."""
    from ._integrate import advised_dt

    limits = {name: jf.max_stable_dt(model, controller(model, s)) for name, s in scenarios.items()}
    worst = min(limits, key=limits.get)
    if dt <= limits[worst] * (1 + 1e-12):
        return
    failing = [name for name, limit in limits.items() if dt > limit * (1 + 1e-12)]
    try:
        jf.check_step_size(model, controller(model, scenarios[failing[0]]), dt)
        reason = ""
    except ValueError as exc:
        reason = ": " + str(exc).partition("stability limit: ")[2].partition(". Use dt")[0]
    raise ValueError(
        f"dt = {dt:g} s is beyond RK4's stability limit in {len(failing)} of the {len(limits)} scenarios "
        f"(first {failing[0]}{reason}); use dt = {_dividing_dt(limits[worst], t_final):g} s: dt must stay "
        f"<= {advised_dt(limits[worst]):g} s in every scenario ({worst} sets it) and divide t_final = {t_final:g} s"
    )


def _dividing_dt(limit: float, t_final: float) -> float:
    """The largest round step (1, 2, 2.5 or 5 times a power of ten) <= ``limit`` dividing ``t_final``."""
    for exponent in range(int(np.floor(np.log10(limit))), int(np.floor(np.log10(limit))) - 6, -1):
        for mantissa in (5.0, 2.5, 2.0, 1.0):
            step = float(f"{mantissa * 10.0**exponent:.12g}")
            ratio = t_final / step
            if step <= limit and abs(ratio - round(ratio)) <= 1e-9 * ratio:
                return step
    return t_final / np.ceil(t_final / limit)


def reproduce(
    out: str | os.PathLike,
    *,
    t_final: float = T_FINAL,
    dt: float = DT,
    n_elements: int = 40,
    progress: bool = True,
) -> dict:
    """Simulate every scenario of section 5, write the 11 figures and ``summary.json`` to ``out``.

    Args:
        out: output folder (created if missing; an existing file is an error).
        t_final: horizon of every run [s] (default 3 s).
        dt: RK4 step [s] (default 1e-4 s); ``t_final`` must be a multiple of it.
        n_elements: beam elements of the default preset's model.
        progress: print one progress line per scenario on stderr.

    Returns:
        The summary that was written, ``{"paper", "model", "scenarios": {name: entry}}``.

    Example:
        >>> summary = reproduce("runs/paper")
        >>> summary["scenarios"]["pzt_controlled"]["peak_voltage_V"]  # [motor, PZT 1, PZT 2]
    """
    path = _check_out(out)
    for name, value in (("t_final", t_final), ("dt", dt)):
        if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
    if dt > t_final / 10:
        raise ValueError(f"dt = {dt:g} s must be at most t_final / 10 = {t_final / 10:g} s")
    model = jf.build_model(jf.LinkParams.paper(), n_elements)
    scenarios = {s.name: s for s in paper_scenarios()}
    _check_dt(model, scenarios, t_final, dt)
    bar = jf.io.Progress(len(scenarios) + 1, "jaxflex reproduce") if progress else None
    trajs: dict[str, jf.Trajectory] = {}
    entries: dict[str, dict] = {}
    for name, scenario in scenarios.items():
        traj = run(model, scenario, t_final=t_final, dt=dt)
        trajs[name] = traj
        entries[name] = summarize(model, scenario, traj, t_final=t_final, dt=dt)
        if bar:
            e = entries[name]
            bar.update(1, f"{name}: settle {e['settle_time_s']:.3f} s, peak |u| {max(e['peak_voltage_V']):.3g} V")
    path.mkdir(parents=True, exist_ok=True)
    for key, fig in figures(model, trajs, scenarios).items():
        jf.io.atomic_savefig(fig, path / f"{key}.png")
    summary = {
        "paper": PAPER,
        "model": {
            "preset": "LinkParams.paper()",
            "n_elements": n_elements,
            "n_modes": model.n_modes,
            "omega_rad_s": np.asarray(model.omega).tolist(),
            "length_m": float(model.length),
        },
        "units": {
            "gains.lambda": "1/s",
            "gains.k": "m/s^2 (outputs y = [L*theta, phi_1(L) a_1, phi_2(L) a_2])",
            "eps": "m/s",
            "final_error": "m per output",
            "peak_voltage_V": "V, commanded, [motor, pzt1, pzt2]",
        },
        "scenarios": entries,
    }
    jf.io.atomic_write_json(path / "summary.json", summary)
    if bar:
        bar.update(1, f"11 figures and summary.json in {path}")
        bar.close()
    return summary


def _run_cli(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    reproduce(args.out, t_final=args.t_final, dt=args.dt)
    print(f"wrote fig5_1.png … fig5_11.png and summary.json to {args.out} in {time.perf_counter() - start:.1f} s")
    return 0


def register(subparsers: Any) -> None:
    """Add the ``reproduce`` subcommand to the ``jaxflex`` command line."""
    p = subparsers.add_parser(
        "reproduce", help="redraw the figures of the paper's section 5 and write a summary of the measured numbers"
    )
    p.add_argument("--out", required=True, help="output folder for fig5_1.png … fig5_11.png and summary.json")
    p.add_argument("--t-final", type=float, default=T_FINAL, help=f"horizon of every run [s] (default {T_FINAL:g})")
    p.add_argument("--dt", type=float, default=DT, help=f"RK4 step [s] (default {DT:g})")
    p.set_defaults(func=_run_cli)


if __name__ == "__main__":  # pragma: no cover
    from jaxflex.cli import main

    sys.exit(main(["reproduce", *sys.argv[1:]]))
