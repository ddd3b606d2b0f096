"""The whole mission in closed loop: plan, take-off, hand-over, follow, land.

Missions over synthetic hills in 4 m/s wind with light turbulence (seeded),
the paper's polynomial test, the bundled demo (short form) and the full
paper mission on the real scenario-1 DEM (skipped when the DEMs are absent).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from missiondata import hills_mission
from terrainflight.config import Mission, load_mission, mission_from_dict
from terrainflight.flight import fly_mission, run_demo, run_fly, summarize_flight
from terrainflight.planning.mission import flight_terrain, plan_mission
from terrainflight.sim.log import ExitStatus

REPO = Path(__file__).resolve().parents[1]

HILLS = hills_mission("hills-wind", [[-20, -12], [0, 4], [22, 10]], nodes_per_segment=30)


def _mission(**override: object) -> Mission:
    data = json.loads(json.dumps(HILLS))
    for key, val in override.items():
        data[key] = val
    return mission_from_dict(data)


@pytest.fixture(scope="module")
def hills():
    mission = _mission()
    terrain = flight_terrain(mission)
    plan = plan_mission(mission, terrain)
    assert plan.ok, plan.diagnosis
    return mission, terrain, plan


@pytest.fixture(scope="module")
def hills_flight(hills):
    mission, terrain, plan = hills
    log = fly_mission(mission, plan, terrain)
    return log, summarize_flight(mission, plan, log)


def test_mission_completes_in_wind(hills, hills_flight):
    mission, _, _ = hills
    log, summary = hills_flight
    assert log.exit_status is ExitStatus.COMPLETE, log.reason
    assert [p.name for p in summary.phases] == ["ground", "takeoff", "handover", "follow", "land"]
    # never below h- - 0.3 m after hand-over, and back on the ground at the end
    assert summary.agl.min_m >= mission.altitude.min_m - 0.3
    assert summary.extra["landing_error_m"] <= 0.5
    assert log["airborne"][-1] < 0.5
    # tracking under 4 m/s wind with light turbulence
    assert summary.tracking.rms_m < 0.05
    assert summary.tracking.max_m < 0.25
    assert summary.mpc.failures == 0


def test_ekf_estimates_the_wind_force(hills_flight):
    log, summary = hills_flight
    rows = log.rows_in(["follow"])
    f_true = np.column_stack([log[f"f{a}_true"] for a in "xy"])[rows]
    f_est = np.column_stack([log[f"f{a}_est"] for a in "xy"])[rows]
    # the wind pushes east: the estimate has the sign and size of the true mean force
    assert np.mean(f_true[:, 0]) > 0.5
    assert np.mean(f_est[:, 0]) == pytest.approx(np.mean(f_true[:, 0]), rel=0.25)
    assert summary.ekf.force_rms_error_n < 1.0


def test_without_ekf_tracking_is_clearly_worse(hills, hills_flight):
    mission, terrain, plan = hills
    _, with_ekf = hills_flight
    log = fly_mission(mission, plan, terrain, use_ekf=False)
    without = summarize_flight(mission, plan, log)
    assert without.tracking.rms_m > 2.0 * with_ekf.tracking.rms_m, (without.tracking, with_ekf.tracking)


def test_flying_into_a_wall_without_mpc_crashes():
    """A plan made for flat ground, flown over a 7 m wall by the autopilot's position
    loop (no MPC, no terrain knowledge): the collision check must end the run."""
    flat = _mission(
        terrain={"synthetic": {"kind": "flat", "size_m": [80, 40], "resolution_m": 1.0}},
        waypoints={"crs": "local", "points": [[-20, 0], [20, 0]]},
        wind={"mean_mps": [0, 0, 0]},
        planner={"nodes_per_segment": "auto"},
    )
    plan = plan_mission(flat)
    assert plan.ok
    wall = _mission(
        terrain={
            "synthetic": {
                "kind": "wall",
                "size_m": [80, 40],
                "height_m": 7.0,
                "width_m": 0.9,
                "position_m": 0.0,
            }
        },
        waypoints={"crs": "local", "points": [[-20, 0], [20, 0]]},
    )
    log = fly_mission(wall, plan, flight_terrain(wall), use_mpc=False)
    assert log.exit_status is ExitStatus.CRASHED
    crash = [e for e in log.events if e["kind"] == "crash"]
    assert crash and abs(log["x"][-1]) < 2.0  # at the wall


@pytest.mark.integration
def test_demo_short_report_matches_flight_json(tmp_path):
    from test_report import _numeric_leaves, _parse

    result = run_demo(tmp_path, short=True)
    assert result.ok, result.log.reason
    for name in ("plan.json", "trajectory.csv", "flight.json", "flight.parquet", "report.html"):
        assert (tmp_path / name).is_file(), name
    assert len(list(tmp_path.glob("*.png"))) >= 8
    parsed = _parse(tmp_path / "report.html")
    flight = json.loads((tmp_path / "flight.json").read_text())
    cells = parsed.tables["flight-summary"]
    leaves = _numeric_leaves(flight)
    for key in (
        "tracking.rms_m",
        "tracking.max_m",
        "agl.min_m",
        "mpc.solve_time_ms.p50",
        "ekf.force_rms_error_n",
        "sim.real_time_factor",
    ):
        raw, shown = cells[key]
        assert float(raw) == leaves[key], key
        assert math.isclose(float(shown), leaves[key], rel_tol=5e-4), key
    assert cells["exit_status"][1] == flight["exit_status"] == "complete"


def test_full_mission_on_scenario1_dem(tmp_path, dem_dir):
    mission = load_mission(REPO / "examples" / "scenario1_ned.yaml")
    result = run_fly(mission, tmp_path, report=False)
    s = result.summary
    assert s.exit_status == "complete", s.reason
    assert s.agl.min_m >= mission.altitude.min_m - 0.3
    assert s.extra["landing_error_m"] <= 0.5
    assert s.tracking.rms_m < 0.03


def test_polynomial_path_with_sharp_corners_in_wind():
    """Paper Sec. 5.3: a polynomial path with sharp corners under 4 m/s wind with light
    turbulence. The paper reports 20 cm maximum error; we require max <= 10 cm, RMS <= 3 cm."""
    from terrainflight.flight import polynomial_test

    log, ref = polynomial_test()
    assert log.exit_status is ExitStatus.COMPLETE, log.reason
    rows = log.rows_in(["follow"])
    err = log.tracking_error()[rows]
    assert rows.sum() >= 0.95 * ref.duration * 50.0
    assert float(np.max(err)) <= 0.10
    assert float(np.sqrt(np.mean(err**2))) <= 0.03
    # the wind really acted: mean true force along the wind of more than 1 N
    assert float(np.mean(log["fx_true"][rows])) > 1.0


def test_polynomial_reference_is_flat_consistent():
    """The reference's thrust and attitude reproduce its own acceleration through the
    planner model (differential flatness), and its pieces join smoothly at the corners."""
    from terrainflight import vehicles as V
    from terrainflight.control.references import PolynomialReference

    ref = PolynomialReference.paper_test()
    t = np.linspace(0.0, ref.duration, 2001)
    x, u = ref.sample_many(t)
    f = V.planner_model(V.FRIENDS_HEXACOPTER)
    vdot = V.PLANNER_STATE.sl("v")
    acc = np.array([np.asarray(f(xi, ui)).ravel()[vdot] for xi, ui in zip(x[::50], u[::50], strict=True)])
    np.testing.assert_allclose(acc, u[::50, 4:7], atol=1e-9)
    # corners: the vehicle stops there, and velocity is continuous everywhere
    corners_t = ref.t_corner
    xc, _ = ref.sample_many(corners_t)
    np.testing.assert_allclose(xc[:, 0:3], ref.corners, atol=1e-12)
    np.testing.assert_allclose(xc[:, 3:6], 0.0, atol=1e-12)
    dt = t[1] - t[0]
    a_max = np.max(np.linalg.norm(u[:, 4:7], axis=1))
    assert np.max(np.linalg.norm(np.diff(x[:, 3:6], axis=0), axis=1)) <= 1.01 * a_max * dt


def test_fly_with_missing_dem_is_bad_input(tmp_path):
    from typer.testing import CliRunner

    from terrainflight.app.cli import app

    mission = tmp_path / "m.yaml"
    mission.write_text(
        "terrain:\n  dem: nothere.tif\nwaypoints:\n  crs: local\n  points: [[0, 0], [10, 0]]\n"
    )
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["fly", str(mission), "--out", str(out)])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "nothere.tif" in lines[0] and "not found" in lines[0]
    assert "Traceback" not in result.output
    assert not out.exists()  # nothing half-written
