"""Physical parameters of the manipulator (paper, Tables 2.1–2.3; README, Model notes 1, 2, 7, 8).

All quantities are SI. Every field is an array leaf, so a batch of parameter sets
(one leading axis on every field) can be passed through ``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_finite, check_numeric, check_positive, check_range, fmt, is_concrete

# Extra patch positions used by ``LinkParams.paper(n_modes=3 or 4)``. The paper has two
# patches (Table 2.3); a third and fourth are jaxflex's choice, placed where the third
# and fourth modes have curvature that the first two patches cannot separate.
_EXTRA_PATCHES = ((0.400, 0.425), (0.700, 0.725))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LinkParams:
    """Parameters of the flexible link, the motor-hub and the PZT patches (SI units).

    Beam (Table 2.1):
        rho: density [kg/m^3] (2700).
        L: length [m] (1.1).
        E: Young's modulus [Pa] (6.9e10).
        S: cross-section area [m^2] (8e-4; README, Model note 1 corrects the printed 8e-8).
        I: second moment of area [m^4] (2.67e-8).
    Motor-hub (Table 2.2):
        J_m: motor-fixture inertia [kg m^2] (4e-3).
        B_m: viscous friction [N m s/rad] (6.79e-2).
        k_m: motor constant [N m/V] (1).
    Damping (README, Model note 7):
        xi: modal damping ratios [-], shape (n_modes,) (0.01 each).
    PZT patches (Table 2.3, README, Model note 8), each of shape (n_patches,):
        d31: charge constant [C/N = m/V] (175e-12).
        E_c: Young's modulus of the ceramic [Pa] (6.5e10).
        W_c: patch width [m] (0.025).
        t_c: patch thickness [m] (5e-4).
        Xi_c: shape function [-] (1).
        sgn_zc: +1 for a patch on the positive-w face, -1 on the other [-] (+1).
        r_s, r_e: start and end of each patch along the beam [m]
            ((0.100, 0.150) and (0.125, 0.175)).

    The beam thickness ``t_b`` needed by the PZT formulas is derived, ``sqrt(12 I / S)``
    (README, Model note 2). The PZT mass is neglected, as in the paper (README, Model note 8).
    """

    rho: jax.Array
    L: jax.Array
    E: jax.Array
    S: jax.Array
    I: jax.Array
    J_m: jax.Array
    B_m: jax.Array
    k_m: jax.Array
    xi: jax.Array
    d31: jax.Array
    E_c: jax.Array
    W_c: jax.Array
    t_c: jax.Array
    Xi_c: jax.Array
    sgn_zc: jax.Array
    r_s: jax.Array
    r_e: jax.Array

    def __post_init__(self) -> None:
        # A string would pass every later check (numpy reads "69e9" as a number): refuse it here.
        # Only strings: JAX rebuilds this pytree with tracers, None, bools or sentinels as leaves.
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, (str, bytes)):
                raise TypeError(f"LinkParams.{field.name} must be a number or an array of numbers, got {value!r}")

    @property
    def t_b(self) -> jax.Array:
        """Beam thickness [m], derived from the section: t_b = sqrt(12 I / S)."""
        return jnp.sqrt(12.0 * self.I / self.S)

    @property
    def n_patches(self) -> int:
        return int(np.shape(self.r_s)[-1])

    @property
    def n_modes(self) -> int:
        """Number of modes the damping vector ``xi`` describes."""
        return int(np.shape(self.xi)[-1])

    @classmethod
    def paper(cls, n_modes: int = 2, *, dtype: Any = None) -> LinkParams:
        """The default preset: Tables 2.1–2.3 with the corrections of the README's Model notes.

        S = 8e-4 m^2 (item 1), xi = 0.01 for every mode (item 7). ``n_modes`` other
        than 2 keeps the paper's first patch (n_modes=1) or adds patches at
        0.400–0.425 m and 0.700–0.725 m (n_modes=3, 4), one patch per mode.
        """
        if n_modes not in (1, 2, 3, 4):
            raise ValueError(f"n_modes must be 1, 2, 3 or 4, got {n_modes}")
        patches = ((0.100, 0.125), (0.150, 0.175), *_EXTRA_PATCHES)[:n_modes]
        dtype = dtype or jnp.result_type(float)
        ones = np.ones(n_modes)

        def arr(x):
            return jnp.asarray(x, dtype=dtype)

        return cls(
            rho=arr(2700.0),
            L=arr(1.1),
            E=arr(6.9e10),
            S=arr(8e-4),
            I=arr(2.67e-8),
            J_m=arr(4e-3),
            B_m=arr(6.79e-2),
            k_m=arr(1.0),
            xi=arr(0.01 * ones),
            d31=arr(175e-12 * ones),
            E_c=arr(6.5e10 * ones),
            W_c=arr(0.025 * ones),
            t_c=arr(5e-4 * ones),
            Xi_c=arr(ones),
            sgn_zc=arr(ones),
            r_s=arr([p[0] for p in patches]),
            r_e=arr([p[1] for p in patches]),
        )

    @classmethod
    def paper_as_printed(cls) -> LinkParams:
        """Table 2.1 exactly as printed (S = 8e-8 m^2), kept for the record.

        Physically inconsistent: with I = 2.67e-8 m^4 it implies a 2 m thick beam
        (README, Model note 1). A ``UserWarning`` says so.
        """
        warnings.warn(
            "LinkParams.paper_as_printed(): S = 8e-8 m^2 with I = 2.67e-8 m^4 is physically "
            "inconsistent (t_b = sqrt(12 I/S) = 2 m); use LinkParams.paper() for real work",
            UserWarning,
            stacklevel=2,
        )
        return dataclasses.replace(cls.paper(), S=jnp.asarray(8e-8, dtype=jnp.result_type(float)))

    def replace(self, **changes: Any) -> LinkParams:
        """A copy with the given fields changed (values converted to arrays)."""
        dtype = jnp.result_type(self.rho)
        return dataclasses.replace(self, **{k: jnp.asarray(v, dtype=dtype) for k, v in changes.items()})

    def astype(self, dtype: Any) -> LinkParams:
        """A copy with every field cast to ``dtype`` (e.g. ``jnp.float32``)."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=dtype), self)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first non-finite or non-physical field (``TypeError``
        for a field that is not a real number or an array of them).

        Works on a single parameter set and on a batch (leading axis on every field).
        Does nothing under tracing, where values are unknown.
        """
        for field in dataclasses.fields(self):
            check_numeric(f"LinkParams.{field.name}", getattr(self, field.name))
        if not is_concrete(self):
            return
        n_p = np.shape(self.r_s)[-1] if np.ndim(self.r_s) else 0
        if n_p == 0:
            raise ValueError("LinkParams.r_s must hold at least one patch position")
        for name in ("d31", "E_c", "W_c", "t_c", "Xi_c", "sgn_zc", "r_e"):
            if np.shape(getattr(self, name))[-1:] != (n_p,):
                raise ValueError(
                    f"LinkParams.{name} must have one entry per patch ({n_p}, like r_s), "
                    f"got shape {np.shape(getattr(self, name))}"
                )
        for name in ("rho", "L", "E", "S", "I", "J_m", "E_c", "W_c", "t_c"):
            check_positive(f"LinkParams.{name}", getattr(self, name))
        check_positive("LinkParams.B_m", self.B_m, allow_zero=True)
        for name in ("k_m", "d31", "Xi_c"):
            value = getattr(self, name)
            check_finite(f"LinkParams.{name}", value)
            if np.any(np.asarray(value) == 0):
                raise ValueError(f"LinkParams.{name} must be non-zero, got {fmt(value)}")
        check_range("LinkParams.xi", self.xi, 0.0, 1.0, hi_open=True)
        sgn = np.asarray(self.sgn_zc)
        if not np.all(np.isin(sgn, (-1.0, 1.0))):
            raise ValueError(f"LinkParams.sgn_zc must be +1 or -1 per patch, got {fmt(sgn)}")
        L = np.asarray(self.L)[..., None]
        r_s, r_e = np.asarray(self.r_s), np.asarray(self.r_e)
        check_finite("LinkParams.r_s", r_s)
        check_finite("LinkParams.r_e", r_e)
        if np.any(r_s < 0) or np.any(r_e > L):
            raise ValueError(
                "LinkParams.r_s, LinkParams.r_e: every PZT patch must lie on the beam, "
                f"0 <= r_s < r_e <= L = {fmt(self.L)} m; "
                f"got r_s = {fmt(r_s)}, r_e = {fmt(r_e)}"
            )
        if np.any(r_e <= r_s):
            raise ValueError(
                "LinkParams.r_s, LinkParams.r_e: every PZT patch needs r_e > r_s; "
                f"got r_s = {fmt(r_s)}, r_e = {fmt(r_e)}"
            )
        # Two patches on the same face cannot share a stretch of the beam (opposite faces can).
        sgn = np.broadcast_to(sgn, r_s.shape)
        overlap = (
            (np.minimum(r_e[..., :, None], r_e[..., None, :]) > np.maximum(r_s[..., :, None], r_s[..., None, :]))
            & (sgn[..., :, None] == sgn[..., None, :])
            & ~np.eye(n_p, dtype=bool)
        )
        if np.any(overlap):
            i, j = np.argwhere(overlap)[0][-2:]
            raise ValueError(
                f"LinkParams.r_s, LinkParams.r_e: PZT patches {i + 1} and {j + 1} overlap on the same face (sgn_zc): "
                f"patch {i + 1} spans "
                f"{fmt(r_s[..., i].ravel()[0])}-{fmt(r_e[..., i].ravel()[0])} m, patch {j + 1} "
                f"{fmt(r_s[..., j].ravel()[0])}-{fmt(r_e[..., j].ravel()[0])} m"
            )

    @classmethod
    def from_toml(cls, path: Any) -> LinkParams:
        """The parameters of the ``[plant]`` table of a TOML file (``jaxflex.Rig.from_toml``,
        which also reads its ``n_elements`` and ``pzt_cross_stiffness``; README, "Modelling
        your own rig"). Keys left out keep the default preset's values."""
        from ._rig import Rig

        return Rig.from_toml(path).params

    def to_toml(self, path: Any = None, *, n_elements: int = 40) -> str:
        """The ``[plant]`` table of these parameters as commented TOML (written atomically to
        ``path`` when given); ``LinkParams.from_toml`` reads it back exactly."""
        from ._rig import Rig

        return Rig(self, n_elements).to_toml(path)
