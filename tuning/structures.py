"""Controller structures and slew references the tuner knows by name, with their starting
values, their search spaces and the jobs built from them.

A *structure* is a ``jf.Controller`` type with a way to build it from the nominal model and
starting values that give a stable, feasible loop:

* ``decoupled``: the paper's full Falb–Wolovich decoupling (``jf.DecoupledSMC``);
* ``joint``: the paper's joint-only input-output linearisation (``jf.JointLinearisedSMC``);
* ``collocated``: rigid-body computed torque on the hub angle and rate (``jf.CollocatedSMC``);
* ``partial``: the collocated joint plus PZT damping channels (``jf.PartialSMC``);
* ``lqr``: LQR state feedback about the reference (``jf.LQR``), Q and R tuned in log space.

A *reference* kind is one of ``jf.references.REFERENCE_KINDS``: ``step`` (the paper's
set-point), ``quintic`` (a minimum-jerk rest-to-rest slew of duration T), ``zv`` and ``zvd``
(that slew shaped on the first mode's nominal ω₁ and ξ₁). The slew's duration T is searched
with the gains.

``slew_problem(structure, reference)`` is the job of a structure: the paper's 40 s horizon
for a step, a slew-sized horizon and the slew-time cost otherwise. ``structure_space`` is
its search space. README, "Choosing a controller", compares them.

``slew_problem(..., realtime=True)`` puts the job in the real-time loop (README, "The real-time
loop"): sampled at ``REALTIME_PERIOD`` with ``REALTIME_DELAY`` sample of delay, read through
``realtime_sensors`` (a 16384-count encoder, a tachometer, piezo films on the PZT patches), and
judged on a truth plant of ``TRUTH_MODES`` modes. Each structure then runs from its sensors as a
``jf.OutputFeedback``: ``collocated`` on a ``jf.HubEstimator`` (the tachometer's rate through a
low-pass on its deviation from the slew's rate), every other structure on a steady-state Kalman
filter of the design model (``jf.Observer.kalman``: LQR becomes LQG).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from .problem import CostWeights, TuningProblem, default_problem
from .space import Leaf, Space, gain_space, law_of, law_path, with_law

STRUCTURES = ("decoupled", "joint", "collocated", "partial", "lqr")
REFERENCES = jf.references.REFERENCE_KINDS

#: The main job: the structure and reference of ``jaxflex tune`` with no option (README,
#: "Choosing a controller": the best pass rate under the default limits and uncertainty).
MAIN_STRUCTURE = "collocated"
MAIN_REFERENCE = "quintic"

#: Slew jobs: horizon [s], RK4 step [s] and the slew's starting duration [s].
SLEW_T_FINAL = 1.5
SLEW_DT = 5e-4
SLEW_DURATION = 0.8
#: Bounds of the slew duration the tuner searches [s].
DURATION_BOUNDS = (0.2, 1.2)

#: The real-time loop of ``jaxflex tune``: sample period [s], computation delay [samples].
REALTIME_PERIOD = 1e-3
REALTIME_DELAY = 1
#: Its sensors: encoder counts per revolution, tachometer noise [rad/s (1 sigma)], piezo films
#: on the paper's PZT patches [m], their gain [V per unit strain] and noise [V (1 sigma)].
ENCODER_COUNTS = 16384
TACH_STD = 0.01
FILMS = ((0.100, 0.125), (0.150, 0.175))
FILM_GAIN = 1e4
FILM_STD = 1e-3
#: The truth plant's modes (the design model keeps 2).
TRUTH_MODES = 4
#: In the real-time loop the joint's λ and k/ε are searched from this floor [1/s] up: the feedback
#: that holds the joint on a mismatched plant. A nominal tune would drive it to 0 (the nominal truth
#: plant, fed forward exactly, needs none) and fail half the Monte Carlo plants (README, "The
#: real-time loop").
REALTIME_MIN_RATE = 5.0
#: The collocated law's rate filter [rad/s]: a first-order low-pass on the tachometer's deviation
#: from the slew's rate (the hub's light inertia needs the roll-off in a sampled, delayed loop).
HUB_RATE_CUTOFF = 20.0
#: The LQR's R starts this many e-folds above Bryson's in the real-time loop (R x 55: Bryson's
#: gains are unstable at 1 kHz with a sample of delay, spectral radius 1.56 on the truth plant).
REALTIME_LQR_LOG_R_SHIFT = 4.0


def realtime_sensors(key: Any = None, *, films: Any = FILMS) -> jf.Sensors:
    """The real-time loop's sensors (``ENCODER_COUNTS``, ``TACH_STD``, ``FILMS``)."""
    return jf.Sensors.create(
        jax.random.key(0) if key is None else key,
        encoder_counts=ENCODER_COUNTS,
        tach_std=TACH_STD,
        films=films,
        film_gain=FILM_GAIN,
        film_std=FILM_STD,
    )


