"""Checkpoints of a tuning run: the ``TunerState`` in two files that stay cheap to write.

``checkpoint.json`` (written atomically, ``jf.io``) holds everything of bounded size: the
current point, the optimiser state (every leaf with its dtype and shape), the point to return
to after a rejected step, the counters, the best point, the run's target iteration count, a
*fingerprint* (a hash of everything the continuation depends on: the problem, the search space
and its base values, the optimiser settings, the plants) and the data the fingerprint hashes, so
that a refused resume can name the settings that differ.

The history, one record per iteration, is *appended* to ``checkpoint.history.jsonl`` beside it
(one JSON line ``{"index": i, "record": {...}}`` per new record; a later line of the same index
replaces the record, as a retried step does). Each checkpoint appends the records since the last
one, fsyncs them, then writes ``checkpoint.json`` with the number of bytes of the history file it
stands on; a resume reads exactly those bytes, so a torn last line (a run killed while it wrote)
or lines written after the last ``checkpoint.json`` are dropped, and overwritten by the next
write. Writing a checkpoint therefore costs the same at iteration 10 and at iteration 100 000.

A run with ``resume=True`` refuses a checkpoint of another fingerprint (naming the settings that
differ) and a damaged one (naming the field); ``tuning.tune`` refuses to start afresh over a
checkpoint unless told to (``overwrite=True``). Checkpoints of format ``jaxflex-tune-checkpoint/1``
(the history inside ``checkpoint.json``) are still read.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxflex as jf

from .problem import TuningProblem
from .space import Space
from .step import History, TunerState

FORMAT = "jaxflex-tune-checkpoint/2"
LEGACY_FORMAT = "jaxflex-tune-checkpoint/1"  # the history inside checkpoint.json: read, not written
FIX = "delete it, or start afresh with --overwrite (tuning.tune: overwrite=True)"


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


def fingerprint_data(problem: TuningProblem, space: Space, settings: dict, plants: Any = None) -> dict:
    """What the fingerprint hashes, by setting (JSON); ``"plants"``: a digest of the plants (or None)."""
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
    # JSON's own round trip (tuples become lists, keys strings): what a checkpoint holds compares equal.
    data = json.loads(json.dumps(data, sort_keys=True))
    data["plants"] = None if plants is None else hashlib.sha256(json.dumps(_tree_digest(plants)).encode()).hexdigest()
    return data


def hash_data(data: dict, plants: Any = None) -> str:
    """The fingerprint of ``fingerprint_data(..., plants)`` (the plants hashed in full)."""
    body = {k: v for k, v in data.items() if k != "plants"}
    h = hashlib.sha256(json.dumps(body, sort_keys=True).encode())
    if plants is not None:
        h.update(json.dumps(_tree_digest(plants)).encode())
    return h.hexdigest()[:16]


def fingerprint(problem: TuningProblem, space: Space, settings: dict, plants: Any = None) -> str:
    """Hash of everything a checkpoint's continuation depends on (not the iteration count)."""
    return hash_data(fingerprint_data(problem, space, settings, plants), plants)


# What a refused resume calls each entry of ``fingerprint_data``.
_LABELS = {
    "A": "the model's state matrix A",
    "base": "the starting controller and reference (initial gains, model, reference)",
    "tie": "the tied leaves of the search space",
    "names": "the searched parameters",
    "lo": "the lower bounds of the search space",
    "hi": "the upper bounds of the search space",
    "plants": "the plants of robust tuning",
    "eps": "eps rule, rate and Courant factor",
}


def _show(v: Any) -> str:
    text = json.dumps(v)
    return text if len(text) <= 60 else text[:57] + "..."


