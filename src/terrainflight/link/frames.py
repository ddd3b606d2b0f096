"""Frames and units at the MAVLink boundary, in one place.

terrainflight works in a local **ENU** frame (x east, y north, z up) with a
**FLU** body frame (x forward, y left, z up); quaternions are ``(w, x, y, z)``
and rotate body vectors into the local frame. PX4 and MAVLink use **NED**
(x north, y east, z down) and **FRD** bodies (x forward, y right, z down);
MAVLink quaternions are ``(w, x, y, z)`` as well and rotate FRD into NED.

The two conversions are fixed rotations by half a turn:

* ENU <-> NED swaps x and y and negates z (a half turn about the axis
  ``(1, 1, 0) / sqrt(2)``), its own inverse;
* FLU <-> FRD negates y and z (a half turn about body x), its own inverse.

So ``q_ned_frd = Q_ENU_NED * q_enu_flu * Q_FLU_FRD``. In Euler angles
(Z-Y-X): roll stays, pitch changes sign, yaw becomes ``pi/2 - yaw``.

Thrust: PX4's offboard attitude setpoint takes a collective thrust
normalized to 0..1; the project's controllers give thrust per unit mass
[m/s^2]. The mapping is linear through the hover point, as PX4's
hover-thrust estimate (``MPC_THR_HOVER``) assumes: ``thrust_normalized =
hover_thrust * a / g``.

The tracker helper's frame module (``terrainflight.control``) was not on
main when this was written; when it lands, these functions should become
thin re-exports of it (one owner of the frame conventions).
"""

from __future__ import annotations

import math

import numpy as np

from terrainflight._util.rotations import euler_to_quat, quat_to_euler
from terrainflight.vehicles.params import GRAVITY

_H = math.sqrt(0.5)
Q_ENU_NED = np.array([0.0, _H, _H, 0.0])
"""Quaternion of the ENU <-> NED change of frame (a half turn about (1, 1, 0)/sqrt 2)."""
Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])
"""Quaternion of the FLU <-> FRD change of body frame (a half turn about body x)."""


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions ``(w, x, y, z)``."""
    aw, ax, ay, az = (float(c) for c in a)
    bw, bx, by, bz = (float(c) for c in b)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _canonical(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


# --------------------------------------------------------------------------- #
# vectors
# --------------------------------------------------------------------------- #
def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """A vector (or array of vectors, last axis 3) from ENU to NED."""
    v = np.asarray(v, float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """A vector (or array of vectors, last axis 3) from NED to ENU (the same swap)."""
    return enu_to_ned(v)


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """A body vector (e.g. body rates) from FLU to FRD."""
    v = np.asarray(v, float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def frd_to_flu(v: np.ndarray) -> np.ndarray:
    """A body vector from FRD to FLU (the same sign change)."""
    return flu_to_frd(v)


# --------------------------------------------------------------------------- #
# attitudes
# --------------------------------------------------------------------------- #
def quat_enu_flu_to_ned_frd(q_enu: np.ndarray) -> np.ndarray:
    """Attitude quaternion body FLU -> ENU to MAVLink's body FRD -> NED, ``(w, x, y, z)``, w >= 0."""
    return _canonical(quat_multiply(quat_multiply(Q_ENU_NED, q_enu), Q_FLU_FRD))


def quat_ned_frd_to_enu_flu(q_ned: np.ndarray) -> np.ndarray:
    """MAVLink attitude quaternion body FRD -> NED to body FLU -> ENU, ``(w, x, y, z)``, w >= 0."""
    return _canonical(quat_multiply(quat_multiply(Q_ENU_NED, q_ned), Q_FLU_FRD))


def euler_enu_to_ned(eta: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles (roll, pitch, yaw) [rad] of an ENU/FLU attitude as NED/FRD angles."""
    r, p, y = (float(a) for a in eta)
    return np.array([r, -p, _wrap(0.5 * math.pi - y)])


def euler_ned_to_enu(eta: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles (roll, pitch, yaw) [rad] of a NED/FRD attitude as ENU/FLU angles."""
    r, p, y = (float(a) for a in eta)
    return np.array([r, -p, _wrap(0.5 * math.pi - y)])


def attitude_setpoint_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """MAVLink quaternion (NED -> FRD attitude, w, x, y, z) of an ENU/FLU Euler setpoint [rad]."""
    return quat_enu_flu_to_ned_frd(euler_to_quat(np.array([roll, pitch, yaw])))


def attitude_setpoint_euler(q_ned: np.ndarray) -> np.ndarray:
    """ENU/FLU Euler angles (roll, pitch, yaw) [rad] of a MAVLink attitude quaternion."""
    return quat_to_euler(quat_ned_frd_to_enu_flu(q_ned))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# --------------------------------------------------------------------------- #
# thrust
# --------------------------------------------------------------------------- #
def thrust_to_normalized(thrust_mps2: float, hover_thrust: float) -> float:
    """PX4 normalized collective thrust (0..1) of a thrust per unit mass [m/s^2].

    Linear through hover: ``hover_thrust`` (``MPC_THR_HOVER``, 0..1) hovers at
    ``g``. Clipped to 0..1.
    """
    if not 0.0 < hover_thrust < 1.0:
        raise ValueError(f"hover thrust {hover_thrust} must lie in (0, 1)")
    return min(max(hover_thrust * float(thrust_mps2) / GRAVITY, 0.0), 1.0)


def normalized_to_thrust(thrust_normalized: float, hover_thrust: float) -> float:
    """Thrust per unit mass [m/s^2] of a PX4 normalized thrust (inverse of :func:`thrust_to_normalized`)."""
    if not 0.0 < hover_thrust < 1.0:
        raise ValueError(f"hover thrust {hover_thrust} must lie in (0, 1)")
    return float(thrust_normalized) / hover_thrust * GRAVITY