def realtime_implementation(
    period: float = REALTIME_PERIOD, delay: int = REALTIME_DELAY, sensors: jf.Sensors | None = None
) -> jf.Sampled:
    """The real-time target's implementation: ``jf.Sampled(period, delay, sensors)``, RK4 between samples."""
    return jf.Sampled(sensors=realtime_sensors() if sensors is None else sensors, period=period, delay=delay)


def output_feedback(structure: str, law: Any, model: jf.Model, implementation: jf.Sampled,
                    cutoff: float = HUB_RATE_CUTOFF, start: bool = True) -> jf.OutputFeedback:  # fmt: skip
    """``law`` run from the implementation's sensors: ``collocated`` on a ``jf.HubEstimator``, every
    other structure on the design model's steady-state Kalman filter (``start``: an LQR's weights
    moved to the real loop's starting point, ``REALTIME_LQR_LOG_R_SHIFT``)."""
    sensors, period = implementation.sensors, implementation.period
    if structure == "collocated":
        rate = "tachometer" if sensors.tachometer else "difference"
        estimator = jf.HubEstimator.create(model, period, rate=rate, cutoff=cutoff)
    else:
        estimator = jf.Observer.kalman(model, sensors, period)
    if structure == "lqr" and start:
        law = jf.LQR.from_weights(model, law.log_q, law.log_r + REALTIME_LQR_LOG_R_SHIFT)
    return jf.OutputFeedback.build(law, estimator, delay=implementation.delay, n_inputs=model.n_inputs)


def hub_inertia_ratio(model: jf.Model) -> float:
    """J_r / J_hub: the rigid inertia over the hub's inertia with the modes free, M_00 - M_0a M_aa^-1 M_a0.

    A law on the hub angle alone sees its velocity gain amplified by this ratio at high
    frequency (the beam decouples from the hub): 114.5 for the default preset (40 elements).
    """
    m = np.asarray(model.M, dtype=float)
    j_hub = m[0, 0] - m[0, 1:] @ np.linalg.solve(m[1:, 1:], m[1:, 0])
    return float(m[0, 0] / j_hub)


def _hub_rate(model: jf.Model, dt: float) -> float:
    return 0.25 * jf.RK4_STABILITY_LIMIT / dt / hub_inertia_ratio(model)


def hub_rate_limit(problem: TuningProblem) -> float:
    """Largest λ and k/ε [1/s] of a collocated joint channel: each at most a quarter of RK4's
    limit / dt divided by ``hub_inertia_ratio`` (their sum sets the loop's fast pole)."""
    return _hub_rate(problem.model, problem.dt)


def is_paper_job(structure: str, reference: str) -> bool:
    """The paper's job: its decoupled or joint-only SMC on a set-point (40 s horizon, settle-time cost)."""
    check_names(structure, reference)
    return reference == "step" and structure in ("decoupled", "joint")


def check_names(structure: str, reference: str) -> None:
    if structure not in STRUCTURES:
        raise ValueError(f"controller must be one of {STRUCTURES}, got {structure!r}")
    if reference not in REFERENCES:
        raise ValueError(f"reference must be one of {REFERENCES}, got {reference!r}")


