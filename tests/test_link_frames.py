"""Frames and units at the MAVLink boundary: known attitudes and round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest

from terrainflight._util.rotations import euler_to_quat, quat_to_euler, quat_to_rotation
from terrainflight.link.frames import (
    attitude_setpoint_euler,
    attitude_setpoint_quat,
    enu_to_ned,
    euler_enu_flu_to_ned_frd,
    flu_to_frd,
    ned_to_enu,
    normalized_to_thrust,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    thrust_to_normalized,
)
from terrainflight.link.px4 import (
    LAND,
    LOITER,
    OFFBOARD,
    Px4Mode,
    mavlink,
    param_value_from_wire,
    param_value_to_wire,
)
from terrainflight.vehicles.params import GRAVITY


def test_vectors_swap_axes_and_flip_up() -> None:
    assert enu_to_ned([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert ned_to_enu(enu_to_ned([1.0, 2.0, 3.0])).tolist() == [1.0, 2.0, 3.0]
    assert flu_to_frd([0.1, 0.2, 0.3]).tolist() == [0.1, -0.2, -0.3]


def test_known_attitudes() -> None:
    # level, nose north: ENU yaw 90 deg is NED yaw 0, the identity quaternion
    q = attitude_setpoint_quat(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(q, [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    # level, nose east: NED yaw +90 deg
    np.testing.assert_allclose(
        quat_to_euler(attitude_setpoint_quat(0.0, 0.0, 0.0)), [0, 0, math.pi / 2], atol=1e-12
    )
    # nose west: NED yaw -90 deg (270)
    np.testing.assert_allclose(
        quat_to_euler(attitude_setpoint_quat(0, 0, math.pi))[2], -math.pi / 2, atol=1e-12
    )


def test_nose_down_and_right_wing_down_mean_the_same_in_both_frames() -> None:
    for roll, pitch in ((0.0, 0.3), (0.25, 0.0), (-0.2, -0.15)):
        q_enu = euler_to_quat(np.array([roll, pitch, 0.4]))
        q_ned = quat_enu_flu_to_ned_frd(q_enu)
        R_enu, R_ned = quat_to_rotation(q_enu), quat_to_rotation(q_ned)
        nose_enu, nose_ned = R_enu @ [1, 0, 0], R_ned @ [1, 0, 0]
        # the same physical nose direction: its ENU vector, mapped to NED, is the FRD body x in NED
        np.testing.assert_allclose(enu_to_ned(nose_enu), nose_ned, atol=1e-12)
        # body left in FLU is minus body right in FRD
        np.testing.assert_allclose(enu_to_ned(R_enu @ [0, 1, 0]), -(R_ned @ [0, 1, 0]), atol=1e-12)
        # Euler: roll stays, pitch flips sign (FLU +pitch is nose down, FRD +pitch nose up)
        np.testing.assert_allclose(quat_to_euler(q_ned)[:2], [roll, -pitch], atol=1e-12)


def test_round_trips_on_random_attitudes() -> None:
    rng = np.random.default_rng(16)
    for _ in range(200):
        eta = np.array([rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-math.pi, math.pi)])
        q = euler_to_quat(eta)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(quat_ned_frd_to_enu_flu(quat_enu_flu_to_ned_frd(q)), q, atol=1e-12)
        np.testing.assert_allclose(attitude_setpoint_euler(attitude_setpoint_quat(*eta)), eta, atol=1e-9)
        np.testing.assert_allclose(
            quat_to_euler(attitude_setpoint_quat(*eta)), euler_enu_flu_to_ned_frd(eta), atol=1e-9
        )


def test_thrust_normalization_is_linear_through_hover() -> None:
    assert thrust_to_normalized(GRAVITY, 0.42) == pytest.approx(0.42)
    assert thrust_to_normalized(2 * GRAVITY, 0.3) == pytest.approx(0.6)
    assert thrust_to_normalized(100.0, 0.5) == 1.0 and thrust_to_normalized(-1.0, 0.5) == 0.0
    assert normalized_to_thrust(thrust_to_normalized(7.5, 0.35), 0.35) == pytest.approx(7.5)
    with pytest.raises(ValueError):
        thrust_to_normalized(9.0, 1.2)


def test_px4_mode_encoding_and_params() -> None:
    assert OFFBOARD.custom_mode == 6 << 16
    assert LOITER.custom_mode == (4 << 16) | (3 << 24)
    assert Px4Mode.from_custom_mode(LAND.custom_mode) == LAND and LAND.name == "AUTO.LAND"
    assert param_value_from_wire(param_value_to_wire(3, mavlink.MAV_PARAM_TYPE_INT32), 6) == 3
    assert param_value_from_wire(param_value_to_wire(0.25, 9), 9) == pytest.approx(0.25)
