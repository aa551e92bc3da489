"""argparse value types shared by the ``jaxflex`` subcommands.

Each type refuses a bad value with a message that names the value and the valid range;
argparse prefixes it with the option's name. The factory is ``jaxflex._validation.int_option``
(the core's own ``jaxflex model --n-elements`` uses it too).
"""

from __future__ import annotations

from jaxflex._validation import int_option

non_negative_int = int_option(0, name="non-negative integer")
positive_int = int_option(1, name="positive integer")

SEED_MAX = 2**63 - 1
"""Largest seed ``jax.random.key`` takes (a signed 64-bit integer; larger ones overflow)."""

seed = int_option(0, SEED_MAX, name="seed")
"""A PRNG seed: an integer from 0 to 2**63 - 1, what ``jax.random.key`` accepts."""
