"""Checkpoints of a tuning run: the ``TunerState`` as JSON, written atomically (``jf.io``).

A checkpoint holds the current point, the optimiser state (every leaf with its dtype and
shape), the point to return to after a rejected step, the counters, the best point and the
history, and a *fingerprint*: a hash of everything the continuation depends on (the
problem, the search space and its base values, the optimiser settings, the plants). A run
with ``resume=True`` refuses a checkpoint of another fingerprint.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from .problem import TuningProblem
from .space import Space
from .step import TunerState

FORMAT = "jaxflex-tune-checkpoint/1"


def _digits(x: Any) -> list[str]:
    """Values to 10 significant digits: stable across machines whose last bits differ."""
    return [f"{v:.10g}" for v in np.asarray(x, dtype=float).ravel()]


def _tree_digest(tree: Any) -> list:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return [str(treedef), [_digits(leaf) for leaf in leaves]]


def _qualname(f: Any) -> str | None:
    if f is None:
        return None
    return getattr(f, "__qualname__", type(f).__qualname__)


def fingerprint(problem: TuningProblem, space: Space, settings: dict, plants: Any = None) -> str:
    """Hash of everything a checkpoint's continuation depends on (not the iteration count)."""
    # A tie's own leaves (e.g. the switching rates of ``SwitchingRate``); a plain function has none.
    tie_leaves = [x for x in jax.tree_util.tree_leaves(space.tie) if isinstance(x, (jax.Array, np.ndarray, float))]
    data = {
        "t_final": problem.t_final,
        "dt": problem.dt,
        "u_limit": problem.limits.tolist(),
        "weights": dataclasses.asdict(problem.weights),
        "spec": problem.spec.to_dict(),
        "eps": [problem.eps_rule, problem.eps_rate, problem.eps_courant],
        "saturate": problem.saturate,
        "A": _digits(problem.model.A),
        "base": _tree_digest((space.controller, space.reference)),
        "tie": [_qualname(space.tie), [_digits(leaf) for leaf in tie_leaves]],
        "names": space.names(),
        "lo": space.lo.tolist(),
        "hi": space.hi.tolist(),
        "settings": settings,
    }
    h = hashlib.sha256(json.dumps(data, sort_keys=True).encode())
    if plants is not None:
        h.update(json.dumps(_tree_digest(plants)).encode())
    return h.hexdigest()[:16]


def encode_array(a: Any) -> dict:
    arr = np.asarray(a)
    flat = arr.ravel().tolist()
    if arr.dtype.kind == "f":
        flat = [v if math.isfinite(v) else repr(v) for v in flat]
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": flat}


def decode_array(d: dict) -> np.ndarray:
    data = [float(v) if isinstance(v, str) else v for v in d["data"]]
    return np.asarray(data, dtype=np.dtype(d["dtype"])).reshape(d["shape"])


def encode_tree(tree: Any) -> list[dict]:
    return [encode_array(leaf) for leaf in jax.tree_util.tree_leaves(tree)]


def decode_tree(template: Any, leaves: list[dict]) -> Any:
    """The leaves of a checkpoint in the structure (and dtypes) of ``template``."""
    treedef = jax.tree_util.tree_structure(template)
    tmpl_leaves = jax.tree_util.tree_leaves(template)
    if len(leaves) != len(tmpl_leaves):
        raise ValueError("checkpoint optimiser state does not match this optimiser")
    restored = []
    for t, d in zip(tmpl_leaves, leaves):
        arr = decode_array(d)
        if arr.shape != np.shape(t):
            raise ValueError("checkpoint optimiser state does not match this optimiser (shape)")
        restored.append(jnp.asarray(arr, dtype=jnp.asarray(t).dtype))
    return jax.tree_util.tree_unflatten(treedef, restored)


@dataclasses.dataclass(frozen=True)
class Checkpointer:
    """Read and write the ``TunerState`` of one run at ``path`` (JSON, atomic)."""

    path: pathlib.Path
    fingerprint: str

    def write(self, state: TunerState, session_s: float = 0.0) -> None:
        """Write ``state``; ``session_s``: wall time of this session so far [s]."""
        prev = state.prev
        jf.io.atomic_write_json(
            self.path,
            {
                "format": FORMAT,
                "fingerprint": self.fingerprint,
                "iteration": state.iteration,
                "best": state.best,
                "best_theta": None if state.best_theta is None else encode_array(state.best_theta),
                "theta": encode_array(state.theta),
                "opt_state": encode_tree(state.opt_state),
                "prev": None if prev is None else {"theta": encode_array(prev[0]), "state": encode_tree(prev[1])},
                "step_scale": state.step_scale,
                "retries": state.retries,
                "n_simulations": state.n_simulations,
                "n_rejected": state.n_rejected,
                "wall_time_s": state.wall_time_s + session_s,
                "history": list(state.history),
            },
        )

    def read(self, template: TunerState) -> TunerState:
        """The state saved at ``path``; ``template`` (a fresh state) gives the optimiser state's structure.

        Raises:
            ValueError: no checkpoint there, not a tune checkpoint (not JSON, truncated, a key
                missing or of the wrong type: the message names the file and the key), or
                another fingerprint.
        """
        path = self.path
        if not path.exists():
            raise ValueError(f"--resume: no checkpoint at {path}")
        fix = "delete it, or run without --resume to start afresh"
        try:
            data = json.loads(path.read_bytes().decode("utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(
                f"{path} is not a jaxflex tune checkpoint (unreadable or truncated: {exc}); {fix}"
            ) from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            what = f"a JSON {type(data).__name__}" if not isinstance(data, dict) else f"format {data.get('format')!r}"
            raise ValueError(f"{path} is not a jaxflex tune checkpoint ({what}, expected format {FORMAT!r}); {fix}")
        try:
            return self._decode(data, template)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith(str(path)):
                raise
            detail = f"key {exc.args[0]!r} missing" if isinstance(exc, KeyError) else str(exc)
            raise ValueError(f"{path} is a damaged jaxflex tune checkpoint ({detail}); {fix}") from None

    def _decode(self, data: dict, template: TunerState) -> TunerState:
        path = self.path
        if data["fingerprint"] != self.fingerprint:
            raise ValueError(
                f"{path} was written for a different problem or tuner settings (fingerprint "
                f"{data['fingerprint']} != {self.fingerprint}); remove it or use the same configuration"
            )
        opt_state = decode_tree(template.opt_state, data["opt_state"])
        prev = data.get("prev")
        if prev is not None:
            prev = (jnp.asarray(decode_array(prev["theta"])), decode_tree(template.opt_state, prev["state"]))
        best_theta = data.get("best_theta")
        theta = decode_array(data["theta"])
        if theta.shape != np.shape(template.theta):
            raise ValueError(f"theta has shape {theta.shape}, this search space {np.shape(template.theta)}")
        if not isinstance(data["history"], list):
            raise ValueError(f"history is a JSON {type(data['history']).__name__}, not a list")
        return TunerState(
            theta=jnp.asarray(theta),
            opt_state=opt_state,
            prev=prev,
            iteration=int(data["iteration"]),
            n_simulations=int(data["n_simulations"]),
            n_rejected=int(data["n_rejected"]),
            step_scale=float(data["step_scale"]),
            retries=int(data.get("retries", 0)),
            best=data["best"],
            best_theta=None if best_theta is None else jnp.asarray(decode_array(best_theta)),
            history=tuple(data["history"]),
            wall_time_s=float(data.get("wall_time_s", 0.0)),
        )
