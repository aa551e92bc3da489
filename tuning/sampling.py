"""Uncertainty of the manipulator: a distribution over ``LinkParams`` and operating conditions.

A Monte Carlo study (``tuning.monte_carlo``) asks how a controller designed on the nominal
model behaves on plants that differ from it. ``Uncertainty`` describes how they differ:

* a relative spread per physical field of ``LinkParams``: each sampled value is
  ``nominal * (1 + spread * z)`` with z ~ U(-1, 1) (``kind="uniform"``, the default: "±5 %"
  means a half-width of 5 %) or z ~ N(0, 1) truncated to [-3, 3] (``kind="normal"``: the
  spread is the standard deviation);
* an absolute shift of every PZT patch along the beam (``patch_shift_m``, r_s and r_e move
  together, so the patch length is kept);
* an initial tip deflection in the first mode (``tip_deflection_m``), a constant disturbance
  torque on the joint (``disturbance_torque_Nm``) and white sensor noise on the measured
  state (``noise_std``), all off by default.

Every sample i is drawn from ``fold_in(key, i)`` alone, so sample i is the same whatever the
number of samples drawn, the batch size or the number of devices (the first 100 samples of
a 4096-sample study are the 100-sample study).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

#: Default relative spreads (half-widths for ``kind="uniform"``), per ``LinkParams`` field.
DEFAULT_RELATIVE: Mapping[str, float] = {
    "E": 0.05,  # Young's modulus of the aluminium beam
    "rho": 0.05,  # its density
    "J_m": 0.10,  # motor-fixture inertia
    "B_m": 0.20,  # viscous friction: poorly known, temperature dependent
    "k_m": 0.05,  # motor constant
    "xi": 0.50,  # modal damping ratios: rarely known better than a factor of two
    "d31": 0.10,  # PZT charge constant (datasheet tolerance, ageing)
    "E_c": 0.05,  # PZT Young's modulus
}
#: Default absolute shift of every PZT patch along the beam [m] (±1 mm bonding tolerance).
DEFAULT_PATCH_SHIFT_M = 1e-3
#: Fields of ``DEFAULT_RELATIVE`` that the ``"structural"`` preset keeps: the link's
#: structure, its damping and the motor-side inertia and friction. Its actuator constants
#: (k_m, d31, E_c) and the patch positions count as calibrated.
STRUCTURAL_FIELDS = ("E", "rho", "J_m", "B_m", "xi")
#: Named distributions (``Uncertainty.preset``).
PRESETS = ("default", "structural", "none")

KINDS = ("uniform", "normal")
_FIELDS = tuple(f.name for f in dataclasses.fields(jf.LinkParams))
# Fields that cannot be given a relative spread: the face sign is discrete, the patch
# positions move through ``patch_shift_m``.
_NOT_RELATIVE = ("sgn_zc", "r_s", "r_e")
_RELATIVE_FIELDS = tuple(f for f in _FIELDS if f not in _NOT_RELATIVE)
_TRUNCATION = 3.0  # the normal kind is truncated at +-3 standard deviations


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """How the real plant and its operating conditions differ from the nominal model.

    Attributes:
        relative: relative spread per ``LinkParams`` field [-] (``DEFAULT_RELATIVE``:
            E, rho ±5 %, J_m ±10 %, B_m ±20 %, k_m ±5 %, xi ±50 %, d31 ±10 %, E_c ±5 %).
            Fields not named keep their nominal value. Vector fields (one entry per mode or
            patch) get an independent draw per entry.
        patch_shift_m: spread of the position of each PZT patch along the beam [m] (1e-3).
        kind: ``"uniform"`` (spread = half-width) or ``"normal"`` (spread = standard
            deviation, truncated at ±3 sigma).
        tip_deflection_m: spread of an initial tip deflection in the first mode [m] (0: the
            link starts at rest and straight).
        disturbance_torque_Nm: spread of a constant disturbance torque on the joint [N m]
            (0: none).
        noise_std: standard deviation of white sensor noise on each measured state
            [theta (rad), a_i (m), theta' (rad/s), a_i' (m/s)], a scalar or one value per
            state; ``None`` or 0: noiseless. A new value is drawn every integration step and
            held over it (zero-order hold of the measurement).
    """

    relative: Mapping[str, float] = dataclasses.field(default_factory=lambda: dict(DEFAULT_RELATIVE))
    patch_shift_m: float = DEFAULT_PATCH_SHIFT_M
    kind: str = "uniform"
    tip_deflection_m: float = 0.0
    disturbance_torque_Nm: float = 0.0
    noise_std: float | Sequence[float] | None = None

    @classmethod
    def none(cls) -> Uncertainty:
        """No uncertainty at all: every sample is the nominal plant."""
        return cls(relative={}, patch_shift_m=0.0)

    @classmethod
    def preset(
        cls,
        name: str = "default",
        *,
        scale: float = 1.0,
        spreads: Mapping[str, float] | None = None,
        patch_shift_m: float | None = None,
        **kwargs: Any,
    ) -> Uncertainty:
        """A named distribution, optionally rescaled and with some spreads overridden.

        Args:
            name: ``"default"`` (``DEFAULT_RELATIVE`` and ±1 mm patch shift),
                ``"structural"`` (only ``STRUCTURAL_FIELDS``: E, rho, J_m, B_m, xi at their
                default spreads; k_m, d31, E_c and the patch positions calibrated) or
                ``"none"``.
            scale: factor on every spread of the preset, the patch shift included.
            spreads: field -> relative spread, applied after ``scale`` (0 removes a field).
            patch_shift_m: the patch-position spread [m], applied after ``scale``.
            **kwargs: the other ``Uncertainty`` fields (kind, tip_deflection_m, ...).
        """
        if name not in PRESETS:
            raise ValueError(f"uncertainty preset must be one of {PRESETS}, got {name!r}")
        number = (int, float, np.floating, np.integer)
        if isinstance(scale, bool) or not (isinstance(scale, number) and math.isfinite(scale) and scale >= 0):
            raise ValueError(f"uncertainty scale must be a finite number >= 0, got {scale!r}")
        # Every named field is checked, a zero spread too (a typo must not pass as "off").
        cls(relative=dict(spreads or {}), patch_shift_m=0.0).validate()
        if name == "default":
            relative, shift = dict(DEFAULT_RELATIVE), DEFAULT_PATCH_SHIFT_M
        elif name == "structural":
            relative, shift = {k: DEFAULT_RELATIVE[k] for k in STRUCTURAL_FIELDS}, 0.0
        else:
            relative, shift = {}, 0.0
        relative = {k: v * scale for k, v in relative.items()}
        relative.update(dict(spreads or {}))
        relative = {k: v for k, v in relative.items() if v != 0}
        shift = shift * scale if patch_shift_m is None else patch_shift_m
        out = cls(relative=relative, patch_shift_m=shift, **kwargs)
        try:
            out.validate()
        except ValueError as exc:
            if scale == 1.0:
                raise
            raise ValueError(f"{exc} (after scaling the {name!r} preset by scale = {scale:g})") from None
        return out

    def validate(self, n_states: int | None = None) -> None:
        """Raise ``ValueError`` naming a bad field, its value and the valid range."""
        if self.kind not in KINDS:
            raise ValueError(f"Uncertainty.kind must be one of {KINDS}, got {self.kind!r}")
        bound = 1.0 / _TRUNCATION if self.kind == "normal" else 1.0
        for name, spread in self.relative.items():
            if name not in _FIELDS or name in _NOT_RELATIVE:
                valid = list(_RELATIVE_FIELDS)
                hint = " (patch positions move through patch_shift_m)" if name in ("r_s", "r_e") else ""
                raise ValueError(f"Uncertainty.relative: unknown or fixed field {name!r}{hint}; valid: {valid}")
            if not isinstance(spread, (int, float, np.floating, np.integer)) or not math.isfinite(spread):
                raise ValueError(f"Uncertainty.relative[{name!r}] must be a finite number, got {spread!r}")
            if not 0.0 <= spread < bound:
                extra = " (the normal kind is truncated at 3 sigma, so 3*spread must stay below 1)"
                raise ValueError(
                    f"Uncertainty.relative[{name!r}] = {spread:g} must lie in [0, {bound:g}) for kind "
                    f"{self.kind!r}{extra if self.kind == 'normal' else ''}, so that every sample stays positive"
                )
        for name in ("patch_shift_m", "tip_deflection_m", "disturbance_torque_Nm"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"Uncertainty.{name} must be a finite number >= 0, got {value!r}")
        if self.noise_std is not None:
            std = np.asarray(self.noise_std, dtype=float)
            if std.ndim > 1 or not np.all(np.isfinite(std)) or np.any(std < 0):
                raise ValueError(f"Uncertainty.noise_std must be finite and >= 0 per state, got {self.noise_std!r}")
            if n_states is not None and std.ndim == 1 and std.shape != (n_states,):
                raise ValueError(
                    f"Uncertainty.noise_std must be a scalar or hold one value per state ({n_states}), "
                    f"got shape {std.shape}"
                )

    def noise_vector(self, n_states: int) -> np.ndarray | None:
        """Per-state noise standard deviation, shape (n_states,), or ``None`` when noiseless."""
        if self.noise_std is None:
            return None
        std = np.broadcast_to(np.asarray(self.noise_std, dtype=float), (n_states,))
        return None if not np.any(std > 0) else np.array(std)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly description (for summaries)."""
        noise = self.noise_std
        return {
            "kind": self.kind,
            "relative": dict(self.relative),
            "patch_shift_m": self.patch_shift_m,
            "tip_deflection_m": self.tip_deflection_m,
            "disturbance_torque_Nm": self.disturbance_torque_Nm,
            "noise_std": None if noise is None else np.asarray(noise, dtype=float).tolist(),
        }


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Samples:
    """A batch of sampled plants and conditions; every field has the sample axis first.

    Attributes:
        params: the sampled ``LinkParams`` (batch of n).
        deviation: relative deviation from the nominal value per varied field [-], and the
            patch shift [m] under ``"patch_shift"``: the numbers to plot metrics against.
        tip_deflection: initial tip deflection in the first mode [m], shape (n,).
        disturbance_torque: constant disturbance torque on the joint [N m], shape (n,).
        noise_key: raw key data (uint32) of each sample's sensor-noise stream, shape (n, 2).
        index: the sample numbers i (the key of sample i is ``fold_in(key, i)``), shape (n,).
    """

    params: jf.LinkParams
    deviation: dict[str, jax.Array]
    tip_deflection: jax.Array
    disturbance_torque: jax.Array
    noise_key: jax.Array
    index: jax.Array

    def __len__(self) -> int:
        return int(np.shape(self.index)[0])

    def take(self, idx: Any) -> Samples:
        """The samples at positions ``idx`` (an index array or a slice)."""
        return jax.tree_util.tree_map(lambda a: a[idx], self)


def parse_spread(text: str) -> tuple[str, float]:
    """``"NAME=VALUE"`` (a ``LinkParams`` field and its relative spread) -> (name, value)."""
    name, sep, value = text.partition("=")
    name = name.strip()
    try:
        number = float(value) if sep else None
    except ValueError:
        number = None
    if not name or number is None:
        raise ValueError(f"--spread expects NAME=VALUE (e.g. d31=0.05), got {text!r}")
    return name, number


def _draw(key: jax.Array, kind: str, shape: tuple[int, ...], dtype: Any) -> jax.Array:
    """z ~ U(-1, 1) or N(0, 1) truncated to [-3, 3]."""
    if kind == "uniform":
        return jax.random.uniform(key, shape, dtype, minval=-1.0, maxval=1.0)
    return jax.random.truncated_normal(key, -_TRUNCATION, _TRUNCATION, shape, dtype)


def _sample_one(key, index, nominal, relative, patch_shift, tip, torque, *, kind):
    """Sample ``index`` of the stream of ``key``. ``relative`` holds a spread for every field of
    ``_RELATIVE_FIELDS`` (0 where the field is not varied: its value is then the nominal one
    exactly, x (1 + 0 z) = x) and ``patch_shift`` is 0 where the patches stay; the spreads are
    arguments, not constants, so that every distribution of one ``kind`` shares one compiled
    program (a screen of ten sources compiled ten, ~0.8 s each on a 2-core CPU)."""
    k = jax.random.fold_in(key, index)
    k_fields, k_patch, k_tip, k_torque, k_noise = jax.random.split(k, 5)
    dtype = jnp.result_type(nominal.rho)
    changes, deviation = {}, {}
    for j, name in enumerate(_FIELDS):  # a fixed key per field: adding a field moves no other draw
        if name not in relative:
            continue
        value = getattr(nominal, name)
        z = _draw(jax.random.fold_in(k_fields, j), kind, jnp.shape(value), dtype)
        deviation[name] = relative[name] * z
        changes[name] = value * (1.0 + deviation[name])
    shift = patch_shift * _draw(k_patch, kind, jnp.shape(nominal.r_s), dtype)
    changes["r_s"] = nominal.r_s + shift
    changes["r_e"] = nominal.r_e + shift
    deviation["patch_shift"] = shift
    params = dataclasses.replace(nominal, **changes)
    tip_deflection = tip * _draw(k_tip, kind, (), dtype)
    disturbance = torque * _draw(k_torque, kind, (), dtype)
    return params, deviation, tip_deflection, disturbance, jax.random.key_data(k_noise)


