"""The offboard bridge: fly a plan on a PX4 vehicle from a companion computer.

:func:`run_offboard` (the ``offboard`` command) does, in order:

1. **start-up** -- heartbeat as an onboard controller; wait for the vehicle's
   heartbeat, its local position, attitude and home; read ``MPC_THR_HOVER``
   (unless a hover thrust is given);
2. **pre-flight checks**, each an :class:`~terrainflight.errors.InputError`
   (exit 2) before anything is armed or written: home lies on the plan's
   terrain and its altitude agrees with the DEM (the plan's CRS and origin fit
   the vehicle), the estimate is valid and fresh, the plan starts within
   ``max_start_distance_m`` of the vehicle;
3. **take-off** -- arm and ``MAV_CMD_NAV_TAKEOFF`` to the plan's start height,
   or start from hover when the vehicle already flies;
4. **offboard** -- stream ``SET_ATTITUDE_TARGET`` for more than a second,
   switch with ``MAV_CMD_DO_SET_MODE`` (main mode 6), hand over to the plan's
   start, then follow the plan; the tracker runs at 50 Hz (wall clock, or
   vehicle clock for a lockstep SITL) on ``LOCAL_POSITION_NED`` (or
   ``ODOMETRY``) and ``ATTITUDE_QUATERNION``;
5. **ending** -- AUTO.LAND (waiting for the disarm) or AUTO.LOITER.

Abort conditions (stale telemetry, height above the clearance surface under
``min_m - margin``, tracking error over a limit, the vehicle leaving OFFBOARD,
Ctrl-C) switch the vehicle to AUTO.LOITER and end the flight as ``aborted``
with the reason logged.

Faults the vehicle reports once OFFBOARD is accepted
(:class:`~terrainflight.link.fault_watch.FaultWatch`: unhealthy motor outputs,
GPS or estimator in ``SYS_STATUS``, a GPS glitch in ``ESTIMATOR_STATUS``, an ESC
offline or failing in ``ESC_INFO``) and a jump of the estimate stop the
trajectory instead: the vehicle climbs in AUTO.LOITER to the mission's
``simulation.faults.safe_height_m`` above the highest ground around (where the
envelope allows), holds, and lands (or keeps holding with ``end='hold'``); the
detection and each decision are events of ``flight.json`` with the vehicle
time (``t_vehicle``), and the flight ends ``aborted`` with the fault as reason.

The tracker is the project's one EKF + NMPC wiring, the public
:class:`~terrainflight.control.tracker.Tracker`, built from the plan's mission
(vehicle, controller settings) and run on the vehicle's clock. Its EKF starts
when OFFBOARD is accepted: before that the autopilot flies its own commands,
which the bridge does not know.

Frames: the plan's local ENU frame; the vehicle's local NED origin is placed
in it from ``HOME_POSITION`` (horizontal position from latitude/longitude
through the plan's CRS, height from the DEM's clearance surface at home, where
the vehicle stood), so a GPS altitude offset does not shift the flight.

The log (``flight.json``/``flight.parquet``) follows the simulator's contract;
what a real vehicle cannot know (true state, true force, wind, rotor speeds)
is left empty. It is written whatever ends the flight once the pre-flight
checks have passed (the plan done, an abort, Ctrl-C, SIGTERM, a refused
arming or take-off, an error inside the bridge).

Nonsense from the autopilot's side (undecodable packets, non-finite or
out-of-range samples, modes that do not exist) is rejected by
:class:`~terrainflight.link.vehicle.VehicleLink` with a log line; the bridge
flies on the last good samples and aborts to a hold when they grow older
than the telemetry timeout.
"""

from __future__ import annotations

import math
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from terrainflight._util.files import atomic_write
from terrainflight._util.geo import Georeference
from terrainflight._util.signals import interrupts_end_the_run
from terrainflight.config import Mission, mission_from_dict
from terrainflight.control.nmpc import HoverReference, Reference
from terrainflight.control.tracker import Measurement, Setpoint, Tracker
from terrainflight.errors import InputError, MethodFailure
from terrainflight.flight import mismatched_params
from terrainflight.flight.fly import FAULT_GROUND_RADIUS_M, FAULT_HOLD_S
from terrainflight.io.plan_files import PLAN_JSON, TERRAIN_NPZ, TRAJECTORY_CSV, plan_from_files, write_plan
from terrainflight.io.results import TerrainGrid, load_results
from terrainflight.link.fault_watch import Fault, FaultWatch
from terrainflight.link.frames import thrust_to_normalized
from terrainflight.link.px4 import LAND, LOITER, OFFBOARD, MainMode, mavlink
from terrainflight.link.vehicle import VehicleLink, enu_state
from terrainflight.planning.plan import Plan
from terrainflight.sim.autopilot import StateEstimate
from terrainflight.sim.log import LOG_COLUMNS, ExitStatus, FlightLog, PhaseRecord
from terrainflight.vehicles.dynamics import PLANNER_STATE

