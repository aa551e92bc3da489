"""argparse value types shared by the ``jaxflex`` subcommands.

Each type refuses a bad value with a message that names the value and the valid range;
argparse prefixes it with the option's name.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable


def _int_at_least(low: int, name: str) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = parse.__qualname__ = name
    parse.__doc__ = f"A count >= {low}."
    return parse


non_negative_int = _int_at_least(0, "non_negative_int")
positive_int = _int_at_least(1, "positive_int")
