"""MAVLink: the offboard bridge for PX4 vehicles, the SITL vehicle, frame conversions at the boundary.

* :mod:`~terrainflight.link.frames` -- ENU/FLU <-> NED/FRD, quaternion order, normalized thrust;
* :mod:`~terrainflight.link.px4` -- PX4's mode encoding, identities, parameters, opening links;
* :mod:`~terrainflight.link.offboard` -- ``terrainflight offboard``: fly a plan on a PX4 vehicle;
* :mod:`~terrainflight.link.sitl` -- ``terrainflight sitl``: the simulator as a MAVLink vehicle.

See ``docs/link.md``.
"""

from terrainflight.link.frames import (
    attitude_setpoint_euler,
    attitude_setpoint_quat,
    enu_to_ned,
    ned_to_enu,
    normalized_to_thrust,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    thrust_to_normalized,
)

__all__ = [
    "attitude_setpoint_euler",
    "attitude_setpoint_quat",
    "enu_to_ned",
    "ned_to_enu",
    "normalized_to_thrust",
    "quat_enu_flu_to_ned_frd",
    "quat_ned_frd_to_enu_flu",
    "thrust_to_normalized",
]
