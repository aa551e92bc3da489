"""``controller.json``: a tuned controller written so that another simulator or a real-time
target can re-implement the law, and read back by ``jaxflex simulate`` / ``jaxflex
montecarlo --controller FILE``.

Every structure's law is written in one form, with x the state in ``state_order`` and v
the sliding mode command of each channel (``gains``, ``switching``):

    e = C_e x - r(t),  e' = C_r x - r'(t),  s = lam e + e',  v = -lam e' - k sigma(s / eps) + r''(t)
    u = F x + G v                                        (SMC structures)
    u = u_ff(t) - K (x - x_ref(t)),  u_ff = [ff . (r_1'', r_1'), 0, ...]   (LQR)

``C_e`` and ``C_r`` pick each channel's output and its rate ([L theta, phi_i(L) a_i] and
their rates); for the collocated structures they involve the hub angle and rate only.
``fields`` holds the jaxflex controller's own arrays by name, so that reading the file back
rebuilds the very controller that was tuned.

A controller tuned in the real-time loop also has ``implementation`` (README, "The real-time
loop"): the sample period, the computation delay, the sensors (the measurement matrix C_y on the
design model, noise levels, the encoder's counts), the truth plant's modes, and the estimator that
turns the measurement y_k into the state x the law above reads, with its initial state:

    hub (HubEstimator):  theta = y_k[0],  m_k = y_k[1] (tachometer) or (y_k[0] - y_{k-1}[0]) / T_s,
                         e_k = e_{k-1} + a (m_k - r_1'(t_m) / L - e_{k-1}),  a = 1 - exp(-cutoff T_s),
                         theta' = e_k + r_1'(t_k) / L,  x = [theta, 0, .., theta', 0, ..]
                         (t_m = t_k for a tachometer, t_k - T_s / 2 for a difference)
    observer (Observer): x̄ = Phi x̂_{k-1} + Gamma h_{k-1},  x̂_k = x̄ + L (y_k - C_y x̄),  x = x̂_k

with h_{k-1} = clip(u_{k-1-d}), the command applied over the last period; u_k is computed at t_k
and applied from t_{k+d} until the next sample.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from . import memory
from .space import law_of
from .structures import STRUCTURES, build_structure, reference_report

FORMAT = "jaxflex.controller/1"

DT_MAX = 1.0
"""Largest ``dt`` [s] a controller.json may give (``TuningProblem.dt``'s bound)."""
T_FINAL_MAX = 1e5
"""Longest horizon [s] a controller.json, and ``jaxflex simulate --t-final``, may ask for (``TuningProblem.t_final``'s
bound; also at most ``jaxflex._integrate.MAX_STEPS`` steps of dt)."""
AGREE_RTOL = 1e-12
"""Relative tolerance within which ``gains`` and ``law`` must agree with ``fields`` (what jaxflex runs)."""

_TYPES = {
    jf.DecoupledSMC: "decoupled",
    jf.JointLinearisedSMC: "joint",
    jf.CollocatedSMC: "collocated",
    jf.PartialSMC: "partial",
    jf.LQR: "lqr",
}


def structure_of(controller: Any) -> str:
    """The structure name of a controller (``tuning.structures.STRUCTURES``; of its law in output feedback)."""
    controller = law_of(controller)
    for cls, name in _TYPES.items():
        if type(controller) is cls:
            return name
    raise ValueError(f"controller.json: no export for a controller of type {type(controller).__name__}")


def _state_order(n_modes: int) -> list[str]:
    modes = [f"a_{i + 1}" for i in range(n_modes)]
    return ["theta", *modes, "theta_dot", *[f"{m}_dot" for m in modes]]


def law_matrices(controller: Any, model: jf.Model) -> dict[str, Any]:
    """The law of ``controller`` as matrices of the module docstring's form (numpy arrays)."""
    c = jax.device_get(law_of(controller))
    n_x, n_in, n_out = model.n_states, model.n_inputs, model.n_outputs
    n_q = n_x // 2
    name = structure_of(controller)
    if name == "lqr":
        return {"K": np.asarray(c.K), "feedforward": np.asarray(c.feedforward), "length_m": float(c.length)}
    if name == "decoupled":
        fb = np.asarray(c.feedback)
        return {"C_e": fb[:n_out], "C_r": fb[n_out : 2 * n_out], "F": fb[2 * n_out :], "G": np.asarray(c.G)}
    if name == "joint":
        fb = np.asarray(c.feedback)
        F = np.zeros((n_in, n_x))
        F[0] = fb[2]
        G = np.zeros((n_in, 1))
        G[0, 0] = float(c.motor_gain)
        return {"C_e": fb[:1], "C_r": fb[1:2], "F": F, "G": G}
    # collocated, partial: the hub law u_m = (J_r v / L + B_m theta') / k_m.
    j_r, b_m, k_m, length = (
        float(np.asarray(getattr(c, f))) for f in ("inertia", "friction", "motor_constant", "length")
    )
    n_ch = 1 if name == "collocated" else n_out
    C_e = np.zeros((n_ch, n_x))
    C_r = np.zeros((n_ch, n_x))
    C_e[0, 0] = length
    C_r[0, n_q] = length
    F = np.zeros((n_in, n_x))
    F[0, n_q] = b_m / k_m
    G = np.zeros((n_in, n_ch))
    G[0, 0] = j_r / (length * k_m)
    if name == "partial":
        modal = np.asarray(c.modal)
        n_m = n_out - 1
        C_e[1:], C_r[1:] = modal[:n_m], modal[n_m:]
        G[1:, 1:] = np.asarray(c.G)
    return {"C_e": C_e, "C_r": C_r, "F": F, "G": G}


def _listify(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {k: _listify(v) for k, v in tree.items()}
    if isinstance(tree, (np.ndarray, jax.Array, np.generic)):
        a = np.asarray(tree, dtype=float)
        return a.tolist() if a.ndim else float(a)
    return tree


def _key(path: Any) -> str:
    """A pytree key path as the dotted field name of ``fields`` (``"gains.lam"``)."""
    return ".".join(str(getattr(p, "name", getattr(p, "key", p))) for p in path)


def _fields(controller: Any) -> dict[str, Any]:
    """The controller's array leaves by dotted path."""
    return {_key(path): np.asarray(leaf) for path, leaf in jax.tree_util.tree_flatten_with_path(controller)[0]}


def controller_record(
    problem: Any, controller: Any = None, reference: Any = None, *, rig: jf.Rig | None = None
) -> dict[str, Any]:
    """The ``controller.json`` document of a controller and reference on ``problem``'s model.

    ``rig``: the rig the model was built from (its ``[plant]`` table is recorded as ``plant``,
    so that ``jaxflex montecarlo --controller`` samples around it); without one, the default preset
    (``jf.Rig.paper``), which the file then names by ``plant: null``. Either way the model must be
    that rig's model (``read_controller`` refuses a file whose arrays are not).
    """
    controller = problem.controller if controller is None else controller
    reference = problem.reference if reference is None else reference
    model = problem.model
    _check_rig(rig, model)
    return _document(
        model,
        controller,
        reference,
        limits=problem.limits.tolist(),
        dt=float(problem.dt),
        t_final=float(problem.t_final),
        saturate=bool(problem.saturate),
        implementation=implementation_record(problem, controller),
        rig=rig,
    )


#: The sections of a controller.json, in the order written.
SECTIONS = (
    "format", "structure", "state_order", "mode_normalisation", "units", "phi_tip", "law", "gains", "switching",
    "reference", "u_limit_V", "dt", "t_final", "saturate", "model", "plant", "fields", "implementation",
)  # fmt: skip
MODE_NORMALISATION = (
    "a_i are the amplitudes of clamped-free beam modes phi_i normalised so that "
    "int_0^L phi_i^2 dx = L (|phi_i(L)| = 2); the tip deflection is w(L) = sum_i phi_i(L) a_i [m]"
)
UNITS = {"theta": "rad", "a_i": "m", "u": "V", "outputs": "m (L theta, phi_i(L) a_i)"}


def _document(
    model: jf.Model,
    controller: Any,
    reference: Any,
    *,
    limits: list[float],
    dt: float,
    t_final: float,
    saturate: bool,
    implementation: dict[str, Any],
    rig: jf.Rig | None,
) -> dict[str, Any]:
    """Every section of a controller.json (``SECTIONS``): what jaxflex writes, and what ``read_controller``
    expects of a file it has read back."""
    name = structure_of(controller)
    gains = getattr(law_of(controller), "gains", None)
    record = {
        "format": FORMAT,
        "structure": name,
        "state_order": _state_order(model.n_modes),
        "mode_normalisation": MODE_NORMALISATION,
        "units": dict(UNITS),
        "phi_tip": np.asarray(model.phi_tip, float).tolist(),
        "law": _listify(law_matrices(controller, model)),
        "gains": None
        if gains is None
        else {f: np.asarray(getattr(gains, f), float).tolist() for f in ("lam", "k", "eps")},
        "switching": getattr(law_of(controller), "switching", None),
        "reference": reference_report(reference),
        "u_limit_V": list(limits),
        "dt": dt,
        "t_final": t_final,
        "saturate": saturate,
        "model": {
            "n_elements": int(model.nodal.shape[0]) // 2 - 1,
            "n_modes": int(model.n_modes),
            "omega_rad_s": np.asarray(model.omega, float).tolist(),
            # The nominal model itself (jf.Model's arrays), so that reading the file back needs no parameters.
            "arrays": {f.name: np.asarray(getattr(model, f.name), float).tolist() for f in dataclasses.fields(model)},
        },
        "plant": None if rig is None else rig.to_table(),
        "fields": _listify(_fields(controller)),
        "implementation": implementation,
    }
    assert tuple(record) == SECTIONS
    return record


def implementation_record(problem: Any, controller: Any) -> dict[str, Any]:
    """The ``implementation`` section: how the law runs (module docstring)."""
    impl = problem.implementation
    if not isinstance(impl, jf.Sampled):
        return {"kind": "continuous"}
    truth = problem.truth
    return _implementation_section(impl, problem.model, controller, int(truth.n_modes), jf.plant.motor_of(truth))


def _implementation_section(
    impl: Any, model: jf.Model, controller: Any, truth_modes: int, motor: Any
) -> dict[str, Any]:
    if not isinstance(impl, jf.Sampled):
        return {"kind": "continuous"}
    out: dict[str, Any] = {
        "kind": "sampled",
        "period_s": impl.period,
        "delay_samples": impl.delay,
        "integrator": impl.integrator,
        "truth_modes": truth_modes,
    }
    if motor is not None:
        out["motor"] = {
            "R_ohm": float(motor.R),
            "L_H": float(motor.L),
            "k_t": float(motor.k_t),
            "k_b": float(motor.k_b),
        }
    s = impl.sensors
    if s is not None:
        out["sensors"] = {
            "measurements": list(s.names()),
            "encoder_counts": int(s.encoder_counts),
            "tachometer": bool(s.tachometer),
            "tach_std_rad_s": float(s.tach_std),
            "films_m": np.asarray(s.films, float).tolist(),
            "film_gain_V": np.asarray(s.film_gain, float).tolist(),
            "film_std_V": np.asarray(s.film_std, float).tolist(),
            "film_z_m": float(s.film_z),
            "C_y": np.asarray(s.matrix(model), float).tolist(),
        }
    est = getattr(controller, "estimator", None)
    if isinstance(est, jf.HubEstimator):
        out["estimator"] = {"kind": "hub", "rate": est.rate, "cutoff_rad_s": float(est.cutoff),
                            "filter_a": float(est.alpha()), "initial_state": [0.0, 0.0]}  # fmt: skip
    elif isinstance(est, jf.Observer):
        out["estimator"] = {"kind": "observer", **{k: np.asarray(getattr(est, k), float).tolist()
                                                   for k in ("Phi", "Gamma", "C_y", "L", "x0")}}  # fmt: skip
    if isinstance(controller, jf.OutputFeedback):
        out["initial_commands_V"] = np.zeros((controller.delay + 1, controller.n_inputs)).tolist()
    return out


def _estimator_as_recorded(template: Any, record: dict, model: jf.Model, implementation: Any) -> Any:
    """``template`` (an output-feedback controller) with the estimator kind and rate the record names."""
    if not isinstance(template, jf.OutputFeedback):
        return template
    est = (record.get("implementation") or {}).get("estimator")
    if not isinstance(est, dict):
        raise ValueError(f"implementation.estimator must be a JSON object (kind hub or observer), got {_show(est)}")
    kind, period = est.get("kind"), implementation.period
    if kind == "hub":
        rate = est.get("rate")
        if rate not in ("tachometer", "difference"):
            raise ValueError(f"implementation.estimator.rate must be 'tachometer' or 'difference', got {_show(rate)}")
        new = jf.HubEstimator.create(model, period, rate=rate, cutoff=1.0)
    elif kind == "observer":
        new = jf.Observer.kalman(model, implementation.sensors, period)
    else:
        raise ValueError(f"implementation.estimator.kind must be 'hub' or 'observer', got {_show(kind)}")
    return template.replace(estimator=new)


def implementation_from(record: dict, model: jf.Model) -> tuple[Any, int]:
    """(the ``jf.Sampled`` or ``jf.Continuous`` of a record's ``implementation``, the truth plant's modes)."""
    impl = record.get("implementation") or {"kind": "continuous"}
    if not isinstance(impl, dict):
        raise ValueError(f"implementation must be a JSON object, got {_show(impl)} ({_kind_of(impl)})")
    kind = impl.get("kind")
    if kind == "continuous":
        return jf.Continuous(), model.n_modes
    if kind != "sampled":
        raise ValueError(f"implementation.kind must be 'sampled' or 'continuous', got {kind!r}")
    period = _number("implementation.period_s", impl.get("period_s"), 0.0, 10.0, "s")
    delay = impl.get("delay_samples")
    if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay <= 1000:
        raise ValueError(f"implementation.delay_samples must be an integer from 0 to 1000, got {_show(delay)}")
    truth = impl.get("truth_modes", model.n_modes)
    if isinstance(truth, bool) or not isinstance(truth, int) or not model.n_modes <= truth <= jf.plant.MAX_MODES:
        raise ValueError(
            f"implementation.truth_modes must be an integer from {model.n_modes} to {jf.plant.MAX_MODES}, got "
            f"{_show(truth)}"
        )
    sensors = None
    s = impl.get("sensors")
    if s is not None:
        if not isinstance(s, dict):
            raise ValueError(f"implementation.sensors must be a JSON object, got {_show(s)}")
        counts = s.get("encoder_counts")
        if isinstance(counts, bool) or not isinstance(counts, int):
            raise ValueError(f"implementation.sensors.encoder_counts must be an integer, got {_show(counts)}")
        tach = s.get("tachometer")
        if not isinstance(tach, bool):
            raise ValueError(f"implementation.sensors.tachometer must be true or false, got {_show(tach)}")
        films = _numbers("implementation.sensors.films_m", s.get("films_m")).reshape(-1, 2)
        sensors = jf.Sensors.create(
            jax.random.key(0),
            encoder_counts=counts,
            tachometer=tach,
            tach_std=float(_numbers("implementation.sensors.tach_std_rad_s", s.get("tach_std_rad_s"))),
            films=films,
            film_gain=_numbers("implementation.sensors.film_gain_V", s.get("film_gain_V")),
            film_std=_numbers("implementation.sensors.film_std_V", s.get("film_std_V")),
            film_z=float(_numbers("implementation.sensors.film_z_m", s.get("film_z_m"))),
        )
        sensors.check(model)
    motor = impl.get("motor")
    if motor is not None:
        if not isinstance(motor, dict) or set(motor) != {"R_ohm", "L_H", "k_t", "k_b"}:
            raise ValueError(f"implementation.motor must hold R_ohm, L_H, k_t and k_b, got {_show(motor)}")
        vals = {
            k: _number(f"implementation.motor.{k}", motor[k], -1.0 if k == "k_b" else 0.0, 1e6, "")
            for k in ("R_ohm", "L_H", "k_t", "k_b")
        }
        motor = jf.MotorElectrics.create(R=vals["R_ohm"], L=vals["L_H"], k_t=vals["k_t"], k_b=vals["k_b"])
    integrator = impl.get("integrator", "rk4")
    if integrator not in jf.Sampled.INTEGRATORS:
        raise ValueError(f"implementation.integrator must be one of {jf.Sampled.INTEGRATORS}, got {_show(integrator)}")
    return jf.Sampled(sensors=sensors, period=period, delay=delay, integrator=integrator), (truth, motor)


PLANT_RTOL = 1e-9
"""Relative tolerance within which ``model.arrays`` must be the model of ``plant`` (rebuilt by ``jf.Rig.model()``;
on the machine that wrote the file the two are the same to the bit). With float32 (``JAXFLEX_ENABLE_X64=0``): 1e-2."""

_MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(jf.Model))


def _n_elements(model: jf.Model) -> int:
    return int(model.nodal.shape[0]) // 2 - 1


def _check_rig(rig: jf.Rig | None, model: jf.Model) -> None:
    """Refuse to write ``model`` as the model of ``rig`` (None: the default preset) unless it is (``PLANT_RTOL``)."""
    arrays = {n: np.asarray(getattr(model, n), float) for n in _MODEL_FIELDS}
    try:
        if rig is None:
            _check_model_of_plant(arrays, jf.Rig.paper(model.n_modes, _n_elements(model)), "the default preset")
        else:
            _check_model_of_plant(arrays, rig, "the rig")
    except ValueError as exc:
        fix = "" if rig is not None else " (write_controller(..., rig=...) records the rig it was built from)"
        preset = "this rig" if rig else "the default preset"
        raise ValueError(f"rig: the model was not built from {preset}{fix}: {exc}") from None


def _check_model_of_plant(arrays: dict[str, np.ndarray], rig: jf.Rig, source: str) -> None:
    """Refuse ``arrays`` (``model.arrays``, what simulate runs) unless they are ``rig``'s model (what the Monte
    Carlo samples around and the truth plant is built from) to ``PLANT_RTOL``, naming the first entry that differs."""
    built = rig.model()
    dtype = np.asarray(built.A).dtype
    # (plus round-off of the array's largest entry: an entry that is 0 may be 1e-15. A float32 build differs from
    # a float64 file by up to 1.3e-4 in A and B, through M's inverse.)
    rtol, floor = (PLANT_RTOL, 1e-3 * PLANT_RTOL) if dtype == np.float64 else (1e-2, 1e-4)
    for name in _MODEL_FIELDS:
        given, runs = arrays[name], np.asarray(getattr(built, name), float)
        if given.shape != runs.shape:
            raise ValueError(
                f"model.arrays.{name} has shape {given.shape}, {source} gives {runs.shape} ({rig.n_modes} modes, "
                f"{rig.n_patches} patches, {rig.n_elements} elements): the model arrays must be the model of the plant"
            )
        scale = np.maximum(np.abs(given), np.abs(runs))
        bad = ~(np.abs(given - runs) <= rtol * scale + floor * np.max(np.abs(runs), initial=0.0))
        if np.any(bad):
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            g, r = float(given[idx]), float(runs[idx])
            raise ValueError(
                f"model.arrays.{name}{''.join(f'[{i}]' for i in idx)} is {g!r}, {source} gives {r!r} (relative "
                f"difference {abs(g - r) / max(abs(g), abs(r)):.3g}, more than {rtol:g}): the model arrays must be the "
                "model of the plant (jf.Rig.from_table(plant).model()); correct the entry or the plant table"
            )


def write_controller(
    path: str | pathlib.Path,
    problem: Any,
    controller: Any = None,
    reference: Any = None,
    *,
    rig: jf.Rig | None = None,
) -> None:
    """Write ``controller.json`` atomically (``rig``: see ``controller_record``)."""
    jf.io.atomic_write_json(path, controller_record(problem, controller, reference, rig=rig))


def _show(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 5] + " ...]"


def _kind_of(value: Any) -> str:
    kinds = {str: "a string", bool: "a boolean", type(None): "null", dict: "an object", list: "a list"}
    return kinds.get(type(value), "a number" if isinstance(value, (int, float)) else type(value).__name__)


def _numbers(name: str, value: Any) -> np.ndarray:
    """``value``, a JSON number or nested lists of them (finite), as a float array; raise naming ``name``
    and the first bad entry otherwise (a string, a boolean, null, NaN, infinity)."""

    def walk(v: Any, where: str) -> None:
        if isinstance(v, list):
            for i, item in enumerate(v):
                walk(item, f"{where}[{i}]")
            return
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{where} must be a JSON number, got {_show(v)} ({_kind_of(v)})")
        try:
            finite = math.isfinite(float(v))
        except OverflowError:
            finite = False
        if not finite:
            raise ValueError(f"{where} must be a finite number, got {_show(v)}")

    walk(value, name)
    try:
        return np.asarray(value, dtype=float)
    except ValueError:
        raise ValueError(
            f"{name} must be a rectangular array (nested lists of equal lengths), got {_show(value)}"
        ) from None


def _number(name: str, value: Any, lo: float, hi: float, unit: str, *, hi_open: bool = False) -> float:
    """``value``: one JSON number in (lo, hi] (hi_open: (lo, hi)); raise naming ``name``, the value and the range."""
    right = ")" if hi_open else "]"
    span = f"({lo:g}, {'inf' if math.isinf(hi) else f'{hi:g}'}{right} {unit}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a JSON number in {span}, got {_show(value)} ({_kind_of(value)})")
    try:
        v = float(value)
    except OverflowError:
        v = math.inf
    if not (math.isfinite(v) and lo < v and (v < hi if hi_open else v <= hi)):
        raise ValueError(f"{name} must be a finite number in {span}, got {_show(value)}")
    return v


