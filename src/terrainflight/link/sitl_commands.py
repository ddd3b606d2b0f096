"""The SITL's command handler: ``COMMAND_LONG`` / ``COMMAND_INT``, each answered by ``COMMAND_ACK``.

Commands as PX4's commander and navigator take them: arm/disarm, take-off,
land, set mode (POSCTL, AUTO.LOITER/TAKEOFF/LAND/MISSION/RTL, OFFBOARD), RTL,
mission start, set mission current, change speed, reposition (goto), request
message, set/get message interval, inject failure
(:class:`~terrainflight.link.sitl_faults.FailureInjection`). Anything else is ``UNSUPPORTED``; a
parameter that is not finite or out of range is ``DENIED`` with a log line,
never an exception.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from terrainflight.link.mission_protocol import MISSION, MissionServer
from terrainflight.link.params import auto_limits
from terrainflight.link.px4 import LOITER, MISSION_AUTO, RTL, Px4Mode, finite, for_autopilot, mavlink
from terrainflight.link.sitl_context import SitlContext
from terrainflight.link.sitl_faults import FailureInjection
from terrainflight.link.sitl_modes import FlightModes
from terrainflight.link.sitl_offboard import MAX_LOCAL_M
from terrainflight.link.sitl_telemetry import Telemetry
from terrainflight.sim.mission_mode import NavItem, NavKind

M = mavlink
GOTO_ACCEPTANCE_M = 0.3
"""A goto (DO_REPOSITION) has arrived within this distance, then holds there [m]."""


class CommandHandler:
    """``COMMAND_LONG`` / ``COMMAND_INT`` of the SITL (see the module docstring).

    Parameters
    ----------
    ctx : SitlContext
        The vehicle's shared state: parameters, home, the estimate.
    modes : FlightModes
        The mode state machine the commands change.
    telemetry : Telemetry
        The streams the interval and request commands set.
    missions : MissionServer
        The stored mission (its length bounds a start or current item).
    failures : FailureInjection
        What ``MAV_CMD_INJECT_FAILURE`` is handed to.
    """

    def __init__(
        self,
        ctx: SitlContext,
        modes: FlightModes,
        telemetry: Telemetry,
        missions: MissionServer,
        failures: FailureInjection,
    ) -> None:
        self.ctx = ctx
        self.modes = modes
        self.telemetry = telemetry
        self.missions = missions
        self.failures = failures

    def handle(self, link: Any, msg: Any) -> None:
        """One ``COMMAND_LONG`` or ``COMMAND_INT`` addressed to the autopilot, acknowledged."""
        if not for_autopilot(msg):
            return
        p = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)]
        if msg.get_type() == "COMMAND_LONG":
            p567 = [float(msg.param5), float(msg.param6), float(msg.param7)]
            frame = None
        else:
            p567 = [float(msg.x), float(msg.y), float(msg.z)]
            frame = int(msg.frame)
        cmd = int(msg.command)
        result = self.command(link, cmd, p, p567, frame)
        link.mav.command_ack_send(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def command(
        self, link: Any, cmd: int, p: Sequence[float], p567: Sequence[float], frame: int | None
    ) -> int:
        """The ``MAV_RESULT`` of one command; ``frame`` is None for ``COMMAND_LONG``."""
        ctx = self.ctx
        modes = self.modes
        ok, denied = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED
        p7 = p567[2]
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if not finite(p[0]):
                ctx.refuse("command", "arm/disarm with a non-finite param1")
                return denied
            return modes.arm() if p[0] >= 0.5 else modes.disarm()
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            if math.isnan(p7):
                height = ctx.params["MIS_TAKEOFF_ALT"].value
            elif finite(p7):
                height = p7 - ctx.home[2]
            else:
                return denied
            return modes.takeoff(height)
        if cmd == M.MAV_CMD_NAV_LAND:
            modes.land()
            return ok
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return modes.set_mode(RTL)
        if cmd == M.MAV_CMD_MISSION_START:
            return modes.set_mode(MISSION_AUTO)
        if cmd == M.MAV_CMD_DO_SET_MISSION_CURRENT:
            if not finite(p[0]) or not 0 <= p[0] < len(self.missions.lists[MISSION]):
                return denied
            modes.mission_set_current(int(p[0]))
            return ok
        if cmd == M.MAV_CMD_DO_REPOSITION:
            return self._reposition(p, p567, frame)
        if cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            if not finite(p[1]) or not 0 < p[1] <= ctx.params["MPC_XY_VEL_MAX"].value:
                return denied
            modes.change_speed(float(p[1]))
            return ok
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if not finite(p[0], p[1]) or (not math.isnan(p[2]) and not finite(p[2])):
                ctx.refuse("command", f"DO_SET_MODE with non-finite parameters {list(p[:3])}")
                return denied
            if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return denied
            if not 0 <= p[1] <= 255 or not (math.isnan(p[2]) or 0 <= p[2] <= 255):
                return denied
            return modes.set_mode(Px4Mode(int(p[1]), int(p[2]) if finite(p[2]) else 0))
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            which = int(p[0]) if finite(p[0]) and 0 <= p[0] < 2**24 else -1
            tel = self.telemetry
            sender: Callable[[], None] | None = {
                M.MAVLINK_MSG_ID_HOME_POSITION: lambda: tel.home(link),
                M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: lambda: tel.autopilot_version(link),
                M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda: tel.extended_sys_state(link),
                M.MAVLINK_MSG_ID_BATTERY_STATUS: lambda: tel.battery_status(link),
                M.MAVLINK_MSG_ID_MESSAGE_INTERVAL: lambda: self._message_interval(link, p[1]),
            }.get(which)
            if sender is None:
                return M.MAV_RESULT_UNSUPPORTED
            sender()
            return ok
        if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.telemetry.autopilot_version(link)
            return ok
        if cmd == M.MAV_CMD_INJECT_FAILURE:
            return self.failures.inject(p[0], p[1], p[2])
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(link, p[0], p[1])
        if cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            self._message_interval(link, p[0])
            return ok
        return M.MAV_RESULT_UNSUPPORTED

    def _set_interval(self, link: Any, msg_id: float, interval_us: float) -> int:
        ctx = self.ctx
        if not finite(msg_id, interval_us) or not 0 <= msg_id < 2**24:
            ctx.refuse("command", "SET_MESSAGE_INTERVAL with non-finite or out-of-range parameters")
            return M.MAV_RESULT_DENIED
        entry = M.mavlink_map.get(int(msg_id))
        name = entry.msgname if entry is not None else ""
        if not self.telemetry.schedule(link).set_interval(name, interval_us, ctx.t):
            return M.MAV_RESULT_DENIED
        ctx.event(f"{name} interval {interval_us:g} us on this link")
        return M.MAV_RESULT_ACCEPTED

    def _message_interval(self, link: Any, msg_id: float) -> None:
        if not finite(msg_id) or not 0 <= msg_id < 2**24:
            return
        entry = M.mavlink_map.get(int(msg_id))
        name = entry.msgname if entry is not None else ""
        link.mav.message_interval_send(int(msg_id), self.telemetry.schedule(link).interval_us(name))

    def _reposition(self, p: Sequence[float], p567: Sequence[float], frame: int | None) -> int:
        """DO_REPOSITION (goto): fly there in a straight leg and hold (PX4 reports AUTO.LOITER)."""
        ctx = self.ctx
        if not self.modes.in_air:
            return M.MAV_RESULT_DENIED
        lat, lon, alt = p567
        if frame is not None:  # COMMAND_INT: degrees * 1e7
            lat, lon = lat * 1e-7, lon * 1e-7
        if not finite(lat, lon) or not (-90 <= lat <= 90 and -180 <= lon <= 180):
            ctx.refuse("command", "DO_REPOSITION without a valid latitude/longitude")
            return M.MAV_RESULT_DENIED
        est = ctx.sim.estimate
        x, y = ctx.geo.from_wgs84(lon, lat)
        if math.isnan(alt):
            z = float(est.p[2])
        elif finite(alt):
            z = alt + (ctx.home[2] if frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT else 0.0)
        else:
            return M.MAV_RESULT_DENIED
        if math.hypot(x - ctx.home[0], y - ctx.home[1]) > MAX_LOCAL_M:
            return M.MAV_RESULT_DENIED
        yaw = math.pi / 2 - math.radians(p[3]) if finite(p[3]) else None
        item = NavItem(0, NavKind.LOITER_UNLIM, np.array([x, y, z]), acceptance_m=GOTO_ACCEPTANCE_M, yaw=yaw)
        limits = auto_limits(ctx.params)
        if finite(p[0]) and p[0] > 0:
            limits = dataclasses.replace(limits, cruise_mps=min(float(p[0]), limits.vel_max_xy))
        self.modes.begin_auto(LOITER, [item], limits)
        ctx.event(f"goto ({x:.1f}, {y:.1f}, {z:.1f}) m")
        return M.MAV_RESULT_ACCEPTED
