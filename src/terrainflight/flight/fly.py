"""Flying a reference in the closed-loop simulation (Sec. 5.4).

Phases of a flight, as in the paper:

1. ``ground`` -- the vehicle stands disarmed at the first waypoint;
2. ``takeoff`` -- vertical climb under the autopilot's own position loop to
   the take-off height above the terrain;
3. ``handover`` -- translational control passes to the NMPC, which brings the
   vehicle to the start of the plan (``desired_m`` above the terrain);
4. ``follow`` -- the NMPC tracks the optimized trajectory (``Plan.sample``),
   fed by the external-force EKF;
5. ``land`` -- the autopilot lands at the last waypoint and disarms.

A fault (``simulation.faults``, ``docs/faults.md``) the simulator or the
flight layer detects during ``follow`` -- a rotor failure, a jump of the
position estimate, wind beyond the vehicle's authority -- ends ``follow``
early; then ``fault_hold`` climbs (where the envelope allows) to
``faults.safe_height_m`` above the highest ground below and holds, and
``fault_land`` lands there. Each decision is an event of the log.

:func:`fly_mission` runs them and returns the :class:`~terrainflight.sim.log.FlightLog`.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from terrainflight.config import DEFAULT_MAX_DURATION_S, Mission
from terrainflight.control.nmpc import HoverReference, Reference
from terrainflight.control.tracker import Tracker
from terrainflight.errors import InputError, MethodFailure
from terrainflight.flight.adapters import DisturbanceObserver, LinkLoss, MpcOffboard, WindAuthorityWatch
from terrainflight.flight.phases import GROUND_S, HANDOVER_SETTLE_S, phase_limits
from terrainflight.io.flight_files import FlightSummary
from terrainflight.planning.plan import Plan
from terrainflight.sim.log import ExitStatus, FlightLog
from terrainflight.sim.simulator import Hold, Idle, Land, Offboard, PositionOffboard, Simulator, Takeoff
from terrainflight.sim.wind import Wind
from terrainflight.terrain.model import Terrain
from terrainflight.vehicles.dynamics import PLANNER_STATE
from terrainflight.vehicles.mismatch import mismatched_vehicles
from terrainflight.vehicles.params import VehicleParams

_log = logging.getLogger(__name__)

Progress = Callable[[str, float, float], None]
"""``progress(phase, t_sim, t_total_estimate)``: called every 0.2 s of simulated time [s]."""


@dataclass
class FlightResult:
    """A flown mission: the plan, the log and where the files are."""

    plan: Plan
    log: FlightLog
    summary: FlightSummary
    files: list[Path] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the flight ended ``complete``."""
        return self.log.exit_status is ExitStatus.COMPLETE


def mismatched_params(mission: Mission) -> tuple[VehicleParams, VehicleParams]:
    """The true (plant) and the modelled (NMPC) vehicle of a mission (``simulation.mismatch``).

    Returns ``(plant, model)``, from :func:`~terrainflight.vehicles.mismatch.mismatched_vehicles`
    applied to ``mission.vehicle_params()``.

    Raises
    ------
    InputError
        A mismatch that makes the plant's airframe invalid (names ``simulation.mismatch``).
    """
    mm = mission.simulation.mismatch
    try:
        return mismatched_vehicles(mission.vehicle_params(), **mm.model_dump())
    except ValueError as exc:
        raise InputError(f"simulation.mismatch: {exc}") from None


def _within(sim: Simulator, target: np.ndarray, pos_tol: float, speed_tol: float) -> bool:
    x = sim.state
    return float(np.linalg.norm(x[0:3] - target)) < pos_tol and float(np.linalg.norm(x[3:6])) < speed_tol