def _req(section: dict, key: str, where: str = "") -> Any:
    """``section[key]``; raise naming the entry (``where``: the section's own name, "" at the top) if it lacks it."""
    if key not in section:
        raise ValueError(f"{where or 'controller.json'} lacks key {key!r}")
    return section[key]


def _section(record: dict, key: str, where: str = "") -> dict:
    value = _req(record, key, where)
    if not isinstance(value, dict):
        raise ValueError(f"{_at(where, key)} must be a JSON object, got {_show(value)} ({_kind_of(value)})")
    return value


def _at(where: str, key: Any) -> str:
    return f"{where}[{key}]" if isinstance(key, int) else f"{where}.{key}" if where else str(key)


def _scalar(name: str, value: Any) -> float:
    """One finite JSON number (not a list), named ``name`` when it is not."""
    arr = _numbers(name, value)
    if arr.ndim:
        raise ValueError(f"{name} must be one JSON number, got {_show(value)} ({_kind_of(value)})")
    return float(arr)


def _input_names(n_inputs: int) -> list[str]:
    return ["motor", *(f"pzt{i}" for i in range(1, n_inputs))]


def _run_settings(record: dict, model: jf.Model) -> tuple[float, float, tuple[float, ...], bool]:
    """The file's ``dt``, ``t_final``, ``u_limit_V`` and ``saturate``, checked (JSON numbers in range, one
    limit per input of the model)."""
    from jaxflex._integrate import MAX_STEPS

    dt = _number("dt", record["dt"], 0.0, DT_MAX, "s")
    t_final = _number("t_final", record["t_final"], 0.0, T_FINAL_MAX, "s")
    ratio = t_final / dt
    if ratio > MAX_STEPS or abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio):
        raise ValueError(
            f"t_final = {t_final!r} s must be a multiple of dt = {dt!r} s of at most {MAX_STEPS} (2**31 - 1) steps"
        )
    limits = record["u_limit_V"]
    names = _input_names(model.n_inputs)
    if not isinstance(limits, list) or len(limits) != model.n_inputs:
        count = (
            f"{len(limits)} value{'' if len(limits) == 1 else 's'}"
            if isinstance(limits, list)
            else f"not a list ({_kind_of(limits)})"
        )
        raise ValueError(
            f"u_limit_V must give exactly one limit [V] per input of the rig, {model.n_inputs} "
            f"({', '.join(names)}), got {count}: {_show(limits)}"
        )
    u_limit = tuple(
        _number(f"u_limit_V[{i}] ({n})", v, 0.0, math.inf, "V", hi_open=True)
        for i, (n, v) in enumerate(zip(names, limits))
    )
    saturate = record.get("saturate", False)
    if not isinstance(saturate, bool):
        raise ValueError(f"saturate must be true or false, got {_show(saturate)} ({_kind_of(saturate)})")
    return dt, t_final, u_limit, saturate


