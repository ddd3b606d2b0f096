"""The SITL's offboard setpoint intake: ``SET_ATTITUDE_TARGET`` and ``SET_POSITION_TARGET_*``.

:class:`OffboardIntake` checks each setpoint (finite, in range, a type mask and
frame PX4 flies), keeps the last one with its arrival time (the freshness that
``COM_OF_LOSS_T`` judges) and turns a position/velocity target into the
autopilot's attitude setpoint each step through
:class:`~terrainflight.sim.mission_mode.SetpointTracker`, as PX4's position
controller does for an offboard position setpoint.

* ``SET_ATTITUDE_TARGET``: quaternion NED->FRD and normalized thrust; a
  rates-only mask or a (near) zero quaternion is ignored, as on PX4.
* ``SET_POSITION_TARGET_LOCAL_NED`` (frames LOCAL_NED, LOCAL_OFFSET_NED,
  BODY_NED) and ``_GLOBAL_INT`` (GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT):
  position, velocity, acceleration (feed-forward), yaw and yaw rate by their
  type-mask bits; the force flag is refused, as PX4 does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from terrainflight.link.frames import attitude_setpoint_euler, euler_enu_flu_to_ned_frd, ned_to_enu
from terrainflight.link.params import auto_limits
from terrainflight.link.px4 import finite, mavlink
from terrainflight.link.sitl_context import SitlContext
from terrainflight.sim.autopilot import Mode, OffboardSetpoint
from terrainflight.sim.mission_mode import SetpointTracker

M = mavlink
LIFTOFF_M = 0.3
"""A lift-off in OFFBOARD climbs under the autopilot's take-off to this height before the setpoints fly [m]."""
MAX_LOCAL_M = 1.0e5
"""Offboard position setpoints farther than this from home are refused [m]."""
MAX_SPEED_MPS = 50.0
"""Offboard velocity setpoints faster than this are refused [m/s]."""
MAX_ACC_MPS2 = 50.0
"""Offboard acceleration setpoints larger than this are refused [m/s^2]."""
POS_IGNORE = 0b111
VEL_IGNORE = 0b111 << 3
ACC_IGNORE = 0b111 << 6
FORCE_SET = 1 << 9
YAW_IGNORE = 1 << 10
YAW_RATE_IGNORE = 1 << 11


@dataclass
class Target:
    """An offboard position/velocity target in the local ENU frame (None = not given)."""

    p: np.ndarray | None
    v: np.ndarray | None
    a: np.ndarray | None
    yaw: float | None
    yaw_rate: float | None


