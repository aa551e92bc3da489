"""A rig: the physical parameters and the discretisation of one manipulator, read from and
written to the ``[plant]`` table of a TOML file (README, "Modelling your own rig").

``Rig(params, n_elements, pzt_cross_stiffness)`` is everything ``build_model`` needs. In a
TOML file it is one table::

    [plant]
    n_modes = 2              # flexible modes kept [-]
    n_elements = 40          # Hermite beam elements [-]
    L = 0.6                  # beam length [m]
    r_s = [0.02, 0.09]       # patch starts [m], one per patch
    ...

Every ``LinkParams`` field has its own key, in SI units. Keys left out keep the default
preset's values (``LinkParams.paper(n_modes)``); a per-patch or per-mode field may be one
number for all. An unknown key, a wrong type or a non-physical value (a patch off the beam
or overlapping another on the same face, a size <= 0, ...) raises ``ValueError`` naming the
key, before anything is computed.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import tomllib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import io
from .._validation import check_bool
from ._model import MAX_ELEMENTS, build_model, check_sizes
from ._params import LinkParams

#: Flexible modes a model can keep.
MODES_RANGE = (1, 4)

# Every [plant] key: (unit, description, kind) with kind "scalar", "mode" (one per mode) or
# "patch" (one per patch). The order is the file's.
_BEAM = {
    "rho": ("kg/m^3", "beam density", "scalar"),
    "L": ("m", "beam length", "scalar"),
    "E": ("Pa", "Young's modulus of the beam", "scalar"),
    "S": ("m^2", "cross-section area", "scalar"),
    "I": ("m^4", "second moment of area (t_b = sqrt(12 I / S) is derived)", "scalar"),
}
_HUB = {
    "J_m": ("kg m^2", "motor and hub fixture inertia", "scalar"),
    "B_m": ("N m s/rad", "viscous friction of the motor", "scalar"),
    "k_m": ("N m/V", "motor constant (torque per volt)", "scalar"),
}
_MODES = {"xi": ("-", "modal damping ratio, one per mode", "mode")}
_PATCHES = {
    "r_s": ("m", "start of each patch along the beam", "patch"),
    "r_e": ("m", "end of each patch along the beam", "patch"),
    "W_c": ("m", "patch width", "patch"),
    "t_c": ("m", "patch thickness", "patch"),
    "E_c": ("Pa", "Young's modulus of the ceramic", "patch"),
    "d31": ("m/V", "piezoelectric charge constant (C/N)", "patch"),
    "Xi_c": ("-", "shape function of the electrode", "patch"),
    "sgn_zc": ("-", "+1 on the positive-w face, -1 on the other", "patch"),
}
FIELDS: dict[str, tuple[str, str, str]] = {**_BEAM, **_HUB, **_MODES, **_PATCHES}
_SETTINGS = {
    "n_modes": f"flexible modes kept [-] ({MODES_RANGE[0]} to {MODES_RANGE[1]})",
    "n_elements": f"Hermite beam elements [-] (2 n_modes, at least 4, to {MAX_ELEMENTS})",
    "pzt_cross_stiffness": "full PZT stiffness matrix (false: its diagonal only, the paper's assumption)",
}
KEYS = (*_SETTINGS, *FIELDS)


def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{where} must be a number, got {v!r}")
    if not math.isfinite(v):
        raise ValueError(f"{where} must be finite, got {v!r}")
    return float(v)


def _integer(where: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{where} must be an integer, got {v!r}")
    if not lo <= v <= hi:
        raise ValueError(f"{where} = {v!r} is out of range [{lo}, {hi}]")
    return int(v)


def _values(where: str, v: Any, n: int | None, what: str) -> list[float]:
    """A list of ``n`` numbers (a single number is repeated); ``n=None``: any length >= 1."""
    if isinstance(v, list):
        if not v or (n is not None and len(v) != n):
            want = f"{n} values" if n is not None else "at least one value"
            raise ValueError(f"{where} must be a number or a list of {want} ({what}), got {v!r}")
        return [_number(f"{where}[{i}]", x) for i, x in enumerate(v)]
    x = _number(where, v)
    return [x] * (1 if n is None else n)


# The models built by Rig.model(), by rig (the few most recent): an FEM build costs about a second.
_MODELS: dict = {}
_MODELS_KEPT = 8


def _rig_key(rig: Any) -> tuple:
    leaves = [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(rig.params)]
    arrays = tuple((a.dtype.str, a.shape, a.tobytes()) for a in leaves)
    treedef = str(jax.tree_util.tree_structure(rig.params))
    return (arrays, treedef, rig.n_elements, rig.pzt_cross_stiffness, bool(jax.config.jax_enable_x64))


@dataclasses.dataclass(frozen=True)
class Rig:
    """One manipulator: its ``LinkParams`` and how its beam is discretised.

    Attributes:
        params: the physical parameters (SI units).
        n_elements: Hermite beam elements of the FEM model (default 40).
        pzt_cross_stiffness: keep the full PZT stiffness matrix (default ``True``; README,
            Model note 6).

    ``n_modes`` is the length of ``params.xi``. ``rig.model()`` is ``build_model(params,
    n_elements, n_modes, pzt_cross_stiffness=...)``.
    """

    params: LinkParams
    n_elements: int = 40
    pzt_cross_stiffness: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.params, LinkParams):
            raise TypeError(f"Rig.params must be a jaxflex.LinkParams, got {type(self.params).__name__}")
        check_sizes(self.n_elements, self.n_modes)
        check_bool("Rig.pzt_cross_stiffness", self.pzt_cross_stiffness)
        object.__setattr__(self, "n_elements", int(self.n_elements))
        object.__setattr__(self, "pzt_cross_stiffness", bool(self.pzt_cross_stiffness))

    @property
    def n_modes(self) -> int:
        return self.params.n_modes

    @property
    def n_patches(self) -> int:
        return self.params.n_patches

    @classmethod
    def paper(cls, n_modes: int = 2, n_elements: int = 40) -> Rig:
        """The default preset (``LinkParams.paper(n_modes)``), 40 elements."""
        return cls(LinkParams.paper(n_modes), n_elements)

    def model(self):
        """The modal model of the rig (``jaxflex.build_model``).

        Built once per rig and process: a ``Model`` is an immutable pytree, so the commands that
        each need the nominal model of one rig (a tune, its export, its check) share one build.
        """
        key = _rig_key(self)
        model = _MODELS.get(key)
        if model is None:
            cross = self.pzt_cross_stiffness
            model = build_model(self.params, self.n_elements, self.n_modes, pzt_cross_stiffness=cross)
            if len(_MODELS) >= _MODELS_KEPT:
                _MODELS.pop(next(iter(_MODELS)))
            _MODELS[key] = model
        return model

    # -- tables -------------------------------------------------------------------------------

    @classmethod
    def from_table(cls, table: Any, *, where: str = "plant") -> Rig:
        """A validated ``Rig`` from a ``[plant]`` table (a dict); keys left out keep the preset's.

        ``where`` prefixes the key in error messages (``plant.E must be > 0, got -1``).
        """
        if not isinstance(table, dict):
            raise ValueError(f"[{where}] must be a table, got {table!r}")
        unknown = [k for k in table if k not in KEYS]
        if unknown:
            raise ValueError(f"unknown key {where}.{unknown[0]} (known in [{where}]: {', '.join(KEYS)})")
        n_modes = table.get("n_modes")
        if n_modes is not None:
            n_modes = _integer(f"{where}.n_modes", n_modes, *MODES_RANGE)
        elif isinstance(table.get("xi"), list):
            n_modes = len(table["xi"])
            if not MODES_RANGE[0] <= n_modes <= MODES_RANGE[1]:
                lo, hi = MODES_RANGE
                raise ValueError(f"{where}.xi gives {n_modes} modes; a model keeps {lo} to {hi}")
        else:
            n_modes = 2
        base = LinkParams.paper(n_modes)
        # The patch count: from the first per-patch list given, else the preset's (one per mode).
        given = [(k, len(table[k])) for k in _PATCHES if isinstance(table.get(k), list)]
        n_patches = given[0][1] if given else base.n_patches
        if given and given[0][1] != base.n_patches:
            missing = [k for k in ("r_s", "r_e") if k not in table]
            if missing:
                raise ValueError(
                    f"{where}.{given[0][0]} lists {n_patches} patches; give {where}.{missing[0]} for them too "
                    f"(the preset has {base.n_patches})"
                )
        values: dict[str, Any] = {}
        for name, (_, _, kind) in FIELDS.items():
            key = f"{where}.{name}"
            if kind == "scalar":
                values[name] = _number(key, table[name]) if name in table else float(getattr(base, name))
                continue
            n = n_modes if kind == "mode" else n_patches
            if name in table:
                values[name] = _values(key, table[name], n, f"one per {kind}: {n}")
            else:
                default = np.asarray(getattr(base, name), float)
                if default.shape[-1] != n:  # a preset field for another patch count: only uniform ones carry over
                    if not np.all(default == default[0]):
                        raise ValueError(f"give {key} for the {n} patches")
                    default = np.full(n, default[0])
                values[name] = default.tolist()
        n_elements = table.get("n_elements", 40)
        lo = max(4, 2 * n_modes)
        n_elements = _integer(f"{where}.n_elements", n_elements, lo, MAX_ELEMENTS)
        cross = table.get("pzt_cross_stiffness", True)
        if not isinstance(cross, bool):
            raise ValueError(f"{where}.pzt_cross_stiffness must be true or false, got {cross!r}")
        dtype = jnp.result_type(float)
        params = LinkParams(**{k: jnp.asarray(v, dtype=dtype) for k, v in values.items()})
        try:
            params.validate()
        except ValueError as exc:
            raise ValueError(str(exc).replace("LinkParams.", f"{where}.")) from None
        return cls(params, n_elements, cross)

    def to_table(self) -> dict[str, Any]:
        """The ``[plant]`` table of this rig: every key, plain Python numbers and lists."""
        p = self.params
        table: dict[str, Any] = {
            "n_modes": self.n_modes,
            "n_elements": self.n_elements,
            "pzt_cross_stiffness": bool(self.pzt_cross_stiffness),
        }
        for name, (_, _, kind) in FIELDS.items():
            value = np.asarray(getattr(p, name), float)
            if value.ndim != (0 if kind == "scalar" else 1):
                raise ValueError(f"Rig.to_table needs one parameter set; LinkParams.{name} has shape {value.shape}")
            table[name] = value.item() if kind == "scalar" else value.tolist()
        return table

    # -- TOML ---------------------------------------------------------------------------------

    @classmethod
    def from_toml(cls, path: str | os.PathLike, *, allow_missing: bool = False) -> Rig:
        """The rig of the ``[plant]`` table of a TOML file (other tables are not read).

        Raises ``ValueError`` naming the file for one that cannot be read, is not UTF-8 TOML
        or has no ``[plant]`` table (``allow_missing``: the default preset then), and naming
        the key for an invalid value.
        """
        if not str(path):  # (pathlib.Path("") is the current folder)
            raise ValueError("rig file name is empty: give a TOML file")
        path = pathlib.Path(path)
        # A regular file of at most io.MAX_INPUT_BYTES (a FIFO or a device is refused before it is read).
        text = io.read_text(path, f"rig file {path}")
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"rig file {path} is not valid TOML: {exc}") from None
        if "plant" not in doc and allow_missing:
            return cls.paper()
        if "plant" not in doc:
            raise ValueError(f"rig file {path} has no [plant] table")
        try:
            return cls.from_table(doc["plant"])
        except ValueError as exc:
            raise ValueError(f"rig file {path}: {exc}") from None

    def to_toml(self, path: str | os.PathLike | None = None, *, title: str | None = None) -> str:
        """The ``[plant]`` table as TOML text, every key commented with its unit; written
        atomically to ``path`` when given. ``Rig.from_toml`` reads it back exactly."""
        table = self.to_table()

        def value(v: Any) -> str:
            if isinstance(v, bool):
                return "true" if v else "false"
            if isinstance(v, int):
                return str(v)
            if isinstance(v, list):
                return "[" + ", ".join(value(x) for x in v) + "]"
            v = float(v)
            if v != 0.0 and not 1e-3 <= abs(v) < 1e5:  # the shortest text that reads back to the same float
                return np.format_float_scientific(v, unique=True, trim="0")
            return repr(v)

        lines = [f"# {title}" if title else "# A jaxflex rig (README, Modelling your own rig). SI units."]
        lines += ["", "[plant]"]
        groups = (
            ("Model", {k: (None, _SETTINGS[k], None) for k in _SETTINGS}),
            ("Beam", _BEAM),
            ("Motor and hub", _HUB),
            ("Damping", _MODES),
            ("PZT patches (one entry per patch)", _PATCHES),
        )
        for heading, keys in groups:
            lines.append(f"# {heading}")
            for k, (unit, what, _) in keys.items():
                text = f"{k} = {value(table[k])}"
                comment = what if unit is None else f"{what} [{unit}]"
                lines.append(f"{text:<40} # {comment}")
        text = "\n".join(lines) + "\n"
        if path is not None:
            io.atomic_write_text(path, text)
        return text
