"""The whole mission: plan, then fly it in the closed-loop simulation (Sec. 5.4).

Phases of a flight, as in the paper:

1. ``ground`` -- the vehicle stands disarmed at the first waypoint;
2. ``takeoff`` -- vertical climb under the autopilot's own position loop to
   the take-off height above the terrain;
3. ``handover`` -- translational control passes to the NMPC, which brings the
   vehicle to the start of the plan (``desired_m`` above the terrain);
4. ``follow`` -- the NMPC tracks the optimized trajectory (``Plan.sample``),
   fed by the external-force EKF;
5. ``land`` -- the autopilot lands at the last waypoint and disarms.

:func:`fly_mission` runs them and returns the :class:`~terrainflight.sim.log.FlightLog`;
:func:`run_fly` and :func:`run_demo` are what the ``fly`` and ``demo`` commands call.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib.resources import as_file, files
from pathlib import Path
from typing import Any

import numpy as np

from terrainflight.config import Mission, load_mission
from terrainflight.control.ekf import EKF_MEASUREMENT, DisturbanceEKF
from terrainflight.control.nmpc import NMPC, HoverReference, Reference, StepStatus
from terrainflight.errors import InputError, MethodFailure
from terrainflight.planning.mission import mission_waypoints, plan_mission, require_ok
from terrainflight.planning.plan import Plan
from terrainflight.sim.authority import check_wind
from terrainflight.sim.autopilot import Mode, OffboardSetpoint, StateEstimate
from terrainflight.sim.log import ExitStatus, FlightLog, LogInfo
from terrainflight.sim.simulator import (
    AttitudeCommand,
    Idle,
    Land,
    Offboard,
    PositionOffboard,
    Simulator,
    Takeoff,
)
from terrainflight.sim.wind import Wind
from terrainflight.terrain.dem import load_terrain
from terrainflight.terrain.model import Terrain
from terrainflight.vehicles.dynamics import EKF_INPUT, EKF_STATE, MPC_STATE, PLANNER_STATE
from terrainflight.vehicles.params import GRAVITY

Progress = Callable[[str, float, float], None]
"""``progress(phase, t_sim, t_total_estimate)``: called every 0.2 s of simulated time [s]."""


# --------------------------------------------------------------------------- #
# EKF + NMPC as the simulator's offboard controller
# --------------------------------------------------------------------------- #
class DisturbanceObserver:
    """Runs the EKF once per control step, in every phase.

    The simulator calls the offboard controller first and the observer second
    at each control step; whichever comes first advances the filter to that
    time (predict with the command applied since the previous step, update
    with the autopilot's estimate), the other finds it done.
    """

    def __init__(self, ekf: DisturbanceEKF) -> None:
        self.ekf = ekf
        self._t: float | None = None
        self._u = EKF_INPUT.pack(thrust=GRAVITY)

    @staticmethod
    def measurement(est: StateEstimate) -> np.ndarray:
        """The EKF measurement (p, v, eta) of an autopilot estimate, shape (9,)."""
        return EKF_MEASUREMENT.pack(p=est.p, v=est.v, eta=est.eta)

    def advance(self, t: float, est: StateEstimate) -> None:
        """Bring the filter to time ``t`` [s] with the estimate ``est``."""
        if self._t is not None and t <= self._t + 1e-12:
            return
        if self._t is None:
            x0 = EKF_STATE.pack(p=est.p, v=est.v, eta=est.eta)
            self.ekf.reset(x=x0)
        else:
            self.ekf.step(self._u, t - self._t, self.measurement(est))
        self._t = t

    def __call__(self, t: float, est: StateEstimate, cmd: AttitudeCommand) -> LogInfo:
        if cmd.mode in (Mode.IDLE, Mode.LANDED):
            # standing on the ground: the support force is no disturbance to learn;
            # start afresh at the next step in the air
            self._t = None
            return LogInfo(force_estimate=np.zeros(3))
        self.advance(t, est)
        self._u = EKF_INPUT.pack(thrust=cmd.thrust_mps2, eta_cmd=cmd.eta)
        return LogInfo(force_estimate=self.ekf.f_ext.copy())


class MpcOffboard:
    """The NMPC, fed by the EKF, as an offboard controller of the simulator.

    Parameters
    ----------
    nmpc : NMPC
        Built once for the mission; its reference is set by :meth:`track`.
    observer : DisturbanceObserver
        The EKF; its force estimate is fed forward when ``use_ekf``.
    use_ekf : bool
        Feed the estimated external force into the NMPC model.
    """

    def __init__(self, nmpc: NMPC, observer: DisturbanceObserver, use_ekf: bool = True) -> None:
        self.nmpc = nmpc
        self.observer = observer
        self.use_ekf = use_ekf
        self.t0 = 0.0

    def track(self, reference: Reference, t0: float) -> MpcOffboard:
        """Track ``reference`` with its time 0 at simulation time ``t0`` [s]."""
        self.t0 = t0
        self.nmpc.set_reference(reference)
        return self

    def __call__(self, t: float, est: StateEstimate) -> OffboardSetpoint:
        c0 = time.perf_counter()
        self.observer.advance(t, est)
        f_est = self.observer.ekf.f_ext.copy()
        # the NMPC gets the autopilot's estimate as measured (the EKF only adds the force)
        x_meas = MPC_STATE.pack(p=est.p, v=est.v, eta=est.eta)
        cmd = self.nmpc.step(t - self.t0, x_meas, f_est if self.use_ekf else None)
        x_ref = self.nmpc.reference_now
        assert x_ref is not None
        return OffboardSetpoint(
            roll=cmd.roll_cmd,
            pitch=cmd.pitch_cmd,
            yaw=cmd.yaw_cmd,
            thrust_mps2=cmd.thrust_mps2,
            reference=x_ref[PLANNER_STATE.sl("p")].copy(),
            force_estimate=f_est,
            solve_time_s=time.perf_counter() - c0,
            ok=cmd.status is StepStatus.OK,
            extra={"mpc_qp_iterations": float(cmd.qp_iterations), "thrust_normalized": cmd.thrust_normalized},
        )


# --------------------------------------------------------------------------- #
# Flying a plan
# --------------------------------------------------------------------------- #
@dataclass
class FlightResult:
    """A flown mission: the plan, the log and where the files are."""

    plan: Plan
    log: FlightLog
    summary: dict[str, Any]
    files: list[Path] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the flight ended ``complete``."""
        return self.log.exit_status is ExitStatus.COMPLETE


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
    """
    if isinstance(plan, Plan) and not plan.ok:
        raise MethodFailure(f"cannot fly a plan with status {plan.status!r}")
    params = mission.vehicle_params()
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
    wind = Wind.from_config(
        mission.wind, 1.0 / sim_cfg.plant_rate_hz, sim_cfg.max_duration_s, mission.altitude.desired_m
    )
    observer = DisturbanceObserver(DisturbanceEKF(params, ctrl.ekf, jit=ctrl.jit))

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
    )

    mpc_ctrl = MpcOffboard(NMPC(params, ctrl), observer, use_ekf) if use_mpc else None
    if mpc_ctrl is not None:
        hover_ctrl: Any = mpc_ctrl.track(
            HoverReference((float(start[0]), float(start[1]), float(start[2])), yaw0), 0.0
        )
    else:
        hover_ctrl = PositionOffboard(params, start)

    sim.run_phase("ground", Idle(1.0))
    sim.run_phase("takeoff", Takeoff(height_m=takeoff_h, max_duration_s=60.0))
    if not sim.finished:
        sim.run_phase(
            "handover",
            Offboard(
                hover_ctrl,
                # settled at the plan's start, or after 10 s in any case (a controller
                # without force feed-forward keeps a steady offset in wind)
                until=lambda s: (s.phase_time > 2.0 and _within(s, start, 0.05, 0.1)) or s.phase_time > 10.0,
                max_duration_s=30.0,
            ),
        )
    if not sim.finished:
        t0 = sim.t
        follow_ctrl: Any = (
            mpc_ctrl.track(plan, t0)
            if mpc_ctrl is not None
            else PositionOffboard(params, lambda t: _plan_reference(plan, t - t0))
        )
        sim.run_phase(
            "follow",
            Offboard(
                follow_ctrl,
                until=lambda s: s.t - t0 >= plan.duration and _within(s, end, 0.3, 0.3),
                max_duration_s=plan.duration + 20.0,
            ),
        )
    if not sim.finished:
        sim.run_phase("land", Land(xy=land_xy, max_duration_s=60.0))
    return sim.finish()


def _plan_reference(plan: Plan | Reference, t: float) -> tuple[np.ndarray, np.ndarray, float]:
    x, _ = plan.sample(t)
    return (
        x[PLANNER_STATE.sl("p")].copy(),
        x[PLANNER_STATE.sl("v")].copy(),
        float(x[PLANNER_STATE.idx("yaw")]),
    )


def summary_options(mission: Mission) -> dict[str, Any]:
    """How a mission's flight is summarized: tracking over ``follow``, height after hand-over."""
    return {
        "desired_agl_m": mission.altitude.desired_m,
        "tracking_phases": ["follow"],
        "agl_phases": ["handover", "follow"],
    }


def flight_summary(mission: Mission, plan: Plan, log: FlightLog) -> dict[str, Any]:
    """The content of ``flight.json``: the log's figures plus the mission's own."""
    summary = log.summary(**summary_options(mission))
    wp = plan.waypoints
    final = summary.get("final_position_m") or {}
    if final.get("x") is not None:
        summary["landing_error_m"] = float(math.hypot(final["x"] - wp[-1, 0], final["y"] - wp[-1, 1]))
    summary["plan"] = {"status": plan.status, "duration_s": plan.duration}
    summary["altitude"] = plan.altitude
    # the EKF is judged where it matters: airborne, from hand-over to the end of the plan
    # (on the ground the contact force is an external force the filter rightly sees)
    rows = log.rows_in(["handover", "follow"]) & (log["airborne"] > 0.5)
    err = np.column_stack([log[f"f{a}_est"] - log[f"f{a}_true"] for a in "xyz"])[rows]
    err = err[np.all(np.isfinite(err), axis=1)]
    summary["ekf"] = {
        "force_rms_error_n": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))) if err.size else None,
        "samples": int(err.shape[0]),
        "phases": ["handover", "follow"],
    }
    return summary


