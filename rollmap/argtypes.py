"""Argument types for the rollmap commands' numbers (the one place they are defined).

A value out of range is refused while the arguments are parsed, so argparse's message names the
argument (``argument --speed: must be a finite number > 0, got '-0.5'``) and the command exits 2
before it starts anything: a negative speed or duration must never reach a running service, and
a zero must never quietly turn into a default. Only ``argparse`` and ``math`` are imported, so
registering a command stays cheap.
"""

from __future__ import annotations

import argparse
import math
from typing import Callable


def _checked(kind: type, accepts: Callable[[float], bool], expected: str) -> Callable[[str], float]:
    """An argparse ``type`` parsing ``kind`` and keeping only values ``accepts`` holds for."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {expected}, got '{text}'") from None
        if not accepts(value):
            raise argparse.ArgumentTypeError(f"must be {expected}, got '{text}'")
        return value

    return parse


positive_float = _checked(float, lambda v: math.isfinite(v) and v > 0, "a finite number > 0")
finite_float = _checked(float, math.isfinite, "a finite number")
nonzero_float = _checked(float, lambda v: math.isfinite(v) and v != 0, "a finite number other than 0")
non_negative_float = _checked(float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")
positive_int = _checked(int, lambda v: v > 0, "a whole number > 0")
non_negative_int = _checked(int, lambda v: v >= 0, "a whole number >= 0")
tcp_port = _checked(int, lambda v: 1 <= v <= 65535, "a TCP port, 1 to 65535")
