"""Result folders for the report, export and figure tests, made by the package itself.

Every folder here comes from a real run of the planner and the closed-loop
simulation, made once per test process and copied for each test that asks:

- :func:`short_run`: ``terrainflight demo --short`` through the API (the bundled
  Sagehen DEM, its 4 m/s wind and light turbulence, the first quarter of the
  first segment: about 30 m, 40 s of flight, a few seconds of wall time);
  ``plan.json``, ``trajectory.csv``, ``terrain.npz``, ``flight.json``,
  ``flight.parquet``, no report (the tests build it);
- :func:`demo_run`: the full demo (276 s of planned flight), for the headline
  figures.

Nothing is fabricated: no figure in these folders is written by a test. The
tests that need a shape no run gives (a plan without a CRS, a malformed file,
a half-written folder) edit a copy of a real folder, and say so where they do.

Under ``pytest -n 2`` each worker is a process of its own; the tests that use
one run carry the same ``xdist_group`` mark (``SHORT_RUN``, ``DEMO_RUN``) and
``make test`` distributes by group, so each run is made once per session.
"""

from __future__ import annotations

import atexit
import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from pyproj import Transformer

from terrainflight.config import Mission
from terrainflight.planning.mission import flight_terrain
from terrainflight.terrain.model import Terrain

SHORT_RUN = pytest.mark.xdist_group("short_run")
DEMO_RUN = pytest.mark.xdist_group("demo_run")

PLAN_FILES = ("plan.json", "trajectory.csv", "terrain.npz")
FLIGHT_FILES = ("flight.json", "flight.parquet")

_cache: dict[str, Path] = {}


@dataclass
class Folder:
    """A result folder and what the tests compare it with, from the mission (not the results)."""

    path: Path
    mission: Mission
    crs: str
    origin: tuple[float, float]
    waypoints_lonlat: np.ndarray
    waypoints_local: np.ndarray
    terrain: Terrain
    bounds_lonlat: tuple[float, float, float, float]

    def ground(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Raw terrain height [m] at local (x, y), by the package's own terrain model."""
        return np.asarray(self.terrain.height(np.asarray(x, float), np.asarray(y, float)), dtype=float)

    def clearance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height [m] of the clearance surface (terrain dilated by the footprint) at local (x, y)."""
        return np.asarray(
            self.terrain.clearance_height(np.asarray(x, float), np.asarray(y, float)), dtype=float
        )


def _root() -> Path:
    if "root" not in _cache:
        _cache["root"] = Path(tempfile.mkdtemp(prefix="terrainflight-tests-"))
        atexit.register(shutil.rmtree, _cache["root"], ignore_errors=True)  # gone with the process
    return _cache["root"]


def short_run() -> Path:
    """Folder of one real short demo run (plan + fly, no report), made once per process."""
    if "short" not in _cache:
        from terrainflight.flight import demo_mission, run_fly

        out = _root() / "short"
        result = run_fly(demo_mission(short=True), out, report=False)
        assert result.ok, f"the short demo did not complete: {result.log.reason}"
        _cache["short"] = out
        _cache["short_result"] = result  # type: ignore[assignment]
    return _cache["short"]


def short_run_result() -> object:
    """The FlightResult of :func:`short_run` (its log in memory, in float64, before writing)."""
    short_run()
    return _cache["short_result"]


def demo_run() -> tuple[Path, object]:
    """Folder of the full demo (plan, fly; no report), made once per process, and its FlightResult."""
    if "demo" not in _cache:
        from terrainflight.flight import demo_mission, run_fly

        out = _root() / "demo"
        result = run_fly(demo_mission(), out, report=False)  # what `terrainflight demo` flies
        _cache["demo"] = out
        _cache["demo_result"] = result  # type: ignore[assignment]
    return _cache["demo"], _cache["demo_result"]


def make_result_folder(path: Path, with_flight: bool = True) -> Folder:
    """Copy the cached short run into ``path`` (only the plan's files unless ``with_flight``)."""
    src = short_run()
    path.mkdir(parents=True, exist_ok=True)
    for name in PLAN_FILES + (FLIGHT_FILES if with_flight else ()):
        shutil.copyfile(src / name, path / name)
    plan = json.loads((path / "plan.json").read_text())
    from terrainflight.flight import demo_mission

    mission = demo_mission(short=True)  # the mission the cached run flew
    terrain = flight_terrain(mission)
    crs = plan["crs"]
    ox, oy = float(plan["origin"]["x"]), float(plan["origin"]["y"])
    wps_ll = np.asarray(mission.waypoints.points, dtype=float)
    to_crs = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    ex, ny = to_crs.transform(wps_ll[:, 0], wps_ll[:, 1])
    wps = np.stack([np.asarray(ex) - ox, np.asarray(ny) - oy], axis=1)
    grid = np.load(path / "terrain.npz")
    to_ll = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    gx, gy = grid["x"][[0, -1]] + ox, grid["y"][[0, -1]] + oy
    lon, lat = to_ll.transform(np.array([gx[0], gx[1], gx[0], gx[1]]), np.array([gy[0], gy[0], gy[1], gy[1]]))
    return Folder(
        path=path,
        mission=mission,
        crs=crs,
        origin=(ox, oy),
        waypoints_lonlat=wps_ll,
        waypoints_local=wps,
        terrain=terrain,
        bounds_lonlat=(float(np.min(lon)), float(np.min(lat)), float(np.max(lon)), float(np.max(lat))),
    )