def run_fly(
    mission: Mission,
    out_dir: str | Path,
    *,
    plan_path: str | Path | None = None,
    report: bool = True,
    progress: Progress | None = None,
    plan_progress: Callable[[int, float, float], None] | None = None,
) -> FlightResult:
    """Plan (unless ``plan_path`` is given), fly and report a mission into ``out_dir``.

    Raises
    ------
    InputError
        Bad mission, DEM or plan file.
    MethodFailure
        The plan failed (``failed_iterate.json`` is written) or cannot be flown.
    """
    out = Path(out_dir)
    check_wind(mission.vehicle_params(), mission.wind.mean_mps)  # before anything is written
    terrain = load_terrain(mission)
    if plan_path is not None:
        try:
            plan = Plan.load(plan_path)
        except FileNotFoundError:
            raise InputError(f"{plan_path}: plan file not found") from None
        wp = mission_waypoints(mission, terrain)
        if plan.waypoints.shape != wp.shape or not np.allclose(plan.waypoints, wp, atol=1.0):
            raise InputError(f"{plan_path}: the plan's waypoints do not match the mission's")
    else:
        plan = require_ok(plan_mission(mission, terrain, progress=plan_progress), out)
    files = plan.write(out)
    log = fly_mission(mission, plan, terrain, progress=progress)
    summary = flight_summary(mission, plan, log)
    files.extend(log.write(out, summary=summary))
    if report:
        files.extend(_report(out))
    return FlightResult(plan=plan, log=log, summary=summary, files=files)


