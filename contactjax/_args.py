"""argparse types shared by the command-line front ends: one-line errors on bad values."""

from __future__ import annotations

import argparse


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


__all__ = ["positive_int", "seed_int"]