def fly_mission(
    mission: Mission,
    plan: Plan | Reference,
    terrain: Terrain,
    *,
    use_mpc: bool = True,
    use_ekf: bool | None = None,
    progress: Progress | None = None,
) -> FlightLog:
    """Fly ``plan`` over ``terrain`` in the closed-loop simulation.

    Parameters
    ----------
    mission : Mission
        Vehicle, controller, wind and simulation settings.
    plan : Plan or Reference
        A successful plan (``plan.ok``), or any reference trajectory with
        ``sample``/``duration`` (e.g. :class:`~terrainflight.control.references.PolynomialReference`).
    terrain : Terrain
    use_mpc : bool
        False flies the hand-over and the plan with the autopilot's PID
        position loop instead of the NMPC (a baseline, and the collision test).
    use_ekf : bool, optional
        Feed the EKF force estimate forward (default: ``controller.use_ekf``).
    progress : callable, optional
        ``progress(phase, t, t_total)`` at every control step.

    Returns
    -------
    FlightLog
        Its ``meta["tracker"]`` holds the tracker's counters at the end of the flight
        (:class:`~terrainflight.control.tracker.TrackerCounters` as a dict).
    """
    if isinstance(plan, Plan) and not plan.ok:
        raise MethodFailure(f"cannot fly a plan with status {plan.status!r}")
    params = mission.vehicle_params()
    plant_params, model_params = mismatched_params(mission)
    ctrl = mission.controller
    use_ekf = ctrl.use_ekf if use_ekf is None else use_ekf
    sim_cfg = mission.simulation
    x0, _ = plan.sample(0.0)
    start = x0[PLANNER_STATE.sl("p")].copy()
    yaw0 = float(x0[PLANNER_STATE.idx("yaw")])
    end = plan.sample(plan.duration)[0][PLANNER_STATE.sl("p")].copy()
    if isinstance(plan, Plan):
        land_xy = (float(plan.waypoints[-1, 0]), float(plan.waypoints[-1, 1]))
    else:
        land_xy = (float(end[0]), float(end[1]))
    takeoff_h = sim_cfg.takeoff_height_m or mission.altitude.desired_m
    total = plan.duration + 40.0
    land_z = terrain.clearance.height_at(*land_xy) if terrain is not None else 0.0
    limits = phase_limits(
        plan.duration, takeoff_h, float(end[2] - land_z), float(np.hypot(*(end[:2] - np.asarray(land_xy))))
    )
    if sim_cfg.max_duration_s is None:
        # derived: a phase limit, not the simulator's, ends an overrunning flight; the wind table
        # keeps at least the old default length (a seed's turbulence depends on the table length)
        sim_cfg = sim_cfg.model_copy(update={"max_duration_s": limits.flight_s})
        wind_s = max(limits.flight_s, DEFAULT_MAX_DURATION_S)
    else:
        wind_s = sim_cfg.max_duration_s
        if sim_cfg.max_duration_s < limits.flight_s:
            _log.warning(
                "simulation.max_duration_s (%g s) is shorter than the phase limits of this plan allow "
                "(%.0f s for a %.0f s plan): the flight may end as timeout; leave it out to derive it",
                sim_cfg.max_duration_s,
                limits.flight_s,
                plan.duration,
            )
    wind = Wind.from_config(mission.wind, 1.0 / sim_cfg.plant_rate_hz, wind_s, mission.altitude.desired_m)
    tracker = Tracker(model_params, ctrl, use_ekf=use_ekf)  # the controller's belief of the vehicle
    observer = DisturbanceObserver(tracker)

    sim = Simulator(
        params,
        terrain,
        wind,
        sim_cfg,
        control_rate_hz=ctrl.rate_hz,
        start_xy=(float(start[0]), float(start[1])),
        start_yaw=yaw0,
        observer=observer,
        progress=None if progress is None else (lambda s: progress(s.phase, s.t, total)),
        progress_interval_s=0.2,
        plant_params=plant_params,
    )

    sim.rebase_faults(None)  # the fault times count from the start of the follow phase
    mpc_ctrl = MpcOffboard(tracker) if use_mpc else None
    if mpc_ctrl is not None:
        hover_ctrl: Any = mpc_ctrl.track(
            HoverReference((float(start[0]), float(start[1]), float(start[2])), yaw0), 0.0
        )
    else:
        hover_ctrl = PositionOffboard(params, start)

    sim.run_phase("ground", Idle(GROUND_S))
    sim.run_phase("takeoff", Takeoff(height_m=takeoff_h, max_duration_s=limits.takeoff_s))
    if not sim.finished:
        sim.run_phase(
            "handover",
            Offboard(
                hover_ctrl,
                # settled at the plan's start, or after 10 s in any case (a controller
                # without force feed-forward keeps a steady offset in wind)
                until=lambda s: (
                    (s.phase_time > 2.0 and _within(s, start, 0.05, 0.1)) or s.phase_time > HANDOVER_SETTLE_S
                ),
                max_duration_s=limits.handover_s,
            ),
        )
    if not sim.finished:
        t0 = sim.t
        follow_ctrl: Any = (
            mpc_ctrl.track(plan, t0)
            if mpc_ctrl is not None
            else PositionOffboard(params, lambda t: _plan_reference(plan, t - t0))
        )
        if sim_cfg.link_loss_s is not None:
            follow_ctrl = LinkLoss(follow_ctrl, t0 + sim_cfg.link_loss_s)
        sim.rebase_faults(t0)
        watch = WindAuthorityWatch(
            observer, model_params.airframe.mass_kg, model_params.mpc_limits.tilt_max_deg
        )
        fault: list[str] = []

        def follow_done(s: Simulator) -> bool:
            reason = _fault_reason(s, watch)
            if reason:
                fault.append(reason)
                return True
            return s.t - t0 >= plan.duration and _within(s, end, 0.3, 0.3)

        sim.run_phase("follow", Offboard(follow_ctrl, until=follow_done, max_duration_s=limits.follow_s))
        if fault and not sim.finished:
            _fault_landing(sim, terrain, fault[0], watch, limits.land_s)
    if not sim.finished and not sim.phases[-1].name.startswith("fault_"):
        sim.run_phase("land", Land(xy=land_xy, max_duration_s=limits.land_s))
    c = tracker.counters
    if sim.faults is not None:
        sim.note_event(
            "ekf",
            f"measurements rejected by the gate {c.ekf_rejections}, covariance inflations {c.ekf_inflations}, "
            f"re-initializations {c.ekf_reinits}",
        )
    log = sim.finish()
    log.meta["tracker"] = dataclasses.asdict(c)  # flight.json's sim.tracker; the campaign's counters
    return log


