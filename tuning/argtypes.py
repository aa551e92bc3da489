"""argparse value types shared by the ``jaxflex`` subcommands.

Each type refuses a bad value with a message that names the value and the valid range;
argparse prefixes it with the option's name. The factory is ``jaxflex._validation.int_option``
(the core's own ``jaxflex model --n-elements`` uses it too).
"""

from __future__ import annotations

import argparse
import pathlib

from jaxflex._validation import int_option

non_negative_int = int_option(0, name="non-negative integer")
positive_int = int_option(1, name="positive integer")

SEED_MAX = 2**63 - 1
"""Largest seed ``jax.random.key`` takes (a signed 64-bit integer; larger ones overflow)."""

seed = int_option(0, SEED_MAX, name="seed")
"""A PRNG seed: an integer from 0 to 2**63 - 1, what ``jax.random.key`` accepts."""


def path(text: str) -> pathlib.Path:
    """A file or folder name: refuses the empty string, which ``pathlib.Path`` would take as the current folder."""
    if not text:
        raise argparse.ArgumentTypeError("must name a file or folder, got ''")
    return pathlib.Path(text)
