"""Rotor geometry of any multirotor and the allocation: wrench <-> rotor speeds.

An airframe places ``n`` rotors in the body x-y plane (FLU, metres from the centre of
mass), each spinning counter-clockwise (+1) or clockwise (-1) seen from above, either
by a named layout with an arm length or rotor by rotor:

=============  ======  =========================================================
layout         rotors  arm directions (from body x toward body y)
=============  ======  =========================================================
``quad_x``     4       45, 135, 225, 315 deg
``quad_plus``  4       0, 90, 180, 270 deg
``hexa_x``     6       30, 90, ..., 330 deg (the ``friends-hexacopter``)
``hexa_plus``  6       0, 60, ..., 300 deg
``octa_x``     8       22.5, 67.5, ..., 337.5 deg
``octa_plus``  8       0, 45, ..., 315 deg
=============  ======  =========================================================

In a named layout the spins alternate around the circle, the first rotor
counter-clockwise. A counter-clockwise rotor pushes the body clockwise (negative yaw
torque ``-c_m f``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np


class RotorPlace(Protocol):
    """Where a rotor sits and which way it spins (what :class:`~terrainflight.vehicles.params.Rotor` holds)."""

    @property
    def x_m(self) -> float: ...
    @property
    def y_m(self) -> float: ...
    @property
    def spin(self) -> int: ...


class AirframeGeometry(Protocol):
    """What the functions here read of an airframe: its geometry and rotor constants (the fields
    of :class:`~terrainflight.vehicles.params.Airframe`, which this module's callers pass; a
    protocol here, so that this lower module does not import the parameters that use it)."""

    @property
    def rotors(self) -> Sequence[RotorPlace] | None: ...
    @property
    def layout(self) -> str | None: ...
    @property
    def arm_length_m(self) -> float | None: ...
    @property
    def thrust_constant(self) -> float: ...
    @property
    def moment_constant_m(self) -> float: ...


LAYOUTS: dict[str, tuple[int, float]] = {
    "quad_x": (4, 45.0),
    "quad_plus": (4, 0.0),
    "hexa_x": (6, 30.0),
    "hexa_plus": (6, 0.0),
    "octa_x": (8, 22.5),
    "octa_plus": (8, 0.0),
}
"""Named layouts: (rotor count, direction of the first arm [deg])."""

ROTOR_ANGLES_DEG = (30.0, 90.0, 150.0, 210.0, 270.0, 330.0)
"""Arm directions of the ``hexa_x`` layout, from body x toward body y [deg]."""
ROTOR_SPIN = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)
"""Spins of the ``hexa_x`` layout seen from above: +1 counter-clockwise, -1 clockwise."""


def layout_geometry(layout: str, arm_length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotor positions (n, 2) [m, body x-y] and spins (n,) of a named layout."""
    n, first = LAYOUTS[layout]
    angles = np.deg2rad(first + 360.0 / n * np.arange(n))
    positions = arm_length_m * np.column_stack([np.cos(angles), np.sin(angles)])
    spins = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    return positions, spins


def rotor_geometry(airframe: AirframeGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Rotor positions (n, 2) [m, body x-y] and spins (n,) of an airframe."""
    if airframe.rotors is not None:
        positions = np.array([(r.x_m, r.y_m) for r in airframe.rotors], dtype=float)
        spins = np.array([float(r.spin) for r in airframe.rotors])
        return positions, spins
    # the airframe's validator makes sure
    assert airframe.layout is not None and airframe.arm_length_m is not None
    return layout_geometry(airframe.layout, airframe.arm_length_m)


def allocation_matrix(airframe: AirframeGeometry) -> np.ndarray:
    """Map rotor thrusts to the body wrench.

    Parameters
    ----------
    airframe : AirframeGeometry

    Returns
    -------
    numpy.ndarray, shape (4, n)
        ``[T, Mx, My, Mz] = A @ f`` with rotor thrusts ``f = k_n w^2`` [N], the
        collective thrust ``T`` [N] along body z and torques [N m] about body
        x, y, z: a thrust ``f`` at ``(x, y)`` gives ``(y f, -x f)``, its drag torque
        ``-spin c_m f``.
    """
    pos, spin = rotor_geometry(airframe)
    return np.vstack(
        [
            np.ones(pos.shape[0]),
            pos[:, 1],
            -pos[:, 0],
            -spin * airframe.moment_constant_m,
        ]
    )


def wrench_to_rotor_speeds(airframe: AirframeGeometry, wrench: np.ndarray) -> np.ndarray:
    """Rotor speeds [rad/s] that produce ``wrench = [T, Mx, My, Mz]`` (N, N m).

    The minimum-norm thrust distribution (pseudo-inverse of
    :func:`allocation_matrix`) is used; negative rotor thrusts, which a wrench
    beyond the vehicle's authority asks for, are clipped to zero, and speeds
    are not saturated (the autopilot's mixer handles saturation).
    """
    f = np.linalg.pinv(allocation_matrix(airframe)) @ np.asarray(wrench, dtype=float)
    return np.sqrt(np.clip(f, 0.0, None) / airframe.thrust_constant)


def rotor_speeds_to_wrench(airframe: AirframeGeometry, speeds: np.ndarray) -> np.ndarray:
    """Body wrench ``[T, Mx, My, Mz]`` (N, N m) of rotor speeds [rad/s]."""
    f = airframe.thrust_constant * np.asarray(speeds, dtype=float) ** 2
    return allocation_matrix(airframe) @ f
