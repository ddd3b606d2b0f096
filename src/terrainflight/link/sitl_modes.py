"""The SITL's flight-mode state machine: PX4's modes driving the simulator's autopilot.

:class:`FlightModes` holds what PX4's commander and navigator decide: armed or
not, the mode the heartbeat reports, the automatic mode being flown
(AUTO.MISSION / AUTO.RTL / goto, each an
:class:`~terrainflight.sim.mission_mode.AutoNav` generating setpoints for the
autopilot), offboard (attitude or position) with its lift-off from the ground,
and the phase names of the truth log. Each step :meth:`FlightModes.drive`
gives the autopilot this step's setpoints and :meth:`FlightModes.follow_autopilot`
reacts to the autopilot's own mode changes (setpoint loss, a hold on a jumped
position estimate, landing).

Mode changes follow PX4's commander: OFFBOARD is accepted armed on the ground
or in the air once the last setpoint is younger than ``COM_OF_LOSS_T`` (a
disarmed vehicle keeps the mode and arming starts it); AUTO.MISSION needs a
mission (from the ground arming starts it with a take-off); AUTO.RTL needs the
vehicle in the air; POSCTL/ALTCTL/AUTO.LOITER in the air hold.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from terrainflight.link.mission_protocol import MISSION, MissionItem, MissionServer
from terrainflight.link.params import auto_limits
from terrainflight.link.px4 import (
    LAND,
    LOITER,
    MISSION_AUTO,
    OFFBOARD,
    POSCTL,
    RTL,
    TAKEOFF,
    AutoMode,
    MainMode,
    Px4Mode,
    finite,
    mavlink,
)
from terrainflight.link.sitl_context import SitlContext
from terrainflight.link.sitl_offboard import LIFTOFF_M, OffboardIntake
from terrainflight.sim.autopilot import Mode
from terrainflight.sim.mission_mode import AutoLimits, AutoNav, AutoStatus, NavItem, NavKind, rtl_items

M = mavlink
DISARM_PREFLIGHT_S = 10.0
"""Armed on the ground without a take-off this long: disarm (PX4 COM_DISARM_PRFLT) [s]."""
FAULT_HOLD_REASON = "position estimate jumped"
"""How the simulator's hold on a jumped position estimate starts its reason: it ends offboard and the
automatic modes (the vehicle reports AUTO.LOITER)."""
NAV_KINDS = {
    M.MAV_CMD_NAV_WAYPOINT: NavKind.WAYPOINT,
    M.MAV_CMD_NAV_TAKEOFF: NavKind.TAKEOFF,
    M.MAV_CMD_NAV_LAND: NavKind.LAND,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: NavKind.RTL,
    M.MAV_CMD_NAV_LOITER_TIME: NavKind.LOITER_TIME,
    M.MAV_CMD_NAV_LOITER_UNLIM: NavKind.LOITER_UNLIM,
    M.MAV_CMD_DO_CHANGE_SPEED: NavKind.SPEED,
}
"""Mission item commands the navigator flies, by their kind in the setpoint generator."""


class FlightModes:
    """Armed state, PX4 mode, automatic modes and offboard of the SITL (see the module docstring).

    Parameters
    ----------
    ctx : SitlContext
        The vehicle's shared state: the simulator the modes drive.
    setpoints : OffboardIntake
        The offboard setpoints (and the offboard kind flown) the modes start, fly and end.
    missions : MissionServer
        The stored mission the automatic mode flies.
    item_reached : callable
        ``item_reached(seq)`` announces a reached mission item (``MISSION_ITEM_REACHED``).
    """

    def __init__(
        self,
        ctx: SitlContext,
        setpoints: OffboardIntake,
        missions: MissionServer,
        item_reached: Callable[[int], None],
    ) -> None:
        self.ctx = ctx
        self.setpoints = setpoints
        self.missions = missions
        self._item_reached = item_reached
        self.armed = False
        """Armed on the ground (in the air the autopilot's own state counts)."""
        self.armed_at = 0.0
        self.ground_mode = POSCTL
        """The mode reported on the ground (and started by arming)."""
        self.phase = "ground"
        """Phase name of the truth log."""
        self.liftoff = False
        """Offboard engaged on the ground: the lift-off waits for a climbing setpoint."""
        self.auto: AutoNav | None = None
        self.auto_mode: Px4Mode | None = None
        self.mission_current = 0
        self.mission_done = False
        self.flew = False
        """A take-off (of any mode) has been started."""
        self._events_seen = 0
        self.offboard_rejections = 0
        self.offboard_losses: list[dict[str, float]] = []
        """Setpoint losses: when the autopilot held (``t``) and when the last setpoint had come [s]."""
        self.reached_log: list[dict[str, float]] = []
        """Mission items reached: ``seq`` and time [s]."""

    # ------------------------------------------------------------------ views
    @property
    def offboard(self) -> str | None:
        """Offboard flown by the SITL: None, ``attitude`` or ``position`` (kept by the intake,
        which follows the kind of setpoint that arrives)."""
        return self.setpoints.flying

    @offboard.setter
    def offboard(self, kind: str | None) -> None:
        self.setpoints.flying = kind

    @property
    def in_air(self) -> bool:
        """Whether the autopilot flies (take-off, hold, offboard, land)."""
        return self.ctx.sim.autopilot.mode not in (Mode.IDLE, Mode.LANDED)

    @property
    def is_armed(self) -> bool:
        """Armed as PX4 reports it (flying, or armed on the ground)."""
        return self.in_air or self.armed

    @property
    def mode(self) -> Px4Mode:
        """The PX4 mode the heartbeat reports."""
        if self.auto is not None and self.auto_mode is not None:
            return self.auto_mode
        if self.offboard is not None:
            return OFFBOARD
        m = self.ctx.sim.autopilot.mode
        if m is Mode.TAKEOFF:
            return TAKEOFF
        if m is Mode.OFFBOARD:
            return OFFBOARD
        if m is Mode.LAND:
            return LAND
        if m is Mode.HOLD:
            return LOITER
        return self.ground_mode

    def landed_state(self) -> int:
        """``EXTENDED_SYS_STATE.landed_state`` from the autopilot's mode."""
        m = self.ctx.sim.autopilot.mode
        if m in (Mode.IDLE, Mode.LANDED):
            return M.MAV_LANDED_STATE_ON_GROUND
        if m is Mode.TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        if m is Mode.LAND:
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    # ------------------------------------------------------------------ arming, take-off, land
    def arm(self) -> int:
        """Arm on the ground (PX4 answers ACCEPTED when already armed); start what the mode does."""
        ctx = self.ctx
        if not self.in_air and not self.armed:
            self.armed, self.armed_at = True, ctx.t
            ctx.event("armed")
            off = self.setpoints
            if (self.ground_mode == OFFBOARD and off.sp is not None) or off.target is not None:
                if self.ground_mode == OFFBOARD and off.fresh():
                    self.engage_offboard()
            elif self.ground_mode == MISSION_AUTO and self.missions.lists[MISSION]:
                self.start_mission()
        return M.MAV_RESULT_ACCEPTED

    def disarm(self) -> int:
        """Disarm on the ground; in the air DENIED."""
        if self.in_air:
            return M.MAV_RESULT_DENIED
        if self.armed:
            self.ctx.event("disarmed (commanded)")
        self.armed = False
        return M.MAV_RESULT_ACCEPTED

    def takeoff(self, height: float) -> int:
        """Take off to ``height`` above the ground [m] (armed, on the ground, 0.5..500 m)."""
        ctx = self.ctx
        if self.in_air or not self.armed or not math.isfinite(height) or not 0.5 <= height <= 500.0:
            return M.MAV_RESULT_DENIED
        ctx.sim.autopilot.takeoff(ctx.t, ctx.sim.estimate, ctx.ground_z() + height)
        self.armed = False  # the autopilot's own armed state takes over in the air
        self.flew = True
        self.phase = "takeoff"
        ctx.event(f"take-off to {height:.2f} m")
        return M.MAV_RESULT_ACCEPTED

    def land(self) -> None:
        """Land where the vehicle is (ends an automatic mode or offboard)."""
        ctx = self.ctx
        if self.in_air:
            self.end_auto()
            ctx.sim.autopilot.land(ctx.t, ctx.sim.estimate)
            self.phase = "land"

    # ------------------------------------------------------------------ mode changes
    def set_mode(self, want: Px4Mode) -> int:
        """A commanded mode change; the ``MAV_RESULT`` PX4's commander gives it."""
        ctx = self.ctx
        ap, est, t = ctx.sim.autopilot, ctx.sim.estimate, ctx.t
        if want.main == MainMode.OFFBOARD:
            if self.offboard is not None:
                return M.MAV_RESULT_ACCEPTED
            off = self.setpoints
            if off.kind is None:
                why = "no offboard setpoint has arrived"
            elif not off.fresh():
                why = (
                    f"the last offboard setpoint is {t - off.t:.2f} s old "
                    f"(COM_OF_LOSS_T {ctx.params['COM_OF_LOSS_T'].value:g} s)"
                )
            else:
                why = ""
            if why:
                self.offboard_rejections += 1
                ctx.event(f"OFFBOARD rejected: {why}")
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            if not self.in_air and not self.armed:
                self.ground_mode = OFFBOARD  # disarmed: the mode is set, arming starts it
                return M.MAV_RESULT_ACCEPTED
            self.engage_offboard()
            return M.MAV_RESULT_ACCEPTED
        if want.main in (MainMode.POSCTL, MainMode.ALTCTL) or (
            want.main == MainMode.AUTO and want.sub == AutoMode.LOITER
        ):
            if self.in_air:
                self.end_auto()
                ap.hold(t, est, reason=f"{want.name} commanded")
                self.phase = "hold"
            else:
                self.ground_mode = want
            return M.MAV_RESULT_ACCEPTED
        if want.main == MainMode.AUTO and want.sub == AutoMode.LAND:
            self.land()
            return M.MAV_RESULT_ACCEPTED
        if want.main == MainMode.AUTO and want.sub == AutoMode.TAKEOFF:
            return self.takeoff(ctx.params["MIS_TAKEOFF_ALT"].value)
        if want.main == MainMode.AUTO and want.sub == AutoMode.MISSION:
            if not self.missions.lists[MISSION]:
                ctx.event("AUTO.MISSION rejected: no mission")
                return M.MAV_RESULT_DENIED
            if not self.in_air and not self.armed:
                self.ground_mode = MISSION_AUTO  # arming starts it
                return M.MAV_RESULT_ACCEPTED
            self.start_mission()
            return M.MAV_RESULT_ACCEPTED
        if want.main == MainMode.AUTO and want.sub == AutoMode.RTL:
            if not self.in_air:
                return M.MAV_RESULT_DENIED
            p = ctx.params
            items = rtl_items(
                est.p, ctx.home, float(p["RTL_RETURN_ALT"].value), float(p["RTL_DESCEND_ALT"].value)
            )
            self.begin_auto(RTL, items, auto_limits(p))
            ctx.event("RTL")
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_UNSUPPORTED

    def engage_offboard(self) -> None:
        """Start offboard on the last setpoint's kind; from the ground through a short lift-off."""
        ctx = self.ctx
        ap, t, off = ctx.sim.autopilot, ctx.t, self.setpoints
        self.end_auto()
        if (off.kind or "attitude") == "position":
            off.start_position()
        else:
            self.offboard = "attitude"
        self.phase = "offboard"
        if not self.in_air:
            self.liftoff = True  # waits in drive() until the setpoint asks to climb
            self.flew = True
            return
        if self.offboard == "attitude":
            assert off.sp is not None
            ap.set_offboard_setpoint(t, off.sp)
            ap.start_offboard(t)

    def start_mission(self) -> None:
        """Fly the stored mission from the current item (from the first after a completed one)."""
        lst = self.missions.lists[MISSION]
        items = [self.nav_item(it) for it in lst]
        start = min(self.mission_current, len(items) - 1) if items else 0
        if self.mission_done:
            start = 0
        self.mission_done = False
        self.begin_auto(MISSION_AUTO, items, auto_limits(self.ctx.params), start)
        self.ctx.event(f"AUTO.MISSION from item {start} of {len(items)}")

    def begin_auto(self, mode: Px4Mode, items: list[NavItem], limits: AutoLimits, start: int = 0) -> None:
        """Fly ``items`` in the automatic mode ``mode`` (a take-off first from the ground)."""
        ctx = self.ctx
        self.offboard = None
        self.liftoff = False
        self.auto = AutoNav(
            ctx.sim.autopilot,
            ctx.vehicle_params,
            limits,
            items,
            start=start,
            takeoff_height_m=float(ctx.params["MIS_TAKEOFF_ALT"].value),
        )
        self.auto_mode = mode
        if not self.in_air:
            self.armed = False
            self.flew = True
        self.phase = {MISSION_AUTO: "mission", RTL: "rtl"}.get(mode, "goto")

    def end_auto(self) -> None:
        """Leave the automatic mode and offboard (the autopilot keeps its own mode)."""
        self.auto = None
        self.auto_mode = None
        self.offboard = None
        self.liftoff = False

    def nav_item(self, it: MissionItem) -> NavItem:
        """A stored mission item in the local ENU frame."""
        ctx = self.ctx
        kind = NAV_KINDS.get(it.command, NavKind.OTHER)
        pos = None
        if kind not in (NavKind.RTL, NavKind.SPEED, NavKind.OTHER):
            lat, lon = it.lat_lon
            if kind in (NavKind.TAKEOFF, NavKind.LAND) and it.x == 0 and it.y == 0:
                x, y = float(ctx.sim.estimate.p[0]), float(ctx.sim.estimate.p[1])  # "here"
            else:
                x, y = ctx.geo.from_wgs84(lon, lat)
            z = it.z + (ctx.home[2] if it.relative_alt else 0.0)
            if kind is NavKind.LAND:
                z = float(ctx.terrain.clearance.height_at(x, y))
            pos = np.array([x, y, z])
        hold = 0.0
        if kind in (NavKind.WAYPOINT, NavKind.LOITER_TIME) and finite(it.param1):
            hold = max(float(it.param1), 0.0)
        acc = float(it.param2) if kind is NavKind.WAYPOINT and finite(it.param2) and it.param2 > 0 else None
        yaw = None
        if kind in (NavKind.WAYPOINT, NavKind.TAKEOFF, NavKind.LAND) and finite(it.param4):
            yaw = math.pi / 2 - math.radians(it.param4)
        speed = float(it.param2) if kind is NavKind.SPEED and finite(it.param2) else None
        return NavItem(it.seq, kind, pos, hold, acc, yaw, speed)

    def change_speed(self, speed: float) -> None:
        """``DO_CHANGE_SPEED``: the cruise speed of the automatic modes [m/s]."""
        self.ctx.params["MPC_XY_CRUISE"].value = speed
        if self.auto is not None:
            self.auto.cruise = speed

    # ------------------------------------------------------------------ mission list events
    def mission_changed(self, mission_type: int) -> None:
        """A mission list was replaced or cleared: restart at item 0 (PX4 holds if it flew it)."""
        if mission_type != MISSION:
            return
        ctx = self.ctx
        self.mission_current = 0
        self.mission_done = False
        ctx.event(f"mission: {len(self.missions.lists[MISSION])} items")
        if self.auto is not None and self.auto_mode == MISSION_AUTO:
            self.end_auto()  # PX4 holds when the mission it flies is replaced
            if self.in_air:
                ctx.sim.autopilot.hold(ctx.t, ctx.sim.estimate, reason="mission changed")
                self.phase = "hold"

    def mission_set_current(self, seq: int) -> None:
        """``MISSION_SET_CURRENT`` / ``DO_SET_MISSION_CURRENT`` of a valid item."""
        self.mission_current = seq
        self.mission_done = False
        if self.auto is not None and self.auto_mode == MISSION_AUTO:
            self.auto.set_current(seq)

    # ------------------------------------------------------------------ each step
    def drive(self) -> None:
        """The SITL's own setpoints for this step: automatic modes, position offboard, lift-off."""
        ctx = self.ctx
        ap, est, t, off = ctx.sim.autopilot, ctx.sim.estimate, ctx.t, self.setpoints
        if self.auto is not None:
            if (
                ap.mode is Mode.HOLD
                and self.auto.state != "start"
                and ap.mode_reason == "offboard setpoint timeout"
            ):
                self.end_auto()
                return
            status = self.auto.step(t, est, ctx.ground_z())
            if self.auto_mode == MISSION_AUTO:
                self._mission_progress(status)
            elif status.finished and self.auto_mode == RTL and ap.mode is Mode.LANDED:
                self.end_auto()
            return
        if self.offboard is None:
            return
        fresh = off.fresh()
        if self.liftoff:
            if not fresh:
                self.liftoff = False
                self.offboard = None
                ctx.event("offboard setpoints lost on the ground")
                return
            if ap.mode in (Mode.IDLE, Mode.LANDED):
                if off.wants_climb():
                    ap.takeoff(t, est, ctx.ground_z() + LIFTOFF_M + 0.2)
                return
            if ap.mode is Mode.TAKEOFF and est.p[2] - ctx.ground_z() < LIFTOFF_M:
                return
            self.liftoff = False
            if self.offboard == "attitude":
                assert off.sp is not None
                ap.set_offboard_setpoint(off.t, off.sp)
                ap.start_offboard(t)
                return
        if self.offboard == "position" and off.target is not None and ap.mode is not Mode.LAND:
            if ap.mode in (Mode.LANDED, Mode.IDLE):
                return
            sp = off.position_step()
            if sp is None:  # at the ground: the autopilot lands
                self.phase = "land"
                return
            ap.set_offboard_setpoint(off.t, sp)  # stamped with the last setpoint: the loss timeout holds
            if ap.mode is not Mode.OFFBOARD and fresh:
                ap.start_offboard(t)

    def _mission_progress(self, status: AutoStatus) -> None:
        """Items reached, the current item and the mission's end, as the navigator reports them."""
        ctx = self.ctx
        for seq in status.reached:
            self.reached_log.append({"seq": seq, "t": ctx.t})
            self._item_reached(seq)
        if status.current != self.mission_current:
            self.mission_current = status.current
        if status.finished and not self.mission_done:
            self.mission_done = True
            ctx.event("mission complete")
        if status.rtl:
            self.set_mode(RTL)

    def follow_autopilot(self) -> None:
        """Phase names and loss actions from the autopilot's own mode changes."""
        ctx = self.ctx
        ap = ctx.sim.autopilot
        while self._events_seen < len(ap.events):
            _, mode, reason = ap.events[self._events_seen]
            self._events_seen += 1
            if reason == "offboard setpoint timeout":
                last = self.setpoints.t
                self.offboard_losses.append({"t": ctx.t, "last_setpoint_t": last})
                ctx.event(f"offboard setpoints lost: hold ({ctx.t - last:.2f} s after the last setpoint)")
                self.end_auto()
                if int(ctx.params["COM_OBL_RC_ACT"].value) == 4:
                    ap.land(ctx.t, ctx.sim.estimate)
                    mode = Mode.LAND.value
            elif mode == Mode.HOLD.value and reason.startswith(FAULT_HOLD_REASON):
                # the simulator's own reaction to a jumped estimate: the vehicle holds (AUTO.LOITER)
                if self.auto is not None or self.offboard is not None:
                    ctx.event(f"failsafe: AUTO.LOITER ({reason})")
                self.end_auto()
            if mode == Mode.LANDED.value:
                if self.offboard is not None:
                    self.ground_mode = OFFBOARD
                if self.auto is not None and self.auto_mode == MISSION_AUTO:
                    # a NAV_LAND item is reached on the land detector, as PX4's MissionBlock has it
                    if self.auto.state == "landing":
                        self._mission_progress(self.auto.step(ctx.t, ctx.sim.estimate, ctx.ground_z()))
                    self.ground_mode = MISSION_AUTO
                self.end_auto()
            if self.auto is not None or self.offboard is not None:
                continue
            self.phase = {
                Mode.HOLD.value: "hold",
                Mode.LAND.value: "land",
                Mode.LANDED.value: "landed",
                Mode.OFFBOARD.value: "offboard",
                Mode.TAKEOFF.value: "takeoff",
            }.get(mode, self.phase)
        if self.armed and not self.in_air and ctx.t - self.armed_at > DISARM_PREFLIGHT_S:
            self.armed = False
            ctx.event("disarmed: no take-off within COM_DISARM_PRFLT")