def _agree(name: str, given: np.ndarray, ref_name: str, runs: np.ndarray) -> None:
    """Refuse ``given`` (a section an implementer reads) unless it equals ``runs`` (what jaxflex runs)
    to ``AGREE_RTOL``, naming the first differing entry."""
    if given.shape != runs.shape:
        raise ValueError(
            f"{name} has shape {given.shape} but {ref_name}, which jaxflex runs, has {runs.shape}: they must agree"
        )
    scale = np.maximum(np.abs(given), np.abs(runs))
    # (plus round-off of the section's largest entry: an entry that should be 0 may come out 1e-30 elsewhere)
    bad = np.abs(given - runs) > AGREE_RTOL * scale + 1e-15 * np.max(np.abs(runs), initial=0.0)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        at = "".join(f"[{i}]" for i in idx)
        g, r = float(given[idx]), float(runs[idx])
        raise ValueError(
            f"{name}{at} = {g!r} disagrees with {ref_name}{at} = {r!r}, which jaxflex runs (relative difference "
            f"{abs(g - r) / max(abs(g), abs(r)):.3g}, more than {AGREE_RTOL:g}): make the two agree"
        )


def _check_sections(record: dict, controller: Any, model: jf.Model, name: str) -> None:
    """Refuse ``gains`` or ``law`` (read by another implementer) that disagree with ``fields`` (run by jaxflex)."""
    gains = record.get("gains")
    own = getattr(law_of(controller), "gains", None)
    if gains is not None:
        if own is None:
            raise ValueError(
                f"gains must be null for the {name} structure (it has no sliding mode gains), got {_show(gains)}"
            )
        if not isinstance(gains, dict):
            raise ValueError(f"gains must be a JSON object with lam, k and eps, got {_show(gains)} ({_kind_of(gains)})")
        keys = ("lam", "k", "eps")
        odd = [k for k in gains if k not in keys]
        if odd:
            raise ValueError(f"gains has unknown key {odd[0]!r}: it holds lam, k and eps")
        for k in keys:
            if k not in gains:
                raise ValueError(f"gains lacks {k!r}: it holds lam, k and eps")
            _agree(f"gains.{k}", _numbers(f"gains.{k}", gains[k]), f"fields.gains.{k}", np.asarray(getattr(own, k)))
    law = record.get("law")
    if law is not None:
        if not isinstance(law, dict):
            raise ValueError(f"law must be a JSON object, got {_show(law)} ({_kind_of(law)})")
        runs = law_matrices(controller, model)
        odd = [k for k in law if k not in runs]
        if odd:
            raise ValueError(f"law has unknown key {odd[0]!r}: the {name} structure's law holds {', '.join(runs)}")
        for k, v in runs.items():
            if k not in law:
                raise ValueError(f"law lacks {k!r}: the {name} structure's law holds {', '.join(runs)}")
            _agree(f"law.{k}", _numbers(f"law.{k}", law[k]), f"the law of fields ({k})", np.asarray(v, float))