def starting_gains(structure: str, model: jf.Model, dt: float) -> jf.SMCGains | None:
    """Starting SMC gains of a structure (None for ``lqr``): stable and within the limits."""
    if structure in ("decoupled", "joint", "lqr"):
        return None  # the paper's gains (default_problem); the LQR has weights, not gains
    n = model.n_outputs
    lam = rate = min(5.0, 0.5 * _hub_rate(model, dt))
    if structure == "collocated":
        return jf.SMCGains.create(lam, 5.0, 5.0 / rate)
    k = np.r_[5.0, np.full(n - 1, 1e-3)]
    return jf.SMCGains.create(np.r_[lam, np.full(n - 1, 20.0)], k, k / np.r_[rate, np.full(n - 1, 100.0)])


def build_structure(
    structure: str, model: jf.Model, gains: Any = None, switching: str = "tanh", *, dt: float = SLEW_DT,
    implementation: Any = None,
):  # fmt: skip
    """The controller of ``structure`` on ``model`` (``gains``: its SMC gains, default ``starting_gains``);
    with a ``jf.Sampled`` implementation that has sensors, run from them (``output_feedback``)."""
    law = _build_law(structure, model, gains, switching, dt)
    if isinstance(implementation, jf.Sampled) and implementation.sensors is not None:
        return output_feedback(structure, law, model, implementation)
    return law


def _build_law(structure: str, model: jf.Model, gains: Any, switching: str, dt: float):
    if structure == "decoupled":
        return jf.DecoupledSMC.build(model, gains, switching)
    if structure == "joint":
        return jf.JointLinearisedSMC.build(model, gains, switching)
    gains = starting_gains(structure, model, dt) if gains is None else gains
    if structure == "collocated":
        return jf.CollocatedSMC.build(model, gains, switching)
    if structure == "partial":
        return jf.PartialSMC.build(model, gains, switching)
    if structure == "lqr":
        return jf.LQR.build(model)
    raise ValueError(f"controller must be one of {STRUCTURES}, got {structure!r}")


def build_reference(kind: str, model: jf.Model, y_final: Any, duration: float = SLEW_DURATION) -> jf.Reference:
    """The reference ``kind`` to ``y_final`` [m]; shapers on the model's ω₁ and ξ₁."""
    if kind == "step":
        return jf.Setpoint(jnp.asarray(y_final))
    omega1 = model.omega[0]
    m11, h11 = model.M[1, 1], model.H[1, 1]
    xi1 = h11 / (2.0 * m11 * omega1)  # the first mode's damping ratio (Rayleigh-free, modal H)
    return jf.references.slew_reference(kind, jnp.asarray(y_final), duration, omega1, xi1)


def slew_weights() -> CostWeights:
    """The cost of a slew job: the soft slew time, the voltage limits with a 10 % reserve."""
    return CostWeights(settle=0.0, slew=1.0, track=0.01, vibration=0.0, voltage=100.0, voltage_margin=0.1)


