"""The batches a Monte Carlo study has done, kept on disk so that an interrupted study can resume.

``monte_carlo(..., partial=FOLDER)`` writes ``FOLDER/manifest.json`` (the settings that fix every
sample's numbers: the samples' key and distribution, the controller, reference and loop as digests, the
batch layout) before its first batch, and each batch's per-sample results as ``FOLDER/batch_NNNNNN.npz``
as soon as it is done (atomically: a file is whole or absent, one small file a batch, so that keeping
them costs the same at every batch). ``resume=True`` takes the batches found there, if the manifest's
settings are this study's, and runs the others: every batch is the same program on the same items
whether it ran before or after the interruption, so the result equals an uninterrupted study's.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import shutil
import sys
from typing import Any

import jax
import numpy as np

import jaxflex as jf

FORMAT = "jaxflex.montecarlo-partial/1"
MANIFEST = "manifest.json"


def digest(tree: Any) -> str:
    """A SHA-256 of a pytree's structure and of every leaf's dtype, shape and bytes."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    h = hashlib.sha256(str(treedef).encode())
    for leaf in leaves:
        if leaf is None:
            h.update(b"none")
            continue
        if jax.dtypes.issubdtype(getattr(leaf, "dtype", None), jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:32]


def _normal(doc: Any) -> Any:
    return json.loads(json.dumps(doc, default=str))


#: The options of ``jaxflex montecarlo`` that set a manifest's entries (named beside an entry that differs).
OPTIONS = {
    "n_samples": "--samples",
    "samples.key": "--seed",
    "samples.uncertainty": "the uncertainty options",
    "samples.around": "the rig",
    "nominal_params": "the rig",
    "controller_reference_loop": "--controller or --gains",
    "batch.items": "--batch-size",
    "batch.per_device": "--batch-size",
    "batch.devices": "--host-devices",
    "config.t_final": "--t-final",
    "config.dt": "--dt",
    "config.engine": "--engine",
    "config.saturate": "--saturate",
    "config.tip_tol_m": "--tip-tol-mm",
    "config.disturbed": "--disturbance-nm",
    "config.noisy": "--noise-std",
}


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new), key=str):
            out += _differences(old.get(key), new.get(key), f"{prefix}{key}.")
        return out
    if old != new:
        show = lambda v: json.dumps(v) if len(json.dumps(v)) <= 40 else json.dumps(v)[:37] + "..."  # noqa: E731
        key = prefix[:-1]
        option = next((v for k, v in OPTIONS.items() if key == k or key.startswith(k + ".")), None)
        return [f"{key}{'' if option is None else f' ({option})'}: {show(old)} there, {show(new)} here"]
    return []


class PartialStore:
    """The batch files of one study in ``folder`` (see the module docstring)."""

    def __init__(self, folder: str | pathlib.Path, settings: dict, n_batches: int, *, hint: str = "resume=True"):
        self.folder = pathlib.Path(folder)
        self.settings = _normal(settings)
        self.n_batches = int(n_batches)
        self.hint = hint

    def path(self, b: int) -> pathlib.Path:
        return self.folder / f"batch_{b:06d}.npz"

    def done(self) -> list[int]:
        """The batches kept so far."""
        return [b for b in range(self.n_batches) if self.path(b).is_file()]

    def check_fresh(self) -> None:
        """Refuse to start a study afresh over the kept batches of an interrupted one (a study stopped before
        its first batch kept nothing, and is simply started again)."""
        kept = list(self.folder.glob("batch_*.npz"))
        if (self.folder / MANIFEST).exists() and kept:
            raise ValueError(
                f"{self.folder} holds the batches of an interrupted Monte Carlo study ({len(kept)} kept): "
                f"give {self.hint} to continue it, or remove {self.folder} to start afresh"
            )

    def start(self, resume: bool) -> dict[int, dict[str, np.ndarray]]:
        """The batches to take over (resume), after checking that they are this study's; a fresh study
        refuses a folder that holds another's batches."""
        manifest = self.folder / MANIFEST
        if not resume:
            self.check_fresh()
            for stale in self.folder.glob("batch_*.npz"):  # (files without a manifest: of no study)
                stale.unlink()
            jf.io.atomic_write_json(manifest, {"format": FORMAT, "settings": self.settings,
                                               "n_batches": self.n_batches})  # fmt: skip
            return {}
        try:
            doc = json.loads(manifest.read_text())
        except FileNotFoundError:
            raise ValueError(
                f"{self.hint}: no interrupted Monte Carlo study in {self.folder} (no {MANIFEST})"
            ) from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{self.hint}: {manifest} cannot be read ({exc}): remove {self.folder}") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ValueError(f"{self.hint}: {manifest} is not a Monte Carlo manifest ({FORMAT}): remove {self.folder}")
        diff = _differences(doc.get("settings"), self.settings)
        if doc.get("n_batches") != self.n_batches:
            diff.append(f"n_batches (--samples, --batch-size): {doc.get('n_batches')} there, {self.n_batches} here")
        if diff:
            raise ValueError(
                f"{self.hint}: {self.folder} holds batches of another study; these settings differ: "
                + "; ".join(diff[:6])
                + ": give the options of the interrupted run, or remove the folder to start afresh"
            )
        kept = {}
        for b in self.done():
            try:
                with np.load(self.path(b)) as f:
                    kept[b] = {k: f[k] for k in f.files}
            except Exception as exc:  # a damaged batch is run again
                print(f"note: {self.path(b)} cannot be read ({exc}): batch {b} runs again", file=sys.stderr)
        return kept

    def write(self, b: int, part: dict[str, np.ndarray]) -> None:
        with jf.io.atomic_open(self.path(b), "wb") as fh:
            np.savez(fh, **part)

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)
