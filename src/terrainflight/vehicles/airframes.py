"""Rotor geometry and the mixer: wrench <-> rotor speeds."""

from __future__ import annotations

import numpy as np

from terrainflight.vehicles.params import Airframe

# --------------------------------------------------------------------------- #
# Hexarotor geometry
# --------------------------------------------------------------------------- #
ROTOR_ANGLES_DEG = (30.0, 90.0, 150.0, 210.0, 270.0, 330.0)
"""Arm directions of the X-hexarotor, measured from body x toward body y [deg]."""
ROTOR_SPIN = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)
"""Spin of each rotor seen from above: +1 counter-clockwise, -1 clockwise.

A counter-clockwise rotor pushes the body clockwise (negative yaw torque).
"""


def allocation_matrix(airframe: Airframe) -> np.ndarray:
    """Map rotor thrusts to the body wrench.

    Parameters
    ----------
    airframe : Airframe

    Returns
    -------
    numpy.ndarray, shape (4, 6)
        ``[T, Mx, My, Mz] = A @ f`` with rotor thrusts ``f = k_n w^2`` [N], the
        collective thrust ``T`` [N] along body z and torques [N m] about body
        x, y, z.
    """
    a = np.deg2rad(ROTOR_ANGLES_DEG)
    arm = airframe.arm_length_m
    spin = np.asarray(ROTOR_SPIN)
    return np.vstack(
        [
            np.ones(6),
            arm * np.sin(a),
            -arm * np.cos(a),
            -spin * airframe.moment_constant_m,
        ]
    )


def wrench_to_rotor_speeds(airframe: Airframe, wrench: np.ndarray) -> np.ndarray:
    """Rotor speeds [rad/s] that produce ``wrench = [T, Mx, My, Mz]`` (N, N m).

    The minimum-norm thrust distribution (pseudo-inverse of
    :func:`allocation_matrix`) is used; negative rotor thrusts, which a wrench
    beyond the vehicle's authority asks for, are clipped to zero, and speeds
    are not saturated (the autopilot's mixer handles saturation).
    """
    f = np.linalg.pinv(allocation_matrix(airframe)) @ np.asarray(wrench, dtype=float)
    return np.sqrt(np.clip(f, 0.0, None) / airframe.thrust_constant)


def rotor_speeds_to_wrench(airframe: Airframe, speeds: np.ndarray) -> np.ndarray:
    """Body wrench ``[T, Mx, My, Mz]`` (N, N m) of rotor speeds [rad/s]."""
    f = airframe.thrust_constant * np.asarray(speeds, dtype=float) ** 2
    return allocation_matrix(airframe) @ f