class OffboardIntake:
    """The last offboard setpoint, its freshness, the offboard kind flown, and the position
    target flown from it.

    Parameters
    ----------
    ctx : SitlContext
        The vehicle's shared state: the autopilot and estimate the setpoints act on.
    step_s : float
        Control step of the SITL [s].
    """

    def __init__(self, ctx: SitlContext, step_s: float) -> None:
        self.ctx = ctx
        self.step_s = step_s
        self.flying: str | None = None
        """Offboard flown by the SITL: None, ``attitude`` or ``position`` (the flight modes start
        and end it; PX4 follows the kind of setpoint that arrives)."""
        self.sp: OffboardSetpoint | None = None
        """The last attitude setpoint."""
        self.target: Target | None = None
        """The last position/velocity target."""
        self.kind: str | None = None
        """Kind of the last offboard setpoint: ``attitude`` or ``position``."""
        self.stamp_ms = -1
        """``time_boot_ms`` the last setpoint carried (lockstep waits for it)."""
        self.t = -math.inf
        """Simulated time the last setpoint arrived [s]."""
        self.count = 0
        self.lock_stalled = False
        """Lockstep gave up waiting; set back by the next setpoint."""
        self._tracker: SetpointTracker | None = None
        self._ext_p: np.ndarray | None = None
        self._ext_yaw: float | None = None

    def fresh(self) -> bool:
        """Whether the last setpoint is younger than ``COM_OF_LOSS_T`` (PX4's offboard check)."""
        return self.ctx.t - self.t <= float(self.ctx.params["COM_OF_LOSS_T"].value)

    def _note(self, stamp_ms: int, kind: str) -> None:
        self.t = self.ctx.t
        self.stamp_ms = int(stamp_ms)
        self.kind = kind
        self.lock_stalled = False
        self.count += 1

    # ------------------------------------------------------------------ intake
    def attitude(self, msg: Any) -> None:
        """``SET_ATTITUDE_TARGET``: checked, kept, and flown at once when attitude offboard runs."""
        ctx = self.ctx
        q = np.asarray(msg.q, float)
        mask = int(msg.type_mask)
        if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-3 or not finite(msg.thrust):
            ctx.refuse("setpoint", "SET_ATTITUDE_TARGET with a non-finite or zero quaternion or thrust")
            return  # PX4 ignores a quaternion of (near) zero norm: it does not count
        if mask & (M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE | M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE):
            ctx.refuse(
                "setpoint", "SET_ATTITUDE_TARGET without attitude or thrust (rates only are not flown)"
            )
            return
        thrust = float(msg.thrust)
        if not -1.0 <= thrust <= 1.0:
            ctx.refuse("setpoint", f"SET_ATTITUDE_TARGET thrust {thrust:g} outside -1..1")
            return
        roll, pitch, yaw = attitude_setpoint_euler(q / np.linalg.norm(q))
        self._note(int(msg.time_boot_ms), "attitude")
        self.sp = OffboardSetpoint(
            roll=float(roll), pitch=float(pitch), yaw=float(yaw), thrust_normalized=max(thrust, 0.0)
        )
        if self.flying == "position":
            self.flying = "attitude"  # PX4 follows the setpoint type that arrives
        if self.flying == "attitude" and ctx.sim.autopilot.mode is Mode.OFFBOARD:
            ctx.sim.autopilot.set_offboard_setpoint(ctx.t, self.sp)

    def position(self, msg: Any, global_frame: bool) -> None:
        """SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT -> a target in the local ENU frame."""
        ctx = self.ctx
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        est = ctx.sim.estimate
        if mask & FORCE_SET:
            ctx.refuse("setpoint", "position target with the force flag (not supported, as on PX4)")
            return
        use_p, use_v, use_a = (mask & POS_IGNORE) == 0, (mask & VEL_IGNORE) == 0, (mask & ACC_IGNORE) == 0
        use_yaw, use_rate = not mask & YAW_IGNORE, not mask & YAW_RATE_IGNORE
        fields = [msg.vx, msg.vy, msg.vz] if use_v else []
        fields += [msg.afx, msg.afy, msg.afz] if use_a else []
        fields += [msg.yaw] if use_yaw else []
        fields += [msg.yaw_rate] if use_rate else []
        if not finite(*(float(f) for f in fields)):
            ctx.refuse("setpoint", "position target with a non-finite field it uses")
            return
        yaw_now_ned = float(euler_enu_flu_to_ned_frd(est.eta)[2])
        p = vel = a = None
        if global_frame:
            if frame not in (M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL):
                ctx.refuse("setpoint", f"SET_POSITION_TARGET_GLOBAL_INT frame {frame} not supported")
                return
            if use_p:
                lat, lon, alt = msg.lat_int * 1e-7, msg.lon_int * 1e-7, float(msg.alt)
                if not (-90 <= lat <= 90 and -180 <= lon <= 180 and finite(alt)):
                    ctx.refuse("setpoint", "global position target off the globe or not finite")
                    return
                x, y = ctx.geo.from_wgs84(lon, lat)
                z = alt + (ctx.home[2] if frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT else 0.0)
                p = np.array([x, y, z])
            rot = 0.0
        else:
            if frame == M.MAV_FRAME_LOCAL_NED:
                rot = 0.0
            elif frame == M.MAV_FRAME_BODY_NED:
                rot = yaw_now_ned  # vectors turn with the heading, position is an offset from here
            elif frame == M.MAV_FRAME_LOCAL_OFFSET_NED:
                rot = 0.0
            else:
                ctx.refuse("setpoint", f"SET_POSITION_TARGET_LOCAL_NED frame {frame} not supported")
                return
            if use_p:
                pos = np.array([float(msg.x), float(msg.y), float(msg.z)])
                if not np.all(np.isfinite(pos)):
                    ctx.refuse("setpoint", "position target with a non-finite position")
                    return
                pos = _turn(pos, rot)
                if frame == M.MAV_FRAME_LOCAL_NED:
                    p = ctx.home + ned_to_enu(pos)
                else:
                    p = est.p + ned_to_enu(pos)
        if use_v:
            vel = ned_to_enu(_turn(np.array([float(msg.vx), float(msg.vy), float(msg.vz)]), rot))
        if use_a:
            a = ned_to_enu(_turn(np.array([float(msg.afx), float(msg.afy), float(msg.afz)]), rot))
        if p is None and vel is None and a is None:
            ctx.refuse("setpoint", "position target without position, velocity or acceleration")
            return
        if (
            (p is not None and float(np.linalg.norm(p - ctx.home)) > MAX_LOCAL_M)
            or (vel is not None and float(np.linalg.norm(vel)) > MAX_SPEED_MPS)
            or (a is not None and float(np.linalg.norm(a)) > MAX_ACC_MPS2)
        ):
            ctx.refuse("setpoint", "position target out of range")
            return
        yaw = math.pi / 2 - float(msg.yaw) if use_yaw else None
        rate = -float(msg.yaw_rate) if use_rate else None
        self.target = Target(p, vel, a, yaw, rate)
        self._note(int(msg.time_boot_ms), "position")
        if self.flying == "attitude":
            self.start_position()

    # ------------------------------------------------------------------ flying the target
    def start_position(self) -> None:
        """Start position offboard: a fresh tracker seeded from the autopilot's state."""
        ctx = self.ctx
        ap = ctx.sim.autopilot
        self.flying = "position"
        self._tracker = SetpointTracker(ctx.vehicle_params, ap.gains, auto_limits(ctx.params))
        self._tracker.seed(ap)
        self._ext_p = ctx.sim.estimate.p.copy()
        self._ext_yaw = float(ctx.sim.estimate.eta[2])

    def wants_climb(self) -> bool:
        """Whether the last setpoint asks a vehicle on the ground to climb (offboard lift-off)."""
        if self.kind == "attitude":
            return (
                self.sp is not None
                and (self.sp.thrust_normalized or 0.0) > 1.05 * self.ctx.sim.autopilot.hover_thrust
            )
        tg = self.target
        if tg is None:
            return False
        gz = self.ctx.ground_z()
        return (tg.p is not None and tg.p[2] > gz + LIFTOFF_M) or (tg.v is not None and tg.v[2] > 0.1)

    def position_step(self) -> OffboardSetpoint | None:
        """The attitude setpoint that flies the position target this step; None when the target
        is at the ground under a vehicle near it: the autopilot then lands (PX4's land detector
        takes over)."""
        ctx = self.ctx
        tg, est, t = self.target, ctx.sim.estimate, ctx.t
        assert tg is not None and self._tracker is not None
        dt = self.step_s
        if self._ext_p is None:
            self._ext_p = est.p.copy()
        if tg.p is not None:
            p_ref = tg.p.copy()
            v_ref = np.zeros(3) if tg.v is None else tg.v
        elif tg.v is not None:
            # velocity control: the reference moves with the setpoint, kept near the vehicle
            self._ext_p = self._ext_p + tg.v * dt
            lag = self._ext_p - est.p
            n = float(np.linalg.norm(lag))
            if n > 1.0:
                self._ext_p = est.p + lag / n
            p_ref, v_ref = self._ext_p, tg.v
        else:
            p_ref, v_ref = est.p.copy(), np.zeros(3)
        if self._ext_yaw is None:
            self._ext_yaw = float(est.eta[2])
        if tg.yaw is not None:
            self._ext_yaw = tg.yaw
        elif tg.yaw_rate is not None:
            self._ext_yaw = (self._ext_yaw + tg.yaw_rate * dt + math.pi) % (2 * math.pi) - math.pi
        gz = ctx.ground_z()
        if est.p[2] - gz < LIFTOFF_M and (
            (tg.p is not None and tg.p[2] < gz + 0.2)
            or (tg.p is None and tg.v is not None and tg.v[2] < -0.05)
        ):
            ctx.sim.autopilot.land(t, est)  # down at the ground: PX4's land detector takes over
            return None
        return self._tracker(t, est, p_ref, v_ref, self._ext_yaw, tg.a)


def _turn(v: np.ndarray, yaw_ned: float) -> np.ndarray:
    """A NED vector given in a frame turned by ``yaw_ned`` [rad] about down, in NED."""
    if yaw_ned == 0.0:
        return v
    c, s = math.cos(yaw_ned), math.sin(yaw_ned)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