def _reference_from(report: dict, model: jf.Model) -> jf.Reference:
    if not isinstance(report, dict):
        raise ValueError(f"reference must be a JSON object, got {_show(report)} ({_kind_of(report)})")
    kind = _req(report, "kind", "reference")
    dtype = jnp.result_type(model.A)

    def num(key: str, section: dict = report, where: str = "reference") -> Any:
        return _numbers(f"{where}.{key}", _req(section, key, where))

    if kind not in ("step", "quintic", "zv", "zvd"):
        raise ValueError(f"reference.kind must be one of 'step', 'quintic', 'zv' or 'zvd', got {_show(kind)}")
    y = jnp.asarray(num("y_final_m"), dtype=dtype)
    if kind == "step":
        return jf.Setpoint(y)
    start = num("y_start_m")
    t0 = _scalar("reference.t0_s", _req(report, "t0_s", "reference"))
    duration = _scalar("reference.duration_s", _req(report, "duration_s", "reference"))
    base = jf.QuinticSlew.create(y, duration, start=start, t0=t0)
    if kind == "quintic":
        return base
    sh = _section(report, "shaper", "reference")
    omega, xi = (_scalar(f"reference.shaper.{k}", _req(sh, k, "reference.shaper")) for k in ("omega_rad_s", "xi"))
    return jf.ShapedSlew.create(base, omega, xi, kind=kind)


