"""The one XLA:CPU option jaxflex sets: compile a small loop as one kernel (README, "Speed on the CPU").

XLA:CPU runs a ``while`` loop (what ``jax.lax.scan`` becomes) either as one compiled function or,
once its body is estimated to move more than ``xla_cpu_small_while_loop_byte_threshold`` bytes per
iteration (1024 by default), as a sequence of separately dispatched kernels: one per fusion and per
dot, ~30 per RK4 step of a jaxflex closed loop, each with a dispatch cost that dwarfs its 6-state
arithmetic. One trajectory's loop body moves 4-16 kB, just above the default, so a simulation pays
that dispatch 20 000 times a second of simulated time. Raising the threshold to ``SMALL_LOOP_BYTES``
compiles one trajectory's loop (and its forward-sensitivity and reverse-mode loops) as one function:
on the 2-core benchmark machine, one simulation ~1.6x faster, every-step storage ~4x and the
gradients of the tuning cost 2-8x. Batched loops (a ``vmap`` of hundreds of trajectories, Monte
Carlo) move megabytes per step and keep the dispatched form, whose library matrix products suit them.

XLA reads ``XLA_FLAGS`` once, when JAX starts its CPU backend (at the first computation, not at
``import jax``), so the option is added on ``import jaxflex`` and takes effect when jaxflex is
imported before anything has been computed. Nothing is changed where ``XLA_FLAGS`` already names the
option, where ``JAXFLEX_KEEP_XLA_FLAGS`` is set to anything but an empty string, or where jaxlib is
older than 0.7 (whose CPU runtime has no such option).
"""

from __future__ import annotations

import importlib.metadata
import os
from collections.abc import MutableMapping

SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
SMALL_LOOP_BYTES = 1 << 18
"""Bytes per loop iteration below which XLA:CPU compiles a loop as one function (256 KiB: one
trajectory and a few of them batched; the ``vmap`` of 512 and Monte Carlo batches stay above)."""

OPT_OUT = "JAXFLEX_KEEP_XLA_FLAGS"
MIN_JAXLIB = (0, 7)


def _version(text: str) -> tuple[int, ...]:
    parts = []
    for part in text.split("."):
        digits = "".join(c for c in part if c.isdigit()) if part[:1].isdigit() else ""
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts)


def with_small_loop_option(flags: str, threshold: int = SMALL_LOOP_BYTES) -> str:
    """An ``XLA_FLAGS`` value with the small-loop option added (into an existing
    ``--xla_backend_extra_options=`` list if there is one); unchanged if it names the option."""
    if SMALL_LOOP_OPTION in flags:
        return flags
    entry = f"{SMALL_LOOP_OPTION}={int(threshold)}"
    tokens = flags.split()
    prefix = "--xla_backend_extra_options="
    for i, token in enumerate(tokens):
        if token.startswith(prefix):
            tokens[i] = token + ("," if len(token) > len(prefix) else "") + entry
            break
    else:
        tokens.append(prefix + entry)
    return " ".join(tokens)


def configure(environ: MutableMapping[str, str] | None = None, jaxlib_version: str | None = None) -> bool:
    """Add the small-loop option to ``environ["XLA_FLAGS"]`` (``os.environ`` by default).

    Returns whether the flags changed. Skipped where ``JAXFLEX_KEEP_XLA_FLAGS`` is set, the flags
    already name the option, or jaxlib (``jaxlib_version``, default: the installed one) is < 0.7.
    """
    environ = os.environ if environ is None else environ
    if environ.get(OPT_OUT, ""):
        return False
    if jaxlib_version is None:
        try:
            jaxlib_version = importlib.metadata.version("jaxlib")
        except importlib.metadata.PackageNotFoundError:
            return False
    if _version(jaxlib_version)[:2] < MIN_JAXLIB:
        return False
    old = environ.get("XLA_FLAGS", "")
    new = with_small_loop_option(old)
    if new == old:
        return False
    environ["XLA_FLAGS"] = new
    return True


configure()
