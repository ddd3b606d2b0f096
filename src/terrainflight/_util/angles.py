"""Angle helpers."""

from __future__ import annotations

import math


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [-pi, pi) [rad]."""
    return (a + math.pi) % (2 * math.pi) - math.pi
