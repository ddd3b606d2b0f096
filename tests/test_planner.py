"""Trajectory optimizer (paper Sec. 3): properties of the solutions, not digits.

Every test solves a real NLP (IPOPT or fatrop); none is timed (speed lives in
``benchmarks/bench_planner.py``).
"""

from __future__ import annotations

import copy
import ctypes
import itertools
import json
import math
import os
from collections.abc import Iterator
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import yaml
from scipy import ndimage
from typer.testing import CliRunner

from terrainflight.app.cli import app
from terrainflight.config import (
    AltitudeConfig,
    PlannerConfig,
    PlannerWeights,
    load_mission,
    mission_from_dict,
)
from terrainflight.errors import InputError
from terrainflight.io.plan_files import TRAJECTORY_COLUMNS, read_plan, write_plan
from terrainflight.planning.backends import FatropBackend, IpoptBackend
from terrainflight.planning.clearance import dense_clearance
from terrainflight.planning.formulation import CORRIDOR_BLEND_M, corridor_excess
from terrainflight.planning.iterate import PlanIterate
from terrainflight.planning.mission import flight_terrain, plan_mission
from terrainflight.planning.nlp import SoftMaxHeightWarning, TrajectoryPlanner
from terrainflight.planning.plan import Plan
from terrainflight.terrain.model import Terrain
from terrainflight.terrain.surface import Grid, Surface
from terrainflight.vehicles.dynamics import PLANNER_INPUT, PLANNER_STATE, planner_model
from terrainflight.vehicles.params import FRIENDS_HEXACOPTER

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
S, U = PLANNER_STATE, PLANNER_INPUT
LIM = FRIENDS_HEXACOPTER.planner_limits
TOL = 1e-5  # constraint tolerance of the solver's answer

HILLS = {
    "name": "hills",
    "terrain": {
        "synthetic": {
            "kind": "hills",
            "size_m": [120, 120],
            "resolution_m": 2.0,
            "height_m": 6.0,
            "hill_sigma_m": 15.0,
            "seed": 3,
        },
        "footprint": {"enabled": False},
    },
    "waypoints": {"crs": "local", "points": [[-30, -20], [-10, 0], [15, -5], [30, 20]]},
    "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 3.5},
    "planner": {"nodes_per_segment": 30, "waypoint_tolerance_m": 0.5},
}


def _override(d: dict, over: dict[str, object]) -> dict:
    """Set ``a__b__c=value`` entries of ``over`` into the nested mapping ``d``; returns ``d``."""
    for path, value in over.items():
        node = d
        keys = path.split("__")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return d


def _mission(base: dict, **over: object) -> object:
    return mission_from_dict(_override(copy.deepcopy(base), over))


def _wall(**over: object) -> dict:
    return _override(yaml.safe_load((EXAMPLES / "wall_high_ktf.yaml").read_text()), over)


def _check_bounds(plan: Plan) -> None:
    """Eq. 16-18 and the model: every bound and the collocation residual at every node."""
    x, u = plan.x, plan.u
    tilt = math.radians(LIM.tilt_max_deg)
    vxy = np.hypot(x[:, S.idx("vx")], x[:, S.idx("vy")])
    assert vxy.max() <= LIM.vxy_max_mps + TOL
    assert np.abs(x[:, S.idx("vz")]).max() <= LIM.vz_max_mps + TOL
    assert np.abs(x[:, S.sl("eta")][:, :2]).max() <= tilt + TOL
    assert np.abs(x[:, S.idx("roll_rate")]).max() <= math.radians(LIM.roll_rate_max_dps) + TOL
    assert np.abs(x[:, S.idx("pitch_rate")]).max() <= math.radians(LIM.pitch_rate_max_dps) + TOL
    assert np.abs(x[:, S.idx("yaw_rate")]).max() <= math.radians(LIM.yaw_rate_max_dps) + TOL
    assert u[:, U.idx("thrust")].min() >= LIM.thrust_min_mps2 - TOL
    assert u[:, U.idx("thrust")].max() <= LIM.thrust_max_mps2 + TOL
    assert np.abs(u[:, U.sl("eta_cmd")][:, :2]).max() <= tilt + TOL
    assert np.abs(u[:, U.sl("a")]).max() <= LIM.accel_max_mps2 + TOL
    np.testing.assert_allclose(x[:, S.sl("v_int")], x[:, S.sl("v")], atol=1e-6)
    # final state at rest (Eq. 16)
    assert np.abs(x[-1, S.sl("v")]).max() <= 0.05 + TOL
    # backward Euler (Eq. 9) with the vehicle's own planner model
    f = planner_model(FRIENDS_HEXACOPTER)
    dt = np.diff(plan.t)
    xdot = np.asarray(f(x[1:].T, u[1:].T)).T
    resid = x[1:] - x[:-1] - dt[:, None] * xdot
    assert np.abs(resid).max() < 1e-6


@pytest.fixture(scope="module")
def hills_plan() -> Plan:
    return plan_mission(_mission(HILLS))


# --------------------------------------------------------------------------- #
# analytic and property checks
# --------------------------------------------------------------------------- #
def test_flat_terrain_gives_constant_height() -> None:
    m = _mission(HILLS, terrain__synthetic={"kind": "flat", "size_m": [120, 120], "base_m": 12.0})
    plan = plan_mission(m)
    assert plan.ok
    z = plan.x[:, S.idx("z")]
    np.testing.assert_allclose(z, 12.0 + 3.0, atol=1e-4)
    assert plan.agl.rms_error_m < 1e-4


def test_waypoints_window_and_bounds_on_hills(hills_plan: Plan) -> None:
    plan = hills_plan
    assert plan.status == "optimal"
    assert np.all(plan.waypoint_errors_m <= 0.5 + TOL)
    agl = plan.x[:, S.idx("z")] - plan.clearance_z
    assert agl[1:].min() >= 2.5 - TOL and agl[1:].max() <= 3.5 + TOL
    # the hills really make the vehicle climb and descend
    assert np.ptp(plan.x[:, S.idx("z")]) > 2.0
    _check_bounds(plan)
    # durations: sum of segments is the total; at most the speed limit is used
    assert math.isclose(float(np.sum(plan.segment_durations_s)), plan.duration, rel_tol=1e-12)
    path = float(np.sum(np.linalg.norm(np.diff(plan.waypoints, axis=0), axis=1)))
    assert plan.duration >= (path - 3 * 0.5) / LIM.vxy_max_mps
    # yaw follows the segment heading (cost Eq. 15b)
    heading = TrajectoryPlanner.headings(plan.waypoints)
    mid = np.cumsum([0, *plan.nodes_per_segment])[:-1] + np.asarray(plan.nodes_per_segment) // 2
    np.testing.assert_allclose(plan.x[mid, S.idx("yaw")], heading, atol=0.1)


def test_costs_by_term_add_up(hills_plan: Plan) -> None:
    c = hills_plan.cost
    parts = c.terrain + c.time + c.accel + c.yaw + c.soft_max_height + c.leg_corridor
    assert math.isclose(parts, c.total, rel_tol=1e-12)
    assert math.isclose(c.time, hills_plan.duration * 1.0, rel_tol=1e-9)  # k_time = 1


def test_sample_is_consistent_with_nodes(hills_plan: Plan) -> None:
    plan = hills_plan
    vel = [S.sl("v"), S.sl("v_int")]
    keep = np.ones(S.size, dtype=bool)
    for sl in vel:
        keep[sl] = False
    for i in (0, 7, plan.t.size - 1):
        xs, us = plan.sample(plan.t[i])
        # every node is passed exactly; attitude, rates and inputs are the node's
        np.testing.assert_allclose(xs[keep], plan.x[i][keep], atol=1e-12)
        if i > 0:
            np.testing.assert_allclose(us, plan.u[i], atol=1e-12)
    # start and end: the node's own velocity (hover, rest)
    np.testing.assert_allclose(plan.sample(0.0)[0][S.sl("v")], plan.x[0, S.sl("v")], atol=1e-12)
    np.testing.assert_allclose(plan.sample(plan.duration)[0][S.sl("v")], plan.x[-1, S.sl("v")], atol=1e-12)
    # clamped outside [0, duration]
    np.testing.assert_allclose(plan.sample(-5.0)[0], plan.sample(0.0)[0])
    np.testing.assert_allclose(plan.sample(plan.duration + 9.0)[0], plan.sample(plan.duration)[0])
    # the reference velocity is the time derivative of the reference position
    t = np.linspace(0.01, plan.duration - 0.01, 997)
    h = 1e-6
    p_plus = plan.sample_many(t + h)[0][:, S.sl("p")]
    p_minus = plan.sample_many(t - h)[0][:, S.sl("p")]
    v = plan.sample_many(t)[0][:, S.sl("v")]
    np.testing.assert_allclose((p_plus - p_minus) / (2 * h), v, atol=1e-5)
    # ... and continuous (C1 curve): no jumps between neighbouring samples
    tt = np.linspace(0.0, plan.duration, 20001)
    vv = plan.sample_many(tt)[0][:, S.sl("v")]
    a_max = np.sqrt(3) * LIM.accel_max_mps2
    assert np.max(np.linalg.norm(np.diff(vv, axis=0), axis=1)) <= 2 * a_max * (tt[1] - tt[0])
    # between nodes the curve stays close to the backward-Euler polyline (<= a dt^2 / 8)
    i = 12
    tm = 0.5 * (plan.t[i - 1] + plan.t[i])
    xs, _ = plan.sample(tm)
    dt = plan.t[i] - plan.t[i - 1]
    p_be = plan.x[i - 1, S.sl("p")] + 0.5 * dt * plan.x[i, S.sl("v")]
    assert np.linalg.norm(xs[S.sl("p")] - p_be) <= a_max * dt**2 / 8 + 1e-9


def test_write_and_load_round_trip(hills_plan: Plan, tmp_path: Path) -> None:
    files = write_plan(hills_plan, tmp_path)
    assert {p.name for p in files} == {"plan.json", "trajectory.csv", "terrain.npz"}
    header = (tmp_path / "trajectory.csv").read_text().splitlines()[0]
    assert header.split(",") == TRAJECTORY_COLUMNS
    info = json.loads((tmp_path / "plan.json").read_text())
    for key in ("status", "total_time_s", "segment_durations_s", "nodes_per_segment", "waypoint_errors_m",
                "crs", "origin", "mission"):  # fmt: skip
        assert key in info
    for key in ("name", "iterations", "solve_time_s", "build_time_s"):
        assert key in info["solver"]
    for key in ("min_m", "max_m", "rms_error_m", "dense_min_m"):
        assert key in info["agl"]
    for key in ("terrain", "time", "accel", "yaw", "total"):
        assert key in info["cost"]
    assert info["mission"]["name"] == "hills"
    back = read_plan(tmp_path)
    assert back.status == hills_plan.status
    np.testing.assert_allclose(back.t, hills_plan.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.x, hills_plan.x, rtol=0, atol=1e-9)  # rates rebuilt from eta
    np.testing.assert_allclose(back.u, hills_plan.u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.clearance_z, hills_plan.clearance_z, atol=1e-9)
    with np.load(tmp_path / "terrain.npz") as npz:
        assert npz["z"].shape == (npz["y"].size, npz["x"].size) == npz["clearance_z"].shape
    assert read_plan(tmp_path / "plan.json").duration == pytest.approx(hills_plan.duration)


def test_load_rejects_missing_files(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="plan file not found"):
        read_plan(tmp_path)


def test_warm_start_and_fatrop_agree_with_ipopt(hills_plan: Plan) -> None:
    m = _mission(HILLS)
    terrain = flight_terrain(m)
    wp = terrain.waypoints_local
    fat = TrajectoryPlanner(
        terrain, FRIENDS_HEXACOPTER, m.altitude, m.planner.model_copy(update={"solver": "fatrop"})
    )
    p_f = fat.solve(wp)
    assert p_f.ok
    assert p_f.cost.total == pytest.approx(hills_plan.cost.total, rel=1e-3)
    assert p_f.duration == pytest.approx(hills_plan.duration, rel=1e-3)
    w_f = fat.solve(wp, warm_start=p_f)  # fatrop re-solves from the plan with its cold settings
    assert w_f.ok and w_f.solver.iterations < p_f.solver.iterations
    assert w_f.cost.total == pytest.approx(p_f.cost.total, rel=1e-6)
    ip = TrajectoryPlanner(terrain, FRIENDS_HEXACOPTER, m.altitude, m.planner)
    cold = ip.solve(wp)
    warm = ip.solve(wp, warm_start=cold)
    assert warm.ok and warm.solver.iterations <= cold.solver.iterations
    assert warm.cost.total == pytest.approx(cold.cost.total, rel=1e-6)
    assert warm.solver.warm_start == "primal-dual"
    again = ip.solve(wp)
    assert again.solver.build_time_s == cold.solver.build_time_s  # the NLP was built once
    np.testing.assert_allclose(again.x, cold.x, atol=1e-9)  # same cold solve, same answer


def test_plan_iterate_round_trips_through_json_and_warm_starts(hills_plan: Plan) -> None:
    """A plan's iterate is typed and public, survives JSON exactly, and warm-starts the NLP it
    belongs to (primal-dual) but not another shape."""
    it = hills_plan.iterate
    assert (
        it is not None
        and it.shape.solver == "ipopt"
        and it.shape.nodes == tuple(hills_plan.nodes_per_segment)
    )
    back = PlanIterate.from_json(json.loads(json.dumps(it.to_json())))
    assert back.shape == it.shape and np.array_equal(back.w, it.w) and np.array_equal(back.lam_g, it.lam_g)
    assert back.allclose(it, tol=0.0)
    assert not back.allclose(PlanIterate(it.shape, it.w + 1e-6, it.lam_g, it.lam_x), tol=1e-9)
    m = _mission(HILLS)
    terrain = flight_terrain(m)
    ip = TrajectoryPlanner(terrain, FRIENDS_HEXACOPTER, m.altitude, m.planner)
    assert it.fits(ip.shape(it.shape.nodes, it.shape.soft))
    assert not it.fits(ip.shape(it.shape.nodes, not it.shape.soft))
    start = copy.copy(hills_plan)
    start.iterate = back
    warm = ip.solve(terrain.waypoints_local, warm_start=start)
    assert warm.ok and warm.solver.warm_start == "primal-dual"
    assert warm.cost.total == pytest.approx(hills_plan.cost.total, rel=1e-6)


def test_auto_nodes_follow_segment_length() -> None:
    m = _mission(HILLS, planner={"nodes_per_segment": "auto", "nodes_per_metre": 1.0, "min_nodes": 5,
                                 "max_nodes": 100})  # fmt: skip
    terrain = flight_terrain(m)
    pl = TrajectoryPlanner(terrain, FRIENDS_HEXACOPTER, m.altitude, m.planner)
    wp = terrain.waypoints_local
    n = pl.nodes_per_segment(wp)
    length = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    assert all(5 <= k <= 100 for k in n)
    assert all(k >= math.ceil(d) for k, d in zip(n, length, strict=True))
    assert n[2] > n[0]  # the longer segment gets more nodes


def test_waypoint_outside_terrain_is_input_error() -> None:
    m = _mission(HILLS)
    terrain = flight_terrain(m)
    pl = TrajectoryPlanner(terrain, FRIENDS_HEXACOPTER, m.altitude, m.planner)
    with pytest.raises(InputError, match="waypoint 1"):
        pl.solve(np.array([[0.0, 0.0], [5000.0, 0.0]]))


# --------------------------------------------------------------------------- #
# the paper's scenarios
# --------------------------------------------------------------------------- #
def test_scenario1_real_dem(dem_dir: Path) -> None:
    m = load_mission(EXAMPLES / "scenario1_ned.yaml")
    plan = plan_mission(m)
    assert plan.status == "optimal"
    assert plan.nodes_per_segment == [80, 80, 80]
    assert np.all(plan.waypoint_errors_m <= 0.5 + TOL)
    agl = plan.x[1:, S.idx("z")] - plan.clearance_z[1:]
    assert agl.min() >= 2.5 - TOL and agl.max() <= 3.5 + TOL
    assert plan.agl.dense_min_m >= 2.5 - 0.1
    assert np.ptp(plan.terrain_z) > 5.0  # real relief under the path
    assert plan.crs is not None and plan.crs.startswith("EPSG:")
    assert plan.origin["lon"] == pytest.approx(-79.12, abs=0.05)
    _check_bounds(plan)


@pytest.fixture(scope="module")
def wall_plans() -> tuple[Plan, Plan]:
    low = plan_mission(load_mission(EXAMPLES / "wall_low_ktf.yaml"))
    high = plan_mission(load_mission(EXAMPLES / "wall_high_ktf.yaml"))
    return low, high


def test_wall_high_ktf_keeps_height_and_takes_longer(wall_plans: tuple[Plan, Plan]) -> None:
    low, high = wall_plans
    assert low.ok and high.ok
    for p in (low, high):
        assert p.agl.min_m >= 2.5 - TOL
        assert p.agl.dense_min_m >= 2.5 - 0.1
        _check_bounds(p)
    assert high.duration > low.duration + 5.0
    # height above ground stays near h_des with high k_TF; the low one arcs far above it
    assert high.agl.rms_error_m < 0.1 < 1.0 < low.agl.rms_error_m
    assert high.agl.max_m < low.agl.max_m - 2.0
    # the climb is nearly vertical: the vehicle gains 7 m within ~2 m horizontally of the wall
    x, z = high.x[:, S.idx("x")], high.x[:, S.idx("z")]
    rising = (z > 3.5) & (z < 9.5) & (x < 0)
    assert np.ptp(x[rising]) < 2.0
    assert np.ptp(low.x[(low.x[:, S.idx("z")] > 3.5) & (low.x[:, 0] < 0), 0]) > 3.0  # an arc


def test_wall_footprint_keeps_horizontal_clearance() -> None:
    d = _wall(terrain__footprint={"enabled": True, "radius_m": 0.6, "margin_m": 0.3})
    plan = plan_mission(mission_from_dict(d))
    assert plan.ok
    r = 0.6
    assert plan.agl.footprint_radius_m == pytest.approx(r)
    assert plan.agl.dense_min_m >= 2.5 - 0.1
    # dense path: no point within r horizontally of the wall (|x| <= 0.45) is below 7 m + h-
    ts = np.linspace(0, plan.duration, 20_000)
    xs, _ = plan.sample_many(ts)
    near = np.abs(xs[:, S.idx("x")]) <= 0.45 + r
    assert near.any()
    assert xs[near, S.idx("z")].min() >= 7.0 + 2.5 - 0.1


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_infeasible_max_height_fails_once_and_always_soft_relaxes_it(solver: str) -> None:
    # 34 nodes of at most 1 s for 30 m: the window 2.5..3.5 m would need a slow vertical
    # climb and descent at the wall, which does not fit; an arc does. The window is never empty
    # (no footprint), so 'auto' holds h+ and the one solve fails with a diagnosis that says how
    # to relax it; no second, soft solve hides the failure
    d = _wall(altitude__max_m=3.5, planner__nodes_per_segment=34, planner__solver=solver)
    hard = plan_mission(mission_from_dict(d))
    assert not hard.ok
    tries = hard.solver.attempts
    assert [t["soft"] for t in tries] == [False]
    assert "Succe" not in tries[0]["return_status"] and "SUCCESS" not in tries[0]["return_status"]
    assert hard.solver.relaxed_h_plus is not None and hard.solver.relaxed_h_plus.nodes == ()
    assert hard.diagnosis is not None
    if hard.diagnosis.constraint in ("height_window", "height_max"):
        assert "planner.soft_max_height: always" in hard.diagnosis.message
    # 'always' relaxes h+ at every node: the arc, in one solve
    d["planner"]["soft_max_height"] = "always"
    with pytest.warns(SoftMaxHeightWarning, match="could not be held"):
        plan = plan_mission(mission_from_dict(d))
    assert plan.ok
    assert [t["soft"] for t in plan.solver.attempts] == [True]
    s = plan.soft_max_height
    assert s is not None and s.max_excess_m > 0.5
    assert abs(s.worst_at[0]) < 5.0  # exceeded at the wall
    agl = plan.x[1:, S.idx("z")] - plan.clearance_z[1:]
    assert agl.min() >= 2.5 - TOL  # h- stays hard
    assert np.max(agl - 3.5) == pytest.approx(s.max_excess_m, abs=1e-6)
    assert any(w.startswith("h+ = 3.5 m could not be held") for w in plan.warnings)
    # so few nodes cut the wall's corners between nodes: the dense re-check says so
    assert plan.agl.dense_min_m < 2.4
    assert any("between nodes" in w for w in plan.warnings)


# --------------------------------------------------------------------------- #
# command line
# --------------------------------------------------------------------------- #
def test_cli_plan_writes_files(tmp_path: Path) -> None:
    d = copy.deepcopy(HILLS)
    d["planner"]["nodes_per_segment"] = 40
    mission = tmp_path / "m.yaml"
    mission.write_text(yaml.safe_dump(d))
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["plan", str(mission), "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["status"] == "optimal"
    for name in ("plan.json", "trajectory.csv", "terrain.npz"):
        assert (out / name).is_file()
    assert not list(out.glob(".*tmp"))  # nothing half-written left


def test_cli_plan_failure_exits_1_with_diagnosis(tmp_path: Path) -> None:
    # 45 m along a 60 deg slope climbs about 78 m at vz <= 1 m/s, but 50 nodes of at most
    # 1 s allow 50 s: infeasible with or without slack (the horizontal distance alone fits)
    d = copy.deepcopy(HILLS)
    d["terrain"]["synthetic"] = {"kind": "slope", "size_m": [120, 120], "resolution_m": 2.0, "slope_deg": 60}
    d["waypoints"]["points"] = [[-20, 0], [25, 0]]
    d["planner"].update({"nodes_per_segment": 50, "max_step_s": 1.0, "max_iter": 60})
    mission = tmp_path / "bad.yaml"
    mission.write_text(yaml.safe_dump(d))
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["plan", str(mission), "--out", str(out), "--quiet"])
    assert res.exit_code == 1
    msg = res.stderr
    assert "trajectory optimization failed" in msg and "most violated" in msg and "node" in msg
    assert len(msg.strip().splitlines()) == 1
    data = json.loads((out / "failed_iterate.json").read_text())
    diag = data["diagnosis"]
    assert diag["constraint"] and diag["violation"] > 1e-3 and len(diag["position_m"]) == 3
    assert np.asarray(data["x"]).shape == (51, S.size)
    assert not (out / "plan.json").exists()


def test_cli_plan_too_few_fixed_nodes_is_input_error(tmp_path: Path) -> None:
    # 10 nodes of at most 0.5 s reach 5 m at 1 m/s; the segment is 45 m: refused before solving
    d = copy.deepcopy(HILLS)
    d["waypoints"]["points"] = [[-20, 0], [0, 0], [25, 0]]
    d["planner"].update({"nodes_per_segment": 10, "max_step_s": 0.5})
    mission = tmp_path / "few.yaml"
    mission.write_text(yaml.safe_dump(d))
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["plan", str(mission), "--out", str(out), "--quiet"])
    assert res.exit_code == 2
    msg = res.stderr.strip()
    assert len(msg.splitlines()) == 1 and "Traceback" not in res.output
    assert (
        "planner.nodes_per_segment" in msg
        and "segment 1 (waypoint 0 -> 1" in msg
        and "at least 39 nodes" in msg
    )
    assert not out.exists() or not any(out.iterdir())
    # the number it asks for passes the check
    m = _mission(
        HILLS, waypoints__points=[[-20, 0], [0, 0]], planner__nodes_per_segment=39, planner__max_step_s=0.5
    )
    pl = TrajectoryPlanner(flight_terrain(m), FRIENDS_HEXACOPTER, m.altitude, m.planner)
    assert pl.nodes_per_segment(flight_terrain(m).waypoints_local) == (39,)


def test_config_step_bounds_validated() -> None:
    with pytest.raises(ValueError, match="min_step_s"):
        PlannerConfig(min_step_s=1.0, max_step_s=0.5)
    assert PlannerWeights().terrain > 0 and AltitudeConfig().max_m == 3.5


FOOTPRINT = {"enabled": True, "radius_m": 0.6, "margin_m": 0.3}
"""A footprint: the clearance surface differs from the ground below (two height rows per node)."""


def _small_nlp_at_a_random_point(solver: str, seed: int, footprint: bool = False) -> tuple:
    """A small soft-h+ NLP of the hills mission (never solved), a seeded point near its
    initial guess, its parameters and random constraint multipliers; with ``footprint`` the
    h- row is above the clearance surface and the h+ row and the cost above the ground below."""
    over: dict[str, object] = {"planner__solver": solver}
    if footprint:
        over["terrain__footprint"] = FOOTPRINT
    m = _mission(HILLS, **over)
    terrain = flight_terrain(m)
    pl = TrajectoryPlanner(terrain, FRIENDS_HEXACOPTER, m.altitude, m.planner)
    wp = terrain.waypoints_local
    nlp = pl.nlp_for((8,) * (len(wp) - 1), soft=True)
    rng = np.random.default_rng(seed)
    w = pl.initial_guess(nlp, wp, pl.initial_state(wp)) + 0.05 * rng.standard_normal(nlp.n_w)
    return nlp, w, pl._params(wp, 1000.0), rng.standard_normal(nlp.n_g)


@pytest.mark.parametrize("footprint", [False, True])
def test_fatrop_differentiates_the_numpy_heights_like_the_interpolant(footprint: bool) -> None:
    """fatrop's NLP takes the heights from NumPy with derivatives from the cached gradient and
    Hessian; casadi's AD through it must give what it gives through the interpolant."""
    import casadi as ca

    nlp, w, p, lam_g = _small_nlp_at_a_random_point("fatrop", seed=11, footprint=footprint)
    assert list(nlp.index.g_kind).count("height_min") == (nlp.shape.nodes[0] * 3 if footprint else 0)
    lf, lg = ca.SX.sym("lf"), ca.SX.sym("lg", nlp.n_g)
    out = []
    for prob in (nlp.problem, nlp.reference):
        x, par, f, g = (prob[k] for k in ("x", "p", "f", "g"))
        fn = ca.Function(
            "d",
            [x, par, lf, lg],
            [f, g, ca.gradient(f, x), ca.jacobian(g, x), ca.hessian(lf * f + ca.dot(lg, g), x)[0]],
        )
        out.append([a.full() for a in fn(w, p, 0.7, lam_g)])
    for got, ref in zip(*out, strict=True):
        assert np.abs(got - ref).max() <= 1e-9 * max(1.0, np.abs(ref).max())
    assert np.abs(out[1][4]).max() > 0


@pytest.mark.parametrize("footprint", [False, True])
def test_hand_assembled_derivatives_match_casadi(footprint: bool) -> None:
    """IPOPT gets the terrain chain rule written out (of one surface, or of the clearance surface
    and the ground below with a footprint); it must equal casadi's own AD."""
    import casadi as ca

    nlp, w, p, lam_g = _small_nlp_at_a_random_point("ipopt", seed=7, footprint=footprint)
    x, par, f, g = (nlp.reference[k] for k in ("x", "p", "f", "g"))
    lf, lg = ca.SX.sym("lf"), ca.SX.sym("lg", nlp.n_g)
    ref = ca.Function(
        "ref",
        [x, par, lf, lg],
        [ca.triu(ca.hessian(lf * f + ca.dot(lg, g), x)[0]), ca.jacobian(g, x), ca.gradient(f, x)],
    )
    h_ref, j_ref, g_ref = (a.full() for a in ref(w, p, 0.7, lam_g))
    h = nlp.options["hess_lag"](w, p, 0.7, lam_g).full()
    j = nlp.options["jac_g"](w, p)[1].full()
    gr = nlp.options["grad_f"](w, p)[1].full()
    assert np.abs(h - h_ref).max() <= 1e-10 * max(1.0, np.abs(h_ref).max())
    assert np.abs(j - j_ref).max() <= 1e-12 * max(1.0, np.abs(j_ref).max())
    assert np.abs(gr - g_ref).max() <= 1e-12 * max(1.0, np.abs(g_ref).max())
    assert np.abs(h_ref).max() > 0 and np.abs(np.diag(h_ref)).sum() > 0
    # IPOPT's own cost and constraints (heights from NumPy) equal the differentiable NLP's
    fg = ca.Function("fg", [x, par], [f, g])
    fg_ipopt = ca.Function(
        "fg_ipopt", [nlp.problem["x"], nlp.problem["p"]], [nlp.problem["f"], nlp.problem["g"]]
    )
    (f_ref, g_ref_v), (f_num, g_num) = fg(w, p), fg_ipopt(w, p)
    assert abs(float(f_num) - float(f_ref)) <= 1e-10 * max(1.0, abs(float(f_ref)))
    assert np.abs(g_num.full() - g_ref_v.full()).max() <= 1e-10


def test_dense_clearance_takes_the_higher_of_the_spline_and_the_raw_dem() -> None:
    """Between DEM nodes the cubic spline and the bilinear raw DEM differ; the check takes the higher."""
    z = np.zeros((6, 9))
    z[:, 4] = 8.0  # a ridge along y at x = 20 m on a 5 m grid
    grid = Grid(np.arange(9) * 5.0, np.arange(6) * 5.0, z)
    surface = Surface(grid)
    terrain = Terrain(grid, surface, surface, source="ridge")
    # at x = 12.5 m the spline undershoots below the flat raw DEM, at 17.5 m it overshoots the flank
    assert surface.height(12.5, 12.5) < -0.5 and grid.bilinear(12.5, 12.5) == 0.0
    assert surface.height(17.5, 12.5) > grid.bilinear(17.5, 12.5) + 0.5
    for x, top in ((12.5, 0.0), (17.5, float(surface.height(17.5, 12.5)))):
        path = np.array([[x, 2.0, 3.0], [x, 23.0, 3.0]])
        agl, where = dense_clearance(terrain, path)
        assert agl == pytest.approx(3.0 - top, abs=1e-6)
        assert where[0] == pytest.approx(x)
    # a list of points is taken as well; nothing to check is refused with a clear message
    assert dense_clearance(terrain, [[12.5, 2.0, 3.0], [12.5, 23.0, 3.0]])[0] == pytest.approx(3.0, abs=1e-6)
    with pytest.raises(ValueError, match="shape"):
        dense_clearance(terrain, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="spacing_m"):
        dense_clearance(terrain, [[12.5, 2.0, 3.0], [12.5, 23.0, 3.0]], spacing_m=0.0)


@pytest.mark.parametrize("roughness_m", [0.2, 3.0])
def test_dense_clearance_pruned_by_slope_bounds_equals_the_full_stencil(monkeypatch, roughness_m) -> None:
    """The dense check evaluates the footprint stencil only where a slope bound says the minimum
    could be; its minimum and place must equal the stencil's at every point.

    A random terrain (2 m grid, gentle or rough), a vehicle of 0.6 m radius, a lawnmower path of
    about 40 000 points at a wavy height: on the rough terrain the bound prunes less, and the
    second pass (points beyond the first block whose bound still lies below the minimum) runs.
    """
    import terrainflight.planning.clearance as clearance

    rng = np.random.default_rng(11)
    z = ndimage.gaussian_filter(rng.normal(0.0, roughness_m, (60, 60)), 1.0) * 3.0
    grid = Grid(np.arange(60) * 2.0, np.arange(60) * 2.0, z)
    surface = Surface(grid)
    terrain = Terrain(grid, surface, surface, source="random", footprint_radius_m=0.6, raw_grid=grid)
    lines = [
        np.array([[5.0, y, 0.0], [110.0, y, 0.0]])[:: 1 if k % 2 == 0 else -1]
        for k, y in enumerate(range(5, 115, 10))
    ]
    path = np.vstack(lines)
    path = np.vstack([np.linspace(a, b, 400) for a, b in itertools.pairwise(path)])
    path[:, 2] = 4.0 + 0.5 * np.sin(path[:, 0] / 7.0) + terrain.height(path[:, 0], path[:, 1])
    evaluated: list[int] = []
    exact = terrain.max_height_within

    def counting(self, x, y, radius_m=None, raw=False):  # Terrain is frozen: patched on the class
        evaluated.append(np.size(x))
        return exact(x, y, radius_m=radius_m, raw=raw)

    monkeypatch.setattr(Terrain, "max_height_within", counting)
    pruned = dense_clearance(terrain, path, spacing_m=0.03)
    n_pruned, first = sum(evaluated), clearance.DENSE_FIRST
    monkeypatch.setattr(clearance, "DENSE_FIRST", 10**9)
    evaluated.clear()
    full = dense_clearance(terrain, path, spacing_m=0.03)
    assert sum(evaluated) > 30_000
    assert pruned[0] == full[0]
    np.testing.assert_array_equal(pruned[1], full[1])
    assert n_pruned < sum(evaluated)
    if roughness_m > 1.0:
        assert n_pruned > first  # the second pass ran


@pytest.fixture
def mumps_blas(monkeypatch: pytest.MonkeyPatch) -> Iterator[ctypes.CDLL | None]:
    """The OpenBLAS copy MUMPS calls (loaded by IPOPT's plugin), or None off the Linux wheel.

    No thread variable set; the thread count and the setter's cache are restored afterwards.
    """
    import os

    import casadi as ca

    from terrainflight.planning import linsolve as planner_module

    for var in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    x = ca.SX.sym("x")  # IPOPT's plugin loads MUMPS and, with it, the OpenBLAS copy it calls
    ca.nlpsol("probe", "ipopt", {"x": x, "f": x**2}, {"ipopt.print_level": 0, "print_time": False})
    try:
        lib = ctypes.CDLL(planner_module.CASADI_OPENBLAS_PREFIX + ".so.0", mode=os.RTLD_NOLOAD)
    except OSError:
        lib = None
    before = lib.openblas_get_num_threads() if lib is not None else None
    planner_module._single_threaded_mumps_blas.cache_clear()
    yield lib
    if lib is not None:
        lib.openblas_set_num_threads(before)
    planner_module._single_threaded_mumps_blas.cache_clear()


def test_mumps_blas_runs_on_one_thread(mumps_blas: ctypes.CDLL | None) -> None:
    """The setter reaches the OpenBLAS copy MUMPS calls, even when a plugin loaded it before."""
    from terrainflight.planning import linsolve as planner_module

    if mumps_blas is None:
        pytest.skip("no bundled OpenBLAS of the Linux casadi wheel")
    mumps_blas.openblas_set_num_threads(2)
    if mumps_blas.openblas_get_num_threads() != 2:
        pytest.skip("OpenBLAS runs on one thread here anyway")
    assert planner_module._single_threaded_mumps_blas()
    assert mumps_blas.openblas_get_num_threads() == 1
    maps = Path("/proc/self/maps")
    if maps.is_file():  # one copy of the library in the process, not a second one loaded beside it
        copies = {
            line.split()[-1] for line in maps.read_text().splitlines() if "libcasadi-tp-openblas" in line
        }
        assert len(copies) == 1


def test_a_fresh_process_plans_with_mumps_blas_on_one_thread(tmp_path: Path) -> None:
    """The first IPOPT build of a process (the mapped one) leaves MUMPS' OpenBLAS on one thread.

    In a fresh interpreter, as a user's ``terrainflight plan`` runs: the setter used to run
    before the plugin was loaded, found nothing, cached that, and MUMPS ran on every core.
    """
    import subprocess
    import sys

    code = """
import json, threadpoolctl
from terrainflight.config import mission_from_dict
from terrainflight.planning.mission import plan_mission
from terrainflight.planning.linsolve import CASADI_OPENBLAS_PREFIX
m = mission_from_dict({"terrain": {"synthetic": {"kind": "flat", "size_m": [60, 60], "resolution_m": 2.0}},
                       "waypoints": {"crs": "local", "points": [[-10, 0], [10, 0]]}})
plan = plan_mission(m)
libs = threadpoolctl.ThreadpoolController().select(prefix=CASADI_OPENBLAS_PREFIX).info()
print(json.dumps({"ok": plan.ok, "threads": [lib["num_threads"] for lib in libs]}))
"""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")
    }
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path
    )
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["ok"] and out["threads"] == [1], out


def test_mumps_blas_left_alone_when_the_user_sets_threads(
    mumps_blas, monkeypatch: pytest.MonkeyPatch
) -> None:
    from terrainflight.planning import linsolve as planner_module

    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    if mumps_blas is not None:
        mumps_blas.openblas_set_num_threads(2)
        threads = mumps_blas.openblas_get_num_threads()
    assert not planner_module._single_threaded_mumps_blas()
    if mumps_blas is not None:
        assert mumps_blas.openblas_get_num_threads() == threads


@pytest.mark.parametrize("footprint", [False, True])
def test_mapped_build_is_the_per_node_build(footprint: bool) -> None:
    """The two back-ends assemble the one node formulation into the same NLP: the IPOPT back-end's
    mapped build (one node function over all nodes, derivatives by hand) has the variables,
    constraints, bounds and order of the fatrop back-end's per-node assembly (with one step per
    segment), the same cost and constraints at a random point, and its hand-assembled Jacobian
    and Lagrangian Hessian equal casadi's AD of the per-node assembly."""
    import casadi as ca

    nlp, w, p, lam_g = _small_nlp_at_a_random_point("ipopt", seed=5, footprint=footprint)
    m = _mission(HILLS, **({"terrain__footprint": FOOTPRINT} if footprint else {}))
    pl = TrajectoryPlanner(flight_terrain(m), FRIENDS_HEXACOPTER, m.altitude, m.planner)
    assert isinstance(pl.backend, IpoptBackend)
    old, _ = FatropBackend(pl.formulation).assemble(nlp.shape, stagewise=False)
    assert (old.n_w, old.n_g, old.n_p) == (nlp.n_w, nlp.n_g, nlp.n_p)
    for name in ("lbx", "ubx", "lbg", "ubg"):
        assert np.array_equal(getattr(old, name), getattr(nlp, name)), name
    for name in ("ix", "iu", "idt", "isl", "g_node", "g_height", "g_initial"):
        assert np.array_equal(getattr(old.index, name), getattr(nlp.index, name)), name
    assert list(old.index.g_kind) == list(nlp.index.g_kind)
    fo = ca.Function("fo", [old.problem["x"], old.problem["p"]], [old.problem["f"], old.problem["g"]])
    fn = ca.Function("fn", [nlp.problem["x"], nlp.problem["p"]], [nlp.problem["f"], nlp.problem["g"]])
    (f0, g0), (f1, g1) = fo(w, p), fn(w, p)
    assert abs(float(f1) - float(f0)) <= 1e-10 * max(1.0, abs(float(f0)))
    assert np.abs(g1.full() - g0.full()).max() <= 1e-10 * max(1.0, np.abs(g0.full()).max())
    assert np.allclose(np.asarray(old.terms(w, p)), np.asarray(nlp.terms(w, p)), rtol=1e-10, atol=1e-10)
    # the derivatives IPOPT is given against casadi's AD of the per-node assembly (through the
    # terrain evaluators' cached derivatives, as fatrop differentiates it)
    x, par, f, g = (old.problem[k] for k in ("x", "p", "f", "g"))
    lf, lg = ca.SX.sym("lf"), ca.SX.sym("lg", old.n_g)
    ref = ca.Function(
        "ref", [x, par, lf, lg], [ca.triu(ca.hessian(lf * f + ca.dot(lg, g), x)[0]), ca.jacobian(g, x)]
    )
    h_ref, j_ref = (a.full() for a in ref(w, p, 0.7, lam_g))
    h = nlp.options["hess_lag"](w, p, 0.7, lam_g).full()
    j = nlp.options["jac_g"](w, p)[1].full()
    assert np.abs(h - h_ref).max() <= 1e-10 * max(1.0, np.abs(h_ref).max())
    assert np.abs(j - j_ref).max() <= 1e-12 * max(1.0, np.abs(j_ref).max())


