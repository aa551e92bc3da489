"""The tuning problem: controller, reference, horizon, voltage limits, pass criteria, cost weights.

A ``TuningProblem`` fixes everything the cost of a controller depends on except the values
being tuned: the nominal model (the plant by default), the controller structure and its
starting values, the reference, the horizon and RK4 step, the actuators' voltage limits,
the pass criteria (``jaxflex.Spec``, shared with Monte Carlo) and the weights of the cost
terms (``tuning.cost``). The default is the job the project exists for: a 45° slew with
zero modal set-points (vibration suppression) under motor ±10 V and PZT ±200 V, with the
paper's controller (``jaxflex.DecoupledSMC``, paper gains).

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

CONTROLLERS = ("decoupled", "joint")
"""Controller structures ``default_problem`` builds: ``jf.DecoupledSMC``, ``jf.JointLinearisedSMC``."""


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

    The settling band and the pass thresholds are the problem's ``spec`` (``jf.Spec``).

    Attributes:
        settle: weight of the soft settle time divided by the horizon (0..1).
        slew: weight of the soft slew time (joint settled and the tip inside the spec's
            ``tip_tol_m``) divided by the horizon (0 = off, the paper's job).
        track: weight of the mean squared joint error relative to the slew.
        vibration: weight of the mean squared modal tip contributions relative to ``vib_scale_m``.
        voltage: weight of the voltage-limit penalty (zero while every commanded voltage is
            within ``(1 - voltage_margin)`` of its limit).
        effort: weight of the mean squared voltage relative to the limits (0 = off).
        chatter: weight of the total variation of the voltages in full-limit swings (0 = off).
        settle_width: softness of the settle indicator in e-folds of the error (1.0).
        vib_scale_m: modal tip displacement [m] that counts as one unit of vibration.
        voltage_margin: fraction of each limit kept in reserve by the penalty.
        pass_temperature: softness of the ``risk="pass"`` indicator, in log units of the
            margins (0.1: a plant 10 % inside every criterion counts as ~73 % passed).
    """

    settle: float = 1.0
    slew: float = 0.0
    track: float = 0.01
    vibration: float = 1.0
    voltage: float = 100.0
    effort: float = 0.0
    chatter: float = 0.0
    settle_width: float = 1.0
    vib_scale_m: float = 1e-3
    voltage_margin: float = 0.01
    pass_temperature: float = 0.1

    def validate(self) -> None:
        for name in ("settle", "slew", "track", "vibration", "voltage", "effort", "chatter"):
            _check(f"cost.w_{name}", getattr(self, name), 0.0, 1e12)
        _check("cost.settle_width", self.settle_width, 0.0, 100.0, lo_open=True)
        _check("cost.vib_scale_m", self.vib_scale_m, 0.0, 10.0, lo_open=True)
        _check("cost.voltage_margin", self.voltage_margin, 0.0, 0.5, hi_open=True)
        _check("cost.pass_temperature", self.pass_temperature, 0.0, 10.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class TuningProblem:
    """The closed-loop scenario and the cost a controller is judged by.

    Attributes:
        model: the nominal ``jf.Model`` the controller is built on (and the plant of the
            nominal job).
        controller: the controller structure with its starting values (a ``jf.Controller``).
        reference: the ``jf.Reference`` to track (a ``jf.Setpoint`` by default).
        t_final: horizon [s] (a multiple of ``dt``).
        dt: RK4 step [s], also used by the acceptance re-simulation.
        u_limit: voltage limits [V] per input [motor, pzt1, pzt2, ...] (positive).
        weights: ``CostWeights``.
        spec: the pass criteria (``jf.Spec``; its ``u_limit_V`` defaults to ``u_limit``).
        eps_rule: ``"rate"`` (eps = k / eps_rate), ``"courant"`` (eps = k·dt / eps_courant)
            or ``"fixed"`` (the controller's eps): how a SMC controller's boundary layer
            follows its switching gain while k is tuned.
        eps_rate: switching rate k/eps [1/s] of the ``"rate"`` rule.
        eps_courant: k·dt/eps of the ``"courant"`` rule (< 2.78, RK4's limit).
        saturate: apply ``u_limit`` to the plant (default False: the limits are a design
            constraint on the commanded voltages, the plant gets what the controller asks).
        implementation: how the controller runs (``jf.Continuous()``, the default, or
            ``jf.Sampled(period, delay, sensors)``: the real-time loop).
        plant: the plant the controller is judged on (default None: ``model``), e.g. a truth
            plant with more modes (``jf.truth_model``) in the real-time loop.
    """

    model: jf.Model
    controller: Any
    reference: Any
    t_final: float = 40.0
    dt: float = 1e-3
    u_limit: Any = (10.0, 200.0, 200.0)
    weights: CostWeights = dataclasses.field(default_factory=CostWeights)
    spec: jf.Spec = dataclasses.field(default_factory=jf.Spec)
    eps_rule: str = "rate"
    eps_rate: float = 1000.0
    eps_courant: float = 1.0
    saturate: bool = False
    implementation: Any = dataclasses.field(default_factory=jf.Continuous)
    plant: Any = None

    @property
    def sampled(self) -> bool:
        """Whether the controller runs sampled (``jf.Sampled``): the real-time loop."""
        return isinstance(self.implementation, jf.Sampled)

    @property
    def truth(self) -> jf.Model:
        """The plant the controller is judged on: ``plant``, or the nominal ``model``."""
        return self.model if self.plant is None else self.plant

    @property
    def n_channels(self) -> int:
        return int(self.model.n_outputs)

    @property
    def n_steps(self) -> int:
        return round(self.t_final / self.dt)

    @property
    def switching(self) -> str | None:
        """The controller's switching function (its law's, in output feedback), if it has one."""
        return getattr(getattr(self.controller, "law", self.controller), "switching", None)

    @property
    def slew(self) -> float:
        """Size of the joint move [m of tip arc]: r_1(T) from rest at zero."""
        r = self.reference(jnp.asarray(self.t_final, dtype=jnp.result_type(self.model.A)))[0]
        return float(np.asarray(r)[0])

    @property
    def limits(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.u_limit, dtype=float), (self.model.n_inputs,)).copy()

    @property
    def resolved_spec(self) -> jf.Spec:
        """``spec`` with the problem's limits filled in."""
        return self.spec.resolved(self.limits, self.t_final)

    def channel_names(self) -> tuple[str, ...]:
        return CHANNELS[: self.n_channels]

    def rate_limit(self) -> float:
        """Largest switching rate k/eps or slope lambda [1/s] the tuner allows: half RK4's limit / dt, or
        in a sampled loop (where RK4 integrates the plant alone) the sampling's Nyquist rate pi / T_s
        (the sampled loop's own stability bounds the hub further: ``tuning.structures``)."""
        if self.sampled:
            return math.pi / self.implementation.period
        return 0.5 * jf.RK4_STABILITY_LIMIT / self.dt

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent setting."""
        self.weights.validate()
        _check("problem.t_final", self.t_final, 0.0, 1e5, lo_open=True)
        _check("problem.dt", self.dt, 0.0, 1.0, lo_open=True)
        ratio = self.t_final / self.dt
        if abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio):
            raise ValueError(f"problem.t_final = {self.t_final:g} s must be a multiple of problem.dt = {self.dt:g} s")
        if self.eps_rule not in EPS_RULES:
            raise ValueError(f"problem.eps_rule must be one of {EPS_RULES}, got {self.eps_rule!r}")
        limit = self.rate_limit()
        _check("problem.eps_rate", self.eps_rate, 0.0, limit, lo_open=True)
        _check("problem.eps_courant", self.eps_courant, 0.0, 0.5 * jf.RK4_STABILITY_LIMIT, lo_open=True)
        if np.asarray(self.model.f).shape[-1] != np.size(self.u_limit) and np.size(self.u_limit) != 1:
            raise ValueError(f"problem.u_limit needs one limit per input ({self.model.n_inputs}), got {self.u_limit}")
        _check("limits.u_limit", self.limits, 0.0, math.inf, lo_open=True, hi_open=True)
        if not isinstance(self.reference, jf.Reference):
            raise ValueError(f"problem.reference must be a jf.Reference, got {type(self.reference).__name__}")
        self.reference.validate(self.n_channels)
        try:
            jf.references.check_horizon(self.reference, self.t_final)
        except ValueError as exc:
            raise ValueError(f"problem.reference: {exc}") from None
        if self.controller is None or not callable(self.controller):
            raise ValueError(f"problem.controller must be a jf.Controller, got {type(self.controller).__name__}")
        if hasattr(self.controller, "validate"):
            self.controller.validate(self.model)
        if self.slew == 0.0:
            raise ValueError("problem.reference must ask for a non-zero joint move (r_1 at the horizon is 0)")
        if not isinstance(self.implementation, (jf.Continuous, jf.Sampled)):
            got = type(self.implementation).__name__
            raise ValueError(f"problem.implementation must be jf.Continuous() or jf.Sampled(...), got {got}")
        if self.sampled:
            self.implementation.substeps(self.dt)  # the period a multiple of dt
        if self.plant is not None:
            if not isinstance(self.plant, jf.Model):
                raise ValueError(f"problem.plant must be a jf.Model, got {type(self.plant).__name__}")
            if self.plant.n_modes < self.model.n_modes or self.plant.n_inputs != self.model.n_inputs:
                raise ValueError(
                    f"problem.plant ({self.plant.n_modes} modes, {self.plant.n_inputs} inputs) must have at least the "
                    f"model's {self.model.n_modes} modes and its {self.model.n_inputs} inputs"
                )
            if self.plant.n_modes > self.model.n_modes and not self.sampled:
                raise ValueError(
                    "problem.plant has more modes than the model: a truth plant needs the sampled loop "
                    "(problem.implementation = jf.Sampled(...)), where the controller reads only its sensors"
                )
        self.resolved_spec  # noqa: B018 (validates the spec against the limits and the horizon)

    def eps_for(self, k: Any, rate: Any = None) -> jnp.ndarray:
        """ε [output unit / s] of the rule for switching gains ``k`` (``rate`` overrides it)."""
        if rate is not None:
            return k / rate
        if self.eps_rule == "courant":
            return k * self.dt / self.eps_courant
        return k / self.eps_rate

    def replace(self, **changes: Any) -> TuningProblem:
        return dataclasses.replace(self, **changes)

    def check_loop(self, controller: Any = None) -> None:
        """Raise ``ValueError`` if ``controller`` (default the problem's) cannot run: RK4's step-size limit
        in the continuous loop (``jf.check_step_size``), the sampled loop's checks on the truth plant
        otherwise (``jf.check_sampled_loop``)."""
        controller = self.controller if controller is None else controller
        if self.sampled:
            jf.check_sampled_loop(self.truth, controller, self.implementation, float(self.dt), self.model.n_modes)
        else:
            jf.check_step_size(self.model, controller, float(self.dt), self.limits if self.saturate else None)


def build_controller(
    kind: str, model: jf.Model, gains: jf.SMCGains | None = None, switching: str = "tanh"
) -> jf.Controller:
    """The controller ``kind`` of ``CONTROLLERS`` on ``model`` (default: the paper's gains)."""
    if kind == "decoupled":
        return jf.DecoupledSMC.build(model, gains, switching)
    if kind == "joint":
        return jf.JointLinearisedSMC.build(model, gains, switching)
    raise ValueError(f"controller must be one of {CONTROLLERS}, got {kind!r}")


def default_problem(
    *,
    slew_deg: float = 45.0,
    modal_setpoints_m: Any = None,
    params: jf.LinkParams | None = None,
    n_elements: int = 40,
    model: jf.Model | None = None,
    controller: str | jf.Controller = "decoupled",
    gains: jf.SMCGains | None = None,
    switching: str = "tanh",
    **overrides: Any,
) -> TuningProblem:
    """The default tuning job: a 45° slew with zero modal set-points, default preset and limits.

    Args:
        slew_deg: joint move [deg] (from rest at 0).
        modal_setpoints_m: modal tip set-points [m] (default zeros: vibration suppression).
        params: physical parameters (default ``jf.LinkParams.paper()``).
        n_elements: beam elements of the FEM model.
        model: a ready nominal model (instead of ``params`` and ``n_elements``: building the
            FEM model costs seconds, so a study of several jobs builds it once).
        controller: ``"decoupled"`` (the paper's ``jf.DecoupledSMC``, default), ``"joint"``
            (``jf.JointLinearisedSMC``) or a ready ``jf.Controller``.
        gains: starting SMC gains (default: the paper's, with ε from the problem's rule).
        switching: the SMC's switching function (``jf.SWITCHING``; default ``"tanh"``).
        **overrides: any ``TuningProblem`` field (``t_final``, ``dt``, ``weights``, ...).

    Example:
        >>> problem = default_problem(t_final=10.0)
        >>> problem.reference.y  # [1.1 * pi / 4, 0, 0] m
    """
    if model is None:
        model = jf.build_model(jf.LinkParams.paper() if params is None else params, n_elements)
    elif params is not None:
        raise ValueError("default_problem: give params or model, not both")
    elif not isinstance(model, jf.Model):
        raise ValueError(f"model must be a jf.Model (jf.build_model), got {type(model).__name__}")
    n_modes = model.n_modes
    modal = np.zeros(n_modes) if modal_setpoints_m is None else np.asarray(modal_setpoints_m, dtype=float)
    if modal.shape != (n_modes,):
        raise ValueError(f"modal_setpoints_m must hold {n_modes} values [m], got {modal.tolist()}")
    length = float(np.asarray(model.length))
    y_ref = jnp.asarray(np.concatenate([[length * math.radians(slew_deg)], modal]))
    if switching not in jf.SWITCHING:
        raise ValueError(f"problem.switching must be one of {jf.SWITCHING}, got {switching!r}")
    problem = TuningProblem(model=model, controller=None, reference=jf.Setpoint(y_ref), **overrides)
    if isinstance(controller, str):
        if gains is None:
            paper = jf.SMCGains.paper(n_modes)
            gains = jf.SMCGains(paper.lam, paper.k, problem.eps_for(paper.k))
        controller = build_controller(controller, model, gains, switching)
    problem = problem.replace(controller=controller)
    problem.validate()
    return problem
