"""Input checks shared by the public API.

Checks run eagerly, at the API boundary, on concrete values only: under ``jit``,
``vmap`` or ``grad`` the values are tracers and only shapes can be checked. A
failed check raises ``ValueError`` naming the parameter, its value and the valid
range, so that a bad input never turns into a NaN trajectory deep inside XLA.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


def is_concrete(*values: Any) -> bool:
    """True when no leaf of ``values`` is a JAX tracer (values can be inspected)."""
    leaves = jax.tree_util.tree_leaves(values)
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


try:  # no transformation active at all: the common eager call, ~1 us instead of a dispatched add
    from jax._src.core import trace_state_clean as _trace_state_clean
except ImportError:  # pragma: no cover - a jax without it takes the probe below
    _trace_state_clean = None


def tracing() -> bool:
    """True while a ``jit`` (or another staging transformation) traces the caller: a new array is
    then one of its tracers. Concrete values can still be evaluated there, but only under
    ``jax.ensure_compile_time_eval``, which runs a jitted function operation by operation."""
    if _trace_state_clean is not None and _trace_state_clean():
        return False
    zero = np.zeros((), np.float32)  # (jnp.zeros(()) is not staged: a scalar broadcast is folded)
    return isinstance(jax.lax.add(zero, zero), jax.core.Tracer)


def fmt(value: Any) -> str:
    """Short, readable rendering of a scalar or array value for error messages."""
    arr = np.asarray(value)
    if arr.ndim == 0:
        return f"{arr.item():.6g}"
    flat = arr.ravel()
    if flat.size <= 8:
        text = ", ".join(f"{v:.6g}" for v in flat)
    else:
        text = ", ".join(f"{v:.6g}" for v in flat[:3]) + ", ..., " + ", ".join(f"{v:.6g}" for v in flat[-3:])
    return f"[{text}]" if arr.ndim == 1 else f"[{text}] (shape {arr.shape})"


def check_finite(name: str, value: Any) -> None:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {fmt(value)}")


def check_positive(name: str, value: Any, *, allow_zero: bool = False) -> None:
    """Raise unless every entry of ``value`` is finite and > 0 (>= 0 with allow_zero)."""
    check_finite(name, value)
    arr = np.asarray(value, dtype=float)
    bad = arr < 0 if allow_zero else arr <= 0
    if np.any(bad):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be {bound}, got {fmt(value)}")


def check_range(name: str, value: Any, lo: float, hi: float, *, lo_open=False, hi_open=False) -> None:
    """Raise unless every entry lies in the interval [lo, hi] (open ends as asked)."""
    check_finite(name, value)
    arr = np.asarray(value, dtype=float)
    below = arr <= lo if lo_open else arr < lo
    above = arr >= hi if hi_open else arr > hi
    if np.any(below | above):
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        raise ValueError(f"{name} must lie in {left}{lo:g}, {hi:g}{right}, got {fmt(value)}")


def check_shape(name: str, value: Any, shape: tuple[int, ...]) -> None:
    got = tuple(np.shape(value))
    if got != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got shape {got}")


def check_numeric(name: str, value: Any) -> None:
    """Raise ``TypeError`` unless ``value`` is a real number or an array of them (int or float:
    not a string, a bool, a complex number or an object). Works on tracers (their dtype)."""
    dtype = getattr(value, "dtype", None)
    if dtype is None:
        if isinstance(value, (str, bytes)):
            raise TypeError(f"{name} must be a real number or an array of them, got the string {value!r}")
        try:
            dtype = np.asarray(value).dtype
        except (TypeError, ValueError):  # ragged nesting
            raise TypeError(f"{name} must be a real number or an array of them, got {value!r}") from None
    if np.dtype(dtype).kind not in "iuf" and not jax.dtypes.issubdtype(dtype, np.floating):
        scalar = np.ndim(value) == 0 and not isinstance(value, jax.core.Tracer)
        kinds = {"U": "strings", "S": "strings", "O": "objects", "b": "bools", "c": "complex numbers"}
        shown = repr(value) if scalar else f"an array of {kinds.get(np.dtype(dtype).kind, np.dtype(dtype).name)}"
        raise TypeError(f"{name} must be a real number or an array of them (int or float), got {shown}")


def check_bool(name: str, value: Any) -> None:
    """Raise ``TypeError`` unless ``value`` is a bool (``True``/``False`` or a numpy bool): a string
    such as ``"no"`` would otherwise count as true."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r} ({type(value).__name__})")


def check_model_finite(model: Any, who: str = "the model", fields: tuple[str, ...] = ("A", "B", "C")) -> None:
    """Raise unless the model's state-space matrices are finite (concrete values only).

    A NaN in the plant would otherwise surface as a numpy ``LinAlgError`` in a decoupling or an
    eigenvalue solver, or as a misleading "not controllable", naming none of the fields.
    """
    values = [getattr(model, name) for name in fields]
    if not is_concrete(*values):
        return
    bad = [name for name, v in zip(fields, values) if not np.all(np.isfinite(np.asarray(v)))]
    if bad:
        raise ValueError(f"{who}'s {', '.join(bad)} hold non-finite values: check the parameters")


def int_option(low: int, high: int | None = None, name: str = "integer"):
    """An ``argparse`` type: an integer in [low, high] (no upper bound with ``high=None``).

    The message of a refused value names the value and the range; argparse prefixes the
    option's name (``argument --samples: expected an integer >= 1, got 'abc'``). ``name``
    is the type's ``__name__``, which argparse prints should anything else go wrong.
    """
    import argparse

    wanted = f"an integer >= {low}" if high is None else f"an integer from {low} to {high}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}") from None
        if value < low or (high is not None and value > high):
            bound = f">= {low}" if high is None else f"from {low} to {high}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        return value

    parse.__name__ = parse.__qualname__ = name
    parse.__doc__ = f"{wanted[0].upper()}{wanted[1:]}."
    return parse
