"""argparse value types shared by the ``jaxflex`` subcommands.

Each type refuses a bad value with a message that names the value and the valid range;
argparse prefixes it with the option's name.
"""

from __future__ import annotations

import argparse


def non_negative_int(text: str) -> int:
    """A count >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_int(text: str) -> int:
    """A count >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value