def setting_differences(saved: dict, now: dict, prefix: str = "") -> list[str]:
    """``"name: <saved> in the checkpoint, <now> now"`` for each entry of two ``fingerprint_data``."""
    out = []
    for key in sorted(set(saved) | set(now), key=str):
        a, b = saved.get(key, "(none)"), now.get(key, "(none)")
        if a == b:
            continue
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out += setting_differences(a, b, f"{name}.")
        elif key in _LABELS and not prefix:
            small = len(json.dumps(a)) <= 60 and len(json.dumps(b)) <= 60
            out.append(f"{_LABELS[key]}: {_show(a)} in the checkpoint, {_show(b)} now" if small else
                       f"{_LABELS[key]} differ")  # fmt: skip
        else:
            out.append(f"{name}: {_show(a)} in the checkpoint, {_show(b)} now")
    return out


def history_path(path: str | os.PathLike) -> pathlib.Path:
    """The history file beside checkpoint ``path`` (``checkpoint.json`` -> ``checkpoint.history.jsonl``)."""
    path = pathlib.Path(path)
    return path.with_name(path.stem + ".history.jsonl")


def encode_array(a: Any) -> dict:
    arr = np.asarray(a)
    flat = arr.ravel().tolist()
    if arr.dtype.kind == "f":
        flat = [v if math.isfinite(v) else repr(v) for v in flat]
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": flat}


class Damaged(ValueError):
    """A field of a checkpoint that is missing, of the wrong type or shape, or not finite (named)."""


def _json_type(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, (int, float)):
        return "number"
    return {str: "string", list: "array", dict: "object"}.get(type(v), type(v).__name__)


def _what(v: Any) -> str:
    return f"a JSON {_json_type(v)} ({_show(v)})" if _json_type(v) in ("string", "number", "boolean") else (
        f"a JSON {_json_type(v)}")  # fmt: skip


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _field(data: dict, key: str, where: str = "") -> Any:
    if key not in data:
        raise KeyError(f"{where}{key}")
    return data[key]


def _int_field(data: dict, key: str, lo: int = 0, default: Any = None) -> int:
    v = data.get(key, default) if default is not None else _field(data, key)
    if not _is_int(v) or v < lo:
        raise Damaged(f"{key} is {_what(v)}, expected an integer >= {lo}")
    return v


def _float_field(data: dict, key: str, lo: float, hi: float, default: Any = None, lo_open: bool = False) -> float:
    v = data.get(key, default) if default is not None else _field(data, key)
    if not _is_number(v) or not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo):
        bounds = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise Damaged(f"{key} is {_what(v)}, expected a finite number in {bounds}")
    return float(v)


def decode_array(d: Any, name: str = "array", *, finite: bool = False) -> np.ndarray:
    """The array of ``encode_array``'s dict ``d``; ``Damaged`` naming ``name`` and what is wrong."""
    if not isinstance(d, dict):
        raise Damaged(f"{name} is {_what(d)}, expected an object with dtype, shape and data")
    for key in ("dtype", "shape", "data"):
        if key not in d:
            raise Damaged(f"{name}.{key} is missing")
    try:
        dtype = np.dtype(d["dtype"]) if isinstance(d["dtype"], str) else None
    except TypeError:
        dtype = None
    if dtype is None or dtype.kind not in "fiub":
        raise Damaged(f"{name}.dtype is {_what(d['dtype'])}, expected a numpy dtype such as '<f8'")
    shape = d["shape"]
    if not isinstance(shape, list) or not all(_is_int(n) and n >= 0 for n in shape) or len(shape) > 8:
        raise Damaged(f"{name}.shape is {_what(shape)}, expected a list of non-negative integers")
    data = d["data"]
    size = math.prod(shape)
    if not isinstance(data, list) or len(data) != size:
        what = f"{len(data)} values" if isinstance(data, list) else _what(data)
        raise Damaged(f"{name}.data is {what}, expected {size} values for shape {tuple(shape)}")
    values = []
    for i, v in enumerate(data):
        if isinstance(v, str) and dtype.kind == "f" and v in ("inf", "-inf", "nan"):
            v = float(v)
        if not _is_number(v) and not (dtype.kind == "b" and isinstance(v, bool)):
            raise Damaged(f"{name}.data[{i}] is {_what(v)}, expected a number")
        if finite and not math.isfinite(v):
            raise Damaged(f"{name}.data[{i}] is {v}, expected a finite number")
        values.append(v)
    try:
        return np.asarray(values, dtype=dtype).reshape(shape)
    except (OverflowError, ValueError) as exc:
        raise Damaged(f"{name}.data does not fit dtype {dtype.str} ({exc})") from None


