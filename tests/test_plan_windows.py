"""Windowed plans (issue 24 item 1): each window solved once, its overlap with the previous window
started from that window's solution, and plan.json saying so."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from conftest import DEM_DIR
from terrainflight.config import mission_from_dict
from terrainflight.io.plan_files import plan_summary
from terrainflight.planning.mission import flight_terrain, plan_mission
from terrainflight.planning.nlp import TrajectoryPlanner
from terrainflight.planning.windows import solve_windowed

FOOTPRINT = {"enabled": True, "radius_m": 0.6, "margin_m": 0.3}


def _zigzag(segments: int = 6) -> dict:
    """A zigzag of 12 m segments across a 35 deg slope, planned in windows of 3 segments keeping 2."""
    return {
        "name": "zigzag-windows",
        "terrain": {
            "synthetic": {"kind": "slope", "slope_deg": 35.0, "size_m": [120, 60], "resolution_m": 1.0},
            "footprint": dict(FOOTPRINT),
        },
        "waypoints": {
            "crs": "local",
            "points": [[-36.0 + 12.0 * k, (-10.0, 10.0)[k % 2]] for k in range(segments + 1)],
        },
        "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 3.5},
        # the paper's cost inside the corridor (no spring beyond the waypoint tolerance): on this
        # zigzag the overlap's head start over the straight line is one iteration, which the
        # spring's pull at the corners takes away
        "planner": {
            "nodes_per_segment": 25,
            "windows": "always",
            "window_segments": 3,
            "window_commit": 2,
            "weights": {"leg_offset": 0.0},
        },
    }


@pytest.fixture(scope="module")
def windowed() -> tuple[TrajectoryPlanner, dict]:
    mission = mission_from_dict(_zigzag())
    terrain = flight_terrain(mission)
    planner = TrajectoryPlanner(terrain, mission.vehicle_params(), mission.altitude, mission.planner)
    wp = terrain.waypoints_local
    x0 = planner.initial_state(wp)
    nodes = planner.nodes_per_segment(wp)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plans = {warm: solve_windowed(planner, wp, x0, nodes, warm_overlap=warm) for warm in (True, False)}
    return planner, plans


def test_window_overlap_warm_start_takes_fewer_iterations(windowed: tuple[TrajectoryPlanner, dict]) -> None:
    _, plans = windowed
    warm, cold = plans[True], plans[False]
    assert warm.ok and cold.ok
    ww, wc = warm.solver.windows, cold.solver.windows
    assert len(ww) == len(wc) >= 3
    assert ww[0]["start"] == wc[0]["start"] == "guess"  # the first window has no predecessor
    assert all(w["start"] == "previous window's overlap" for w in ww[1:])
    assert all(w["start"] == "guess" for w in wc[1:])
    # window 2 from window 1's overlap: fewer iterations than from the straight line, and the
    # windows together too
    assert ww[1]["iterations"] < wc[1]["iterations"]
    assert warm.solver.iterations < cold.solver.iterations
    # the same plan, to the solver's tolerance
    assert warm.x.shape == cold.x.shape
    assert np.max(np.abs(warm.x[:, :3] - cold.x[:, :3])) < 0.05
    assert warm.cost.total == pytest.approx(cold.cost.total, rel=1e-3)


def test_every_window_is_solved_once_and_plan_json_says_so(windowed: tuple[TrajectoryPlanner, dict]) -> None:
    _, plans = windowed
    plan = plans[True]
    summary = json.loads(json.dumps(plan_summary(plan)))
    solver = summary["solver"]
    assert solver["windows_solved_twice"] == 0
    assert all(w["solves"] == 1 for w in solver["windows"])
    assert len(solver["attempts"]) == len(solver["windows"])
    assert sum(w["iterations"] for w in solver["windows"]) == solver["iterations"]
    # a window's CPU time is the sum of its solves'; the plan's the sum of its windows'
    assert solver["solve_cpu_s"] == pytest.approx(sum(w["solve_cpu_s"] for w in solver["windows"]))
    for w in solver["windows"]:
        assert isinstance(w["relaxed_h_plus_nodes"], list)
    assert solver["relaxed_h_plus"]["mode"] == "auto"


ST_HELENS = DEM_DIR / "mount_st_helens_wa_30m.dem"


def _st_helens_lines(**planner: object) -> dict:
    """Seven 240 m lines of bench_long's St Helens survey (the steepest box of the DEM), 13 segments
    in windows of 6 keeping 5: the second window holds a line whose straight path runs along a
    lateral ridge of the ceiling's lift."""
    x0, y0 = 562590.0, 5115455.75
    poly = [[x0, y0], [x0 + 240.0, y0], [x0 + 240.0, y0 + 72.5], [x0, y0 + 72.5]]
    return {
        "name": "st-helens-lines",
        "terrain": {"dem": str(ST_HELENS)},
        "survey": {
            "crs": "EPSG:26710",
            "polygon": poly,
            "spacing_m": 12.0,
            "heading_deg": 90,
            "start": "south-west",
        },
        "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 4.0},
        "planner": {"nodes_per_segment": "auto", "windows": "always", **planner},
        "vehicle": "friends-hexacopter",
    }


def test_a_line_on_a_lateral_ridge_is_not_split_across_the_corridor() -> None:
    """Where the lift has a lateral ridge along a line, a cost-free corridor splits the line between
    its two edges and IPOPT moves the split along the line by about a node per iteration (hundreds
    of iterations in one window); the spring beyond the waypoint tolerance keeps every window
    within the iterations of an ordinary one (the others take 20-60)."""
    if not ST_HELENS.is_file():
        pytest.skip(f"{ST_HELENS.name} not found in {DEM_DIR}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = plan_mission(mission_from_dict(_st_helens_lines()))
    assert plan.ok and len(plan.solver.windows) == 3
    assert max(w["iterations"] for w in plan.solver.windows) <= 100
