"""The tuning problem: scenario, voltage limits, cost weights and the ε rule.

A ``TuningProblem`` fixes everything the cost of a gain set depends on except the gains
themselves: the model (default preset), the set-point, the horizon and RK4 step, the
switching function, the actuators' voltage limits and the weights of the cost terms
(``tuning.cost``). The default is the job the project exists for: a 45° slew with zero
modal set-points (vibration suppression) under motor ±10 V and PZT ±200 V.

Why the default horizon is 40 s: under exact decoupling the PZT voltage is dominated by
G[:, 0]·v_θ, the cancellation of the joint's acceleration coupling into the modes; for the
default preset |G[2, 0]| ≈ 1.08e4 V per m/s² of tip-arc acceleration, so ±200 V allows
about 0.019 m/s², and a 0.864 m slew then needs on the order of 25 s to settle.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax.numpy as jnp
import numpy as np

import jaxflex as jf

CHANNELS = ("theta", "a1", "a2", "a3", "a4")
"""Channel names: the joint, then the flexible modes."""

EPS_RULES = ("rate", "courant", "fixed")
"""How ε follows the switching gain: eps = k / eps_rate, eps = k·dt / eps_courant, or fixed."""


def _check(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> None:
    """Raise ValueError naming ``name`` unless every entry of ``value`` lies in the interval."""
    arr = np.asarray(value, dtype=float)
    left, right = "(" if lo_open else "[", ")" if hi_open else "]"
    bad = ~np.isfinite(arr) | ((arr <= lo) if lo_open else (arr < lo)) | ((arr >= hi) if hi_open else (arr > hi))
    if np.any(bad):
        shown = arr.item() if arr.ndim == 0 else arr.tolist()
        raise ValueError(f"{name} must lie in {left}{lo:g}, {hi:g}{right}, got {shown}")


@dataclasses.dataclass(frozen=True)
class CostWeights:
    """Weights and scales of the cost terms (all terms are dimensionless, see ``tuning.cost``).

    Attributes:
        settle: weight of the soft settle time divided by the horizon (0..1).
        track: weight of the mean squared joint error relative to the slew.
        vibration: weight of the mean squared modal tip contributions relative to ``vib_scale_m``.
        voltage: weight of the voltage-limit penalty (zero while every commanded voltage is
            within ``(1 - voltage_margin)`` of its limit).
        effort: weight of the mean squared voltage relative to the limits (0 = off).
        chatter: weight of the total variation of the voltages in full-limit swings (0 = off).
        settle_tol: the settling band, a fraction of the slew (0.01 = 1%).
        settle_width: softness of the settle indicator in e-folds of the error (1.0).
        vib_scale_m: modal tip displacement [m] that counts as one unit of vibration.
        voltage_margin: fraction of each limit kept in reserve by the penalty.
        pass_modal_tip_m: the ``risk="pass"`` criterion's largest modal tip contribution [m]
            (5 mm, as ``tuning.Spec``).
        pass_temperature: softness of the ``risk="pass"`` indicator, in log units of the
            margins (0.1: a plant 10 % inside every criterion counts as ~73 % passed).
    """

    settle: float = 1.0
    track: float = 0.01
    vibration: float = 1.0
    voltage: float = 100.0
    effort: float = 0.0
    chatter: float = 0.0
    settle_tol: float = 0.01
    settle_width: float = 1.0
    vib_scale_m: float = 1e-3
    voltage_margin: float = 0.01
    pass_modal_tip_m: float = 5e-3
    pass_temperature: float = 0.1

    def validate(self) -> None:
        for name in ("settle", "track", "vibration", "voltage", "effort", "chatter"):
            _check(f"cost.w_{name}", getattr(self, name), 0.0, 1e12)
        _check("cost.settle_tol", self.settle_tol, 0.0, 0.5, lo_open=True)
        _check("cost.settle_width", self.settle_width, 0.0, 100.0, lo_open=True)
        _check("cost.vib_scale_m", self.vib_scale_m, 0.0, 10.0, lo_open=True)
        _check("cost.voltage_margin", self.voltage_margin, 0.0, 0.5, hi_open=True)
        _check("cost.pass_modal_tip_m", self.pass_modal_tip_m, 0.0, 10.0, lo_open=True)
        _check("cost.pass_temperature", self.pass_temperature, 0.0, 10.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class TuningProblem:
    """The closed-loop scenario and the cost a gain set is judged by.

    Attributes:
        model: the nominal ``jf.Model`` the controller is built on.
        decoupling: ``jf.decouple(model)``.
        y_ref: set-point in output units [m of tip arc, m of modal tip displacement].
        t_final: horizon [s] (a multiple of ``dt``).
        dt: RK4 step [s], also used by the acceptance re-simulation.
        switching: ``"sign"``, ``"tanh"``, ``"sat"`` or ``"smooth"``.
        u_limit: voltage limits [V] per input [motor, pzt1, pzt2, ...] (positive).
        weights: ``CostWeights``.
        eps_rule: ``"rate"`` (eps = k / eps_rate), ``"courant"`` (eps = k·dt / eps_courant)
            or ``"fixed"`` (eps of the initial gains).
        eps_rate: switching rate k/eps [1/s] of the ``"rate"`` rule.
        eps_courant: k·dt/eps of the ``"courant"`` rule (< 2.78, RK4's limit).
        saturate: apply ``u_limit`` to the plant (default False: the limits are a design
            constraint on the commanded voltages, the plant gets what the controller asks).
    """

    model: jf.Model
    decoupling: jf.Decoupling
    y_ref: Any
    t_final: float = 40.0
    dt: float = 1e-3
    switching: str = "tanh"
    u_limit: Any = (10.0, 200.0, 200.0)
    weights: CostWeights = dataclasses.field(default_factory=CostWeights)
    eps_rule: str = "rate"
    eps_rate: float = 1000.0
    eps_courant: float = 1.0
    saturate: bool = False

    @property
    def n_channels(self) -> int:
        return int(self.model.n_outputs)

    @property
    def n_steps(self) -> int:
        return round(self.t_final / self.dt)

    @property
    def slew(self) -> float:
        """Size of the joint move [m of tip arc] (from rest at zero)."""
        return float(np.asarray(self.y_ref)[0])

    @property
    def limits(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.u_limit, dtype=float), (self.model.n_inputs,)).copy()

    def channel_names(self) -> tuple[str, ...]:
        return CHANNELS[: self.n_channels]

    def rate_limit(self) -> float:
        """Largest switching rate k/eps or slope lambda [1/s] the tuner allows: half RK4's limit."""
        return 0.5 * jf.RK4_STABILITY_LIMIT / self.dt

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent setting."""
        self.weights.validate()
        _check("problem.t_final", self.t_final, 0.0, 1e5, lo_open=True)
        _check("problem.dt", self.dt, 0.0, 1.0, lo_open=True)
        ratio = self.t_final / self.dt
        if abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio):
            raise ValueError(f"problem.t_final = {self.t_final:g} s must be a multiple of problem.dt = {self.dt:g} s")
        if self.switching not in jf.SWITCHING:
            raise ValueError(f"problem.switching must be one of {jf.SWITCHING}, got {self.switching!r}")
        if self.eps_rule not in EPS_RULES:
            raise ValueError(f"problem.eps_rule must be one of {EPS_RULES}, got {self.eps_rule!r}")
        limit = self.rate_limit()
        _check("problem.eps_rate", self.eps_rate, 0.0, limit, lo_open=True)
        _check("problem.eps_courant", self.eps_courant, 0.0, 0.5 * jf.RK4_STABILITY_LIMIT, lo_open=True)
        _check("limits.u_limit", self.limits, 0.0, math.inf, lo_open=True, hi_open=True)
        y_ref = np.asarray(self.y_ref, dtype=float)
        if y_ref.shape != (self.n_channels,):
            raise ValueError(f"problem.y_ref must have shape ({self.n_channels},), got {y_ref.shape}")
        if not np.all(np.isfinite(y_ref)) or y_ref[0] == 0.0:
            raise ValueError(f"problem.y_ref must be finite with a non-zero joint move, got {y_ref.tolist()}")
        if np.asarray(self.model.f).shape[-1] != self.limits.shape[0]:
            raise ValueError("problem.u_limit needs one limit per input")

    def eps_for(self, k: Any, rate: Any = None) -> jnp.ndarray:
        """ε [output unit / s] of the rule for switching gains ``k`` (``rate`` overrides it)."""
        if rate is not None:
            return k / rate
        if self.eps_rule == "courant":
            return k * self.dt / self.eps_courant
        return k / self.eps_rate

    def replace(self, **changes: Any) -> TuningProblem:
        return dataclasses.replace(self, **changes)


def default_problem(
    *,
    slew_deg: float = 45.0,
    modal_setpoints_m: Any = None,
    params: jf.LinkParams | None = None,
    n_elements: int = 40,
    **overrides: Any,
) -> TuningProblem:
    """The default tuning job: a 45° slew with zero modal set-points, default preset and limits.

    Args:
        slew_deg: joint move [deg] (from rest at 0).
        modal_setpoints_m: modal tip set-points [m] (default zeros: vibration suppression).
        params: physical parameters (default ``jf.LinkParams.paper()``).
        n_elements: beam elements of the FEM model.
        **overrides: any ``TuningProblem`` field (``t_final``, ``dt``, ``weights``, ...).

    Example:
        >>> problem = default_problem(t_final=10.0)
        >>> problem.y_ref  # [1.1 * pi / 4, 0, 0] m
    """
    params = jf.LinkParams.paper() if params is None else params
    model = jf.build_model(params, n_elements)
    dec = jf.decouple(model)
    n_modes = model.n_modes
    modal = np.zeros(n_modes) if modal_setpoints_m is None else np.asarray(modal_setpoints_m, dtype=float)
    if modal.shape != (n_modes,):
        raise ValueError(f"modal_setpoints_m must hold {n_modes} values [m], got {modal.tolist()}")
    length = float(np.asarray(model.length))
    y_ref = jnp.asarray(np.concatenate([[length * math.radians(slew_deg)], modal]))
    problem = TuningProblem(model=model, decoupling=dec, y_ref=y_ref, **overrides)
    problem.validate()
    return problem
