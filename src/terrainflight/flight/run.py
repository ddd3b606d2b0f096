"""Plan, fly and report a mission into a result folder: what ``plan``, ``fly`` and ``demo`` run."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from terrainflight.config import Mission
from terrainflight.errors import InputError, MethodFailure
from terrainflight.flight.demo import demo_mission
from terrainflight.flight.fly import FlightResult, Progress, fly_mission
from terrainflight.flight.summary import summarize_flight
from terrainflight.io.plan_files import read_plan, write_failed_iterate, write_plan
from terrainflight.io.report import build_report
from terrainflight.planning.mission import flight_terrain, mission_waypoints, plan_mission
from terrainflight.planning.plan import Plan
from terrainflight.sim.authority import check_wind
from terrainflight.terrain.degrade import planning_terrain


def require_ok(plan: Plan, out_dir: str | Path) -> Plan:
    """Return ``plan`` if it can be flown; else save its last iterate and raise.

    Raises
    ------
    MethodFailure
        With the solver's diagnosis, after ``out_dir/failed_iterate.json`` is written.
    """
    if not plan.ok:
        path = write_failed_iterate(plan, out_dir)
        why = plan.diagnosis.message if plan.diagnosis else plan.status
        raise MethodFailure(f"trajectory optimization failed: {why}; last iterate in {path}")
    return plan


def run_plan(
    mission: Mission,
    out_dir: str | Path,
    progress: Callable[[int, float, float], None] | None = None,
) -> Plan:
    """Plan a mission and write ``plan.json``, ``trajectory.csv``, ``terrain.npz``.

    Raises
    ------
    MethodFailure
        When the solver does not converge; ``failed_iterate.json`` is written
        to ``out_dir`` first and the message carries the diagnosis.
    """
    plan = require_ok(plan_mission(mission, progress=progress), out_dir)
    write_plan(plan, out_dir)
    return plan


def run_fly(
    mission: Mission,
    out_dir: str | Path,
    *,
    plan_path: str | Path | None = None,
    report: bool = True,
    self_contained: bool = False,
    progress: Progress | None = None,
    plan_progress: Callable[[int, float, float], None] | None = None,
) -> FlightResult:
    """Plan (unless ``plan_path`` is given), fly and report a mission into ``out_dir``.

    ``self_contained`` makes ``report.html`` one file with plotly.js and the figures inside
    (:func:`terrainflight.io.report.build_report`); by default it links them beside it.

    Raises
    ------
    InputError
        Bad mission, DEM or plan file.
    MethodFailure
        The plan failed (``failed_iterate.json`` is written) or cannot be flown.
    """
    out = Path(out_dir)
    check_wind(mission.vehicle_params(), mission.wind.mean_mps)  # before anything is written
    terrain = flight_terrain(mission)
    if plan_path is not None:
        try:
            plan = read_plan(plan_path)
        except FileNotFoundError:
            raise InputError(f"{plan_path}: plan file not found") from None
        wp = mission_waypoints(mission, terrain)
        if plan.waypoints.shape != wp.shape or not np.allclose(plan.waypoints, wp, atol=1.0):
            raise InputError(f"{plan_path}: the plan's waypoints do not match the mission's")
    else:
        # terrain.planning: plan on a degraded copy, fly over the original
        plan_terrain = planning_terrain(mission, terrain)
        plan = require_ok(plan_mission(mission, plan_terrain, progress=plan_progress), out)
    files = write_plan(plan, out)
    log = fly_mission(mission, plan, terrain, progress=progress)
    summary = summarize_flight(mission, plan, log)
    files.extend(log.write(out, summary=summary))
    if report:
        files.extend(_report(out, self_contained))
    return FlightResult(plan=plan, log=log, summary=summary, files=files)


def _report(out: Path, self_contained: bool = False) -> list[Path]:
    return [build_report(out, self_contained=self_contained)]


def run_demo(
    out_dir: str | Path,
    *,
    short: bool = False,
    self_contained: bool = False,
    progress: Progress | None = None,
    plan_progress: Callable[[int, float, float], None] | None = None,
) -> FlightResult:
    """Plan, fly and report the bundled demo mission into ``out_dir`` (``self_contained``: as :func:`run_fly`)."""
    return run_fly(
        demo_mission(short),
        out_dir,
        self_contained=self_contained,
        progress=progress,
        plan_progress=plan_progress,
    )
