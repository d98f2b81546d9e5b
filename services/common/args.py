"""Argument types every command line shares: finite positive (or >= 0) numbers, bounded integers."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from services.common.msgs import MAX_ROBOTS


def _finite(text: str, ok: Callable[[float], bool], bound: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not ok(value) or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number {bound}, got {text!r}")
    return value


def positive(text: str) -> float:
    """A finite number > 0."""
    return _finite(text, lambda v: v > 0, "> 0")


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    return _finite(text, lambda v: v >= 0, ">= 0")


def integer(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An integer in [lo, hi] (no upper bound if ``hi`` is None)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            bound = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        return value
    return parse


robots = integer(1, MAX_ROBOTS)  # --robots: how many robots a world holds
SEED_MAX = 2**32 - 1  # numpy takes no negative seed, torch none above 2**64 - 1: one range for both
SEED = integer(0, SEED_MAX)  # --seed


def beyond_limit(name: str, value: float, limit: float, unit: str, what: str) -> str | None:
    """Why ``value`` is out of [-limit, limit] (``what`` names the limit), or None: input beyond
    the robot's limits is refused, not scaled down without a word."""
    if abs(value) > limit:
        return f"{name} must be within +-{limit:g} {unit} ({what}), got {value:g}"
    return None
