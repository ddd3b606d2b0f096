"""Angle wrapping, the one place every component takes it from."""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [-pi, pi) [rad] (scalar; the control loop's fast path)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def wrap_angles(a: np.ndarray) -> np.ndarray:
    """Every entry of ``a`` wrapped to [-pi, pi) [rad]."""
    return (np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi
