"""Survey patterns: lawnmower lines over convex, concave and holed polygons; bad polygons exit 2."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from shapely.geometry import LineString, Polygon
from typer.testing import CliRunner

from terrainflight.app.cli import app
from terrainflight.config import load_mission
from terrainflight.survey_geometry import lawnmower, make_polygon, sweep_lines

SQUARE = [(0.0, 0.0), (60.0, 0.0), (60.0, 60.0), (0.0, 60.0)]
# an L: the concave corner splits the lines that cross both arms
ELL = [(-60.0, -60.0), (60.0, -60.0), (60.0, -20.0), (-20.0, -20.0), (-20.0, 60.0), (-60.0, 60.0)]
# a rectangle 120 m x 45 m turned by 30 degrees: fewest lines along its long side
THETA = math.radians(30.0)
RECT = [
    (float(x * math.cos(THETA) - y * math.sin(THETA)), float(x * math.sin(THETA) + y * math.cos(THETA)))
    for x, y in [(-60.0, -22.5), (60.0, -22.5), (60.0, 22.5), (-60.0, 22.5)]
]
HOLE = [(-15.0, -15.0), (15.0, -15.0), (15.0, 15.0), (-15.0, 15.0)]


def _lines_inside(poly: Polygon, lines: np.ndarray, tol: float = 1e-6) -> None:
    grown = poly.buffer(tol)
    for k, (a, b) in enumerate(lines):
        assert grown.covers(LineString([a, b])), f"line {k} leaves the polygon"


def _spacing_exact(lines: np.ndarray, heading_deg: float, spacing: float) -> None:
    # across-track coordinate of every line: all on a grid of `spacing`, adjacent lines one step apart
    h = math.radians(heading_deg)
    normal = np.array([-math.cos(h), math.sin(h)])  # perpendicular to (sin h, cos h)
    across = np.unique(np.round(lines[:, 0] @ normal, 9))
    assert np.allclose(lines[:, 0] @ normal, lines[:, 1] @ normal, atol=1e-9)  # lines are parallel
    gaps = np.diff(np.sort(across))
    assert gaps.size >= 1
    assert np.allclose(gaps, spacing, atol=1e-6), gaps


@pytest.mark.parametrize(
    ("shell", "holes", "heading"),
    [(SQUARE, [], 90.0), (SQUARE, [], 37.0), (ELL, [], 0.0), (ELL, [], 120.0), (SQUARE, [HOLE], 90.0)],
    ids=["square-ew", "square-37", "ell-ns", "ell-120", "holed-square"],
)
def test_lines_inside_and_spacing_exact(shell, holes, heading):
    if holes:
        shell = [(x - 30.0, y - 30.0) for x, y in shell]
    poly = make_polygon(shell, holes, "")
    lines, h, _ = lawnmower(poly, 10.0, heading)
    assert h == pytest.approx(heading)
    _lines_inside(poly, lines)
    _spacing_exact(lines, heading, 10.0)
    # lines run along the heading
    d = lines[:, 1] - lines[:, 0]
    bearing = np.degrees(np.arctan2(d[:, 0], d[:, 1])) % 180.0
    assert np.allclose(bearing, heading % 180.0, atol=1e-6)


def test_square_edges_are_lines_and_cover_the_width():
    poly = make_polygon(SQUARE, [], "")
    lines, _, sweeps = lawnmower(poly, 15.0, 90.0)
    # 60 m across at 15 m: 5 lines, the two edges included, each the full 60 m
    assert sweeps == 5 and lines.shape[0] == 5
    assert np.allclose(np.linalg.norm(lines[:, 1] - lines[:, 0], axis=1), 60.0, atol=1e-6)
    assert np.allclose(sorted(lines[:, 0, 1]), [0.0, 15.0, 30.0, 45.0, 60.0], atol=1e-6)


def test_holed_polygon_splits_lines_around_the_hole():
    shell = [(x - 30.0, y - 30.0) for x, y in SQUARE]
    poly = make_polygon(shell, [HOLE], "")
    lines, _, sweeps = lawnmower(poly, 10.0, 90.0)
    hole = Polygon(HOLE)
    for a, b in lines:
        assert LineString([a, b]).intersection(hole).length < 1e-6
    # lines at y = -10, 0, 10 cross the hole: two pieces each
    assert lines.shape[0] == sweeps + 3


def test_concave_polygon_pieces_and_alternating_direction():
    poly = make_polygon(ELL, [], "")
    lines, _, _ = lawnmower(poly, 10.0, 0.0)  # north-south lines
    _lines_inside(poly, lines)
    # no line crosses the notch (x > -20, y > -20)
    notch = Polygon([(-20.0, -20.0), (60.0, -20.0), (60.0, 60.0), (-20.0, 60.0)])
    for a, b in lines:
        assert LineString([a, b]).intersection(notch).length < 1e-6
    # consecutive sweeps fly in opposite directions
    dy = np.sign(lines[:, 1, 1] - lines[:, 0, 1])
    assert np.all(dy[1:] != dy[:-1])


@pytest.mark.parametrize("shell", [SQUARE, ELL, RECT], ids=["square", "ell", "rotated-rect"])
def test_auto_heading_gives_fewest_lines(shell):
    poly = make_polygon(shell, [], "")
    _, h_auto, _ = lawnmower(poly, 10.0, "auto")
    n_auto = lawnmower(poly, 10.0, h_auto)[0].shape[0]
    counts = [sum(len(p) for p in sweep_lines(poly, 10.0, h)[0]) for h in np.arange(0.0, 180.0, 0.25)]
    assert n_auto <= min(counts)
    if shell is RECT:
        # along the long side (bearing 60 deg): 45 m across -> 5 lines; across it 13
        assert h_auto == pytest.approx(60.0, abs=1e-6)
        assert n_auto == 5


def test_overshoot_extends_each_line_beyond_the_boundary():
    poly = make_polygon(SQUARE, [], "")
    base, _, _ = lawnmower(poly, 15.0, 90.0)
    over, _, _ = lawnmower(poly, 15.0, 90.0, overshoot_m=5.0)
    assert np.allclose(np.linalg.norm(over[:, 1] - over[:, 0], axis=1), 70.0, atol=1e-6)
    # trimmed by the overshoot the lines are the plain ones
    u = (over[:, 1] - over[:, 0]) / 70.0
    assert np.allclose(over[:, 0] + 5.0 * u, base[:, 0], atol=1e-6)


@pytest.mark.parametrize(
    ("start", "corner"),
    [("south-west", (0, 0)), ("south-east", (60, 0)), ("north-west", (0, 60)), ("north-east", (60, 60))],
)
def test_start_corner(start, corner):
    poly = make_polygon(SQUARE, [], "")
    lines, _, _ = lawnmower(poly, 15.0, 90.0, start=start)
    assert np.allclose(lines[0, 0], corner, atol=1e-6)


# --------------------------------------------------------------------------- #
# the mission file
# --------------------------------------------------------------------------- #
def _mission(tmp_path: Path, survey: dict, name: str = "survey.yaml") -> Path:
    data = {
        "name": "survey-test",
        "terrain": {"synthetic": {"kind": "hills", "size_m": [200.0, 200.0], "resolution_m": 2.0}},
        "survey": survey,
        "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 3.5},
    }
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_mission_survey_generates_waypoints_and_check_prints_summary(tmp_path):
    path = _mission(tmp_path, {"polygon": [list(p) for p in SQUARE], "spacing_m": 15.0, "heading_deg": 90})
    m = load_mission(path)
    assert m.waypoints is not None and m.waypoints.crs == "local"
    assert len(m.waypoints.points) == 10  # 5 lines
    # a saved mission carries both and loads again
    again = load_mission(_mission(tmp_path, {**m.model_dump(mode="json")["survey"]}, "again.yaml"))
    assert again.waypoints == m.waypoints
    res = CliRunner().invoke(app, ["check", str(path)])
    assert res.exit_code == 0, res.output
    assert "5 lines" in res.output and "route     360 m" in res.output  # 5 x 60 m + 4 x 15 m
    assert "estimated flight time" in res.output


def test_geojson_and_kml_files(tmp_path):
    ring = [list(p) for p in SQUARE] + [list(SQUARE[0])]
    (tmp_path / "area.geojson").write_text(
        json.dumps({"type": "FeatureCollection", "features": [
            {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": [ring]}}]})
    )  # fmt: skip
    coords = " ".join(f"{x},{y},0" for x, y in ring)
    (tmp_path / "area.kml").write_text(
        '<?xml version="1.0"?><kml xmlns="http://www.opengis.net/kml/2.2"><Placemark><Polygon>'
        f"<outerBoundaryIs><LinearRing><coordinates>{coords}</coordinates></LinearRing></outerBoundaryIs>"
        "</Polygon></Placemark></kml>"
    )
    inline = load_mission(_mission(tmp_path, {"polygon": ring, "spacing_m": 15.0, "heading_deg": 90}))
    for f in ("area.geojson", "area.kml"):
        m = load_mission(
            _mission(tmp_path, {"file": f, "crs": "local", "spacing_m": 15.0, "heading_deg": 90})
        )
        assert m.waypoints == inline.waypoints


BAD = {
    "self-intersecting": ({"polygon": [[0, 0], [60, 60], [60, 0], [0, 60]], "spacing_m": 10}, "Self-intersection"),
    "two-points": ({"polygon": [[0, 0], [60, 60]], "spacing_m": 10}, "at least 3"),
    "collinear-repeat": ({"polygon": [[0, 0], [60, 0], [0, 0]], "spacing_m": 10}, "at least 3"),
    "outside": ({"polygon": [[0, 0], [150, 0], [150, 60], [0, 60]], "spacing_m": 10}, "outside"),
    "no-line": ({"polygon": [[0, 0], [0.5, 0], [0.5, 60], [0, 60]], "spacing_m": 10, "heading_deg": 90}, "no line"),
    "missing-file": ({"file": "nope.geojson", "spacing_m": 10}, "not found"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_polygon_exit_2_one_line(tmp_path, case):
    survey, needle = BAD[case]
    res = CliRunner().invoke(app, ["check", str(_mission(tmp_path, survey))])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    assert "survey" in lines[0] and needle in lines[0], lines[0]
    assert "Traceback" not in res.output


# --------------------------------------------------------------------------- #
# windowed planning and endurance
# --------------------------------------------------------------------------- #
def _zigzag_mission(windows: str, **planner: object):
    from terrainflight.config import mission_from_dict

    pts = [[-40.0 + 10.0 * k, (-15.0, 15.0)[k % 2]] for k in range(9)]  # 8 segments of ~32 m
    return mission_from_dict(
        {
            "name": "zigzag",
            "terrain": {
                "synthetic": {"kind": "hills", "size_m": [140, 100], "resolution_m": 2.0, "height_m": 5.0,
                              "hill_sigma_m": 15.0, "seed": 4},
                "footprint": {"enabled": False},
            },
            "waypoints": {"crs": "local", "points": pts},
            "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 3.5},
            "planner": {"nodes_per_segment": 40, "windows": windows, "window_segments": 3, "window_commit": 2,
                        **planner},
        }
    )  # fmt: skip


def test_windowed_plan_matches_full_plan_and_keeps_every_guarantee():
    from terrainflight.planning.mission import plan_mission
    from terrainflight.vehicles.dynamics import PLANNER_STATE, planner_model
    from terrainflight.vehicles.params import FRIENDS_HEXACOPTER

    full = plan_mission(_zigzag_mission("never"))
    win = plan_mission(_zigzag_mission("always"))
    assert full.ok and win.ok
    assert len(win.solver.windows) == 4  # segments 0-3, 2-5, 4-7, 6-8
    # cost within 1 % of the full problem's (the NumPy cost of a full plan is its NLP cost)
    assert abs(win.cost.total - full.cost.total) <= 0.01 * full.cost.total
    nodes = tuple(full.nodes_per_segment)
    pl_cost = win.cost
    assert win.x.shape == full.x.shape and tuple(win.nodes_per_segment) == nodes
    assert pl_cost.time == pytest.approx(win.t[-1], rel=1e-9)
    # the dynamics (Eq. 9) hold at every node, joins included: the state is continuous there
    f = planner_model(FRIENDS_HEXACOPTER)
    dt = np.diff(win.t)
    xdot = np.asarray(f(win.x[1:].T, win.u[1:].T)).T
    assert np.abs(win.x[1:] - win.x[:-1] - dt[:, None] * xdot).max() < 1e-6
    # window at every node, waypoint tolerance, final state at rest, the dense raw-DEM check ran
    S = PLANNER_STATE
    agl = win.x[1:, S.idx("z")] - win.clearance_z[1:]
    assert agl.min() >= 2.5 - 1e-5 and agl.max() <= 3.5 + 1e-5
    assert np.all(win.waypoint_errors_m <= 0.5 + 1e-5)
    assert np.abs(win.x[-1, S.sl("v")]).max() <= 0.05 + 1e-5
    assert math.isfinite(win.agl.dense_min_m)


def test_cost_terms_in_numpy_equal_the_nlp_terms():
    from terrainflight.planning.mission import mission_terrain, mission_waypoints
    from terrainflight.planning.nlp import TrajectoryPlanner

    m = _zigzag_mission("never")
    terrain = mission_terrain(m)
    wp = mission_waypoints(m, terrain)
    pl = TrajectoryPlanner(terrain, m.vehicle_params(), m.altitude, m.planner)
    plan = pl.solve(wp)
    terms = pl.assessment.cost_terms(
        plan.t, plan.x, plan.u, plan.nodes_per_segment, pl.headings(wp), False, wp
    )
    for k in ("terrain", "time", "accel", "yaw", "leg_corridor", "total"):
        assert terms[k] == pytest.approx(getattr(plan.cost, k), rel=1e-9, abs=1e-12), k


def test_endurance_warning_in_check_and_plan(tmp_path):
    import warnings as _w

    from terrainflight.planning.mission import EnduranceWarning, plan_mission

    survey = {"polygon": [list(p) for p in SQUARE], "spacing_m": 30.0, "heading_deg": 90}
    path = _mission(tmp_path, survey)
    data = yaml.safe_load(path.read_text())
    data["vehicle"] = {"preset": "friends-hexacopter", "endurance_s": 60.0}
    path.write_text(yaml.safe_dump(data))
    res = CliRunner().invoke(app, ["check", str(path)])
    assert res.exit_code == 0, res.output
    # 3 lines of 60 m and 2 of 30 m at 1 m/s, 1 m/s^2: 5 x (d + 1) = 245 s; take-off and landing 6 s
    assert "estimated flight time 245 s + take-off and landing 6 s = 251 s" in res.output
    assert "by 191 s" in res.output
    with _w.catch_warnings(record=True) as caught:
        _w.simplefilter("always")
        plan = plan_mission(load_mission(path))
    assert plan.ok
    msgs = [str(w.message) for w in caught if w.category is EnduranceWarning]
    over = plan.t[-1] + 6.0 - 60.0
    assert len(msgs) == 1 and f"by {over:.0f} s" in msgs[0] and msgs[0] in plan.warnings
    # the report shows it on the first screen, not only in the folded plan table
    from terrainflight.io.plan_files import write_plan
    from terrainflight.io.report import build_report

    write_plan(plan, tmp_path / "out")
    text = build_report(tmp_path / "out").read_text()
    block = text.split('<div id="warnings"', 1)[1].split("</div>", 1)[0]
    assert f"by {over:.0f} s" in block and "endurance_s 60 s" in block
    assert text.index('id="warnings"') < text.index('id="summary-tables"')


@pytest.mark.slow
def test_windowed_20_waypoint_survey_within_one_percent_of_full(dem_dir, tmp_path):
    """Issue 14's 20-waypoint Sagehen survey (10 lines 15 m apart, 3.1 km): windows vs one NLP."""
    from terrainflight.planning.mission import plan_mission

    base = yaml.safe_load(
        (Path(__file__).resolve().parents[1] / "examples" / "survey_sagehen.yaml").read_text()
    )
    base["terrain"]["dem"] = str(dem_dir / "sagehen_creek_ca_10m.tif")
    base["survey"]["polygon"] = [[217500.0, 4369500.0], [217800.0, 4369500.0], [217800.0, 4369635.0],
                                 [217500.0, 4369635.0]]  # fmt: skip
    plans = {}
    for mode in ("never", "always"):
        data = {**base, "planner": {"nodes_per_segment": "auto", "windows": mode}}
        path = tmp_path / f"{mode}.yaml"
        path.write_text(yaml.safe_dump(data))
        m = load_mission(path)
        assert len(m.waypoints.points) == 20
        plans[mode] = plan_mission(m)
    full, win = plans["never"], plans["always"]
    assert full.ok and win.ok and len(win.solver.windows) >= 3
    assert abs(win.cost.total - full.cost.total) <= 0.01 * full.cost.total
    assert np.all(win.waypoint_errors_m <= 0.5 + 1e-5)
    assert win.agl.min_m >= 2.5 - 1e-5 and win.agl.max_m <= 3.5 + 1e-5
    assert win.agl.dense_min_m == pytest.approx(full.agl.dense_min_m, abs=0.05)


def test_plan_reports_height_above_the_ground_below_and_above_clearance():
    """On a steep synthetic slope with a footprint the clearance surface lies above the ground
    below; plan.json reports both heights (the window holds above clearance)."""
    from terrainflight.config import mission_from_dict
    from terrainflight.planning.mission import plan_mission
    from terrainflight.vehicles.dynamics import PLANNER_STATE

    m = mission_from_dict(
        {
            "terrain": {"synthetic": {"kind": "slope", "slope_deg": 30.0, "size_m": [80, 40], "resolution_m": 1.0},
                        "footprint": {"enabled": True, "radius_m": 0.6, "margin_m": 0.3}},
            "waypoints": {"crs": "local", "points": [[-20.0, 0.0], [20.0, 0.0]]},
            "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 3.5},
            "planner": {"nodes_per_segment": 60},
        }
    )  # fmt: skip
    plan = plan_mission(m)
    assert plan.ok
    S = PLANNER_STATE
    z = plan.x[1:, S.idx("z")]
    above_ground = z - plan.terrain_z[1:]
    above_clear = z - plan.clearance_z[1:]
    assert plan.agl.ground_min_m == pytest.approx(above_ground.min(), abs=1e-9)
    assert plan.agl.ground_max_m == pytest.approx(above_ground.max(), abs=1e-9)
    assert plan.agl.min_m == pytest.approx(above_clear.min(), abs=1e-9)
    # a 30 deg slope lifts the footprint's clearance 0.9 m x tan 30 deg ~ 0.5 m above the ground below
    assert np.median(above_ground - above_clear) > 0.3
    assert above_clear.min() >= 2.5 - 1e-5


def _demo_dem_mission(tmp_path, survey):
    from terrainflight.flight import demo_mission_file

    with demo_mission_file() as demo:
        dem = str(demo.parent / "sagehen_demo_10m.tif")
    path = tmp_path / "m.yaml"
    path.write_text(json.dumps({"terrain": {"dem": dem}, "survey": survey}))
    return path


# a 200 m x 150 m block inside the bundled DEM, in its own CRS (NAD83 / UTM 11N)
UTM_RING = [[216700.0, 4371400.0], [216900.0, 4371400.0], [216900.0, 4371550.0], [216700.0, 4371550.0]]


def test_geojson_with_a_legacy_crs_member_is_read_in_that_crs(tmp_path):
    ring = [*UTM_RING, UTM_RING[0]]
    doc = {
        "type": "FeatureCollection",
        "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::26911"}},  # what QGIS writes
        "features": [
            {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": [ring]}}
        ],
    }
    (tmp_path / "area.geojson").write_text(json.dumps(doc))
    from_file = load_mission(_demo_dem_mission(tmp_path, {"file": "area.geojson", "spacing_m": 30.0}))
    inline = load_mission(
        _demo_dem_mission(tmp_path, {"polygon": ring, "crs": "EPSG:26911", "spacing_m": 30.0})
    )
    assert from_file.waypoints.crs == "EPSG:26911"
    assert from_file.waypoints == inline.waypoints
    # survey.crs that contradicts the member is refused, naming both
    res = CliRunner().invoke(
        app,
        [
            "check",
            str(_demo_dem_mission(tmp_path, {"file": "area.geojson", "crs": "EPSG:32611", "spacing_m": 30})),
        ],
    )
    assert res.exit_code == 2 and "EPSG:32611 differs" in res.output and "EPSG:26911" in res.output


def test_projected_geojson_without_a_crs_says_how_to_state_it(tmp_path):
    ring = [*UTM_RING, UTM_RING[0]]
    (tmp_path / "area.geojson").write_text(json.dumps({"type": "Polygon", "coordinates": [ring]}))
    res = CliRunner().invoke(
        app, ["check", str(_demo_dem_mission(tmp_path, {"file": "area.geojson", "spacing_m": 30}))]
    )
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "looks projected" in lines[0] and "survey.crs" in lines[0], lines
    assert "UTM zone" not in lines[0]  # the old message read it as WGS84 and blamed the zone
    # stated as survey.crs, the same file plans
    ok = load_mission(
        _demo_dem_mission(tmp_path, {"file": "area.geojson", "crs": "EPSG:26911", "spacing_m": 30})
    )
    assert ok.waypoints.crs == "EPSG:26911" and len(ok.waypoints.points) >= 10