def slew_problem(
    structure: str = MAIN_STRUCTURE,
    reference: str = MAIN_REFERENCE,
    *,
    slew_deg: float = 45.0,
    duration_s: float = SLEW_DURATION,
    switching: str = "tanh",
    gains: Any = None,
    params: jf.LinkParams | None = None,
    n_elements: int = 40,
    model: jf.Model | None = None,
    realtime: bool = False,
    truth_modes: int = TRUTH_MODES,
    implementation: jf.Sampled | None = None,
    motor: jf.MotorElectrics | None = None,
    **overrides: Any,
) -> TuningProblem:
    """The tuning job of ``structure`` tracking a ``reference`` slew of ``slew_deg``.

    ``realtime=True`` (or an ``implementation``) puts it in the real-time loop: the controller
    sampled as ``implementation`` says (default ``realtime_implementation()``), run from its
    sensors (``output_feedback``) and judged on ``jf.truth_model(params, truth_modes)``.

    A step (``reference="step"``) is the paper's job (``default_problem``: 40 s horizon, the
    settle-time cost). A slew gets a horizon of ``SLEW_T_FINAL`` s at dt = ``SLEW_DT`` s,
    the slew-time cost (``slew_weights``: the joint within 1 % and |tip| < 0.1 mm) and a
    slew of ``duration_s`` to start from. ``model``: a ready nominal model (built once for
    several jobs) instead of ``params`` and ``n_elements``. ``overrides`` are ``TuningProblem``
    fields.
    """
    check_names(structure, reference)
    if realtime or implementation is not None:
        impl = realtime_implementation() if implementation is None else implementation
        if not isinstance(impl, jf.Sampled):
            raise ValueError(f"implementation must be a jf.Sampled, got {type(impl).__name__}")
        problem = slew_problem(
            structure, reference, slew_deg=slew_deg, duration_s=duration_s, switching=switching, gains=gains,
            params=params if model is None else None, n_elements=n_elements, model=model, **overrides,
        )  # fmt: skip
        return realtime_problem(problem, structure, impl, params=params, truth_modes=truth_modes, motor=motor)
    if reference == "step":
        controller = structure if structure in ("decoupled", "joint") else None
        problem = default_problem(
            slew_deg=slew_deg,
            params=params,
            n_elements=n_elements,
            model=model,
            controller=controller or "joint",  # (replaced below; any rig can build the joint-only law)
            gains=gains,
            switching=switching,
            **overrides,
        )
        if controller is None:
            ctrl = build_structure(structure, problem.model, gains, switching, dt=problem.dt)
            problem = problem.replace(controller=ctrl)
            problem.validate()
        return problem
    if not (math.isfinite(duration_s) and DURATION_BOUNDS[0] <= duration_s <= DURATION_BOUNDS[1]):
        raise ValueError(
            f"duration_s must lie in [{DURATION_BOUNDS[0]:g}, {DURATION_BOUNDS[1]:g}] s, got {duration_s!r}"
        )
    settings = {"t_final": SLEW_T_FINAL, "dt": SLEW_DT, "weights": slew_weights(), **overrides}
    # The base's own controller is replaced below: the joint-only law, which any rig can build (the
    # paper's decoupled SMC would refuse a rig that cannot be decoupled, such as a bimorph).
    base = default_problem(
        slew_deg=slew_deg,
        params=params,
        n_elements=n_elements,
        model=model,
        controller="joint",
        switching=switching,
        **settings,
    )
    model = base.model
    ref = build_reference(reference, model, base.reference.y, duration_s)
    controller = build_structure(structure, model, gains, switching, dt=base.dt)
    problem = base.replace(controller=controller, reference=ref)
    problem.validate()
    return problem


def realtime_problem(
    problem: TuningProblem,
    structure: str,
    implementation: jf.Sampled,
    *,
    params: jf.LinkParams | None = None,
    truth_modes: int = TRUTH_MODES,
    motor: jf.MotorElectrics | None = None,
) -> TuningProblem:
    """``problem`` (a structure's job) moved into the real-time loop: its law run from the sensors
    (``output_feedback``), sampled as ``implementation`` says, judged on a truth plant of
    ``truth_modes`` modes built from ``params`` (default the paper's; checked against the model),
    driven through ``motor``'s electrics if given (``jf.with_motor``; default: current-driven)."""
    model = problem.model
    params = jf.LinkParams.paper() if params is None else params
    n_elements = int(model.nodal.shape[0]) // 2 - 1
    truth = jf.truth_model(params, truth_modes, max(n_elements, jf.plant.min_elements(truth_modes)))
    if truth_modes < model.n_modes:
        raise ValueError(f"truth_modes must be >= the model's {model.n_modes} modes, got {truth_modes}")
    if int(truth.nodal.shape[0]) // 2 - 1 == n_elements:
        gap = float(np.max(np.abs(np.asarray(jf.truncate(truth, model.n_modes).omega) - np.asarray(model.omega))))
        if gap > 1e-6 * float(np.max(np.asarray(model.omega))):
            raise ValueError(
                "realtime: the truth plant's first modes differ from the model's: give the params the model was "
                "built from (slew_problem(..., params=...))"
            )
    law = problem.controller
    if isinstance(law, (jf.CollocatedSMC, jf.PartialSMC)):
        # the joint starts at least at the real loop's floor (its continuous start is RK4's, by dt)
        g = law.gains
        lam = jnp.asarray(g.lam).at[0].max(REALTIME_MIN_RATE)
        rate = jnp.maximum(jnp.asarray(g.k)[0] / jnp.asarray(g.eps)[0], REALTIME_MIN_RATE)
        law = law.replace(gains=dataclasses.replace(g, lam=lam, eps=jnp.asarray(g.eps).at[0].set(g.k[0] / rate)))
    controller = output_feedback(structure, law, model, implementation) if implementation.sensors else law
    if motor is not None:
        truth = jf.with_motor(truth, motor)
    problem = problem.replace(controller=controller, implementation=implementation, plant=truth)
    problem.validate()
    return problem