@dataclasses.dataclass(frozen=True)
class LoadedController:
    """What ``read_controller`` returns: the controller, its reference, the nominal model, the
    rig it was built from (``None`` in a file written without one: the default preset) and
    the run settings of the file (``dt``, ``t_final``, ``u_limit_V``, ``saturate``)."""

    controller: Any
    reference: jf.Reference
    model: jf.Model
    structure: str
    dt: float
    t_final: float
    u_limit_V: tuple[float, ...]
    saturate: bool
    record: dict
    rig: jf.Rig | None = None
    implementation: Any = dataclasses.field(default_factory=jf.Continuous)
    truth_modes: int = 2
    motor: Any = None

    @property
    def sampled(self) -> bool:
        return isinstance(self.implementation, jf.Sampled)

    def truth(self) -> jf.Model:
        """The plant the file's controller is judged on: its truth model (the rig's, or the default preset's,
        with ``truth_modes`` modes), or the nominal model."""
        return self.truth_with(self.truth_modes)

    def truth_with(self, n_modes: int) -> jf.Model:
        """The file's truth plant with ``n_modes`` modes (its motor electrics, if any, included)."""
        if n_modes == self.model.n_modes and self.motor is None:
            return self.model
        params = jf.LinkParams.paper() if self.rig is None else self.rig.params
        n_el = int(self.model.nodal.shape[0]) // 2 - 1
        cross = True if self.rig is None else self.rig.pzt_cross_stiffness
        plant = jf.truth_model(params, n_modes, max(n_el, jf.plant.min_elements(n_modes)), pzt_cross_stiffness=cross)
        return plant if self.motor is None else jf.with_motor(plant, self.motor)


