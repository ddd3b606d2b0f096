"""The window held on the raw DEM: a coarse DEM's surface stays within a stated tolerance of it.

A cubic spline through a 30 m DEM swings metres away from the raw DEM (its samples interpolated
bilinearly) over a ridge; the terrain is fitted to a refined copy until it departs by at most
``RAW_TOLERANCE_M`` within the corridor, and ``plan.json`` and the report say how far the raw
DEM departs from the surface planned on.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import DEM_DIR
from terrainflight.config import mission_from_dict
from terrainflight.io.plan_files import read_plan, write_plan
from terrainflight.io.report.plan import _raw_dem_note
from terrainflight.planning.mission import flight_terrain, plan_mission
from terrainflight.terrain.dem import corridor_cells
from terrainflight.terrain.surface import (
    RAW_TOLERANCE_M,
    Grid,
    Surface,
    fit_near_raw,
    raw_departure,
    refine_grid,
)
from terrainflight.vehicles.dynamics import PLANNER_STATE as S

ST_HELENS = DEM_DIR / "mount_st_helens_wa_30m.dem"
#: A ridge of the 30 m DEM (EPSG:26710) and the crossing flown over it, west to east [m]
RIDGE = (561675.0, 5116035.0)
HALF_CROSSING_M = 90.0
WINDOW = {"desired_m": 4.0, "min_m": 3.0, "max_m": 5.0}


def _ridge_grid(spacing: float = 30.0) -> Grid:
    """A sharp synthetic ridge sampled as coarsely as the SRTM DEM: slopes of 0.8 either side."""
    x = np.arange(-8, 9) * spacing
    y = np.arange(-5, 6) * spacing
    xx, _ = np.meshgrid(x, y)
    return Grid(x, y, 100.0 - 0.8 * np.abs(xx) + 0.01 * xx)


def test_refining_keeps_the_raw_dem_and_brings_the_surface_within_the_tolerance() -> None:
    raw = _ridge_grid()
    fine = refine_grid(raw, 4)
    assert fine.resolution == pytest.approx((7.5, 7.5))
    rng = np.random.default_rng(3)
    px, py = rng.uniform(-230, 230, 500), rng.uniform(-140, 140, 500)
    # the refined grid's bilinear interpolant is the raw DEM itself, its nodes among the new ones
    np.testing.assert_allclose(fine.bilinear(px, py), raw.bilinear(px, py), atol=1e-9)
    cells = np.ones((raw.y.size - 1, raw.x.size - 1), bool)
    # the spline through the 30 m samples swings away from the raw DEM over the crest ...
    assert raw_departure(Surface(raw), raw, cells) > 2 * RAW_TOLERANCE_M
    # ... the one fitted to a refined copy lies within the tolerance, and says so
    surface, factor, departure = fit_near_raw(raw, cells)
    assert factor > 1 and surface.grid.resolution == pytest.approx((30.0 / factor,) * 2)
    assert departure <= RAW_TOLERANCE_M
    assert departure == pytest.approx(raw_departure(surface, raw, cells))
    inside = (np.abs(px) < 200) & (np.abs(py) < 120)
    assert np.max(np.abs(surface.height(px, py) - raw.bilinear(px, py))[inside]) <= RAW_TOLERANCE_M


def test_corridor_cells_are_those_near_the_waypoints() -> None:
    raw = _ridge_grid()
    cells = corridor_cells(raw, np.array([[-200.0, 0.0], [200.0, 0.0]]), 10.0)
    assert cells.shape == (raw.y.size - 1, raw.x.size - 1)
    rows = np.flatnonzero(cells.any(axis=1))
    assert list(rows) == [4, 5]  # the two rows of cells beside y = 0
    # a fine DEM needs no refinement: the surface is the spline of its own nodes
    smooth = Grid(raw.x / 30.0, raw.y / 30.0, 0.01 * raw.z)
    surface, factor, _ = fit_near_raw(smooth, np.ones_like(cells))
    assert factor == 1 and surface.grid is smooth


@pytest.fixture(scope="module")
def ridge_plan():
    if not ST_HELENS.is_file():
        pytest.skip(f"{ST_HELENS.name} not found in {DEM_DIR}")
    cx, cy = RIDGE
    mission = mission_from_dict(
        {
            "name": "st-helens-ridge",
            "terrain": {"dem": str(ST_HELENS)},
            "waypoints": {"crs": "dem", "points": [[cx - HALF_CROSSING_M, cy], [cx + HALF_CROSSING_M, cy]]},
            "altitude": WINDOW,
            "planner": {"nodes_per_segment": "auto"},
        }
    )
    terrain = flight_terrain(mission)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = plan_mission(mission, terrain)
    return terrain, plan


def test_a_30m_ridge_holds_the_window_on_the_raw_dem_within_the_tolerance(ridge_plan) -> None:
    terrain, plan = ridge_plan
    assert plan.ok
    # the 30 m DEM was refined: its surface departs from the raw DEM by at most the tolerance
    assert terrain.raw_departure_m is not None and terrain.raw_departure_m <= RAW_TOLERANCE_M
    assert min(terrain.surface.grid.resolution) < min(terrain.grid.resolution) == 30.0
    # at every node (the start excepted) the height above the raw DEM is inside the window,
    # widened by the tolerance: measured here, independently of the plan's own figures
    x, y, z = plan.x[1:, 0], plan.x[1:, 1], plan.x[1:, S.idx("z")]
    above_raw = z - terrain.raw_height(x, y)
    lo, hi = WINDOW["min_m"] - RAW_TOLERANCE_M, WINDOW["max_m"] + RAW_TOLERANCE_M
    assert lo <= above_raw.min() and above_raw.max() <= hi, (above_raw.min(), above_raw.max())
    # between the nodes too: the dense re-check against the raw DEM, footprint included
    assert plan.agl.dense_min_m >= lo
    # the plan's figures say the same
    a = plan.agl
    assert a.raw_min_m == pytest.approx(above_raw.min(), abs=1e-9)
    assert a.raw_max_m == pytest.approx(above_raw.max(), abs=1e-9)
    rms = float(np.sqrt(np.mean((above_raw - WINDOW["desired_m"]) ** 2)))
    assert a.raw_rms_error_m == pytest.approx(rms, abs=1e-9)
    assert 0.0 < a.raw_departure_max_m <= RAW_TOLERANCE_M
    assert abs(a.raw_min_m - a.ground_min_m) <= a.raw_departure_max_m + 1e-9


def test_plan_json_and_the_report_say_how_far_the_raw_dem_departs(ridge_plan, tmp_path: Path) -> None:
    _, plan = ridge_plan
    write_plan(plan, tmp_path)
    agl = json.loads((tmp_path / "plan.json").read_text())["agl"]
    for key in ("raw_min_m", "raw_max_m", "raw_rms_error_m", "raw_departure_max_m"):
        assert agl[key] == getattr(plan.agl, key)
    assert read_plan(tmp_path).agl == plan.agl
    note = _raw_dem_note(agl)
    assert f"{plan.agl.raw_departure_max_m:.2f} m under the path" in note
    assert f"{plan.agl.raw_min_m:.2f} .. {plan.agl.raw_max_m:.2f} m" in note
    # a plan written before these figures existed has no note
    assert _raw_dem_note({k: v for k, v in agl.items() if not k.startswith("raw_")}) == ""
