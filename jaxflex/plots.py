"""Pictures of a rig and of a closed loop (public: ``jaxflex.plots``; matplotlib, Agg backend).

* ``plot_mode_shapes``: the clamped-free mode shapes phi_i(r) along the beam, with the PZT
  patches drawn on it (README, Model note 3 for the normalisation);
* ``plot_poles``: the poles of a ``StateSpace`` in the complex plane;
* ``plot_bode``: magnitude and phase from chosen inputs to chosen outputs;
* ``plot_model``: all three for a model, the picture set of ``jaxflex model --plot DIR``.

Every function writes its figure atomically (``jaxflex.io``) and returns the path.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from . import io
from ._statespace import StateSpace, frequency_response, to_statespace
from .plant import LinkParams, Model


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | os.PathLike) -> pathlib.Path:
    path = pathlib.Path(path)
    with io.atomic_open(path, "wb") as fh:
        fig.savefig(fh, format=path.suffix.lstrip(".") or "png", dpi=110)
    _pyplot().close(fig)
    return path


def plot_mode_shapes(model: Model, params: LinkParams, path: str | os.PathLike, *, title: str = "") -> pathlib.Path:
    """phi_i(r) of every mode along the beam [-], the patches shaded on their face."""
    plt = _pyplot()
    L = float(np.asarray(model.length))
    r = np.linspace(0.0, L, 400)
    phi = np.asarray(model.mode_shape(r))
    omega = np.asarray(model.omega, float)
    fig, ax = plt.subplots(figsize=(8, 4))
    for i in range(model.n_modes):
        ax.plot(r, phi[:, i], label=f"mode {i + 1}: {omega[i]:.1f} rad/s ({omega[i] / (2 * np.pi):.1f} Hz)")
    ax.axhline(0.0, color="k", lw=0.8)
    top = 1.15 * float(np.max(np.abs(phi)))
    r_s, r_e = np.asarray(params.r_s, float), np.asarray(params.r_e, float)
    sgn = np.broadcast_to(np.asarray(params.sgn_zc, float), r_s.shape)
    for n, (a, b, s) in enumerate(zip(r_s, r_e, sgn), 1):
        y0 = 0.0 if s > 0 else -0.12 * top
        ax.add_patch(plt.Rectangle((a, y0), b - a, 0.12 * top, color="tab:orange", alpha=0.6))
        ax.text(0.5 * (a + b), y0 + 0.14 * top * (1 if s > 0 else -0.4), f"PZT {n}", ha="center", fontsize=8)
    ax.set_xlim(0.0, L)
    ax.set_ylim(-top, top)
    ax.set_xlabel("r [m] (hub at 0)")
    ax.set_ylabel("phi_i(r) [-]  (int phi_i^2 = L)")
    ax.set_title(title or "clamped-free mode shapes and PZT patches")
    ax.legend(loc="lower left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_poles(system: StateSpace, path: str | os.PathLike, *, title: str = "") -> pathlib.Path:
    """The eigenvalues of ``system.A`` in the complex plane [rad/s] (a symmetric-log scale)."""
    plt = _pyplot()
    p = system.poles
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.scatter(p.real, p.imag, marker="x", s=50, color="tab:red")
    for z in p:
        if z.imag > 0:
            ax.annotate(f"|s| = {abs(z):.4g}\nzeta = {-z.real / abs(z):.3g}", (z.real, z.imag), fontsize=7,
                        textcoords="offset points", xytext=(-70, 4))  # fmt: skip
    ax.axhline(0.0, color="k", lw=0.6)
    ax.axvline(0.0, color="k", lw=0.6)
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_yscale("symlog", linthresh=1.0)
    re_max, im_max = max(1.0, float(np.max(np.abs(p.real)))), max(1.0, float(np.max(np.abs(p.imag))))
    ax.set_xlim(-4.0 * re_max, max(2.0, 0.5 * re_max))
    ax.set_ylim(-4.0 * im_max, 4.0 * im_max)
    ax.set_xlabel("Re s [1/s]")
    ax.set_ylabel("Im s [rad/s]")
    ax.set_title(title or "poles")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def default_frequencies(system: StateSpace, n: int = 400) -> np.ndarray:
    """A log grid [rad/s] from a decade below the slowest non-zero pole to a decade above the fastest."""
    mag = np.abs(system.poles)
    mag = mag[mag > 1e-9]
    lo, hi = (1.0, 1e3) if mag.size == 0 else (float(mag.min()), float(mag.max()))
    return np.geomspace(0.1 * lo, 10.0 * hi, n)


def plot_bode(
    systems: StateSpace | dict[str, StateSpace],
    path: str | os.PathLike,
    *,
    inputs: Sequence[int] | None = None,
    outputs: Sequence[int] | None = None,
    omega: np.ndarray | None = None,
    title: str = "",
) -> pathlib.Path:
    """Bode magnitude [dB] and phase [deg] from ``inputs`` to ``outputs`` (indices; default all).

    ``systems``: one ``StateSpace`` (one line per input) or several by label (one line per
    system and input, e.g. closed loops side by side). One column per output.
    """
    plt = _pyplot()
    if isinstance(systems, StateSpace):
        systems = {"": systems}
    first = next(iter(systems.values()))
    inputs = range(first.B.shape[1]) if inputs is None else inputs
    outputs = range(first.C.shape[0]) if outputs is None else outputs
    omega = default_frequencies(first) if omega is None else np.asarray(omega, float)
    outputs, inputs = list(outputs), list(inputs)
    fig, axes = plt.subplots(2, len(outputs), figsize=(5.2 * len(outputs), 6), sharex=True, squeeze=False)
    for label, sys in systems.items():
        h = frequency_response(sys, omega)
        for col, o in enumerate(outputs):
            for i in inputs:
                name = sys.inputs[i] + (f", {label}" if label else "")
                g = h[o, i]
                axes[0, col].semilogx(omega, 20 * np.log10(np.maximum(np.abs(g), 1e-300)), label=name)
                axes[1, col].semilogx(omega, np.degrees(np.unwrap(np.angle(g))), label=name)
    for col, o in enumerate(outputs):
        axes[0, col].set_title(first.outputs[o], fontsize=9)
        axes[0, col].set_ylabel("|G| [dB]")
        axes[1, col].set_ylabel("phase [deg]")
        axes[1, col].set_xlabel("omega [rad/s]")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_model(
    model: Model, params: LinkParams, out_dir: str | os.PathLike, *, name: str = "the rig"
) -> list[pathlib.Path]:
    """``mode_shapes.png``, ``poles.png`` and ``bode.png`` (every input to the joint, L theta,
    and to the tip deflection w(L)) of ``model`` in ``out_dir``."""
    out = pathlib.Path(out_dir)
    ss = to_statespace(model, tip=True)
    joint, tip = 0, ss.C.shape[0] - 1
    return [
        plot_mode_shapes(model, params, out / "mode_shapes.png", title=f"mode shapes of {name}"),
        plot_poles(ss, out / "poles.png", title=f"open-loop poles of {name}"),
        plot_bode(ss, out / "bode.png", outputs=(joint, tip), title=f"open loop of {name}: inputs [V] to outputs [m]"),
    ]
