"""Falb–Wolovich state-feedback decoupling (paper §3.1–3.2, README, Model note 10).

For output i the relative degree d_i is the smallest j with C_i A^j B != 0. With
D_i = C_i A^{d_i} B and Ã_i = C_i A^{d_i + 1}, the feedback u = F x + G v with

    F = -D^{-1} Ã,    G = D^{-1}

makes y_i^{(d_i + 1)} = v_i: each output an integrator chain in its own units. For the
manipulator every d_i = 1 (D = C A B, Ã = C A^2) and each channel is ÿ_i = v_i.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_model_finite, is_concrete
from ..plant import Model

# C_i A^j B counts as zero below this fraction of |C_i A^j| |B|.
_ZERO_TOL = 1e-10
# D counts as singular when its equilibrated condition number exceeds this.
_COND_MAX = 1e10


class DecouplingError(ValueError):
    """The system cannot be decoupled by state feedback (the decoupling matrix D is singular)."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Decoupling:
    """Decoupling feedback u = F x + G v.

    Attributes:
        F: state feedback, shape (n_inputs, n_states) [V per state unit].
        G: input gain D^{-1}, shape (n_inputs, n_outputs) [V per (output unit / s^2)].
        relative_degree: d_i per output (static metadata, a tuple of ints).
    """

    F: jax.Array
    G: jax.Array
    relative_degree: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))


def relative_degrees(model: Model) -> tuple[int, ...]:
    """Relative degree d_i of each output, from concrete model values (not under tracing)."""
    if not is_concrete(model.A, model.B, model.C):
        raise ValueError(
            "relative degrees cannot be read from traced values: pass relative_degree=... to "
            "decouple() under jit/grad/vmap (it is (1,) * n_outputs for the manipulator)"
        )
    A, B, C = (np.asarray(m, dtype=float) for m in (model.A, model.B, model.C))
    n = A.shape[0]
    degrees = []
    for i in range(C.shape[0]):
        row = C[i]
        for j in range(n):
            cb = row @ B
            if np.linalg.norm(cb) > _ZERO_TOL * np.linalg.norm(row) * np.linalg.norm(B):
                degrees.append(j)
                break
            row = row @ A
        else:
            raise DecouplingError(
                f"output {i} is not affected by any input (C_{i} A^j B = 0 for every j < {n}): "
                "it cannot be decoupled or controlled"
            )
    return tuple(degrees)


def decouple(model: Model, relative_degree: Sequence[int] | None = None) -> Decoupling:
    """Falb–Wolovich decoupling gains F = -D^{-1} Ã, G = D^{-1} of a model.

    Args:
        model: the modal model (``build_model``).
        relative_degree: d_i per output. ``None`` determines them from the model's
            concrete values; pass them explicitly to call ``decouple`` under ``jit``,
            ``grad`` or ``vmap`` (e.g. for gradients with respect to beam parameters).

    Raises:
        DecouplingError: D is singular (for example two patches at the same place, or a
            patch that excites no mode), or there are not as many inputs as outputs.
    """
    check_model_finite(model)  # a NaN would read as "output 0 is not affected by any input"
    n_out, n_in = model.C.shape[-2], model.B.shape[-1]
    if n_out != n_in:
        raise DecouplingError(
            f"decoupling needs as many inputs as outputs; the model has {n_in} inputs "
            f"(motor + {n_in - 1} patches) and {n_out} outputs (joint + {n_out - 1} modes): "
            "use one PZT patch per mode"
        )
    if relative_degree is None:
        relative_degree = relative_degrees(model)
    relative_degree = tuple(int(d) for d in relative_degree)
    if len(relative_degree) != n_out or any(d < 0 or d >= model.n_states for d in relative_degree):
        raise ValueError(
            f"relative_degree must hold {n_out} integers in [0, {model.n_states - 1}], got {relative_degree}"
        )
    rows_d, rows_a = [], []
    for i, d in enumerate(relative_degree):
        row = model.C[i]
        for _ in range(d):
            row = row @ model.A
        rows_d.append(row @ model.B)
        rows_a.append(row @ model.A)
    D = jnp.stack(rows_d)
    A_tilde = jnp.stack(rows_a)
    if is_concrete(D):
        _check_decouplable(np.asarray(D, dtype=float), np.asarray(model.f, dtype=float), model.length)
    G = jnp.linalg.inv(D)
    # A direct solve (not G @ Ã) keeps D F + Ã at round-off: with |F| up to 1e9 this is
    # ~60x closer to exact double integrators than multiplying by the explicit inverse.
    F = -jnp.linalg.solve(D, A_tilde)
    return Decoupling(F=F, G=G, relative_degree=relative_degree)


def _check_decouplable(D: np.ndarray, f: np.ndarray, length: Any = None) -> None:
    """Raise DecouplingError naming the cause, and the rig parameters behind it, when D is (numerically) singular."""
    if not np.all(np.isfinite(D)):
        raise DecouplingError("the decoupling matrix D = C A B is not finite: check the model parameters")
    row = np.linalg.norm(D, axis=1)
    col = np.linalg.norm(D, axis=0)
    if np.any(row == 0) or np.any(col == 0):
        dead = [j for j in range(D.shape[1]) if col[j] == 0]
        raise DecouplingError(f"input(s) {dead} act on no output: D = C A B has a zero column or row")
    # Equilibrate rows and columns so that the motor's and the PZTs' scales do not matter.
    scaled = D / row[:, None]
    scaled = scaled / np.linalg.norm(scaled, axis=0)[None, :]
    sv = np.linalg.svd(scaled, compute_uv=False)
    cond = sv[0] / sv[-1] if sv[-1] > 0 else np.inf
    if cond <= _COND_MAX:
        return
    beam = f"L = {float(np.asarray(length)):g} m" if length is not None and is_concrete(length) else "L"
    where = f"the patches' places r_s, r_e (and signs sgn_zc) on the beam of {beam} set their modal forces"
    cause = f"the inputs do not act independently on the outputs ({where})"
    fp = f[1:, 1:]
    if fp.size:
        norms = np.linalg.norm(fp, axis=0)
        for a in range(fp.shape[1]):
            if norms[a] < 1e-12 * max(norms.max(), 1e-300):
                cause = f"PZT patch {a + 1} excites no mode (its modal force column is zero; {where})"
                break
            for b in range(a + 1, fp.shape[1]):
                cos = abs(fp[:, a] @ fp[:, b]) / (norms[a] * norms[b])
                if cos > 1 - 1e-9:
                    cause = (
                        f"PZT patches {a + 1} and {b + 1} produce the same modal forces, up to sign ({where}: a "
                        "bimorph, two patches at one place, or patches short against L act as one)"
                    )
                    break
    raise DecouplingError(f"the system cannot be decoupled: D = C A B is singular (condition {cond:.3g}); {cause}")