@dataclasses.dataclass(frozen=True)
class LQRGain:
    """Tie of an ``jf.LQR``: its gain K recomputed from the searched ``log_q`` and ``log_r``."""

    def __call__(self, controller: Any, reference: Any) -> tuple[Any, Any]:
        return with_law(controller, law_of(controller).with_weights()), reference


def duration_leaves(reference: Any, t_final: float = math.inf) -> list[Leaf]:
    """The slew-duration leaf of a reference (none for a set-point).

    Its bounds are ``DURATION_BOUNDS``, and the slew must end within the horizon ``t_final`` [s]
    (a slew cut short by it is never done, README Model notes 16): the upper bound is at most
    ``t_final`` less the slew's start and, for a shaped slew, the shaper's delay.
    """
    if isinstance(reference, jf.references.QuinticSlew):
        path, slew, extra_s = "reference.duration", reference, 0.0
    elif isinstance(reference, jf.references.ShapedSlew) and isinstance(reference.base, jf.references.QuinticSlew):
        path, slew, extra_s = "reference.base.duration", reference.base, float(reference.shaper_duration)
    else:
        return []
    lo, hi = DURATION_BOUNDS
    hi = min(hi, float(t_final) - float(slew.t0) - extra_s)
    if not hi > lo:
        raise ValueError(
            f"the slew's duration is searched in [{lo:g}, {DURATION_BOUNDS[1]:g}] s and must end within the horizon "
            f"t_final = {float(t_final):g} s (start {float(slew.t0):g} s, shaper {extra_s:g} s): give t_final > "
            f"{lo + float(slew.t0) + extra_s:g} s"
        )
    return [Leaf(path, log=True, bounds=(lo, hi), label="T")]


