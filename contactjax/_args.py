"""What the command-line front ends share: argparse types with one-line errors on bad values,
and the error type of the user's bad input.

`UsageError` is the user's mistake (an argument, a setting, an input file): the command line
prints its message on one line and exits with status 2. Any other exception is a bug or a
failure of the run and keeps its traceback (exit status 1), so each command raises UsageError
only from argument parsing, config resolution and input validation (`as_usage_errors`).
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator


class UsageError(ValueError):
    """Bad input from the user: the CLI prints the message on one line and exits with 2."""


@contextlib.contextmanager
def as_usage_errors(*types: type[BaseException]) -> Iterator[None]:
    """Inside the block, `types` (default ValueError, TypeError) are the user's input errors
    and are re-raised as `UsageError`; wrap only code that validates what the user gave."""
    caught = types or (ValueError, TypeError)
    try:
        yield
    except UsageError:
        raise
    except caught as e:
        raise UsageError(str(e)) from e


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (one-line error otherwise)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def seed_int(text: str) -> int:
    """argparse type: a seed in [0, 2^31)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= v < 2**31:
        raise argparse.ArgumentTypeError(f"expected a seed in [0, 2^31), got {v}")
    return v


__all__ = ["UsageError", "as_usage_errors", "positive_int", "seed_int"]