def _report(out: Path) -> list[Path]:
    from terrainflight.io.report import build_report

    return [build_report(out)]


# --------------------------------------------------------------------------- #
# The paper's polynomial tracking test (Sec. 5.3)
# --------------------------------------------------------------------------- #
POLYNOMIAL_TEST = {
    "name": "polynomial-wind",
    "terrain": {"synthetic": {"kind": "flat", "size_m": [60, 60], "resolution_m": 2.0}},
    "waypoints": {"crs": "local", "points": [[0, 0], [8, 8]]},
    "wind": {"mean_mps": [4.0, 0.0, 0.0], "turbulence": "light", "seed": 3},
    "simulation": {"seed": 5},
}
"""Mission settings of the polynomial test: flat ground, 4 m/s east wind, light turbulence."""


def polynomial_test(use_ekf: bool = True) -> tuple[FlightLog, Any]:
    """Fly the paper's polynomial path with sharp corners under 4 m/s wind (Sec. 5.3).

    Returns
    -------
    (FlightLog, PolynomialReference)
        The flight (tracking statistics over the ``follow`` phase) and the path.
    """
    from terrainflight.config import mission_from_dict
    from terrainflight.control.references import PolynomialReference

    mission = mission_from_dict(POLYNOMIAL_TEST)
    reference = PolynomialReference.paper_test(height_m=mission.altitude.desired_m)
    log = fly_mission(mission, reference, load_terrain(mission), use_ekf=use_ekf)
    return log, reference


# --------------------------------------------------------------------------- #
# The demo
# --------------------------------------------------------------------------- #
@contextlib.contextmanager
def demo_mission_file() -> Iterator[Path]:
    """Path of the bundled demo mission (its DEM beside it) for the duration of the context."""
    with as_file(files("terrainflight.data")) as folder:
        path = Path(folder) / "demo_mission.yaml"
        if not path.is_file():  # pragma: no cover - broken installation
            raise InputError(f"bundled demo mission missing at {path}; reinstall terrainflight")
        yield path


def demo_mission(short: bool = False) -> Mission:
    """The bundled demo mission.

    ``short`` flies only the first quarter of its first segment (about 30 m):
    the same terrain, wind and settings in a fraction of the time, for tests
    and a quick check of an installation.
    """
    with demo_mission_file() as path:
        mission = load_mission(path)
    if short:
        data = mission.model_dump()
        (a0, b0), (a1, b1) = data["waypoints"]["points"][:2]
        data["waypoints"]["points"] = [(a0, b0), (a0 + 0.25 * (a1 - a0), b0 + 0.25 * (b1 - b0))]
        data.pop("source")
        from terrainflight.config import mission_from_dict

        mission = mission_from_dict(data, source=mission.source)
    return mission


def run_demo(
    out_dir: str | Path,
    *,
    short: bool = False,
    progress: Progress | None = None,
    plan_progress: Callable[[int, float, float], None] | None = None,
) -> FlightResult:
    """Plan, fly and report the bundled demo mission into ``out_dir``."""
    return run_fly(demo_mission(short), out_dir, progress=progress, plan_progress=plan_progress)