M = mavlink
FLYING_STATES = (M.MAV_LANDED_STATE_IN_AIR, M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_LANDING)
HEARTBEAT_LOSS_S = 3.0
"""While the autopilot flies a phase on its own (take-off, landing, hold), no heartbeat for this
long [s] (wall clock) since the later of the last one and the phase's start is a lost vehicle."""
CLIMB_TOLERANCE_M = 0.3
"""A fault climb has reached the safe height within this distance [m]."""
MIN_ROTORS_TO_CLIMB = 6
"""A vehicle with fewer rotors does not climb after a motor or ESC fault (it cannot hold attitude
without one; it lands where it is) [-]."""


@dataclass
class BridgeConfig:
    """Settings of the offboard bridge (units in the names).

    Parameters
    ----------
    url : str
        MAVLink connection (pymavlink form).
    hover_thrust : float, optional
        Normalized hover thrust; default: read ``MPC_THR_HOVER`` from the vehicle.
    end : {'land', 'hold'}
        What the vehicle does after the plan.
    clock : {'wall', 'vehicle'}
        Step the tracker every 20 ms of wall-clock time, or on every 20 ms of
        vehicle time (``ATTITUDE_QUATERNION`` stamps; for a lockstep SITL).
    """

    url: str = "udpin:127.0.0.1:14540"
    hover_thrust: float | None = None
    end: Literal["land", "hold"] = "land"
    clock: Literal["wall", "vehicle"] = "wall"
    rate_hz: float = 50.0
    connect_timeout_s: float = 30.0
    max_start_distance_m: float = 5.0
    max_home_alt_error_m: float = 10.0
    telemetry_timeout_s: float = 0.5
    estimate_jump_m: float = 1.0
    agl_margin_m: float = 1.0
    max_tracking_error_m: float = 3.0
    stream_before_switch_s: float = 1.2
    takeoff_timeout_s: float = 60.0
    land_timeout_s: float = 90.0
    extra: dict[str, Any] = field(default_factory=dict)


class Abort(Exception):
    """An abort condition; the message is the logged reason.

    ``hold`` False: the vehicle already left OFFBOARD (a pilot or ground station took
    over); the bridge must not override that mode with its own hold.
    """

    def __init__(self, reason: str, hold: bool = True) -> None:
        super().__init__(reason)
        self.hold = hold


class FaultDetected(Abort):
    """A fault the vehicle reports (:class:`~terrainflight.link.fault_watch.Fault`): the bridge stops
    the trajectory and flies the fault response instead of a plain hold."""

    def __init__(self, fault: Fault) -> None:
        super().__init__(f"fault: {fault.detail}")
        self.fault = fault


class _Timing:
    """Loop timing: period and compute time statistics, missed periods."""

    def __init__(self, period_s: float, say: Callable[[str], None]) -> None:
        self.period = period_s
        self.say = say
        self.periods: list[float] = []
        self.compute: list[float] = []
        self.missed = 0
        self._last: float | None = None

    def tick(self, start: float, compute_s: float) -> None:
        if self._last is not None:
            d = start - self._last
            self.periods.append(d)
            if d > 1.5 * self.period:
                self.missed += 1
                if self.missed <= 3 or self.missed % 50 == 0:
                    self.say(
                        f"warning: control step {len(self.periods)} came {1e3 * d:.1f} ms after the last "
                        f"(period {1e3 * self.period:.0f} ms; {self.missed} missed so far)"
                    )
        self._last = start
        self.compute.append(compute_s)

    def summary(self) -> dict[str, Any]:
        def stats(v: list[float]) -> dict[str, float | None]:
            a = 1e3 * np.asarray(v, float)
            if not a.size:
                return {"p50": None, "p99": None, "max": None}
            return {
                "p50": float(np.percentile(a, 50)),
                "p99": float(np.percentile(a, 99)),
                "max": float(a.max()),
            }

        return {
            "period_ms": stats(self.periods),
            "step_ms": stats(self.compute),
            "steps": len(self.compute),
            "missed_periods": self.missed,
            "target_period_ms": 1e3 * self.period,
        }


