"""The faults the offboard bridge sees in a PX4 vehicle's telemetry.

:class:`FaultWatch` reads the latest messages of a
:class:`~terrainflight.link.vehicle.VehicleLink` at every control step and
reports the first fault that appeared after :meth:`FaultWatch.start` (what was
already unhealthy then is the vehicle's normal state, not a fault):

* ``SYS_STATUS``: a sensor bit present and enabled whose health bit is cleared:
  ``MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS`` (motors / ESCs: PX4's ESC check and
  failure detector), ``MAV_SYS_STATUS_SENSOR_GPS``, ``MAV_SYS_STATUS_AHRS``
  (the estimator);
* ``ESTIMATOR_STATUS.flags``: ``ESTIMATOR_GPS_GLITCH`` or ``ESTIMATOR_ACCEL_ERROR``
  set, or ``ESTIMATOR_POS_HORIZ_ABS`` lost;
* ``ESC_INFO`` (where the link's dialect decodes it): an ESC that went offline
  (``info`` bit cleared) or reports ``failure_flags``.

What the bridge does about a fault is :meth:`~terrainflight.link.offboard.OffboardBridge`'s
(``docs/link.md``, "Faults").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from terrainflight.link.px4 import mavlink

M = mavlink
HEALTH_BITS = {
    M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS: ("motor", "motor outputs unhealthy"),
    M.MAV_SYS_STATUS_SENSOR_GPS: ("gps", "GPS unhealthy"),
    M.MAV_SYS_STATUS_AHRS: ("estimator", "AHRS (estimator) unhealthy"),
}
"""``SYS_STATUS`` sensor bits watched: the fault kind and what a cleared health bit means."""
ESTIMATOR_BAD = {
    M.ESTIMATOR_GPS_GLITCH: ("gps", "GPS glitch"),
    M.ESTIMATOR_ACCEL_ERROR: ("estimator", "accelerometer error"),
}
"""``ESTIMATOR_STATUS`` flags that are faults when set."""


@dataclass(frozen=True)
class Fault:
    """A fault the vehicle reports.

    Parameters
    ----------
    kind : str
        ``motor``, ``esc``, ``gps``, ``estimator`` or ``position`` (a jump of the estimate).
    detail : str
        What was seen, naming the message and field.
    t_vehicle : float
        Vehicle time of the telemetry that showed it [s].
    """

    kind: str
    detail: str
    t_vehicle: float


def _sys_status_bad(msg: Any) -> int:
    present = int(msg.onboard_control_sensors_present)
    enabled = int(msg.onboard_control_sensors_enabled)
    return present & enabled & ~int(msg.onboard_control_sensors_health)


def _esc_bad(msg: Any) -> dict[int, str]:
    """ESC index -> what is wrong, from one ``ESC_INFO``: offline ESCs (``info`` is the online
    bitmask of all of them, as PX4 fills it), failure flags of the ESCs of this message."""
    first, count, info = int(msg.index), int(msg.count), int(msg.info)
    out = {i: "offline" for i in range(min(count, 8)) if not info & (1 << i)}
    for j, flags in enumerate(msg.failure_flags):
        i = first + j
        if i < count and int(flags) and i not in out:
            out[i] = f"failure flags 0x{int(flags):04x}"
    return out


class FaultWatch:
    """The first new fault in a vehicle's telemetry (see the module docstring)."""

    def __init__(self) -> None:
        self._health0 = 0
        self._est0 = 0
        self._esc0: dict[int, str] = {}
        self.started = False
        """Whether :meth:`start` has taken the baseline."""

    def start(self, last: dict[str, Any]) -> None:
        """Take what is unhealthy now as the baseline (``last``: the link's latest messages by type)."""
        s, e, esc = last.get("SYS_STATUS"), last.get("ESTIMATOR_STATUS"), last.get("ESC_INFO")
        self._health0 = _sys_status_bad(s.msg) if s is not None else 0
        self._est0 = int(e.msg.flags) if e is not None else 0
        self._esc0 = _esc_bad(esc.msg) if esc is not None else {}
        self.started = True

    def check(self, last: dict[str, Any], t_vehicle: float) -> Fault | None:
        """The first fault that appeared since :meth:`start`, or None (None before ``start``)."""
        if not self.started:
            return None
        s = last.get("SYS_STATUS")
        if s is not None:
            bad = _sys_status_bad(s.msg) & ~self._health0
            for bit, (kind, what) in HEALTH_BITS.items():
                if bad & bit:
                    return Fault(kind, f"SYS_STATUS: {what}", t_vehicle)
        e = last.get("ESTIMATOR_STATUS")
        if e is not None:
            flags = int(e.msg.flags)
            for bit, (kind, what) in ESTIMATOR_BAD.items():
                if flags & bit and not self._est0 & bit:
                    return Fault(kind, f"ESTIMATOR_STATUS: {what}", t_vehicle)
            if self._est0 & M.ESTIMATOR_POS_HORIZ_ABS and not flags & M.ESTIMATOR_POS_HORIZ_ABS:
                return Fault("estimator", "ESTIMATOR_STATUS: horizontal position estimate invalid", t_vehicle)
        esc = last.get("ESC_INFO")
        if esc is not None:
            for i, what in _esc_bad(esc.msg).items():
                if self._esc0.get(i) != what:
                    return Fault("esc", f"ESC_INFO: ESC {i + 1} {what}", t_vehicle)
        return None
