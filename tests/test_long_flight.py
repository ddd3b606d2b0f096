"""The 42-waypoint Sagehen survey of issue 14 planned and flown to the end (about 110 min of flight).

``examples/survey_sagehen.yaml``: a 300 m x 300 m box over the Sagehen Creek 10 m DEM, 21
lines 15 m apart (6.6 km), in a 4 m/s wind from the west. The plan is flown in the
closed-loop simulation (6-DOF plant, PX4-like autopilot, EKF and NMPC) from take-off to
landing. About 12 minutes on one core: a slow test (``make test-slow``).

Claims checked: the flight completes; tracking error at most 10 cm on the lines of every
direction the survey flies (east- and west-bound lines, the north-bound moves between them,
by the reference's course); no QP failure; the height
above the raw DEM (bilinear, under the vehicle) never below h- - 0.3 m in the air.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from terrainflight.config import Mission, load_mission
from terrainflight.flight import fly_mission
from terrainflight.planning.mission import mission_terrain, plan_mission
from terrainflight.sim.log import FlightLog
from terrainflight.terrain.model import Terrain

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "examples" / "survey_sagehen.yaml"
DEM = REPO.parent / "shared" / "data" / "dem" / "sagehen_creek_ca_10m.tif"

TRACKING_MAX_M = 0.10
"""Issue 14: tracking max on lines of every direction [m]."""
HEIGHT_MARGIN_M = 0.3
"""Issue 14: height above the raw DEM never below h- minus this [m]."""


def _course_bins(log: FlightLog) -> dict[str, np.ndarray]:
    """Rows of the follow phase by the reference's course: east, north, west, south (45 deg sectors).

    Rows where the reference moves slower than 0.2 m/s (the turns' ends, hovering) are left out.
    """
    rows = log.rows_in(["follow"])
    t = log["t"]
    vx = np.gradient(log["x_ref"], t)
    vy = np.gradient(log["y_ref"], t)
    moving = rows & (np.hypot(vx, vy) > 0.2)
    course = np.degrees(np.arctan2(vy, vx))  # 0 east, 90 north
    out = {}
    for name, centre in (("east", 0.0), ("north", 90.0), ("west", 180.0), ("south", -90.0)):
        off = (course - centre + 180.0) % 360.0 - 180.0
        out[name] = moving & (np.abs(off) <= 45.0)
    return out


@pytest.mark.slow
@pytest.mark.skipif(not DEM.exists(), reason="the Sagehen DEM is not beside the repository")
def test_sagehen_survey_flies_to_completion_on_every_heading() -> None:
    mission = load_mission(MISSION)
    terrain = mission_terrain(mission)
    plan = plan_mission(mission, terrain)
    assert plan.ok, plan.status
    assert len(plan.waypoints) == 42
    log = fly_mission(mission, plan, terrain)
    figures = check_long_flight(log, mission, terrain, float(plan.t[-1]))
    print("long survey flight:", figures)


def check_long_flight(log: FlightLog, mission: Mission, terrain: Terrain, duration_s: float) -> dict:
    """Assert issue 14's claims on a flown survey; return the figures.

    Parameters
    ----------
    log : FlightLog
    mission : Mission
    terrain : Terrain
    duration_s : float
        The plan's duration [s].
    """
    summary = log.summarize(tracking_phases=["follow"])
    assert log.exit_status.value == "complete", (log.exit_status, summary.phases)
    assert summary.mpc.failures == 0, summary.mpc

    err = log.tracking_error()
    report = {}
    for name, sel in _course_bins(log).items():
        sel = sel & np.isfinite(err)
        if sel.any():
            report[name] = (int(sel.sum()), float(np.sqrt(np.mean(err[sel] ** 2))), float(err[sel].max()))
    # the lines run east and west (yaw 0 and +-pi), the 15 m moves between them north;
    # the survey never flies south
    assert report["east"][0] > 10_000 and report["west"][0] > 10_000, report
    assert report["north"][0] > 1_000, report
    for name, (_, _, worst) in report.items():
        assert worst <= TRACKING_MAX_M, (name, report)

    # at height: from the hand-over to the end of the plan (take-off and landing start and end on the ground)
    up = log.rows_in(["handover", "follow"]) & (log["airborne"] > 0.5)
    above_raw = log["z"][up] - terrain.raw_height(log["x"][up], log["y"][up])
    h_min = mission.altitude.min_m
    assert above_raw.min() >= h_min - HEIGHT_MARGIN_M, (above_raw.min(), h_min)
    # the footprint too, for the record: the highest raw DEM within the vehicle's radius
    foot = log["z"][up] - terrain.max_height_within(log["x"][up], log["y"][up], raw=True)
    follow = log.rows_in(["follow"])
    assert math.isclose(float(np.ptp(log["t"][follow])), duration_s, rel_tol=0.02), (
        np.ptp(log["t"][follow]),
        duration_s,
    )
    return {
        "tracking_by_course_rows_rms_max_m": report,
        "min_above_raw_dem_m": float(above_raw.min()),
        "min_above_raw_dem_within_footprint_m": float(foot.min()),
        "flight_s": float(log["t"][-1]),
    }