class OffboardBridge:
    """Flies one plan on one vehicle (see the module docstring).

    Parameters
    ----------
    plan : Plan
    mission : Mission
        The mission the plan was made for (vehicle, controller, altitude window).
    terrain : TerrainGrid
        The plan's terrain (``terrain.npz``): home check and height abort.
    geo : Georeference
        The plan's local frame to WGS84.
    config : BridgeConfig
    say : callable, optional
        Status lines (default: stderr).
    """

    def __init__(
        self,
        plan: Plan,
        mission: Mission,
        terrain: TerrainGrid,
        geo: Georeference,
        config: BridgeConfig,
        say: Callable[[str], None] | None = None,
    ) -> None:
        self.plan, self.mission, self.terrain, self.geo, self.config = plan, mission, terrain, geo, config
        self.say = say or (lambda line: print(f"offboard: {line}", file=sys.stderr, flush=True))
        x0, _ = plan.sample(0.0)
        self.start = x0[PLANNER_STATE.sl("p")].copy()
        self.start_yaw = float(x0[PLANNER_STATE.idx("yaw")])
        self.end = plan.sample(plan.duration)[0][PLANNER_STATE.sl("p")].copy()
        self.link: VehicleLink | None = None
        self.origin = np.zeros(3)
        self.hover_thrust = math.nan
        self.hover_source = ""
        self.tracker: Tracker | None = None
        self.rows: list[dict[str, float]] = []
        self.row_phase: list[str] = []
        self.row_mode: list[str] = []
        self.phases: list[PhaseRecord] = []
        self.events: list[dict[str, Any]] = []
        self.timing = _Timing(1.0 / config.rate_hz, self.say)
        self.status = ExitStatus.COMPLETE
        self.reason = "plan flown"
        self._wall0 = time.monotonic()
        self._prev_pos: tuple[float, np.ndarray, np.ndarray] | None = None
        self._in_offboard = False
        self._offboard_wall = math.inf
        self.watch = FaultWatch()

    # ------------------------------------------------------------------ start-up
    def connect(self) -> None:
        """Open the link, wait for the vehicle and its estimate, read the hover thrust, run the checks.

        Raises
        ------
        MethodFailure
            No vehicle heartbeat within ``connect_timeout_s``.
        InputError
            A failed pre-flight check (one line each).
        """
        cfg = self.config
        link = self.link = VehicleLink(cfg.url, say=self.say)
        self.say(f"waiting for a vehicle on {cfg.url}")
        if not link.wait_for(("HEARTBEAT",), cfg.connect_timeout_s):
            raise MethodFailure(f"no vehicle heartbeat on {cfg.url} within {cfg.connect_timeout_s:g} s")
        mode = link.mode
        self.say(f"vehicle system {link.target_system}, mode {mode.name if mode else '?'}")
        link.request_message(M.MAVLINK_MSG_ID_HOME_POSITION)
        link.wait_for(("HOME_POSITION", "ATTITUDE_QUATERNION", "EXTENDED_SYS_STATE"), 5.0)
        if "HOME_POSITION" not in link.last:
            link.request_message(M.MAVLINK_MSG_ID_HOME_POSITION)
            link.wait_for(("HOME_POSITION",), 3.0)
        if cfg.hover_thrust is not None:
            self.hover_thrust, self.hover_source = float(cfg.hover_thrust), "given"
        else:
            value = link.read_param("MPC_THR_HOVER")
            if value is None:
                raise InputError(
                    "vehicle did not answer MPC_THR_HOVER; give the hover thrust with --hover-thrust"
                )
            self.hover_thrust, self.hover_source = float(value), "MPC_THR_HOVER"
        if not 0.05 < self.hover_thrust < 0.95:
            raise InputError(f"hover thrust {self.hover_thrust:g} is outside 0.05..0.95")
        self.say(f"hover thrust {self.hover_thrust:.3f} ({self.hover_source})")
        self._checks()

    def _checks(self) -> None:
        cfg, link = self.config, self.link
        assert link is not None
        if "HOME_POSITION" not in link.last:
            raise InputError("pre-flight: the vehicle sent no HOME_POSITION (no home set?)")
        home = link.last["HOME_POSITION"].msg
        hx, hy = self.geo.from_wgs84(home.longitude / 1e7, home.latitude / 1e7)
        g = self.terrain
        margin = 1.0
        if not (g.x[0] - margin <= hx <= g.x[-1] + margin and g.y[0] - margin <= hy <= g.y[-1] + margin):
            raise InputError(
                f"pre-flight: home ({home.latitude / 1e7:.7f}, {home.longitude / 1e7:.7f}) lies at "
                f"({hx:.1f}, {hy:.1f}) m in the plan's frame, outside its terrain: plan CRS/origin and vehicle disagree"
            )
        ground = float(g.clearance(np.array(hx), np.array(hy)))
        alt = home.altitude / 1000.0
        if (
            abs(alt - float(g.height(np.array(hx), np.array(hy)))) > cfg.max_home_alt_error_m
            and abs(alt - ground) > cfg.max_home_alt_error_m
        ):
            raise InputError(
                f"pre-flight: home altitude {alt:.1f} m differs from the DEM there ({ground:.1f} m) by more "
                f"than {cfg.max_home_alt_error_m:g} m: plan vertical datum and vehicle disagree"
            )
        home_enu = np.array([hx, hy, ground])
        self.origin = home_enu - np.array([home.y, home.x, -home.z])
        # estimate valid and fresh
        end = time.monotonic() + 3.0
        while link.telemetry_age() > cfg.telemetry_timeout_s and time.monotonic() < end:
            link.pump(0.05)
        est = self._estimate()
        if est is None or link.telemetry_age() > cfg.telemetry_timeout_s:
            raise InputError(
                "pre-flight: no valid estimate (no fresh LOCAL_POSITION_NED/ODOMETRY and ATTITUDE_QUATERNION)"
            )
        if not (np.all(np.isfinite(est.p)) and np.all(np.isfinite(est.v)) and np.all(np.isfinite(est.q))):
            raise InputError("pre-flight: the vehicle's estimate is not finite")
        d = float(np.hypot(*(est.p[:2] - self.start[:2])))
        if d > cfg.max_start_distance_m:
            raise InputError(
                f"pre-flight: the plan starts {d:.1f} m from the vehicle (limit {cfg.max_start_distance_m:g} m)"
            )
        self.say(
            f"pre-flight checks passed: home at ({hx:.2f}, {hy:.2f}, {ground:.2f}) m, plan start {d:.2f} m away"
        )

    # ------------------------------------------------------------------ state
    def _estimate(self) -> StateEstimate | None:
        link = self.link
        assert link is not None
        loc, att = link.local_state(), link.attitude()
        if loc is None or att is None:
            return None
        t_pos, p_ned, v_ned = loc
        t_att, q, w = att
        p, v = enu_state(self.origin, p_ned, v_ned)
        # position arrives at 30 Hz, attitude at 50 Hz: carry the position to the attitude's time
        lead = t_att - t_pos
        if 0.0 < lead < 0.1:
            p = p + v * lead
        return StateEstimate(max(t_pos, t_att), p, v, q, w)

    def _check_estimate(self, est: StateEstimate, phase: str, ref: np.ndarray | None) -> None:
        cfg, link = self.config, self.link
        assert link is not None
        age = link.telemetry_age()
        if age > cfg.telemetry_timeout_s:
            raise Abort(
                f"telemetry stale: no position/attitude for {age:.2f} s (limit {cfg.telemetry_timeout_s:g} s)"
            )
        for severity, text in link.take_texts():
            self._event("mavlink", f"vehicle says ({severity}): {text}", t_vehicle=est.t)
        fault = self.watch.check(link.last, est.t)
        if fault is not None:
            raise FaultDetected(fault)
        loc = link.local_state()
        assert loc is not None
        if self._prev_pos is not None and loc[0] > self._prev_pos[0]:
            t0, p0, v0 = self._prev_pos
            pred = p0 + v0 * (loc[0] - t0)
            jump = float(np.linalg.norm(loc[1] - pred))
            if jump > cfg.estimate_jump_m:
                raise FaultDetected(
                    Fault(
                        "position", f"estimate jump of {jump:.2f} m (limit {cfg.estimate_jump_m:g} m)", loc[0]
                    )
                )
        if self._prev_pos is None or loc[0] > self._prev_pos[0]:
            self._prev_pos = loc
        h_min = self.mission.altitude.min_m - cfg.agl_margin_m
        agl = float(est.p[2] - self.terrain.clearance(np.array(est.p[0]), np.array(est.p[1])))
        if phase == "follow" and agl < h_min:
            raise Abort(f"height above the clearance surface {agl:.2f} m under {h_min:.2f} m")
        if phase == "follow" and ref is not None:
            err = float(np.linalg.norm(est.p - ref))
            if err > cfg.max_tracking_error_m:
                raise Abort(f"tracking error {err:.2f} m over {cfg.max_tracking_error_m:g} m")
        hb = link.last.get("HEARTBEAT")
        if self._in_offboard and hb is not None and hb.wall > self._offboard_wall:
            mode = link.mode
            if mode is not None and mode.main != MainMode.OFFBOARD:
                raise Abort(f"vehicle left OFFBOARD (now {mode.name}); leaving it in that mode", hold=False)

    # ------------------------------------------------------------------ logging
    def _row(
        self, phase: str, est: StateEstimate | None, sp: Setpoint | None, extra: dict[str, float]
    ) -> None:
        nan = math.nan
        row: dict[str, float] = dict.fromkeys((c for c, _, _ in LOG_COLUMNS), nan)
        row["t"] = time.monotonic() - self._wall0
        if est is not None:
            row.update(zip(("x_est", "y_est", "z_est"), est.p, strict=True))
            row.update(zip(("vx_est", "vy_est", "vz_est"), est.v, strict=True))
            row.update(zip(("roll_est", "pitch_est", "yaw_est"), est.eta, strict=True))
            tz = float(self.terrain.height(np.array(est.p[0]), np.array(est.p[1])))
            cz = float(self.terrain.clearance(np.array(est.p[0]), np.array(est.p[1])))
            row["terrain_z"], row["clearance_z"], row["agl"] = tz, cz, float(est.p[2]) - cz
            extra = {"t_vehicle": est.t, **extra}
        ls = self.link.landed_state if self.link is not None else None
        row["airborne"] = nan if ls is None else (1.0 if ls in FLYING_STATES else 0.0)
        if sp is not None:
            row.update(zip(("x_ref", "y_ref", "z_ref"), sp.reference_position, strict=True))
            row.update(zip(("fx_est", "fy_est", "fz_est"), sp.force_estimate, strict=True))
            row["thrust_cmd"] = sp.thrust_mps2
            row["roll_cmd"], row["pitch_cmd"], row["yaw_cmd"] = sp.roll, sp.pitch, sp.yaw
            row["solve_time_ms"] = 1e3 * sp.solve_time_s
            row["controller_ok"] = 1.0 if sp.ok else 0.0
            extra = {"mpc_qp_iterations": float(sp.qp_iterations), **extra}
        row.update(extra)
        self.rows.append(row)
        self.row_phase.append(phase)
        mode = self.link.mode if self.link is not None else None
        self.row_mode.append(mode.name if mode is not None else "")

    def _phase(self, name: str) -> PhaseRecord:
        if self.phases and math.isnan(self.phases[-1].end):
            self._end_phase("done", "next phase")
        rec = PhaseRecord(name, "mavlink", time.monotonic() - self._wall0)
        self.phases.append(rec)
        return rec

    def _end_phase(self, status: str, reason: str) -> None:
        rec = self.phases[-1]
        rec.end, rec.status, rec.reason = time.monotonic() - self._wall0, status, reason

    def _event(self, kind: str, detail: str, **extra: float) -> None:
        """An event at the bridge's clock ``t`` [s]; ``extra`` adds fields (``t_vehicle`` [s])."""
        self.events.append({"t": time.monotonic() - self._wall0, "kind": kind, "detail": detail, **extra})
        self.say(detail)

    # ------------------------------------------------------------------ flight
    def _wait_state(self, phase: str, done: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Log at 10 Hz while the autopilot flies on its own, until ``done()`` (bounded)."""
        link = self.link
        assert link is not None
        start = time.monotonic()
        end = start + timeout_s
        while not done():
            if time.monotonic() > end:
                raise Abort(f"{what} not done after {timeout_s:g} s")
            link.pump(0.1)
            # a gap counts from the phase's start: a lockstep vehicle sends no heartbeat while the
            # bridge itself is busy before the phase (building the tracker), and is not lost then
            if min(link.age("HEARTBEAT"), time.monotonic() - start) > HEARTBEAT_LOSS_S:
                raise Abort(f"vehicle heartbeat lost during {phase}")
            self._row(phase, self._estimate(), None, {})

    def _takeoff(self) -> None:
        link = self.link
        assert link is not None
        est = self._estimate()
        assert est is not None
        home = link.last["HOME_POSITION"].msg
        height = float(self.start[2] - self._home_z())
        self._phase("takeoff")
        r = link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        if r != M.MAV_RESULT_ACCEPTED:
            raise MethodFailure(f"arming refused by the vehicle (result {r})")
        self._event("mavlink", "armed")
        alt = home.altitude / 1000.0 + height
        r = link.command(M.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan, alt)
        if r != M.MAV_RESULT_ACCEPTED:
            link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
            raise MethodFailure(f"take-off refused by the vehicle (result {r})")
        self._event("mavlink", f"take-off to {height:.2f} m above home")

        def reached() -> bool:
            e = self._estimate()
            mode = link.mode
            return (
                e is not None
                and link.landed_state == M.MAV_LANDED_STATE_IN_AIR
                and abs(e.p[2] - self.start[2]) < 0.2
                and abs(e.v[2]) < 0.2
                and mode is not None
                and mode.name != "AUTO.TAKEOFF"
            )

        self._wait_state("takeoff", reached, self.config.takeoff_timeout_s, "take-off")
        self._end_phase("done", "reached take-off height")

    def _home_z(self) -> float:
        link = self.link
        assert link is not None
        home = link.last["HOME_POSITION"].msg
        return float(self.origin[2] - home.z)

    def _control(
        self,
        phase: str,
        reference: Reference,
        t0: float | None,
        until: Callable[[float, StateEstimate], bool],
        max_s: float,
        on_step: Callable[[float], None] | None = None,
    ) -> float:
        """Run the tracker on ``reference`` until ``until(t, est)``; returns the vehicle time it started."""
        cfg, link, tracker = self.config, self.link, self.tracker
        assert link is not None and tracker is not None
        est = self._estimate()
        assert est is not None
        t_start = est.t if t0 is None else t0
        tracker.track(reference, t_start)
        period = 1.0 / cfg.rate_hz
        wall_start = time.monotonic()
        next_wall = wall_start
        last_t = -math.inf
        self._phase(phase)
        while True:
            if cfg.clock == "wall":
                delay = next_wall - time.monotonic()
                link.pump(max(delay, 0.0))
                while time.monotonic() < next_wall:
                    link.pump(next_wall - time.monotonic())
                next_wall += period
                if next_wall < time.monotonic() - period:
                    next_wall = time.monotonic() + period  # fell behind: do not try to catch up
            else:
                end = time.monotonic() + cfg.telemetry_timeout_s
                while time.monotonic() < end:
                    att = link.attitude()
                    if att is not None and att[0] >= last_t + period - 1e-4:
                        break
                    link.pump(0.002)
            step0 = time.monotonic()
            est = self._estimate()
            if est is None:
                raise Abort("telemetry stale: no estimate")
            x_ref = reference.sample(max(est.t - t_start, 0.0))[0][PLANNER_STATE.sl("p")]
            self._check_estimate(est, phase, np.asarray(x_ref, float))
            att = link.attitude()
            assert att is not None
            last_t = att[0]
            sp = tracker.update(est.t, Measurement.from_quaternion(est.p, est.v, est.q))
            thrust = thrust_to_normalized(sp.thrust_mps2, self.hover_thrust)
            link.send_attitude_target(round(att[0] * 1000), sp.quaternion_ned_frd(), thrust)
            compute = time.monotonic() - step0
            self.timing.tick(est.t if cfg.clock == "vehicle" else step0, compute)
            self._row(phase, est, sp, {"thrust_normalized": thrust, "step_time_ms": 1e3 * compute})
            if on_step is not None:
                on_step(est.t)
            if until(est.t, est):
                self._end_phase("done", "condition met")
                return t_start
            if time.monotonic() - wall_start > max_s and cfg.clock == "wall":
                raise Abort(f"{phase} not done after {max_s:g} s")

    def fly(self) -> None:
        """Take off (or start from hover), fly the plan in OFFBOARD, then land or hold."""
        cfg, link = self.config, self.link
        assert link is not None
        self.say("building the tracker (EKF + NMPC)")

        # the controller's belief of the vehicle, as in the in-process flight
        self.tracker = Tracker(mismatched_params(self.mission)[1], self.mission.controller)
        try:
            if link.landed_state in FLYING_STATES:
                self._event("mavlink", "vehicle already flying: starting from hover")
            else:
                self._takeoff()
            hover = HoverReference(
                (float(self.start[0]), float(self.start[1]), float(self.start[2])), self.start_yaw
            )
            # stream setpoints before asking for OFFBOARD (PX4 wants > 1 s at >= 2 Hz)
            t_stream: list[float] = []

            def streamed(t: float, est: StateEstimate) -> bool:
                if not t_stream:
                    t_stream.append(t)
                return t - t_stream[0] >= cfg.stream_before_switch_s

            self._control("stream", hover, None, streamed, 10.0)
            r = link.set_mode(OFFBOARD, tries=1, wait_s=0.5)
            if r != M.MAV_RESULT_ACCEPTED:
                raise Abort(f"the vehicle refused OFFBOARD (result {r})")
            self._event("mavlink", "OFFBOARD accepted")
            self._in_offboard, self._offboard_wall = True, time.monotonic()
            self.watch.start(link.last)  # what is unhealthy now is the vehicle's normal state
            self.tracker.reset_estimator()  # from now on the vehicle flies the tracker's commands
            start = self.start
            settle: list[float] = []

            def settled(t: float, est: StateEstimate) -> bool:
                if not settle:
                    settle.append(t)
                near = np.linalg.norm(est.p - start) < 0.05 and np.linalg.norm(est.v) < 0.1
                return (t - settle[0] > 2.0 and near) or t - settle[0] > 10.0

            self._control("handover", hover, None, settled, 30.0)
            plan, end = self.plan, self.end

            def done(t: float, est: StateEstimate) -> bool:
                return bool(
                    t - t0[0] >= plan.duration
                    and np.linalg.norm(est.p - end) < 0.3
                    and np.linalg.norm(est.v) < 0.3
                )

            est = self._estimate()
            assert est is not None
            t0 = [est.t]
            self._control("follow", plan, t0[0], done, plan.duration + 20.0)
            self._in_offboard = False
            self._finish_flight()
        except FaultDetected as exc:
            try:
                self._fault_response(exc.fault)
            except (Abort, KeyboardInterrupt) as again:
                self._abort(str(again) if isinstance(again, Abort) else "interrupted (Ctrl-C)")
            except Exception as again:
                self.say(traceback.format_exc().rstrip())
                self._abort(f"error: {type(again).__name__}: {again}")
        except (Abort, KeyboardInterrupt) as exc:
            reason = str(exc) if isinstance(exc, Abort) else "interrupted (Ctrl-C)"
            self._abort(reason, hold=not isinstance(exc, Abort) or exc.hold)
        except MethodFailure as exc:  # the vehicle refused arming or take-off: nothing flew
            self.status, self.reason = ExitStatus.ABORTED, str(exc)
            if self.phases and math.isnan(self.phases[-1].end):
                self._end_phase("aborted", str(exc))
            raise
        except Exception as exc:  # a failure inside the bridge: the vehicle holds, the log is kept
            self.say(traceback.format_exc().rstrip())
            self._abort(f"error: {type(exc).__name__}: {exc}")

    def _finish_flight(self) -> None:
        link = self.link
        assert link is not None
        if self.config.end == "hold":
            r = link.set_mode(LOITER)
            self._event("mavlink", f"plan done: AUTO.LOITER (result {r})")
            return
        self._land("plan done")

    def _land(self, why: str) -> None:
        """AUTO.LAND, then wait for the landing and the disarm (phase ``land``)."""
        link = self.link
        assert link is not None
        r = link.set_mode(LAND)
        self._event("mavlink", f"{why}: AUTO.LAND (result {r})")
        if r != M.MAV_RESULT_ACCEPTED:
            raise Abort(f"the vehicle refused AUTO.LAND (result {r})")
        self._phase("land")
        self._wait_state(
            "land",
            lambda: not link.armed and link.landed_state == M.MAV_LANDED_STATE_ON_GROUND,
            self.config.land_timeout_s,
            "landing",
        )
        self._end_phase("done", "landed and disarmed")
        self._event("mavlink", "landed and disarmed")

    def _highest_ground(self, x: float, y: float) -> float:
        """The highest clearance surface within ``FAULT_GROUND_RADIUS_M`` of ``(x, y)`` (5 x 5 samples) [m]."""
        g = np.linspace(-FAULT_GROUND_RADIUS_M, FAULT_GROUND_RADIUS_M, 5)
        gx, gy = np.meshgrid(x + g, y + g)
        z = np.asarray(self.terrain.clearance(gx.ravel(), gy.ravel()), float)
        below = float(self.terrain.clearance(np.array(x), np.array(y)))
        return float(np.nanmax(np.append(z, below)))

    def _fault_response(self, fault: Fault) -> None:
        """What the bridge does on a fault the vehicle reports (``docs/link.md``, "Faults").

        The trajectory stops (no more setpoints); the vehicle climbs in AUTO.LOITER
        (``MAV_CMD_DO_REPOSITION`` here, at the safe height) to ``simulation.faults.safe_height_m``
        above the highest clearance surface within ``FAULT_GROUND_RADIUS_M`` (where it is higher
        already it stays; after a motor or ESC fault a vehicle of fewer than six rotors does not
        climb), holds ``FAULT_HOLD_S`` of vehicle time there and lands (AUTO.LAND), or keeps
        holding with ``end='hold'``. Each step is an event with the vehicle time.
        """
        link = self.link
        assert link is not None
        self._in_offboard = False
        reason = f"fault: {fault.detail}"
        self.status, self.reason = ExitStatus.ABORTED, reason
        if self.phases and math.isnan(self.phases[-1].end):
            self._end_phase("aborted", reason)
        self._event("fault_detected", f"{fault.kind}: {fault.detail}", t_vehicle=fault.t_vehicle)
        est = self._estimate()
        assert est is not None
        x, y, z = (float(c) for c in est.p)
        safe = self.mission.simulation.faults.safe_height_m
        ground = self._highest_ground(x, y)
        rotors = self.mission.vehicle_params().airframe.rotor_count
        climb = not (fault.kind in ("motor", "esc") and rotors < MIN_ROTORS_TO_CLIMB)
        z_safe = max(z, ground + safe) if climb else z
        then = "land here" if self.config.end == "land" else "keep holding"
        how = (
            f"climb {z_safe - z:.1f} m to {safe:g} m above the highest ground within {FAULT_GROUND_RADIUS_M:g} m"
            if climb
            else f"no climb (a {rotors}-rotor vehicle after a {fault.kind} fault)"
        )
        self._event(
            "decision", f"stop the trajectory; {how}, hold {FAULT_HOLD_S:g} s, {then}", t_vehicle=est.t
        )
        self._phase("fault_hold")
        r = None
        if z_safe - z > 0.05:
            home = link.last["HOME_POSITION"].msg
            lon, lat = self.geo.to_wgs84(x, y)
            alt = home.altitude / 1000.0 + (z_safe - self._home_z())
            r = link.command_int(
                M.MAV_CMD_DO_REPOSITION,
                M.MAV_FRAME_GLOBAL,
                (-1.0, float(M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), 0.0, math.nan),
                float(lat),
                float(lon),
                alt,
            )
            self._event("mavlink", f"climb: DO_REPOSITION to {z_safe:.2f} m (result {r})", t_vehicle=est.t)
        if r != M.MAV_RESULT_ACCEPTED:
            r = link.set_mode(LOITER, tries=3, wait_s=0.3)
            self._event("mavlink", f"hold: AUTO.LOITER (result {r})", t_vehicle=est.t)
        reached: list[float] = []

        def held() -> bool:
            e = self._estimate()
            if e is None:
                return False
            if not reached and e.p[2] >= z_safe - CLIMB_TOLERANCE_M:
                reached.append(e.t)
            return bool(reached) and e.t - reached[0] >= FAULT_HOLD_S

        self._wait_state("fault_hold", held, 30.0 + 2.0 * (z_safe - z), "fault climb and hold")
        self._end_phase("done", f"held {FAULT_HOLD_S:g} s at {z_safe:.2f} m")
        if self.config.end == "hold":
            self.reason = f"{reason}; holding"
            return
        self._land("fault")
        self.reason = f"{reason}; landed"

    def _abort(self, reason: str, hold: bool = True) -> None:
        self.status, self.reason = ExitStatus.ABORTED, reason
        if self.phases and math.isnan(self.phases[-1].end):
            self._end_phase("aborted", reason)
        self._event("abort", f"abort: {reason}" + ("; switching to AUTO.LOITER" if hold else ""))
        link = self.link
        if link is None or not hold:
            return
        r = link.set_mode(LOITER, tries=3, wait_s=0.3)
        self._event(
            "mavlink",
            f"AUTO.LOITER {'accepted' if r == M.MAV_RESULT_ACCEPTED else f'not confirmed (result {r})'}",
        )

    # ------------------------------------------------------------------ result
    def log(self) -> FlightLog:
        """The flight as a :class:`FlightLog` (vehicle-side quantities only)."""
        keys: list[str] = [c for c, _, _ in LOG_COLUMNS]
        for r in self.rows:
            keys.extend(k for k in r if k not in keys)
        data = {k: np.array([r.get(k, math.nan) for r in self.rows], dtype=float) for k in keys}
        meta = {
            "source": "mavlink",
            "connection": self.config.url,
            "control_rate_hz": self.config.rate_hz,
            "clock": self.config.clock,
            "loop": self.timing.summary(),
            "real_time_factor": None,
            "rotor_speed_max": None,
            "wind": None,
            "vehicle": self.mission.vehicle_params().name,
        }
        return FlightLog(
            data,
            list(self.row_phase),
            list(self.row_mode),
            list(self.phases),
            list(self.events),
            self.status,
            self.reason,
            meta,
        )

    def summary(self, log: FlightLog) -> dict[str, Any]:
        """Extra ``flight.json`` keys: tracking on the estimate, the link, the plan."""
        rows = log.rows_in(["follow"])
        d = np.column_stack([log[f"{a}_est"] - log[f"{a}_ref"] for a in "xyz"])[rows]
        d = d[np.all(np.isfinite(d), axis=1)]
        err = np.linalg.norm(d, axis=1)
        return {
            "tracking_estimate": {
                "rms_m": float(np.sqrt(np.mean(err**2))) if err.size else None,
                "max_m": float(err.max()) if err.size else None,
                "samples": int(err.size),
                "note": "estimate (LOCAL_POSITION_NED) against the reference; a real vehicle has no truth",
            },
            "link": {
                "connection": self.config.url,
                "hover_thrust": self.hover_thrust,
                "hover_thrust_source": self.hover_source,
                "local_origin_m": self.origin.tolist(),
                "rejected": dict(self.link.rejected) if self.link is not None else {},
                "loop": self.timing.summary(),
                "end": self.config.end,
            },
            "plan": {"status": self.plan.status, "duration_s": self.plan.duration},
            "altitude": self.plan.altitude,
        }

    def close(self) -> None:
        """Close the link."""
        if self.link is not None:
            self.link.close()


def load_flight_plan(source: str | Path) -> tuple[Plan, Mission, TerrainGrid, Georeference, Path]:
    """The plan, its mission, terrain grid and georeference from a result folder or a ``plan.json``.

    Raises
    ------
    InputError
        Missing files, a plan that is not ``ok``, no ``terrain.npz``, no mission in ``plan.json``.
    """
    path = Path(source)
    if not path.exists():
        raise InputError(f"{path}: folder or plan file not found")
    folder = path if path.is_dir() else path.parent
    res = load_results(folder)  # the files, read once
    plan = plan_from_files(res.plan, res.trajectory, folder / PLAN_JSON, folder / TRAJECTORY_CSV)
    if not plan.ok:
        raise InputError(f"{folder / PLAN_JSON}: status {plan.status!r}, nothing to fly")
    if res.terrain is None:
        raise InputError(
            f"{folder}: {TERRAIN_NPZ} not found beside {PLAN_JSON} (needed for the height checks)"
        )
    mission_data = res.plan.get("mission")
    if not isinstance(mission_data, dict):
        raise InputError(f"{folder / PLAN_JSON}: no 'mission' entry (re-run 'terrainflight plan')")
    data = {k: v for k, v in mission_data.items() if k != "source"}
    src = mission_data.get("source")
    mission = mission_from_dict(data, source=Path(src) if src else None)
    origin = res.plan.get("origin") or {}
    geo = Georeference(res.plan.get("crs"), (float(origin.get("x") or 0.0), float(origin.get("y") or 0.0)))
    return plan, mission, res.terrain, geo, folder


def run_offboard(
    source: str | Path, out_dir: str | Path, config: BridgeConfig
) -> tuple[FlightLog, list[Path]]:
    """Run the ``offboard`` command: connect, check, fly, write the log and the plan into ``out_dir``.

    Returns
    -------
    (FlightLog, list of Path)
        The log (``exit_status`` complete or aborted) and the files written.
    """
    plan, mission, terrain, geo, folder = load_flight_plan(source)
    bridge = OffboardBridge(plan, mission, terrain, geo, config)
    try:
        with interrupts_end_the_run():  # SIGTERM and SIGINT end the flight as Ctrl-C does
            bridge.connect()  # a failed pre-flight check writes nothing
            try:
                bridge.fly()
            finally:  # whatever ended the flight, its log is written
                log, files = _write_flight(bridge, folder, out_dir)
    finally:
        bridge.close()
    return log, files


def _write_flight(bridge: OffboardBridge, folder: Path, out_dir: str | Path) -> tuple[FlightLog, list[Path]]:
    """The plan's files and the bridge's ``flight.json``/``flight.parquet`` into ``out_dir``."""
    plan, mission = bridge.plan, bridge.mission
    log = bridge.log()
    out = Path(out_dir)
    files: list[Path] = []
    if out.resolve() != folder.resolve():
        files.extend(write_plan(plan, out))
        src = folder / TERRAIN_NPZ
        if src.is_file():
            atomic_write(out / TERRAIN_NPZ, lambda fh: fh.write(src.read_bytes()), binary=True)
            files.append(out / TERRAIN_NPZ)
    files.extend(
        log.write(
            out,
            summary=bridge.summary(log),
            desired_agl_m=mission.altitude.desired_m,
            tracking_phases=["follow"],
            agl_phases=["handover", "follow"],
        )
    )
    return log, files