def encode_tree(tree: Any) -> list[dict]:
    return [encode_array(leaf) for leaf in jax.tree_util.tree_leaves(tree)]


def decode_tree(template: Any, leaves: Any, name: str = "opt_state") -> Any:
    """The leaves of a checkpoint in the structure (and dtypes) of ``template``."""
    treedef = jax.tree_util.tree_structure(template)
    tmpl_leaves = jax.tree_util.tree_leaves(template)
    if not isinstance(leaves, list):
        raise Damaged(f"{name} is {_what(leaves)}, expected a list of arrays")
    if len(leaves) != len(tmpl_leaves):
        raise Damaged(f"{name} holds {len(leaves)} arrays, this optimiser {len(tmpl_leaves)}")
    restored = []
    for i, (t, d) in enumerate(zip(tmpl_leaves, leaves)):
        arr = decode_array(d, f"{name}[{i}]")
        if arr.shape != np.shape(t):
            raise Damaged(f"{name}[{i}] has shape {arr.shape}, this optimiser {np.shape(t)}")
        restored.append(jnp.asarray(arr, dtype=jnp.asarray(t).dtype))
    return jax.tree_util.tree_unflatten(treedef, restored)


def _check_record(rec: Any, name: str) -> dict:
    """A history record (or the best one): an object whose usual keys have their usual types."""
    if not isinstance(rec, dict):
        raise Damaged(f"{name} is {_what(rec)}, expected an object (a history record)")
    if "iteration" in rec and (not _is_int(rec["iteration"]) or rec["iteration"] < 0):
        raise Damaged(f"{name}.iteration is {_what(rec['iteration'])}, expected an integer >= 0")
    if "cost" in rec and not (_is_number(rec["cost"]) and not math.isnan(rec["cost"])):
        raise Damaged(f"{name}.cost is {_what(rec['cost'])}, expected a number")
    if "feasible" in rec and not isinstance(rec["feasible"], bool):
        raise Damaged(f"{name}.feasible is {_what(rec['feasible'])}, expected true or false")
    v = rec.get("peak_voltage_V", [])
    if not isinstance(v, list) or not all(_is_number(x) for x in v):
        raise Damaged(f"{name}.peak_voltage_V is {_what(v)}, expected a list of numbers")
    return rec


def _line(index: int, rec: dict) -> bytes:
    return (json.dumps({"index": index, "record": rec}, default=_json_default) + "\n").encode()


def _json_default(obj: Any) -> Any:
    if hasattr(obj, "__array__"):
        arr = np.asarray(obj)
        return arr.item() if arr.ndim == 0 else arr.tolist()
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


MAX_BYTES = 64 * 2**20  # the largest checkpoint.json read (one is ~10 kB: the history is beside it)


def peek(path: str | os.PathLike) -> dict | None:
    """``checkpoint.json``'s top level if it is a readable JSON object, else None (for messages; a FIFO,
    a device or a file over ``MAX_BYTES`` is not read)."""
    path = pathlib.Path(path)
    try:
        if not path.is_file() or path.stat().st_size > MAX_BYTES:
            return None
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    return data if isinstance(data, dict) else None


def describe(path: str | os.PathLike) -> str:
    """``"iteration 300 of 300"`` (or ``"unreadable"``) of the checkpoint at ``path``, for messages."""
    data = peek(path)
    if data is None or not _is_int(data.get("iteration")):
        return "unreadable"
    target = data.get("iterations")
    return f"iteration {data['iteration']}" + (f" of {target}" if _is_int(target) else "")


