"""Height semantics (issue 14, item 3): h+ and the terrain cost above the ground below, h- above
the footprint clearance surface; both heights in plan.json, flight.json and the report.

Every test solves a real NLP; the heights are recomputed here from the trajectory and the
terrain's own surfaces (or the synthetic terrain's exact formula), not read back from the plan.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import yaml

from terrainflight.config import mission_from_dict
from terrainflight.io.flight_files import read_flight_log
from terrainflight.io.plan_files import write_plan
from terrainflight.io.results import read_csv_columns
from terrainflight.planning.formulation import CEILING_BLEND_M, CEILING_MARGIN_M, ceiling_lift
from terrainflight.planning.mission import flight_terrain, plan_mission
from terrainflight.planning.nlp import FOLLOW_MARGIN_M, SoftMaxHeightWarning, TrajectoryPlanner
from terrainflight.terrain.synthetic import synthetic_height
from terrainflight.vehicles.dynamics import PLANNER_STATE

S = PLANNER_STATE
TOL = 1e-3  # the solver's constraint tolerance on the heights, with room [m]
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
FOOTPRINT = {"enabled": True, "radius_m": 0.6, "margin_m": 0.3}


def _slope(slope_deg: float, **planner: object) -> dict:
    return {
        "name": f"slope-{slope_deg:g}",
        "terrain": {
            "synthetic": {"kind": "slope", "slope_deg": slope_deg, "size_m": [80, 40], "resolution_m": 1.0},
            "footprint": dict(FOOTPRINT),
        },
        "waypoints": {"crs": "local", "points": [[-20.0, 0.0], [0.0, 4.0], [20.0, 0.0]]},
        "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 3.5},
        "planner": {"nodes_per_segment": 40, **planner},
    }


def _heights(plan, terrain) -> tuple[np.ndarray, np.ndarray]:
    """Heights at nodes 1..M above the ground below and above the clearance surface [m]."""
    x, y, z = (plan.x[1:, S.idx(k)] for k in ("x", "y", "z"))
    return z - terrain.height(x, y), z - terrain.clearance_height(x, y)


@pytest.mark.parametrize(("slope_deg", "solver"), [(30.0, "ipopt"), (40.0, "ipopt"), (30.0, "fatrop")])
def test_steep_slope_holds_h_plus_above_the_ground_and_h_minus_above_clearance(
    slope_deg: float, solver: str
) -> None:
    mission = mission_from_dict(_slope(slope_deg, solver=solver))
    terrain = flight_terrain(mission)
    plan = plan_mission(mission, terrain)
    assert plan.status == "optimal"
    assert plan.soft_max_height is None  # the window is not empty on this slope: no fallback
    above_ground, above_clear = _heights(plan, terrain)
    # the B-spline of a plane is the plane: the ground below is the synthetic formula itself
    x, y = plan.x[1:, 0], plan.x[1:, 1]
    exact = synthetic_height(mission.terrain.synthetic, x, y)
    np.testing.assert_allclose(terrain.height(x, y), exact, atol=1e-6)
    # the footprint lifts the clearance surface about (r + margin) tan(slope) above the ground
    # (a little more: the dilation reaches whole grid cells)
    lift = float(np.median(above_ground - above_clear))
    reach = (FOOTPRINT["radius_m"] + FOOTPRINT["margin_m"]) * math.tan(math.radians(slope_deg))
    assert reach <= lift <= reach + 0.1
    # the window: h- above clearance, h+ above the ground below, at every node
    assert above_clear.min() >= 2.5 - TOL
    assert above_ground.min() >= 2.5 - TOL and above_ground.max() <= 3.5 + TOL
    # the desired height above the ground is met wherever h- allows it; on a slope this steep
    # 3 m above the ground lies below h- above clearance, and the cost pulls to FOLLOW_MARGIN_M
    # above h- there: within 3 cm of that, far closer than the old semantics (3 m above clearance)
    rms = float(np.sqrt(np.mean((above_ground - 3.0) ** 2)))
    floor = max(0.0, lift - 0.5 + FOLLOW_MARGIN_M)
    assert rms <= floor + 0.03
    assert plan.agl.ground_rms_error_m == pytest.approx(rms, abs=1e-9)
    if solver == "ipopt":
        # the old semantics: the same planner on a terrain whose "ground" is the clearance surface
        old_terrain = dataclasses.replace(terrain, surface=terrain.clearance)
        old = TrajectoryPlanner(old_terrain, mission.vehicle_params(), mission.altitude, mission.planner)
        old_plan = old.solve(terrain.waypoints_local)
        assert old_plan.ok
        old_ground, old_clear = _heights(old_plan, terrain)
        old_rms = float(np.sqrt(np.mean((old_ground - 3.0) ** 2)))
        assert np.abs(old_clear - 3.0).max() < 0.05  # it held 3 m above clearance
        # the RMS of (height above ground - desired): old about lift, new about lift - 0.4 m
        assert old_rms == pytest.approx(lift, abs=0.05)
        assert rms < old_rms - 0.35


def test_wall_beside_the_footprint_empties_the_window_and_the_warning_says_where() -> None:
    """Beside the 7 m wall a 0.6 m footprint (0.3 m margin) needs 9.5 m while h+ allows 3.5 m
    above the ground below: no height is in the window there, known before solving. h+ is relaxed
    there and only there (the ceiling of the height row raised by the two surfaces), the NLP is
    solved once, and a warning names where."""
    d = yaml.safe_load((EXAMPLES / "wall_high_ktf.yaml").read_text())
    d["terrain"]["footprint"] = dict(FOOTPRINT)
    d["altitude"]["max_m"] = 3.5
    mission = mission_from_dict(d)
    terrain = flight_terrain(mission)
    with pytest.warns(SoftMaxHeightWarning) as record:
        plan = plan_mission(mission, terrain)
    assert plan.ok
    # one solve, h+ relaxed by the ceiling of its row (no slack; no hard solve that fails first)
    assert [a["soft"] for a in plan.solver.attempts] == [False]
    relaxed = plan.solver.relaxed_h_plus
    assert relaxed is not None and relaxed.mode == "auto" and relaxed.form == "ceiling"
    assert relaxed.segments == (1,)
    # the ceiling's lift recorded per relaxed node: max(ground + h+, clearance + h- + margin) - (ground + h+)
    xr, yr = plan.x[list(relaxed.nodes), 0], plan.x[list(relaxed.nodes), 1]
    lift = np.maximum(
        terrain.clearance_height(xr, yr) + 2.5 + CEILING_MARGIN_M - terrain.height(xr, yr) - 3.5, 0.0
    )
    np.testing.assert_allclose(relaxed.raised_m, lift, atol=CEILING_BLEND_M / 6 + 1e-9)
    assert min(relaxed.raised_m) > 0.0
    msg = str(next(w.message for w in record if issubclass(w.category, SoftMaxHeightWarning)))
    s = plan.soft_max_height
    assert s is not None
    # exactly there: every node above h+ was relaxed, and the relaxed nodes are a few beside the
    # wall, not the whole mission
    assert set(s.exceeded_nodes) <= set(relaxed.nodes)
    assert len(relaxed.nodes) < 0.5 * sum(plan.nodes_per_segment)
    near = np.abs(plan.x[list(relaxed.nodes), 0])
    assert near.max() < 0.45 + 0.9 + 5.0
    assert f"h+ relaxed at {len(relaxed.nodes)} nodes of segment(s) 1" in msg
    node = s.worst_node
    x, y = plan.x[node, :2]
    # the warning names the node, its segment, x, y and t, and that the window is empty there
    assert f"at node {node} of segment 1 (waypoint 0 -> 1)" in msg
    assert f"x {x:.1f} m, y {y:.1f} m, t {plan.t[node]:.1f} s" in msg
    assert "the window is empty there" in msg
    # recomputed: beside the wall (within the footprint's reach of it, not over it) ...
    assert 0.45 < abs(x) < 0.45 + 0.9 + 0.5
    assert float(terrain.height(x, y)) < 7.0 - 1.0
    # ... h- above the clearance surface lies above h+ above the ground below
    gap = float(terrain.clearance_height(x, y)) + 2.5 - (float(terrain.height(x, y)) + 3.5)
    assert gap > 1.0
    assert s.worst_window_gap_m == pytest.approx(gap, abs=1e-9)
    assert f"{gap:.2f} m above h+" in msg
    above_ground, above_clear = _heights(plan, terrain)
    assert above_clear.min() >= 2.5 - TOL  # h- stays hard
    assert np.max(above_ground - 3.5) == pytest.approx(s.max_excess_m, abs=1e-6)
    # every node where h+ was relaxed has an empty window or lies on the climb to one
    assert s.nodes_exceeded >= 1 and s.empty_window_nodes >= 1
    # the h+ excess is paid per second, not per node: no crossing of the empty window in a few
    # long steps whose path cuts the footprint's rim between the nodes (the dense raw-DEM check
    # holds h- - 0.1 m; a penalty per node stretched this plan to 200 s and 2.17 m)
    assert plan.agl.dense_min_m >= 2.5 - 0.1
    assert not any(w.startswith("between nodes") for w in plan.warnings)
    assert plan.duration < 0.6 * 200.0
    # the NumPy cost terms (what a windowed plan reports) price the excess as the NLP does
    planner = TrajectoryPlanner(terrain, mission.vehicle_params(), mission.altitude, mission.planner)
    terms = planner.assessment.cost_terms(
        plan.t, plan.x, plan.u, plan.nodes_per_segment, planner.headings(plan.waypoints), True
    )
    assert terms["soft_max_height"] == pytest.approx(plan.cost.soft_max_height, rel=1e-6)
    assert terms["total"] == pytest.approx(plan.cost.total, rel=1e-6)


def _short_slope_mission() -> dict:
    d = _slope(30.0)
    d["waypoints"]["points"] = [[-8.0, 0.0], [8.0, 0.0]]
    d["planner"]["nodes_per_segment"] = 30
    d["simulation"] = {"seed": 5}
    return d


def test_plan_and_flight_json_report_both_heights(tmp_path: Path) -> None:
    from terrainflight.flight import run_fly

    mission = mission_from_dict(copy.deepcopy(_short_slope_mission()))
    terrain = flight_terrain(mission)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SoftMaxHeightWarning)
        result = run_fly(mission, tmp_path, report=True)
    assert result.ok, result.log.reason
    spec = mission.terrain.synthetic
    # plan.json against the trajectory in trajectory.csv and the terrain's surfaces
    plan = json.loads((tmp_path / "plan.json").read_text())
    tr = read_csv_columns(tmp_path / "trajectory.csv")
    x, y, z = tr["x"][1:], tr["y"][1:], tr["z"][1:]
    g = z - synthetic_height(spec, x, y)
    c = z - terrain.clearance_height(x, y)
    agl = plan["agl"]
    assert agl["ground_min_m"] == pytest.approx(g.min(), abs=1e-6)
    assert agl["ground_max_m"] == pytest.approx(g.max(), abs=1e-6)
    assert agl["ground_rms_error_m"] == pytest.approx(np.sqrt(np.mean((g - 3.0) ** 2)), abs=1e-6)
    assert agl["min_m"] == pytest.approx(c.min(), abs=1e-6)
    assert agl["max_m"] == pytest.approx(c.max(), abs=1e-6)
    assert agl["rms_error_m"] == pytest.approx(np.sqrt(np.mean((c - 3.0) ** 2)), abs=1e-6)
    assert agl["ground_max_m"] <= 3.5 + TOL and agl["min_m"] >= 2.5 - TOL
    assert np.median(g - c) > 0.3  # the two heights really differ on this slope
    # flight.json against the log's true positions (airborne, hand-over and follow)
    flight = json.loads((tmp_path / "flight.json").read_text())
    fl = read_flight_log(tmp_path / "flight.parquet")
    rows = np.isin(fl["phase"], ["handover", "follow"]) & (fl["airborne"] > 0.5)
    assert rows.sum() > 100
    fx, fy, fz = fl["x"][rows], fl["y"][rows], fl["z"][rows]
    g = fz - synthetic_height(spec, fx, fy)
    c = fz - terrain.clearance_height(fx, fy)
    fa = flight["agl"]
    for key, value in (
        ("ground_min_m", g.min()),
        ("ground_max_m", g.max()),
        ("ground_rms_error_m", np.sqrt(np.mean((g - 3.0) ** 2))),
        ("min_m", c.min()),
        ("max_m", c.max()),
        ("rms_error_m", np.sqrt(np.mean((c - 3.0) ** 2))),
    ):
        assert fa[key] == pytest.approx(value, abs=2e-3), key  # the clearance fit
    assert fa["ground_rms_error_m"] < fa["rms_error_m"]  # flown closer to 3 m above the ground


def test_report_plots_each_height_with_its_own_bound(tmp_path: Path) -> None:
    from matplotlib.colors import to_rgba

    from terrainflight.io.report.plan import _fig_plan_agl
    from terrainflight.io.results import load_results

    mission = mission_from_dict(_short_slope_mission())
    write_plan(plan_mission(mission), tmp_path)
    res = load_results(tmp_path)
    fig = _fig_plan_agl(res)
    ax = fig.axes[1]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    ground = next(ln for k, ln in lines.items() if k.startswith("above the ground below"))
    clear = next(ln for k, ln in lines.items() if k.startswith("above clearance surface"))
    h_plus = next(ln for k, ln in lines.items() if k.startswith("h\u207a = 3.5 m (above the ground below)"))
    h_minus = next(ln for k, ln in lines.items() if k.startswith("h\u207b = 2.5 m (above clearance surface)"))
    tr = res.trajectory
    spec = mission.terrain.synthetic
    np.testing.assert_allclose(
        ground.get_ydata(), tr["z"] - synthetic_height(spec, tr["x"], tr["y"]), atol=1e-6
    )
    np.testing.assert_allclose(
        clear.get_ydata(), tr["z"] - res.terrain.clearance(tr["x"], tr["y"]), atol=1e-9
    )
    assert np.allclose(h_plus.get_ydata(), 3.5) and np.allclose(h_minus.get_ydata(), 2.5)
    # each bound is drawn in the colour of the height it bounds
    assert to_rgba(h_plus.get_color()) == to_rgba(ground.get_color())
    assert to_rgba(h_minus.get_color()) == to_rgba(clear.get_color())
    assert to_rgba(ground.get_color()) != to_rgba(clear.get_color())


def _zigzag_on_a_slope(windows: str) -> dict:
    d = _slope(30.0, windows=windows, window_segments=3, window_commit=2, nodes_per_segment=25)
    d["terrain"]["synthetic"]["size_m"] = [100, 60]
    d["waypoints"]["points"] = [[-36.0 + 12.0 * k, (-10.0, 10.0)[k % 2]] for k in range(7)]  # 6 segments
    return d


def test_windowed_plan_carries_the_height_semantics() -> None:
    """Windows solve the planner's own NLPs: h+ above the ground below and h- above clearance at
    every stitched node, the stitched cost (NumPy, :meth:`cost_terms`) within 1 % of the full one."""
    plans = {}
    for mode in ("never", "always"):
        mission = mission_from_dict(_zigzag_on_a_slope(mode))
        terrain = flight_terrain(mission)
        plans[mode] = plan_mission(mission, terrain)
    full, win = plans["never"], plans["always"]
    assert full.ok and win.ok and len(win.solver.windows) >= 2
    assert abs(win.cost.total - full.cost.total) <= 0.01 * full.cost.total
    for plan in (full, win):
        above_ground, above_clear = _heights(plan, terrain)
        assert above_clear.min() >= 2.5 - TOL
        assert above_ground.max() <= 3.5 + TOL
        assert np.median(above_ground - above_clear) > 0.5  # the slope lifts the clearance surface
    # the NumPy cost terms (used for stitched plans) equal the NLP's own with two surfaces
    planner = TrajectoryPlanner(terrain, mission.vehicle_params(), mission.altitude, mission.planner)
    terms = planner.assessment.cost_terms(
        full.t,
        full.x,
        full.u,
        full.nodes_per_segment,
        planner.headings(full.waypoints),
        False,
        full.waypoints,
    )
    for k in ("terrain", "time", "accel", "yaw", "leg_corridor", "total"):
        assert terms[k] == pytest.approx(getattr(full.cost, k), rel=1e-9, abs=1e-12), k


def test_ceiling_is_h_plus_where_the_window_is_open_and_keeps_it_open_where_not() -> None:
    """The ceiling ``max(ground + h+, clearance + h- + margin)``, smoothed: exactly h+ (value and
    derivatives 0) where the window is wider than the margin and the blend, so the row is the plain
    h+ row there; never below the margin above h-; at most the blend / 6 above the maximum."""
    ground = np.zeros(7)
    clear = np.array([0.0, 0.5, 0.75, 0.82, 0.85, 0.9, 3.0])
    lift = ceiling_lift(ground, clear, 2.5, 3.5)
    q = clear + 2.5 + CEILING_MARGIN_M - (ground + 3.5)
    open_ = q <= -CEILING_BLEND_M
    assert open_[:3].all() and not open_[3:].any()
    assert np.all(lift[open_] == 0.0)  # exactly: the row is z - ground - 0
    assert np.all(lift >= np.maximum(q, 0.0)) and np.all(lift <= np.maximum(q, 0.0) + CEILING_BLEND_M / 6)
    assert np.all(ground + 3.5 + lift >= clear + 2.5 + CEILING_MARGIN_M - 1e-12)
    hg, hc = ca.SX.sym("hg"), ca.SX.sym("hc")
    expr = ceiling_lift(hg, hc, 2.5, 3.5, sx=True)
    d = ca.Function(
        "d", [hg, hc], [ca.gradient(expr, ca.vertcat(hg, hc)), ca.hessian(expr, ca.vertcat(hg, hc))[0]]
    )
    for c in clear[open_]:
        grad, hess = (np.asarray(v) for v in d(0.0, c))
        assert np.all(grad == 0.0) and np.all(hess == 0.0)
