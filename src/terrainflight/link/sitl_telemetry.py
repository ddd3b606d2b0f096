"""The SITL's telemetry: PX4's streams of the autopilot's estimate, at PX4's rates per link.

:class:`Telemetry` sends, on each link at the rates of its
:class:`~terrainflight.link.streams.StreamSchedule` (PX4's defaults of the link
mode, changed by ``MAV_CMD_SET_MESSAGE_INTERVAL``): ``HEARTBEAT`` (vehicle
type of the airframe, autopilot PX4, PX4's packed ``custom_mode``),
``SYS_STATUS`` (sensor health, with what an injected failure clears) and
``BATTERY_STATUS`` (from :class:`~terrainflight.sim.battery.Battery`),
``ESTIMATOR_STATUS`` (flags and test ratios, a GPS glitch when an injected
GPS failure is rejected), ``ESC_INFO`` and ``ESC_STATUS`` (one ESC per rotor:
online flags, rpm of the true rotor speed, the battery's voltage, the battery
current shared by thrust), ``HOME_POSITION``,
``EXTENDED_SYS_STATE``, ``ATTITUDE`` and ``ATTITUDE_QUATERNION``,
``GPS_RAW_INT`` (the truth plus the estimate's position noise),
``LOCAL_POSITION_NED``, ``ODOMETRY``, ``GLOBAL_POSITION_INT`` and
``MISSION_CURRENT`` (with ``MISSION_ITEM_REACHED`` repeated after a reach).
Everything but GPS is the **estimate**, what PX4 would report, not the truth.
On request it also sends ``AUTOPILOT_VERSION`` (a real version, UID and
capabilities); ``STATUSTEXT`` carries the failure detections.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from terrainflight._util.rotations import quat_to_rotation
from terrainflight.link.esc_messages import ESC_BATCH, esc_info, esc_status
from terrainflight.link.frames import (
    enu_to_ned,
    euler_enu_flu_to_ned_frd,
    flu_to_frd,
    quat_enu_flu_to_ned_frd,
)
from terrainflight.link.mission_protocol import MISSION, MissionServer
from terrainflight.link.px4 import MISSION_AUTO, MainMode, mavlink
from terrainflight.link.sitl_context import SitlContext
from terrainflight.link.sitl_faults import FailureInjection
from terrainflight.link.sitl_modes import FlightModes
from terrainflight.link.streams import StreamSchedule

M = mavlink
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
"""``AUTOPILOT_VERSION.flight_sw_version``: PX4 v1.15.0, release (major, minor, patch, type bytes)."""
UID = 0x7466_5349_544C_0001
"""``AUTOPILOT_VERSION.uid`` of the SITL (non-zero, fixed)."""
HDOP = 0.8
"""Horizontal dilution of precision reported by the simulated GPS [-]."""
SATELLITES = 14
"""Satellites visible to the simulated GPS [-]."""
REACHED_REPEATS = 10
"""``MISSION_ITEM_REACHED`` is sent again with this many ``MISSION_CURRENT`` messages after a reach."""


class Telemetry:
    """The streams of every link (see the module docstring).

    Parameters
    ----------
    ctx : SitlContext
        The vehicle's shared state: the estimate, truth, battery and home reported.
    links : list
        The pymavlink connections, one schedule each.
    link_mode : str
        PX4's link mode of every link (``onboard`` or ``normal``): the default rates.
    modes : FlightModes
        The mode, armed and landed state reported.
    failures : FailureInjection
        The injected failures the health bits and ESC telemetry report.
    missions : MissionServer
        The stored mission ``MISSION_CURRENT`` counts.
    """

    def __init__(
        self,
        ctx: SitlContext,
        links: list[Any],
        link_mode: str,
        modes: FlightModes,
        failures: FailureInjection,
        missions: MissionServer,
    ) -> None:
        self.ctx = ctx
        self.modes = modes
        self.failures = failures
        self.missions = missions
        self.links = links
        self.schedules = [StreamSchedule(link_mode) for _ in links]
        self.reached = -1
        """The last mission item reached (-1: none since the mission changed)."""
        self._reached_repeats = 0
        self._gps_rng = np.random.default_rng(7)
        self._esc_counter = 0

    def schedule(self, link: Any) -> StreamSchedule:
        """The stream schedule of one link."""
        return self.schedules[next(i for i, ln in enumerate(self.links) if ln is link)]

    def mission_changed(self, mission_type: int) -> None:
        """A mission list was replaced or cleared: no item reached of the new one yet."""
        if mission_type == MISSION:
            self.reached = -1

    def item_reached(self, seq: int) -> None:
        """``MISSION_ITEM_REACHED`` on every link now, and again with the next ``MISSION_CURRENT`` messages."""
        self.reached, self._reached_repeats = seq, 0
        for link in self.links:
            link.mav.mission_item_reached_send(seq)

    # ------------------------------------------------------------------ single messages
    def heartbeat(self, link: Any | None = None) -> None:
        """``HEARTBEAT`` on one link (default: all)."""
        modes = self.modes
        mode = modes.mode
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if modes.is_armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if mode.main in (MainMode.POSCTL, MainMode.AUTO, MainMode.OFFBOARD):
            base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode.main in (MainMode.AUTO, MainMode.OFFBOARD):
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_AUTO_ENABLED
        status = M.MAV_STATE_ACTIVE if modes.is_armed else M.MAV_STATE_STANDBY
        args = (self.ctx.mav_type, M.MAV_AUTOPILOT_PX4, base, mode.custom_mode, status)
        for ln in [link] if link is not None else self.links:
            ln.mav.heartbeat_send(*args)

    def home(self, link: Any) -> None:
        """``HOME_POSITION``: where the vehicle started (the local NED origin)."""
        ctx = self.ctx
        lon, lat = ctx.home_lonlat
        link.mav.home_position_send(
            round(lat * 1e7), round(lon * 1e7), round(ctx.home[2] * 1000),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
        )  # fmt: skip

    def extended_sys_state(self, link: Any) -> None:
        """``EXTENDED_SYS_STATE``: the landed state."""
        link.mav.extended_sys_state_send(M.MAV_VTOL_STATE_UNDEFINED, self.modes.landed_state())

    def sys_status(self, link: Any) -> None:
        """``SYS_STATUS``: sensors present and healthy, the battery's voltage, current and charge."""
        s = (
            M.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | M.MAV_SYS_STATUS_SENSOR_GPS
            | M.MAV_SYS_STATUS_PREARM_CHECK
            | M.MAV_SYS_STATUS_SENSOR_BATTERY
            | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | M.MAV_SYS_STATUS_AHRS
        )
        b = self.ctx.battery.state
        link.mav.sys_status_send(
            s, s, s & ~self.failures.unhealthy(), 100, round(b.voltage_v * 1000), min(round(b.current_a * 100), 32767),
            round(b.remaining * 100), 0, 0, 0, 0, 0, 0,
        )  # fmt: skip

    def estimator_status(self, link: Any, ms: int) -> None:
        """``ESTIMATOR_STATUS``: solution flags, test ratios and accuracies of the estimate."""
        f = self.failures
        cfg = self.ctx.sim_config
        link.mav.estimator_status_send(
            ms * 1000, f.estimator_flags(), 0.1, f.position_test_ratio(), 0.1, 0.1, 0.0, 0.0,
            max(cfg.position_noise_m, 0.01), max(cfg.position_noise_m, 0.01),
        )  # fmt: skip

    def escs(self, link: Any, name: str, ms: int) -> None:
        """``ESC_INFO`` or ``ESC_STATUS``, one message per four ESCs (one ESC per rotor, in airframe order)."""
        ctx = self.ctx
        n = ctx.vehicle_params.airframe.rotor_count
        off = self.failures.esc_offline
        w = np.asarray(ctx.sim.state[-n:], float)  # the plant's rotor speeds [rad/s]
        rpm = np.where([(off >> i) & 1 for i in range(n)], 0.0, w * 60.0 / (2.0 * math.pi))
        share = rpm**2 / max(float(np.sum(rpm**2)), 1e-9)
        b = ctx.battery.state
        self._esc_counter += 1
        for first in range(0, n, ESC_BATCH):
            idx = range(first, first + ESC_BATCH)
            if name == "ESC_INFO":
                msg = esc_info(M, first, ms * 1000, self._esc_counter, n, ((1 << n) - 1) & ~off)
            else:
                on = [i < n and not (off >> i) & 1 for i in idx]
                msg = esc_status(
                    M, first, ms * 1000,
                    [round(float(rpm[i])) if i < n else 0 for i in idx],
                    [b.voltage_v if ok else 0.0 for ok in on],
                    [float(b.current_a * share[i]) if ok else 0.0 for i, ok in zip(idx, on, strict=True)],
                )  # fmt: skip
            link.mav.send(msg)

    def statustext(self, severity: int, text: str) -> None:
        """``STATUSTEXT`` on every link (and an event of the truth log)."""
        self.ctx.event(f"STATUSTEXT: {text}")
        for link in self.links:
            link.mav.statustext_send(severity, text.encode()[:50])

    def battery_status(self, link: Any) -> None:
        """``BATTERY_STATUS``: cell voltages, current, charge drawn and remaining."""
        b = self.ctx.battery
        st = b.state
        cell_mv = min(round(st.voltage_v / b.cells * 1000), 65534)
        cells = [cell_mv] * min(b.cells, 10) + [65535] * (10 - min(b.cells, 10))
        link.mav.battery_status_send(
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500, cells,
            min(round(st.current_a * 100), 32767), round(st.drawn_mah), -1, round(st.remaining * 100),
            0, M.MAV_BATTERY_CHARGE_STATE_OK if st.remaining > 0.15 else M.MAV_BATTERY_CHARGE_STATE_LOW,
            [0, 0, 0, 0], 0, 0,
        )  # fmt: skip

    def autopilot_version(self, link: Any) -> None:
        """``AUTOPILOT_VERSION``: PX4's version number, the SITL's UID, the protocol capabilities."""
        caps = (
            M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
        )
        link.mav.autopilot_version_send(
            caps, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0001, UID, [0] * 18
        )

    def mission_current(self, link: Any) -> None:
        """``MISSION_CURRENT`` (item, total, mission state), and a repeated ``MISSION_ITEM_REACHED``."""
        modes = self.modes
        items = self.missions.lists[MISSION]
        if modes.mission_done:
            state = M.MISSION_STATE_COMPLETE
        elif modes.auto is not None and modes.auto_mode == MISSION_AUTO:
            state = M.MISSION_STATE_ACTIVE
        elif not items:
            state = M.MISSION_STATE_NO_MISSION
        else:
            state = M.MISSION_STATE_NOT_STARTED
        seq = min(modes.mission_current, max(len(items) - 1, 0))
        link.mav.mission_current_send(seq, len(items), state, 1 if modes.auto_mode == MISSION_AUTO else 0)
        if self.reached >= 0 and self._reached_repeats < REACHED_REPEATS:
            self._reached_repeats += 1
            link.mav.mission_item_reached_send(self.reached)

    def gps(self, link: Any, ms: int) -> None:
        """``GPS_RAW_INT``: 3-D fix from the true position plus the estimate's position noise."""
        x = self.ctx.sim.state
        cfg = self.ctx.sim_config
        lon, lat = self.ctx.geo.to_wgs84(float(x[0]), float(x[1]))
        rng = self._gps_rng
        sig = cfg.position_noise_m
        lat += rng.normal(0.0, sig) / 111_320.0
        lon += rng.normal(0.0, sig) / (111_320.0 * max(math.cos(math.radians(lat)), 0.01))
        vel = x[3:6]
        speed = math.hypot(float(vel[0]), float(vel[1]))
        cog = (math.degrees(math.atan2(float(vel[0]), float(vel[1]))) % 360.0) if speed > 0.2 else 0.0
        link.mav.gps_raw_int_send(
            ms * 1000, M.GPS_FIX_TYPE_3D_FIX, round(lat * 1e7), round(lon * 1e7), round(float(x[2]) * 1000),
            round(HDOP * 100), round(HDOP * 1.5 * 100), round(speed * 100), round(cog * 100) % 36000, SATELLITES,
            round(float(x[2]) * 1000), max(round(sig * 1000), 1), max(round(sig * 1.5 * 1000), 1),
            max(round(cfg.velocity_noise_mps * 1000), 1), 0, 0,
        )  # fmt: skip

    # ------------------------------------------------------------------ the streams
    def send_due(self) -> None:
        """Every stream due at this step, on every link."""
        ctx = self.ctx
        t, ms = ctx.t, ctx.time_boot_ms
        est = ctx.sim.estimate
        p_ned = enu_to_ned(est.p - ctx.home)
        v_ned = enu_to_ned(est.v)
        q_ned = quat_enu_flu_to_ned_frd(est.q)
        w_frd = flu_to_frd(est.w_b)
        for link, sched in zip(self.links, self.schedules, strict=True):
            for name in sched.due(t):
                self._stream(link, name, ms, est, p_ned, v_ned, q_ned, w_frd)

    def _stream(
        self,
        link: Any,
        name: str,
        ms: int,
        est: Any,
        p_ned: np.ndarray,
        v_ned: np.ndarray,
        q_ned: np.ndarray,
        w_frd: np.ndarray,
    ) -> None:
        mav = link.mav
        if name == "HEARTBEAT":
            self.heartbeat(link)
        elif name == "SYS_STATUS":
            self.sys_status(link)
        elif name == "BATTERY_STATUS":
            self.battery_status(link)
        elif name == "ESTIMATOR_STATUS":
            self.estimator_status(link, ms)
        elif name in ("ESC_INFO", "ESC_STATUS"):
            self.escs(link, name, ms)
        elif name == "HOME_POSITION":
            self.home(link)
        elif name == "MISSION_CURRENT":
            self.mission_current(link)
        elif name == "EXTENDED_SYS_STATE":
            self.extended_sys_state(link)
        elif name == "ATTITUDE_QUATERNION":
            mav.attitude_quaternion_send(ms, *q_ned, *w_frd)
        elif name == "ATTITUDE":
            roll, pitch, yaw = euler_enu_flu_to_ned_frd(est.eta)
            mav.attitude_send(ms, float(roll), float(pitch), float(yaw), *w_frd)
        elif name == "GPS_RAW_INT":
            self.gps(link, ms)
        elif name == "LOCAL_POSITION_NED":
            mav.local_position_ned_send(ms, *p_ned, *v_ned)
        elif name == "ODOMETRY":
            # velocity in the child (body FRD) frame, as PX4 sends it
            R = np.asarray(quat_to_rotation(np.asarray(q_ned, float)), float)
            v_body = R.T @ v_ned
            nan21 = [math.nan] * 21
            mav.odometry_send(
                ms * 1000, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, *p_ned, list(q_ned), *v_body, *w_frd,
                nan21, nan21, 0, M.MAV_ESTIMATOR_TYPE_VIO, 100,
            )  # fmt: skip
        elif name == "GLOBAL_POSITION_INT":
            lon, lat = self.ctx.geo.to_wgs84(float(est.p[0]), float(est.p[1]))
            yaw_ned = euler_enu_flu_to_ned_frd(est.eta)[2]
            mav.global_position_int_send(
                ms,
                round(lat * 1e7),
                round(lon * 1e7),
                round(est.p[2] * 1000),
                round((est.p[2] - self.ctx.home[2]) * 1000),
                *(int(np.clip(round(c * 100), -32767, 32767)) for c in v_ned),
                round(math.degrees(yaw_ned) * 100) % 36000,
            )