class Checkpointer:
    """Read and write the ``TunerState`` of one run at ``path`` (and its history file beside it).

    Args:
        path: the checkpoint (``checkpoint.json``); the history goes to ``history_path(path)``.
        fingerprint: the run's fingerprint (``fingerprint``).
        data: what it hashes (``fingerprint_data``): stored, so that a refused resume names the
            settings that differ.
        iterations: the run's target iteration count (stored, for messages).

    The first ``write`` of a fresh run removes an earlier run's checkpoint and starts the history
    file anew; after ``read`` the writes append to the history the checkpoint stands on.
    """

    def __init__(
        self, path: str | os.PathLike, fingerprint: str, data: dict | None = None, iterations: int | None = None
    ):
        self.path = pathlib.Path(path)
        self.fingerprint, self.data, self.iterations = fingerprint, data, iterations
        self.history_path = history_path(self.path)
        self._fresh = True  # the next write starts the history file anew
        self._offset = 0  # bytes of the history file that the records written so far take
        self._written = 0  # records written
        self._last: Any = None  # the last record written (identity: a retried step replaces it)

    def _new_lines(self, history: Any) -> bytes:
        """The history file's lines for the records not yet written (and a replaced last one)."""
        n, w = len(history), self._written
        if isinstance(history, History):
            if w and n >= w:
                tail = history.tail(n - w + 1)
                first = w if tail[0] is self._last else w - 1  # a retried step replaced the last record
                recs = tail[first - (w - 1) :]
            else:
                first, recs = 0, history.tail(n)
        else:
            recs = list(history)
            first = 0
            if w and n >= w and recs[w - 1] is self._last:
                first = w
            elif w and n >= w:
                first = w - 1
            recs = recs[first:]
        return b"".join(_line(first + i, r) for i, r in enumerate(recs))

    def write(self, state: TunerState, session_s: float = 0.0) -> None:
        """Append the new history records, then write ``state`` (``session_s``: this session's wall time [s])."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self._fresh:
            # A fresh run: an earlier run's checkpoint goes first, so that none stands on the new history.
            self.path.unlink(missing_ok=True)
            self._offset = self._written = 0
            self._last = None
        blob = self._new_lines(state.history)
        mode = "r+b" if not self._fresh and self.history_path.exists() else "wb"
        with open(self.history_path, mode) as fh:
            fh.seek(self._offset)
            fh.truncate()  # a torn line of a killed run, or lines no checkpoint stands on
            fh.write(blob)
            fh.flush()
            os.fsync(fh.fileno())
        self._fresh = False
        self._offset += len(blob)
        self._written = len(state.history)
        self._last = state.history[-1] if len(state.history) else None
        prev = state.prev
        jf.io.atomic_write_json(
            self.path,
            {
                "format": FORMAT,
                "fingerprint": self.fingerprint,
                "iteration": state.iteration,
                "iterations": self.iterations,
                "best": state.best,
                "best_theta": None if state.best_theta is None else encode_array(state.best_theta),
                "theta": encode_array(state.theta),
                "opt_state": encode_tree(state.opt_state),
                "prev": None if prev is None else {"theta": encode_array(prev[0]), "state": encode_tree(prev[1])},
                "step_scale": state.step_scale,
                "retries": state.retries,
                "redo": state.redo,
                "n_simulations": state.n_simulations,
                "n_rejected": state.n_rejected,
                "wall_time_s": state.wall_time_s + session_s,
                "history": {"file": self.history_path.name, "records": self._written, "bytes": self._offset},
                "settings": self.data,
            },
        )

    def read(self, template: TunerState) -> TunerState:
        """The state saved at ``path``; ``template`` (a fresh state) gives the optimiser state's structure.

        Raises:
            ValueError: no checkpoint there; not a tune checkpoint (not JSON, truncated); damaged
                (a field missing, of the wrong type or shape, not finite, or a history file that
                does not hold what the checkpoint stands on: the message names the file and the
                field); or another fingerprint (the message names the settings that differ).
        """
        path = self.path
        if not path.exists():
            raise ValueError(f"--resume: no checkpoint at {path}")
        if not path.is_file():
            raise ValueError(f"{path} is not a jaxflex tune checkpoint (not a regular file); {FIX}")
        if path.stat().st_size > MAX_BYTES:
            size = path.stat().st_size
            raise ValueError(f"{path} is not a jaxflex tune checkpoint ({size} bytes, over {MAX_BYTES}); {FIX}")
        try:
            data = json.loads(path.read_bytes().decode("utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise ValueError(
                f"{path} is not a jaxflex tune checkpoint (unreadable or truncated: {exc}); {FIX}"
            ) from None
        if not isinstance(data, dict) or data.get("format") not in (FORMAT, LEGACY_FORMAT):
            what = f"a JSON {type(data).__name__}" if not isinstance(data, dict) else f"format {data.get('format')!r}"
            raise ValueError(f"{path} is not a jaxflex tune checkpoint ({what}, expected format {FORMAT!r}); {FIX}")
        try:
            return self._decode(data, template)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith(str(path)):
                raise
            detail = f"key {exc.args[0]!r} missing" if isinstance(exc, KeyError) else str(exc)
            raise ValueError(f"{path} is a damaged jaxflex tune checkpoint ({detail}); {FIX}") from None

    def _refuse_fingerprint(self, data: dict) -> None:
        saved = data.get("settings")
        diffs = setting_differences(saved, self.data) if isinstance(saved, dict) and self.data is not None else []
        what = "; ".join(diffs) if diffs else f"fingerprint {data['fingerprint']} != {self.fingerprint}"
        raise ValueError(
            f"{self.path} was written for a different problem or tuner settings ({what}); use the same "
            f"configuration to resume it, or start afresh with --overwrite (tuning.tune: overwrite=True)"
        )

    def _decode(self, data: dict, template: TunerState) -> TunerState:
        fp = _field(data, "fingerprint")
        if not isinstance(fp, str):
            raise Damaged(f"fingerprint is {_what(fp)}, expected a string")
        if fp != self.fingerprint:
            self._refuse_fingerprint(data)
        theta_shape = np.shape(template.theta)
        theta = decode_array(_field(data, "theta"), "theta", finite=True)
        if theta.shape != theta_shape:
            raise Damaged(f"theta has shape {theta.shape}, this search space {theta_shape}")
        opt_state = decode_tree(template.opt_state, _field(data, "opt_state"))
        prev = _field(data, "prev")
        if prev is not None:
            if not isinstance(prev, dict):
                raise Damaged(f"prev is {_what(prev)}, expected an object with theta and state, or null")
            prev_theta = decode_array(_field(prev, "theta", "prev."), "prev.theta", finite=True)
            if prev_theta.shape != theta_shape:
                raise Damaged(f"prev.theta has shape {prev_theta.shape}, this search space {theta_shape}")
            prev_state = decode_tree(template.opt_state, _field(prev, "state", "prev."), "prev.state")
            prev = (jnp.asarray(prev_theta), prev_state)
        iteration = _int_field(data, "iteration")
        n_simulations = _int_field(data, "n_simulations")
        n_rejected = _int_field(data, "n_rejected")
        retries = _int_field(data, "retries", default=0)
        step_scale = _float_field(data, "step_scale", 0.0, 1.0, lo_open=True)
        wall = _float_field(data, "wall_time_s", 0.0, math.inf, default=0.0)
        redo = data.get("redo", False)
        if not isinstance(redo, bool):
            raise Damaged(f"redo is {_what(redo)}, expected true or false")
        best = _field(data, "best")
        best_theta = data.get("best_theta")
        if best is not None:
            _check_record(best, "best")
            for key in ("cost", "feasible"):
                _field(best, key, "best.")
            if best_theta is None:
                raise Damaged("best_theta is null, but best is not")
            best_theta = decode_array(best_theta, "best_theta", finite=True)
            if best_theta.shape != theta_shape:
                raise Damaged(f"best_theta has shape {best_theta.shape}, this search space {theta_shape}")
            best_theta = jnp.asarray(best_theta)
        elif best_theta is not None:
            raise Damaged("best is null, but best_theta is not")
        elif iteration > 0:
            raise Damaged(f"best is null after {iteration} iterations")
        if prev is None and iteration > 0:
            raise Damaged(f"prev is null after {iteration} iterations")
        if data["format"] == LEGACY_FORMAT:
            history = _field(data, "history")
            if not isinstance(history, list):
                raise Damaged(f"history is {_what(history)}, not a list")
            for i, rec in enumerate(history):
                _check_record(rec, f"history[{i}]")
            offset = None
        else:
            history, offset = self._read_history(_field(data, "history"))
        state = TunerState(
            theta=jnp.asarray(theta),
            opt_state=opt_state,
            prev=prev,
            iteration=iteration,
            n_simulations=n_simulations,
            n_rejected=n_rejected,
            step_scale=step_scale,
            retries=retries,
            redo=redo,
            best=best,
            best_theta=best_theta,
            history=History(history),
            wall_time_s=wall,
        )
        # Later writes append to the history this checkpoint stands on (a legacy one: written anew).
        self._fresh = offset is None
        if offset is not None:
            self._offset, self._written = offset, len(history)
            self._last = state.history[-1] if history else None
        return state

    def _read_history(self, meta: Any) -> tuple[list, int]:
        """The records of the history file that the checkpoint stands on (its first ``bytes`` bytes)."""
        if not isinstance(meta, dict):
            raise Damaged(f"history is {_what(meta)}, expected an object with file, records and bytes")
        name = _field(meta, "file", "history.")
        if not isinstance(name, str) or name != self.history_path.name:
            raise Damaged(f"history.file is {_what(name)}, expected {self.history_path.name!r}")
        n_records = _int_field(meta, "records")
        n_bytes = _int_field(meta, "bytes")
        hp = self.history_path
        if n_bytes == 0:
            blob = b""
        elif not hp.is_file():
            raise Damaged(f"its history file {hp} is missing (it should hold {n_records} records)")
        else:
            try:
                with open(hp, "rb") as fh:
                    blob = fh.read(n_bytes)
            except OSError as exc:
                raise Damaged(f"its history file {hp} cannot be read: {exc.strerror}") from None
            if len(blob) < n_bytes:
                raise Damaged(f"its history file {hp} holds {len(blob)} bytes, the checkpoint stands on {n_bytes}")
        if blob and not blob.endswith(b"\n"):
            raise Damaged(f"its history file {hp} does not end a line at byte {n_bytes}")
        records: list = []
        for lineno, line in enumerate(blob.splitlines(), 1):
            where = f"{hp.name} line {lineno}"
            try:
                entry = json.loads(line.decode("utf-8"))
            except (UnicodeDecodeError, ValueError, RecursionError) as exc:
                raise Damaged(f"{where} is not JSON ({exc})") from None
            if not isinstance(entry, dict) or set(entry) != {"index", "record"}:
                raise Damaged(f"{where} is {_what(entry)}, expected an object with index and record")
            i = entry["index"]
            if not _is_int(i) or not 0 <= i <= len(records):
                raise Damaged(f"{where}: index is {_what(i)}, expected an integer in [0, {len(records)}]")
            del records[i:]
            records.append(_check_record(entry["record"], f"{where} record"))
        if len(records) != n_records:
            raise Damaged(f"its history file {hp} holds {len(records)} records, the checkpoint {n_records}")
        return records, n_bytes