@functools.lru_cache(maxsize=len(KINDS))
def _sampler(kind: str):
    one = functools.partial(_sample_one, kind=kind)
    return jax.jit(jax.vmap(one, in_axes=(None, 0, None, None, None, None, None)))


def sample(
    key: jax.Array,
    n: int,
    uncertainty: Uncertainty | None = None,
    nominal: jf.LinkParams | None = None,
    *,
    start: int = 0,
) -> Samples:
    """Draw ``n`` plants (and conditions) from ``uncertainty`` around ``nominal``.

    Args:
        key: a JAX PRNG key (``jax.random.key(seed)``); the whole study follows from it.
        n: number of samples (>= 1).
        uncertainty: the distribution (default ``Uncertainty()``: the documented defaults).
        nominal: the nominal parameters (default ``jaxflex.LinkParams.paper()``).
        start: number of the first sample: ``sample(key, n, start=s)`` gives samples
            s, ..., s + n - 1 of the same stream.

    Returns:
        ``Samples``. The sampled parameters are validated (``LinkParams.validate``): a spread
        that pushes a patch off the beam raises ``ValueError`` before any simulation.

    Example:
        >>> s = sample(jax.random.key(0), 4096)
        >>> s.params.E.shape  # (4096,)
    """
    uncertainty = Uncertainty() if uncertainty is None else uncertainty
    nominal = jf.LinkParams.paper() if nominal is None else nominal
    if isinstance(key, (bool, int, float, np.number)) or not hasattr(key, "dtype"):
        hint = f": for seed {key!r}, pass jax.random.key({key!r})" if isinstance(key, (int, np.integer)) else ""
        raise TypeError(f"key must be a JAX PRNG key, jax.random.key(seed), got {key!r} ({type(key).__name__}){hint}")
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"the number of samples n must be a positive integer, got {n!r}")
    if not isinstance(start, (int, np.integer)) or start < 0:
        raise ValueError(f"start must be an integer >= 0, got {start!r}")
    uncertainty.validate()
    nominal.validate()
    varied = {name: float(v) for name, v in uncertainty.relative.items() if v > 0}
    index = jnp.arange(start, start + n)
    params, deviation, tip, torque, noise_key = _sampler(uncertainty.kind)(
        key,
        index,
        nominal,
        {name: varied.get(name, 0.0) for name in _RELATIVE_FIELDS},
        float(uncertainty.patch_shift_m),
        float(uncertainty.tip_deflection_m),
        float(uncertainty.disturbance_torque_Nm),
    )
    # The deviations of what varies (a field with a spread, the patches if they shift).
    shifted = uncertainty.patch_shift_m > 0
    deviation = {k: v for k, v in deviation.items() if k in varied or (k == "patch_shift" and shifted)}
    try:
        params.validate()
    except ValueError as exc:
        raise ValueError(f"a sampled parameter set is not physical ({exc}); reduce the spread") from None
    return Samples(params, deviation, tip, torque, noise_key, index)