def structure_space(
    problem: TuningProblem, *, tune_eps: bool = True, tune_duration: bool = True, **kwargs: Any
) -> Space:
    """The search space of ``problem``'s controller and reference.

    SMC structures: ``gain_space`` (λ, k and, with ``tune_eps``, k/ε of every channel; a
    collocated joint's λ and k/ε bounded by ``hub_rate_limit``); ``jf.LQR``: log Q and
    log R (±10 e-folds around the start, K recomputed by the ``LQRGain`` tie); plus the
    slew's duration T when ``tune_duration``. ``kwargs`` go to ``gain_space``.
    """
    extra = duration_leaves(problem.reference, problem.t_final) if tune_duration else []
    ctrl = law_of(problem.controller)
    at = law_path(problem.controller)
    estimator = getattr(problem.controller, "estimator", None)
    if isinstance(estimator, jf.HubEstimator) and np.isfinite(float(estimator.cutoff)):
        # the rate filter's cut-off, from a few rad/s to the sampling's Nyquist rate pi / T_s
        nyquist = math.pi / float(estimator.period)
        extra = [*extra, Leaf("controller.estimator.cutoff", log=True, bounds=(2.0, nyquist), label="cutoff")]
    if isinstance(ctrl, jf.LQR):
        lq, lr = np.asarray(ctrl.log_q, float), np.asarray(ctrl.log_r, float)
        select = [
            Leaf(f"{at}.log_q", log=False, bounds=(lq - 10.0, lq + 10.0), label="log_q"),
            Leaf(f"{at}.log_r", log=False, bounds=(lr - 10.0, lr + 10.0), label="log_r"),
            *extra,
        ]
        return Space.build(problem, select, tie=LQRGain())
    if isinstance(ctrl, (jf.CollocatedSMC, jf.PartialSMC)):
        n = int(np.shape(ctrl.gains.lam)[-1])
        limit = np.full(n, problem.rate_limit())
        limit[0] = sampled_hub_rate_limit(problem) if problem.sampled else hub_rate_limit(problem)
        kwargs.setdefault("rate_limit", limit)
        if problem.sampled:
            if not limit[0] >= REALTIME_MIN_RATE:
                m = problem.model
                raise ValueError(
                    f"the sampled loop (period {problem.implementation.period:g} s, delay "
                    f"{problem.implementation.delay} samples) on this rig is unstable for every hub rate from "
                    f"{REALTIME_MIN_RATE:g} 1/s (the largest stable one is {limit[0]:.3g} 1/s): the rig, with "
                    f"[plant] L = {float(np.asarray(m.length)):g} m and omega_1 = {float(np.asarray(m.omega)[0]):.3g} "
                    "rad/s, is beyond the collocated law's reach; check its [plant] values or [realtime] period"
                )
            floor = np.ones(n)
            floor[0] = REALTIME_MIN_RATE
            kwargs.setdefault("rate_floor", floor)
            kwargs.setdefault("lam_bounds", (REALTIME_MIN_RATE, math.inf))
    return gain_space(problem, tune_eps=tune_eps, extra=extra, **kwargs)


def sampled_hub_rate_limit(problem: TuningProblem, top: float = 200.0) -> float:
    """Largest λ = k/ε [1/s] of the joint channel for which the sampled loop stays stable on the truth
    plant (bisection on the spectral radius of its one-period matrix, ``jf.sampled_spectral_radius``,
    the other settings at their starting values), at most ``problem.rate_limit()``: in the real-time
    loop this bound, not RK4's, limits the hub's gains."""
    cap = min(float(top), problem.rate_limit())
    ctrl = problem.controller

    def stable(rate: float) -> bool:
        law = law_of(ctrl)
        g = law.gains
        lam = jnp.asarray(g.lam).at[0].set(rate)
        eps = jnp.asarray(g.eps).at[0].set(jnp.asarray(g.k)[0] / rate)
        law = dataclasses.replace(law, gains=dataclasses.replace(g, lam=lam, eps=eps))
        c = with_law(ctrl, law)
        r = jf.sampled_spectral_radius(problem.truth, c, problem.implementation, design_modes=problem.model.n_modes)
        return r < 1.0 - 1e-9

    if stable(cap):
        return cap
    lo, hi = 0.0, cap
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def reference_report(reference: Any) -> dict[str, Any]:
    """JSON-ready description of a reference (kind, final outputs, duration, shaper)."""
    ref = jax.device_get(reference)
    if isinstance(ref, jf.Setpoint):
        return {"kind": "step", "y_final_m": np.asarray(ref.y, float).tolist()}
    if isinstance(ref, jf.references.QuinticSlew):
        return {
            "kind": "quintic",
            "y_start_m": np.asarray(ref.start, float).tolist(),
            "y_final_m": np.asarray(ref.stop, float).tolist(),
            "duration_s": float(ref.duration),
            "t0_s": float(ref.t0),
        }
    if isinstance(ref, jf.references.ShapedSlew):
        out = reference_report(ref.base)
        amplitudes, times = ref.impulses()
        out.update(
            kind=ref.kind,
            base=out["kind"],
            shaper={
                "omega_rad_s": float(ref.omega),
                "xi": float(ref.xi),
                "amplitudes": np.asarray(amplitudes, float).tolist(),
                "times_s": np.asarray(times, float).tolist(),
            },
        )
        return out
    raise ValueError(f"no report for a reference of type {type(ref).__name__}")