def read_controller(path: str | pathlib.Path) -> LoadedController:
    """Read a ``controller.json`` back into the jaxflex controller it was written from: the one set of checks
    of a controller file, shared by every command that reads one (``simulate``, ``montecarlo --controller``,
    ``validate``).

    Raises ``ValueError`` naming the file and the entry for a file that is missing, not a regular file, too
    large (``jf.io.MAX_INPUT_BYTES``), not JSON (nested too deep, a key named twice: ``jf.io.parse_json``), of
    another format, or whose fields do not fit the structure; for a key missing or unknown (every section,
    ``SECTIONS``, is required: a misspelt or left-out key never falls back to a default); for a number that is
    not a finite JSON number (a string, a boolean, NaN) or out of range (``dt``, ``t_final``, ``u_limit_V``:
    exactly one per input); for ``switching`` other than one of ``jf.SWITCHING`` (null for the LQR); for
    ``model.arrays`` that are not the model of ``plant`` (null: the default preset) to ``PLANT_RTOL``, since
    ``simulate`` runs the arrays and ``montecarlo`` samples around the plant; and for any other entry that
    disagrees with what jaxflex computes from the rest of the file (``gains`` and ``law`` with ``fields``, ω and
    ``phi_tip`` with the arrays, the sensors' C_y, the shaper's impulses, ...) by more than ``AGREE_RTOL``.
    """
    if not str(path):  # (pathlib.Path("") is the current folder)
        raise ValueError("--controller is empty: give a controller.json")
    path = pathlib.Path(path)
    label = f"--controller {path}"
    data = jf.io.read_bytes(path, label)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{label}: not UTF-8 text (byte {exc.start}): give a controller.json") from None
    record = jf.io.parse_json(text, label)
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        got = record.get("format") if isinstance(record, dict) else type(record).__name__
        raise ValueError(f"{label}: expected format {FORMAT!r}, got {got!r}")
    try:
        loaded = _load(record)
        _check_record(record, loaded)
    except KeyError as exc:  # (every key is looked up with _req: a slip of ours still names the key)
        raise ValueError(f"{label}: missing key {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{label}: {exc}") from None
    return loaded


def _load(record: dict) -> LoadedController:
    unknown = [k for k in record if k not in SECTIONS]
    if unknown:
        raise ValueError(
            f"unknown key {unknown[0]!r} (a controller.json holds {', '.join(SECTIONS)}): remove it or correct its "
            "spelling"
        )
    missing = [k for k in SECTIONS if k not in record]
    if missing:
        raise ValueError(f"controller.json lacks key {missing[0]!r} (it holds {', '.join(SECTIONS)})")
    name = record["structure"]
    if not isinstance(name, str) or name not in STRUCTURES:
        raise ValueError(f"structure must be one of {STRUCTURES}, got {_show(name)}")
    model = _model_of(record)
    dt, t_final, u_limit, saturate = _run_settings(record, model)
    switching = record["switching"]
    if name == "lqr":
        if switching is not None:
            raise ValueError(f"switching must be null for the lqr structure (it has none), got {_show(switching)}")
        switching = "tanh"  # (build_structure's argument, unused by the LQR)
    elif not isinstance(switching, str) or switching not in jf.SWITCHING:
        raise ValueError(
            f"switching must be one of {', '.join(map(repr, jf.SWITCHING))} for the {name} structure, got "
            f"{_show(switching)} ({_kind_of(switching)})"
        )
    implementation, truth_spec = implementation_from(record, model)
    truth_modes, motor = truth_spec if isinstance(truth_spec, tuple) else (truth_spec, None)
    if isinstance(implementation, jf.Sampled):
        implementation.substeps(dt)
    template = build_structure(name, model, None, switching, dt=dt, implementation=implementation)
    template = _estimator_as_recorded(template, record, model, implementation)
    fields = _section(record, "fields")
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    new = []
    for p, leaf in leaves:
        key = _key(p)
        if key not in fields:
            raise ValueError(f"fields lacks {key!r}, which the {name} controller in this loop holds")
        value = jnp.asarray(_numbers(f"fields.{key}", fields[key]), dtype=leaf.dtype)
        if value.shape != leaf.shape:
            raise ValueError(f"fields.{key} must have shape {leaf.shape}, got {value.shape}")
        new.append(value)
    controller = jax.tree_util.tree_unflatten(treedef, new)
    controller.validate(model)
    if isinstance(controller, jf.OutputFeedback):
        try:
            controller.check_loop(implementation)
        except ValueError as exc:
            raise ValueError(f"fields and implementation disagree: {exc}") from None
    _check_sections(record, controller, model, name)
    reference = _reference_from(record["reference"], model)
    reference.validate(model.n_outputs)
    return LoadedController(
        controller=controller,
        reference=reference,
        model=model,
        structure=name,
        dt=dt,
        t_final=t_final,
        u_limit_V=u_limit,
        saturate=saturate,
        record=record,
        rig=None if record["plant"] is None else jf.Rig.from_table(record["plant"]),
        implementation=implementation,
        truth_modes=truth_modes,
        motor=motor,
    )