FAULT_GROUND_RADIUS_M = 10.0
"""Radius around the vehicle over which the highest ground sets the safe height of a fault landing [m]."""
FAULT_HOLD_S = 5.0
"""Hold after the climb of a fault landing before descending [s]; repeated while the wind is beyond authority."""
FAULT_WIND_HOLD_MAX_S = 60.0
"""Longest hold waiting for wind beyond authority to drop [s]."""


def _fault_reason(sim: Simulator, watch: WindAuthorityWatch) -> str:
    """Why the follow phase must end on a fault ('' while none is detected)."""
    if sim.motor_failure is not None:
        return f"rotor {sim.motor_failure.rotor} failed"
    if sim.fault_hold is not None:
        return sim.fault_hold[1]
    if watch.beyond(sim.t):
        sim.note_event(
            "fault_detected",
            f"wind beyond authority: force estimate {watch.force_n():.1f} N > {watch.limit_n:.1f} N",
        )
        return "wind beyond authority"
    return ""


def _highest_ground(terrain: Terrain | None, x: float, y: float, radius_m: float) -> float:
    """The highest clearance surface within ``radius_m`` of ``(x, y)`` (a 5 x 5 grid of samples) [m]."""
    if terrain is None:
        return -np.inf
    g = np.linspace(-radius_m, radius_m, 5)
    return max(float(terrain.clearance.height_at(x + dx, y + dy)) for dx in g for dy in g)


def _fault_landing(
    sim: Simulator, terrain: Terrain | None, reason: str, watch: WindAuthorityWatch, land_s: float
) -> None:
    """Climb to the safe height above the highest ground around, hold, then land there (phases
    ``fault_hold`` and ``fault_land``); each decision is an event."""
    safe = sim.config.faults.safe_height_m
    est = sim.estimate
    x, y, z = (float(v) for v in est.p)
    ground = _highest_ground(terrain, x, y, FAULT_GROUND_RADIUS_M)
    z_safe = max(z, ground + safe)
    climb = z_safe - z
    sim.note_event(
        "decision",
        f"{reason}: end the mission; climb {climb:.1f} m to {safe:g} m above the highest ground within "
        f"{FAULT_GROUND_RADIUS_M:g} m, hold, land here",
    )
    sim.run_phase("fault_hold", Hold(duration_s=climb / 1.0 + FAULT_HOLD_S, position=(x, y, z_safe)))
    waited = 0.0
    while not sim.finished and watch.beyond(sim.t) and waited < FAULT_WIND_HOLD_MAX_S:
        sim.run_phase("fault_hold", Hold(duration_s=FAULT_HOLD_S))
        waited += FAULT_HOLD_S
    if not sim.finished:
        sim.note_event("decision", "land here")
        sim.run_phase("fault_land", Land(max_duration_s=land_s + climb / 0.5))


def _plan_reference(plan: Plan | Reference, t: float) -> tuple[np.ndarray, np.ndarray, float]:
    x, _ = plan.sample(t)
    return (
        x[PLANNER_STATE.sl("p")].copy(),
        x[PLANNER_STATE.sl("v")].copy(),
        float(x[PLANNER_STATE.idx("yaw")]),
    )
