"""TOML configuration of every jaxflex command that builds a model, validated before any computation.

Every key has a type and a range; an unknown key, a wrong type or a value out of range
raises ``ValueError`` naming the key (``jaxflex`` turns it into exit code 2). All keys are
optional; the defaults are the main job on the paper's rig (45° slew, motor ±10 V, PZTs
±200 V). ``[plant]`` is the rig (``jaxflex.Rig``: every ``LinkParams`` field, ``n_modes``,
``n_elements``; README, "Modelling your own rig"); its modes and patches set the length of
the per-channel lists below. Example::

    [plant]
    L = 0.6               # m
    E = 2.0e11            # Pa

    [problem]
    slew_deg = 45.0
    t_final = 40.0        # s
    dt = 1e-3             # s

    [limits]
    motor_V = 10.0
    pzt_V = [200.0, 200.0]

    [cost]
    w_settle = 1.0
    w_voltage = 100.0

    [tuner]
    iterations = 150
    optimizer = "adam"
    free_lam = [true, true, true]

    [realtime]            # the real-time loop of a slew job (README, "The real-time loop")
    implementation = "sampled"
    period_s = 1e-3
    delay = 1             # samples
    truth_modes = 4

    [sensors]
    encoder_counts = 16384
    tach_std = 0.01       # rad/s
    films = [[0.100, 0.125], [0.150, 0.175]]   # m (default: on the rig's PZT patches)
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import sys
import tomllib
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from .problem import EPS_RULES, CostWeights, TuningProblem, default_problem
from .structures import (
    DURATION_BOUNDS,
    ENCODER_COUNTS,
    FILM_GAIN,
    FILM_STD,
    MAIN_REFERENCE,
    MAIN_STRUCTURE,
    REALTIME_DELAY,
    REALTIME_PERIOD,
    REFERENCES,
    SLEW_DURATION,
    STRUCTURES,
    TACH_STD,
    TRUTH_MODES,
    is_paper_job,
    slew_problem,
    slew_weights,
)

N_MODES = 2


def _num(lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False, integer: bool = False):
    def check(name: str, v: Any) -> Any:
        ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok_type:
            raise ValueError(f"config key {name} must be {'an integer' if integer else 'a number'}, got {v!r}")
        bad = not math.isfinite(v) or (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi)
        if bad:
            left, right = "(" if lo_open else "[", ")" if hi_open else "]"
            raise ValueError(f"config key {name} = {v!r} is out of range {left}{lo:g}, {hi:g}{right}")
        return int(v) if integer else float(v)

    return check


def _choice(options: tuple[str, ...]):
    def check(name: str, v: Any) -> str:
        if not isinstance(v, str) or v not in options:
            raise ValueError(f"config key {name} must be one of {list(options)}, got {v!r}")
        return v

    return check


def _boolean(name: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"config key {name} must be true or false, got {v!r}")
    return v


def _list(item: Callable[[str, Any], Any], n: int, *, scalar_ok: bool = False):
    def check(name: str, v: Any) -> list:
        if scalar_ok and not isinstance(v, list):
            return [item(name, v)] * n
        if not isinstance(v, list) or len(v) != n:
            raise ValueError(f"config key {name} must be a list of {n} values, got {v!r}")
        return [item(f"{name}[{i}]", x) for i, x in enumerate(v)]

    return check


_POS = _num(0.0, 1e6, lo_open=True)
#: The sections of a config besides ``[plant]`` (``jaxflex.Rig``, validated by ``Rig.from_table``).
SECTIONS = ("plant", "problem", "limits", "cost", "tuner", "initial", "realtime", "sensors", "motor")
IMPLEMENTATIONS = ("sampled", "continuous")


def _films(name: str, v: Any) -> list:
    if not isinstance(v, list) or any(not isinstance(f, list) or len(f) != 2 for f in v):
        raise ValueError(f"config key {name} must be a list of [r_s, r_e] pairs [m], got {v!r}")
    out = []
    for i, (a, b) in enumerate(v):
        r_s, r_e = _num(0.0, 1e3)(f"{name}[{i}][0]", a), _num(0.0, 1e3)(f"{name}[{i}][1]", b)
        if not r_s < r_e:
            raise ValueError(f"config key {name}[{i}] = [{r_s:g}, {r_e:g}] m must have r_s < r_e")
        out.append([r_s, r_e])
    return out


def schema(n_modes: int = N_MODES, n_patches: int | None = None) -> dict[str, dict[str, tuple[Callable, Any]]]:
    """Every key of every section but ``[plant]``: (check, default), list lengths for a rig of
    ``n_modes`` flexible modes and ``n_patches`` PZT patches (default: one per mode)."""
    n_patches = n_modes if n_patches is None else n_patches
    n_ch = 1 + n_modes
    paper = jf.SMCGains.paper(n_modes)
    return {
        "problem": {
            "slew_deg": (_num(0.0, 180.0, lo_open=True), 45.0),
            "modal_setpoints_mm": (_list(_num(-100.0, 100.0), n_modes), [0.0] * n_modes),
            "t_final": (_num(0.0, 1e4, lo_open=True), 40.0),
            "dt": (_num(0.0, 0.01, lo_open=True), 1e-3),
            "switching": (_choice(jf.SWITCHING), "tanh"),
            "saturate": (_boolean, False),
            "eps_rule": (_choice(EPS_RULES), "rate"),
            "eps_rate": (_num(0.0, 1e6, lo_open=True), 1000.0),
            "eps_courant": (_num(0.0, 1.39, lo_open=True), 1.0),
            "n_elements": (_num(4, jf.plant.MAX_ELEMENTS, integer=True), 40),
            "controller": (_choice(STRUCTURES), MAIN_STRUCTURE),
            "reference": (_choice(REFERENCES), MAIN_REFERENCE),
            "duration_s": (_num(DURATION_BOUNDS[0], DURATION_BOUNDS[1]), SLEW_DURATION),
        },
        "limits": {
            "motor_V": (_num(0.0, 1e6, lo_open=True), 10.0),
            "pzt_V": (_list(_num(0.0, 1e6, lo_open=True), n_patches, scalar_ok=True), [200.0] * n_patches),
        },
        "cost": {
            "w_settle": (_num(0.0, 1e9), 1.0),
            "w_slew": (_num(0.0, 1e9), 0.0),
            "w_track": (_num(0.0, 1e9), 0.01),
            "w_vibration": (_num(0.0, 1e9), 1.0),
            "w_voltage": (_num(0.0, 1e9), 100.0),
            "w_effort": (_num(0.0, 1e9), 0.0),
            "w_chatter": (_num(0.0, 1e9), 0.0),
            "settle_tol": (_num(0.0, 0.5, lo_open=True), 0.01),
            "settle_width": (_num(0.0, 100.0, lo_open=True), 1.0),
            "vib_scale_mm": (_num(0.0, 1e4, lo_open=True), 1.0),
            "voltage_margin": (_num(0.0, 0.5, hi_open=True), 0.01),
        },
        "tuner": {
            "optimizer": (_choice(("adam", "lbfgs")), "adam"),
            "gradient": (_choice(("auto", "forward", "reverse")), "auto"),
            "iterations": (_num(0, 100000, integer=True), 150),
            "learning_rate": (_num(0.0, 10.0, lo_open=True), 0.3),
            "lr_decay": (_num(0.0, 1.0, lo_open=True), 0.97),
            "free_lam": (_list(_boolean, n_ch, scalar_ok=True), [True] * n_ch),
            "free_k": (_list(_boolean, n_ch, scalar_ok=True), [True] * n_ch),
            "tune_eps": (_boolean, False),
            "lam_min": (_num(0.0, 1e6, lo_open=True), 1e-3),
            "lam_max": (_num(0.0, 1e9, lo_open=True), 1e9),
            "k_span": (_num(1.0, 1e12, lo_open=True), 1e6),
            "checkpoint_every": (_num(1, 100000, integer=True), 10),
            "max_retries": (_num(0, 100, integer=True), 8),
        },
        "realtime": {
            "implementation": (_choice(IMPLEMENTATIONS), "sampled"),
            "period_s": (_num(0.0, 1.0, lo_open=True), REALTIME_PERIOD),
            "delay": (_num(0, 1000, integer=True), REALTIME_DELAY),
            "truth_modes": (_num(1, jf.plant.MAX_MODES, integer=True), TRUTH_MODES),
            "integrator": (_choice(jf.Sampled.INTEGRATORS), "rk4"),
        },
        "sensors": {
            "encoder_counts": (_num(0, 2**40, integer=True), ENCODER_COUNTS),
            "tachometer": (_boolean, True),
            "tach_std": (_num(0.0, 1e6), TACH_STD),
            "films": (_films, None),
            "film_gain": (_num(-1e12, 1e12), FILM_GAIN),
            "film_std": (_num(0.0, 1e6), FILM_STD),
            "film_z": (_num(0.0, 10.0, lo_open=True), jf.plant.LinkParams.paper().t_b.item() / 2),
        },
        "motor": {  # the truth plant's motor electrics (absent: current-driven, torque = k_m u)
            "R_ohm": (_num(0.0, 1e6, lo_open=True), 1.0),
            "L_H": (_num(0.0, 1e3, lo_open=True), 1e-3),
            "k_t": (_num(0.0, 1e6, lo_open=True), 1.0),
            "k_b": (_num(0.0, 1e6), 0.0),
        },
        "initial": {
            "lam": (_list(_POS, n_ch), np.asarray(paper.lam, float).tolist()),
            "k": (_list(_POS, n_ch), np.asarray(paper.k, float).tolist()),
            "eps": (_list(_POS, n_ch), None),
        },
    }


def validate_config(raw: dict) -> dict:
    """Check a parsed TOML document; return it with every default filled in.

    ``[plant]`` is read first (``jaxflex.Rig.from_table``; ``cfg["rig"]``): its modes and
    patches set the lengths of the per-channel lists of the other sections (``schema``).
    """
    if not isinstance(raw, dict):
        raise ValueError("config must be a TOML table")
    for section in raw:
        if section not in SECTIONS:
            raise ValueError(f"config: unknown section [{section}] (known: {', '.join(SECTIONS)})")
        if not isinstance(raw[section], dict):
            raise ValueError(f"config: [{section}] must be a table, got {raw[section]!r}")
    plant = raw.get("plant", {})
    problem = raw.get("problem", {})
    if "n_elements" in plant and "n_elements" in problem:
        raise ValueError("config: give the number of beam elements once, as plant.n_elements (not problem.n_elements)")
    if "n_elements" in problem:  # the older place of the key
        check = _num(4, jf.plant.MAX_ELEMENTS, integer=True)
        plant = {**plant, "n_elements": check("problem.n_elements", problem["n_elements"])}
    try:
        rig = jf.Rig.from_table(plant)
    except ValueError as exc:
        raise ValueError(f"config: {exc}") from None
    out: dict[str, Any] = {"rig": rig, "given": {f"plant.{key}" for key in raw.get("plant", {})}}
    for section, keys in schema(rig.n_modes, rig.n_patches).items():
        given = raw.get(section, {})
        for key in given:
            if key not in keys:
                raise ValueError(f"config: unknown key {section}.{key} (known in [{section}]: {', '.join(keys)})")
        out[section] = {}
        out["given"].update(f"{section}.{key}" for key in given)
        for key, (check, default) in keys.items():
            out[section][key] = check(f"{section}.{key}", given[key]) if key in given else default
    out["problem"]["n_elements"] = rig.n_elements
    t = out["tuner"]
    if t["lam_min"] >= t["lam_max"]:
        raise ValueError(f"config: tuner.lam_min = {t['lam_min']:g} must be below tuner.lam_max = {t['lam_max']:g}")
    p = out["problem"]
    ratio = p["t_final"] / p["dt"]
    if abs(ratio - round(ratio)) > 1e-6 * ratio:
        raise ValueError(
            f"config: problem.t_final = {p['t_final']:g} s must be a multiple of problem.dt = {p['dt']:g} s"
        )
    rate_max = 0.5 * jf.RK4_STABILITY_LIMIT / p["dt"]
    if p["eps_rule"] == "rate" and p["eps_rate"] > rate_max:
        raise ValueError(
            f"config: problem.eps_rate = {p['eps_rate']:g} 1/s is too fast for dt = {p['dt']:g} s "
            f"(RK4 needs eps_rate <= {rate_max:.4g} 1/s)"
        )
    if p["eps_rule"] == "fixed" and out["initial"]["eps"] is None:
        raise ValueError("config: problem.eps_rule = 'fixed' needs initial.eps")
    if out["initial"]["eps"] is not None and p["eps_rule"] != "fixed":
        raise ValueError(
            f"config: initial.eps is used only with problem.eps_rule = 'fixed' (here {p['eps_rule']!r}, where "
            "eps follows from k): set problem.eps_rule = 'fixed' or remove initial.eps"
        )
    return out


def load_config(path: str | pathlib.Path | None) -> dict:
    """Read and validate a TOML file (``None``: the defaults)."""
    if path is None:
        return validate_config({})
    if not str(path):  # (pathlib.Path("") is the current folder)
        raise ValueError("--config is empty: give a TOML file")
    path = pathlib.Path(path)
    # A regular file of at most jf.io.MAX_INPUT_BYTES, its name within the file system's limits (a FIFO or
    # a device such as /dev/zero is refused before it is read).
    text = jf.io.read_text(path, f"config {path}", ": TOML files must be UTF-8; save it as UTF-8")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config {path} is not valid TOML: {exc}") from None
    return validate_config(raw)


_WEIGHT_KEYS = {
    "w_settle": "settle",
    "w_slew": "slew",
    "w_track": "track",
    "w_vibration": "vibration",
    "w_voltage": "voltage",
    "w_effort": "effort",
    "w_chatter": "chatter",
    "settle_width": "settle_width",
    "voltage_margin": "voltage_margin",
}


def problem_from_config(cfg: dict, structure: str | None = None, reference: str | None = None) -> TuningProblem:
    """The ``TuningProblem`` of a validated config.

    ``structure`` and ``reference`` override ``problem.controller`` and ``problem.reference``.
    The paper's job (``decoupled`` or ``joint`` on a ``step``) starts at the config's initial
    gains (``initial_gains``); every other job is ``tuning.structures.slew_problem`` with its
    own horizon, step, cost and starting values, of which the config changes only the keys
    it gives (``[initial]`` belongs to the paper's job and is refused there).
    """
    p, c, lim = cfg["problem"], cfg["cost"], cfg["limits"]
    structure = p["controller"] if structure is None else structure
    reference = p["reference"] if reference is None else reference
    if reference == "step" and "problem.duration_s" in cfg.get("given", set()):
        raise ValueError(
            "config: problem.duration_s is the duration of a slew reference; a step (set-point) has none: "
            f"remove it, or choose problem.reference from {[r for r in REFERENCES if r != 'step']}"
        )
    realtime_keys = sorted(k for k in cfg.get("given", ()) if k.split(".")[0] in ("realtime", "sensors", "motor"))
    sampled = cfg["realtime"]["implementation"] == "sampled"
    if realtime_keys and (is_paper_job(structure, reference) or not sampled):
        why = "the paper's job runs in the continuous loop" if sampled else "realtime.implementation is 'continuous'"
        given = [k for k in realtime_keys if k != "realtime.implementation"]
        if given:
            raise ValueError(f"config: {', '.join(given)} set the real-time loop, which this job does not run ({why})")
    if not is_paper_job(structure, reference):
        return _slew_problem_from_config(cfg, structure, reference)
    _check_start_in_bounds(cfg)
    weights = CostWeights(**{name: c[key] for key, name in _WEIGHT_KEYS.items()}, vib_scale_m=c["vib_scale_mm"] * 1e-3)
    problem = default_problem(
        slew_deg=p["slew_deg"],
        modal_setpoints_m=[x * 1e-3 for x in p["modal_setpoints_mm"]],
        model=config_model(cfg),
        controller=structure,
        t_final=p["t_final"],
        dt=p["dt"],
        switching=p["switching"],
        u_limit=tuple([lim["motor_V"], *lim["pzt_V"]]),
        weights=weights,
        spec=jf.Spec(settle_tol=c["settle_tol"]),
        eps_rule=p["eps_rule"],
        eps_rate=p["eps_rate"],
        eps_courant=p["eps_courant"],
        saturate=p["saturate"],
    )
    gains = initial_gains(cfg, problem)
    if structure == "joint":  # the joint-only law has one channel: the joint's entries of [initial] (the first)
        gains = jax.tree_util.tree_map(lambda g: g[..., :1], gains)
    problem = problem.replace(controller=problem.controller.replace(gains=gains))
    problem.validate()
    return problem


def config_model(cfg: dict) -> jf.Model:
    """The nominal model of a validated config's rig (``[plant]``), built once per config."""
    if "model" not in cfg:
        cfg["model"] = cfg["rig"].model()
    return cfg["model"]


def _check_start_in_bounds(cfg: dict) -> None:
    """The paper job's starting λ must lie within the tuner's bounds (else it would start clipped)."""
    t, lam = cfg["tuner"], cfg["initial"]["lam"]
    if any(not t["lam_min"] <= v <= t["lam_max"] for v in lam):
        where = "initial.lam" if "initial.lam" in cfg.get("given", ()) else "the starting lambda (the paper's)"
        raise ValueError(
            f"config: {where} = {lam} lies outside [tuner.lam_min, tuner.lam_max] = "
            f"[{t['lam_min']:g}, {t['lam_max']:g}]: the tuner would start from clipped gains; "
            "widen the bounds or set initial.lam inside them"
        )


#: Tuner keys of the paper job's gain space (``tuning.gain_space``), refused for a slew job.
_PAPER_TUNER_KEYS = tuple(f"tuner.{k}" for k in ("free_lam", "free_k", "tune_eps", "lam_min", "lam_max", "k_span"))


def _slew_problem_from_config(cfg: dict, structure: str, reference: str) -> TuningProblem:
    p, c, lim = cfg["problem"], cfg["cost"], cfg["limits"]
    given = cfg.get("given", set())
    initial = sorted(k for k in given if k.startswith("initial."))
    if initial:
        raise ValueError(
            f"config: {', '.join(initial)} sets the paper job's starting gains; the {structure} controller on a "
            f"{reference} reference starts from its own (tuning.structures.starting_gains): remove [initial]"
        )
    paper_only = sorted(k for k in given if k in _PAPER_TUNER_KEYS)
    if paper_only:
        raise ValueError(
            f"config: {', '.join(paper_only)} bound the paper job's gain space; the {structure} controller on a "
            f"{reference} reference searches its own (tuning.structures.structure_space): remove them"
        )
    eps_keys = sorted(k for k in given if k in ("problem.eps_rule", "problem.eps_rate", "problem.eps_courant"))
    if eps_keys:
        raise ValueError(
            f"config: {', '.join(eps_keys)} tie the paper job's eps to k; the {structure} controller on a "
            f"{reference} reference tunes each channel's switching rate k/eps itself "
            "(tuning.structures.structure_space): remove them"
        )
    if structure == "lqr" and "problem.switching" in given:
        raise ValueError(
            "config: problem.switching is the sliding mode controllers' switching function; the lqr controller "
            "has none: remove it, or choose another problem.controller"
        )
    if any(float(v) != 0.0 for v in p["modal_setpoints_mm"]):
        raise ValueError("config: problem.modal_setpoints_mm must be zero for a slew job (the slew ends at rest)")
    weights = slew_weights()
    changes = {name: c[key] for key, name in _WEIGHT_KEYS.items() if f"cost.{key}" in given}
    if "cost.vib_scale_mm" in given:
        changes["vib_scale_m"] = c["vib_scale_mm"] * 1e-3
    weights = dataclasses.replace(weights, **changes)
    overrides = {k: p[k] for k in ("t_final", "dt", "saturate") if f"problem.{k}" in given}
    rt = cfg["realtime"]
    sampled = rt["implementation"] == "sampled"
    return slew_problem(
        structure,
        reference,
        slew_deg=p["slew_deg"],
        duration_s=p["duration_s"],
        switching=p["switching"],
        model=config_model(cfg),
        params=cfg["rig"].params if sampled else None,  # the truth plant's (the model is built already)
        u_limit=tuple([lim["motor_V"], *lim["pzt_V"]]),
        weights=weights,
        spec=jf.Spec(settle_tol=c["settle_tol"]),
        implementation=config_implementation(cfg) if sampled else None,
        truth_modes=rt["truth_modes"],
        motor=config_motor(cfg),
        **overrides,
    )


def config_sensors(cfg: dict) -> jf.Sensors:
    """The ``[sensors]`` of a validated config (films default to the rig's PZT patches' footprints)."""
    s, params = cfg["sensors"], cfg["rig"].params
    films = s["films"]
    if films is None:
        films = np.stack([np.asarray(params.r_s, float), np.asarray(params.r_e, float)], axis=1).tolist()
    length = float(np.asarray(params.L))
    for i, (r_s, r_e) in enumerate(films):
        if r_e > length:
            raise ValueError(
                f"config key sensors.films[{i}] = [{r_s:g}, {r_e:g}] m lies beyond the beam (L = {length:g} m)"
            )
    return jf.Sensors.create(
        jax.random.key(0),
        encoder_counts=s["encoder_counts"],
        tachometer=s["tachometer"],
        tach_std=s["tach_std"],
        films=films,
        film_gain=s["film_gain"],
        film_std=s["film_std"],
        film_z=s["film_z"],
    )


def config_motor(cfg: dict) -> jf.MotorElectrics | None:
    """The ``[motor]`` of a validated config (None when the table is absent: the current-driven motor)."""
    if not any(k.startswith("motor.") for k in cfg.get("given", ())):
        return None
    m = cfg["motor"]
    return jf.MotorElectrics.create(R=m["R_ohm"], L=m["L_H"], k_t=m["k_t"], k_b=m["k_b"])


def config_implementation(cfg: dict) -> jf.Sampled:
    """The ``jf.Sampled`` of a validated config's ``[realtime]`` and ``[sensors]``."""
    rt = cfg["realtime"]
    return jf.Sampled(
        sensors=config_sensors(cfg), period=rt["period_s"], delay=rt["delay"], integrator=rt["integrator"]
    )


def initial_gains(cfg: dict, problem: TuningProblem) -> jf.SMCGains:
    """Starting gains of a validated config; ε from ``initial.eps`` or the problem's rule."""
    ini = cfg["initial"]
    k = jnp.asarray(ini["k"], dtype=float)
    eps = problem.eps_for(k) if ini["eps"] is None or problem.eps_rule != "fixed" else jnp.asarray(ini["eps"])
    return jf.SMCGains.create(ini["lam"], k, eps, dtype=jnp.result_type(problem.model.A))


def tuner_kwargs(cfg: dict) -> dict:
    """Keyword arguments of ``tuning.tune`` from a validated config."""
    t = cfg["tuner"]
    return {
        "iterations": t["iterations"],
        "optimizer": t["optimizer"],
        "gradient": t["gradient"],
        "learning_rate": t["learning_rate"],
        "lr_decay": t["lr_decay"],
        # Not given: every channel free, whatever the structure's channel count (the joint-only law has one).
        "free_lam": t["free_lam"] if "tuner.free_lam" in cfg.get("given", ()) else True,
        "free_k": t["free_k"] if "tuner.free_k" in cfg.get("given", ()) else True,
        "tune_eps": t["tune_eps"],
        "lam_bounds": (t["lam_min"], t["lam_max"]),
        "k_span": t["k_span"],
        "checkpoint_every": t["checkpoint_every"],
        "max_retries": t["max_retries"],
    }


def note_unused_sections(cfg: dict, command: str, path: Any) -> None:
    """Say on stderr which given config tables ``command`` does not read (it reads ``[plant]``)."""
    unused = sorted({k.split(".")[0] for k in cfg.get("given", ()) if not k.startswith("plant.")})
    if unused:
        tables = ", ".join(f"[{t}]" for t in unused)
        print(f"jaxflex {command}: note: reads only [plant] from {path}; {tables} not used", file=sys.stderr)
