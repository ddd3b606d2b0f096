"""Rotations shared by every component: Euler angles (Z-Y-X), quaternions (w, x, y, z)."""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np


def quat_to_rotation(q: Any) -> Any:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (CasADi or NumPy)."""
    lib = ca if isinstance(q, (ca.SX, ca.MX, ca.DM)) else np
    w, x, y, z = q[0], q[1], q[2], q[3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    if lib is ca:
        return ca.vertcat(*[ca.horzcat(*row) for row in rows])
    return np.array(rows, dtype=float)


def as_floats(v: Any) -> list[float]:
    """The entries of a vector as Python floats (an array's ``tolist``: one call, not one per entry)."""
    if isinstance(v, np.ndarray):
        return v.tolist() if v.ndim == 1 else v.ravel().tolist()
    return [float(c) for c in v]


def euler_to_quat(eta: np.ndarray) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` of Z-Y-X Euler angles ``(roll, pitch, yaw)`` [rad]."""
    r, p, y = (0.5 * a for a in as_floats(eta))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles ``(roll, pitch, yaw)`` [rad] of a quaternion ``(w, x, y, z)``."""
    w, x, y, z = as_floats(q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions ``(w, x, y, z)``, shape (4,)."""
    aw, ax, ay, az = as_floats(a)
    bw, bx, by, bz = as_floats(b)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )
