"""Argument types shared by the subcommands: each rejects bad values with a message naming
what was expected, which argparse prints beside the option's name."""

from __future__ import annotations

import argparse
import math
import sys

__all__ = [
    "add_progress_argument",
    "finite_cost",
    "non_negative_int",
    "positive_float",
    "positive_int",
    "progress_enabled",
]


def _int(text: str, what: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def positive_int(text: str) -> int:
    v = _int(text, "a positive integer")
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def non_negative_int(text: str) -> int:
    v = _int(text, "a non-negative integer")
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {v}")
    return v


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not v > 0 or math.isinf(v):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return v


def add_progress_argument(p: argparse.ArgumentParser) -> None:
    """``--progress/--no-progress``; the default shows progress only when stderr is a terminal."""
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bars on stderr (default: only when stderr is a terminal)",
    )


def progress_enabled(flag: bool | None) -> bool:
    """``--progress`` → True, ``--no-progress`` → False, neither → whether stderr is a terminal."""
    if flag is not None:
        return bool(flag)
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def finite_cost(cost: float) -> str:
    """A cost for a progress bar; a non-finite one (no valid pixel yet) is shown as ``-``."""
    return f"{cost:.5g}" if math.isfinite(cost) else "-"