def test_warm_start_with_a_progress_callback() -> None:
    """A planner that reports progress re-plans warm (its callback could not be deep-copied)."""
    m = mission_from_dict(
        {
            "terrain": {"synthetic": {"kind": "flat", "size_m": [60, 60], "resolution_m": 2.0}},
            "waypoints": {"crs": "local", "points": [[0, 0], [8, 8], [16, 0]]},
            "planner": {"nodes_per_segment": 20},
        }
    )
    terrain = flight_terrain(m)
    calls: list[tuple] = []
    planner = TrajectoryPlanner(
        terrain, m.vehicle_params(), m.altitude, m.planner, progress=lambda *a: calls.append(a)
    )
    cold = planner.solve(terrain.waypoints_local)
    n_cold = len(calls)
    warm = planner.solve(terrain.waypoints_local, warm_start=cold)
    assert cold.ok and warm.ok
    assert n_cold > 0
    assert warm.cost.total == pytest.approx(cold.cost.total, rel=1e-6)


def _leg_distance(plan: Plan) -> np.ndarray:
    """Distance of nodes 1..M from the line of their segment [m]."""
    wp = plan.waypoints
    seg = np.repeat(np.arange(len(plan.nodes_per_segment)), plan.nodes_per_segment)
    d = np.diff(wp, axis=0)[seg]
    d /= np.linalg.norm(d, axis=1)[:, None]
    r = plan.x[1:, :2] - wp[1:][seg]
    return np.abs(r[:, 1] * d[:, 0] - r[:, 0] * d[:, 1])


def test_corridor_excess_is_zero_inside_the_corridor_and_the_distance_beyond() -> None:
    """The leg corridor's excess: exactly 0 (value and derivatives) inside the corridor less the
    blend, ``|e| - c`` beyond the blend, the same in NumPy and CasADi, on either side of the leg."""
    c, psi = 1.0, 0.3  # the leg through (2, 1) heading 0.3 rad
    e = np.array([-3.0, -1.2, -c + 2 * CORRIDOR_BLEND_M, 0.0, 0.5, c - 2 * CORRIDOR_BLEND_M, 1.07, 2.5])
    x, y = 2.0 - e * math.sin(psi) + 4.0 * math.cos(psi), 1.0 + e * math.cos(psi) + 4.0 * math.sin(psi)
    ex = corridor_excess(x, y, 2.0, 1.0, psi, c)
    inside = np.abs(e) < c - CORRIDOR_BLEND_M
    assert np.all(ex[inside] == 0.0)
    beyond = np.abs(e) > c + CORRIDOR_BLEND_M
    np.testing.assert_allclose(ex[beyond], np.abs(e[beyond]) - c, atol=1e-12)
    assert np.all(ex[~inside & ~beyond] > 0.0) and np.all(
        ex <= np.maximum(np.abs(e) - c, 0) + CORRIDOR_BLEND_M / 6
    )
    xs, ys = ca.SX.sym("x"), ca.SX.sym("y")
    expr = corridor_excess(xs, ys, 2.0, 1.0, psi, c, sx=True)
    f = ca.Function(
        "f", [xs, ys], [expr, ca.gradient(expr, ca.vertcat(xs, ys)), ca.hessian(expr, ca.vertcat(xs, ys))[0]]
    )
    for xi, yi, ei, inn in zip(x, y, ex, inside, strict=True):
        val, grad, hess = (np.asarray(v) for v in f(xi, yi))
        assert val.item() == pytest.approx(ei, abs=1e-12)
        if inn:
            assert np.all(grad == 0.0) and np.all(hess == 0.0)


def test_leg_corridor_term_is_off_on_the_legs_and_priced_as_the_numpy_cost_off_them(hills_plan: Plan) -> None:
    """The hills plan keeps within the default corridor (its term is 0); with a corridor narrower
    than its path's distance from the legs the term is paid, less of the path lies outside, and
    the NumPy cost terms (windowed plans) price it as the NLP does."""
    assert hills_plan.cost.leg_corridor == 0.0
    far = _leg_distance(hills_plan)
    m = _mission(HILLS, planner__leg_corridor_m=0.1, planner__weights__leg_corridor=1000.0)
    plan = plan_mission(m)
    assert plan.ok and plan.cost.leg_corridor is not None and plan.cost.leg_corridor > 0.0
    assert np.sum(_leg_distance(plan) > 0.15) < np.sum(far > 0.15)
    planner = TrajectoryPlanner(flight_terrain(m), m.vehicle_params(), m.altitude, m.planner)
    terms = planner.assessment.cost_terms(
        plan.t,
        plan.x,
        plan.u,
        plan.nodes_per_segment,
        planner.headings(plan.waypoints),
        False,
        plan.waypoints,
    )
    assert terms["leg_corridor"] == pytest.approx(plan.cost.leg_corridor, rel=1e-9)
    assert terms["total"] == pytest.approx(plan.cost.total, rel=1e-9)