def _count(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer from {lo} to {hi}, got {_show(value)} ({_kind_of(value)})")
    return value


def _model_of(record: dict) -> jf.Model:
    """The nominal model of ``model.arrays``, checked to be the model of ``plant`` (null: the default preset)."""
    from jaxflex.plant._model import MAX_ELEMENTS
    from jaxflex.plant._rig import MODES_RANGE

    section = _section(record, "model")
    n_modes = _count("model.n_modes", _req(section, "n_modes", "model"), *MODES_RANGE)
    n_elements = _count("model.n_elements", _req(section, "n_elements", "model"), max(4, 2 * n_modes), MAX_ELEMENTS)
    arrays = _section(section, "arrays", "model")
    unknown = [k for k in arrays if k not in _MODEL_FIELDS]
    if unknown:
        raise ValueError(
            f"unknown key model.arrays.{unknown[0]} (model.arrays holds {', '.join(_MODEL_FIELDS)}): remove it or "
            "correct its spelling"
        )
    missing = [n for n in _MODEL_FIELDS if n not in arrays]
    if missing:
        raise ValueError(f"model.arrays lacks {', '.join(missing)}")
    given = {n: _numbers(f"model.arrays.{n}", arrays[n]) for n in _MODEL_FIELDS}
    plant = record["plant"]
    if plant is None:  # a file written without a rig: the default preset, which montecarlo samples around
        rig, source = jf.Rig.paper(n_modes, n_elements), "the default preset (plant is null)"
    else:
        rig, source = jf.Rig.from_table(plant), "the plant table"
        for key, value, own in (("n_modes", n_modes, rig.n_modes), ("n_elements", n_elements, rig.n_elements)):
            if value != own:
                raise ValueError(f"model.{key} is {value}, plant.{key} is {own}: the model must be the plant's")
    _check_model_of_plant(given, rig, source)
    dtype = jnp.result_type(float)
    return jf.Model(**{n: jnp.asarray(given[n], dtype=dtype) for n in _MODEL_FIELDS})


#: What each entry that jaxflex computes from the rest of the file is computed from (the first prefix that fits).
_SOURCES = (
    ("phi_tip", "model.arrays.phi_tip"),
    ("model.omega_rad_s", "model.arrays.omega"),
    ("state_order", "the model's modes"),
    ("law", "fields, which jaxflex runs"),
    ("gains", "fields.gains, which jaxflex runs"),
    ("switching", "the structure"),
    ("reference.shaper", "reference.shaper.omega_rad_s and xi"),
    ("reference.base", "reference.kind"),
    ("implementation.sensors.C_y", "the sensors of implementation.sensors on model.arrays"),
    ("implementation.sensors.measurements", "implementation.sensors"),
    ("implementation.estimator", "fields.estimator, which jaxflex runs"),
    ("implementation.initial_commands_V", "implementation.delay_samples and the inputs"),
)


def _source(where: str) -> str:
    for prefix, source in _SOURCES:
        if where == prefix or where.startswith((prefix + ".", prefix + "[")):
            return source
    return "the rest of the file"


def _check_record(record: dict, loaded: LoadedController) -> None:
    """Refuse any entry of ``record`` that is not what jaxflex writes for the controller it has read from it:
    an unknown or missing key at any depth, and every value (``plant`` apart: ``Rig.from_table`` checks it)."""
    expected = _document(
        loaded.model,
        loaded.controller,
        loaded.reference,
        limits=list(loaded.u_limit_V),
        dt=loaded.dt,
        t_final=loaded.t_final,
        saturate=loaded.saturate,
        implementation=_implementation_section(
            loaded.implementation, loaded.model, loaded.controller, loaded.truth_modes, loaded.motor
        ),
        rig=None,
    )
    _compare(record, expected, "")


def _compare(given: Any, expected: Any, where: str) -> None:
    name = where or "controller.json"
    if isinstance(expected, dict):
        if not isinstance(given, dict):
            raise ValueError(f"{name} must be a JSON object, got {_show(given)} ({_kind_of(given)})")
        unknown = [k for k in given if k not in expected]
        if unknown:
            raise ValueError(
                f"unknown key {_at(where, unknown[0])} ({name} holds {', '.join(expected)} here): remove it or "
                "correct its spelling"
            )
        for key, value in expected.items():
            sub = _at(where, key)
            if sub == "plant" or (sub in ("gains", "law") and given.get(key, 0) is None):  # (null: not written)
                continue
            _compare(_req(given, key, where), value, sub)
        return
    numeric = isinstance(expected, (int, float)) and not isinstance(expected, bool)
    if isinstance(expected, list):
        flat = np.asarray(expected, dtype=object).ravel().tolist() if expected else []
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in flat)
    if isinstance(expected, int) and numeric:  # (a count: exactly)
        if isinstance(given, bool) or not isinstance(given, int) or given != expected:
            raise ValueError(f"{name} must be {expected} (from {_source(where)}), got {_show(given)}")
        return
    if not numeric:  # strings, booleans, null and lists of strings: exactly
        if type(given) is not type(expected) or given != expected:
            raise ValueError(f"{name} must be {_show(expected)} (from {_source(where)}), got {_show(given)}")
        return
    g, e = _numbers(name, given), np.asarray(expected, dtype=float)
    if g.shape != e.shape:
        raise ValueError(f"{name} has shape {g.shape}; from {_source(where)} it has {e.shape}: they must agree")
    scale = np.maximum(np.abs(g), np.abs(e))
    bad = np.abs(g - e) > AGREE_RTOL * scale + 1e-15 * np.max(np.abs(e), initial=0.0)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        gv, ev = float(g[idx]), float(e[idx])
        raise ValueError(
            f"{name}{''.join(f'[{i}]' for i in idx)} = {gv!r} disagrees with {ev!r}, what jaxflex computes from "
            f"{_source(where)} (relative difference {abs(gv - ev) / max(abs(gv), abs(ev)):.3g}, more than "
            f"{AGREE_RTOL:g}): make the two agree"
        )


def simulate_loaded(loaded: LoadedController, *, plant: jf.Model | None = None) -> jf.Trajectory:
    """The response of a read-back controller at its own dt, horizon, limits and implementation (a
    sampled controller on its truth plant unless ``plant`` is given)."""
    limits = jnp.asarray(loaded.u_limit_V, dtype=jnp.result_type(loaded.model.A))
    return jf.simulate(
        (loaded.truth() if loaded.sampled else loaded.model) if plant is None else plant,
        loaded.controller,
        loaded.reference,
        t_final=loaded.t_final,
        dt=loaded.dt,
        u_limit=limits if loaded.saturate else None,
        implementation=loaded.implementation,
    )


def _run_simulate(args: Any) -> int:
    from .report import closed_loop_bode, plot_trajectory

    cfg = None
    if args.config is not None:
        from .config import load_config

        cfg = load_config(args.config)
    loaded = read_controller(args.controller)
    out = pathlib.Path(args.out)
    plant, on = None, "its nominal plant"
    if cfg is not None:
        from .config import config_model, note_unused_sections

        note_unused_sections(cfg, "simulate", args.config)
        plant = config_model(cfg)
        if plant.n_modes != loaded.model.n_modes or plant.n_inputs != loaded.model.n_inputs:
            raise ValueError(
                f"--config {args.config}: its rig has {plant.n_modes} modes and {plant.n_inputs - 1} patches, the "
                f"controller of {args.controller} was built for {loaded.model.n_modes} and {loaded.model.n_inputs - 1}"
            )
        on = f"the rig of {args.config}"
        if loaded.sampled and (loaded.truth_modes > plant.n_modes or loaded.motor is not None):
            rig = cfg["rig"]
            plant = dataclasses.replace(loaded, rig=rig).truth()
            on += f" as a truth plant of {loaded.truth_modes} modes"
    elif loaded.sampled and loaded.truth_modes > loaded.model.n_modes:
        on = f"its truth plant of {loaded.truth_modes} modes"
    if args.t_final is not None:
        longest = memory.longest_horizon(loaded.dt)
        ratio = args.t_final / loaded.dt
        # (inf and nan fail the first test, before round(), which takes neither.)
        if not (0 < args.t_final <= longest and abs(ratio - round(ratio)) <= 1e-9 * ratio):
            raise ValueError(
                f"--t-final must be > 0, at most {longest:.10g} s (the longest horizon accepted) and a multiple of "
                f"dt = {loaded.dt:g} s, got {args.t_final!r}"
            )
        loaded = dataclasses.replace(loaded, t_final=float(args.t_final))
    try:  # (montecarlo --controller refuses it too: problem.reference)
        jf.references.check_horizon(loaded.reference, loaded.t_final)
    except ValueError as exc:
        horizon = "--t-final" if args.t_final is not None else f"t_final of {args.controller}"
        raise ValueError(f"reference of {args.controller} ({horizon} = {loaded.t_final:g} s): {exc}") from None
    impl = loaded.implementation
    loop = (
        f"sampled every {impl.period * 1e3:g} ms with {impl.delay} sample(s) of delay"
        if loaded.sampled
        else "continuous (the idealised loop)"
    )
    print(
        f"jaxflex simulate: {loaded.structure} controller from {args.controller}, {loaded.record['reference']['kind']} "
        f"reference, horizon {loaded.t_final:g} s, dt {loaded.dt:g} s, {loop}, on {on}"
    )
    memory.check_simulate(loaded, "--t-final" if args.t_final is not None else f"the horizon of {args.controller}")
    traj = simulate_loaded(loaded, plant=plant)
    spec = jf.Spec().resolved(np.asarray(loaded.u_limit_V), loaded.t_final)
    m = jax.device_get(jf.trajectory_metrics(traj, spec.settle_tol, tip_tol_m=spec.recorder_tip_tol_m))
    slew_t = float(m.slew_time_s)
    summary = {
        "controller": str(args.controller),
        "structure": loaded.structure,
        "loop": loop,
        "plant": on,
        "dt": loaded.dt,
        "t_final": loaded.t_final,
        "u_limit_V": list(loaded.u_limit_V),
        "slew_time_s": slew_t if np.isfinite(slew_t) else None,
        "peak_voltage_V": np.asarray(m.peak_voltage_V, float).tolist(),
        "max_tip_m": float(m.max_tip_m),
        "final_error_m": np.asarray(m.final_error_m, float).tolist(),
        "within_limits": bool(np.all(np.asarray(m.peak_voltage_V) <= np.asarray(loaded.u_limit_V))),
        "passed": bool(spec.passed(m, loaded.t_final)),
        "spec": spec.to_dict(),
    }
    t = np.asarray(traj.t)
    cols = {"t_s": t, "theta_rad": np.asarray(traj.x[:, 0]), "tip_m": np.asarray(jf.tip_deflection(traj))}
    for i in range(traj.u.shape[1]):
        cols["u_motor_V" if i == 0 else f"u_pzt{i}_V"] = np.asarray(traj.u[:, i])
    with jf.io.atomic_open(out / "trajectory.npz", "wb") as fh:
        np.savez(fh, t=t, x=np.asarray(traj.x), y=np.asarray(traj.y), r=np.asarray(traj.r), u=np.asarray(traj.u))
    plant = loaded.model if plant is None else plant
    plot_trajectory({loaded.structure: traj}, out / "response.png", loaded.u_limit_V, float(plant.length))
    # (of the continuous law on the design model: the sampled loop's margins are jaxflex validate's)
    bode_plant = jf.truncate(plant, loaded.model.n_modes) if plant.n_modes > loaded.model.n_modes else plant
    closed = closed_loop_bode({loaded.structure: law_of(loaded.controller)}, bode_plant, out / "closed_loop_bode.png")
    summary["closed_loop"] = closed
    jf.io.atomic_write_json(out / "summary.json", summary)
    done = "not done" if summary["slew_time_s"] is None else f"{summary['slew_time_s']:.3f} s"
    print(
        f"slew time {done}, peak |u| {np.round(summary['peak_voltage_V'], 2).tolist()} V, "
        f"peak |tip| {summary['max_tip_m'] * 1e3:.3g} mm, {'passes' if summary['passed'] else 'FAILS'} the spec"
    )
    print(f"wrote {out}/summary.json, trajectory.npz, response.png, closed_loop_bode.png")
    return 0


def register(subparsers) -> None:
    """Add the ``simulate`` subcommand."""
    p = subparsers.add_parser("simulate", help="re-run a controller.json (from jaxflex tune) and plot its response")
    p.add_argument("--controller", required=True, help="controller.json written by jaxflex tune or compare")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--t-final", type=float, help="horizon [s] (default: the file's)")
    p.add_argument(
        "--config", help="TOML file whose [plant] is the plant to run the controller on (default: its nominal plant)"
    )
    p.set_defaults(func=_run_simulate)
