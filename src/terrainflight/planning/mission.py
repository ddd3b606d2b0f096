"""Plan a :class:`~terrainflight.config.Mission`: terrain, waypoints, solve, files."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from terrainflight._util.files import atomic_write_text
from terrainflight.config import Mission
from terrainflight.errors import MethodFailure
from terrainflight.planning.nlp import TrajectoryPlanner
from terrainflight.planning.plan import Plan, _jsonable
from terrainflight.terrain.degrade import planning_altitude
from terrainflight.terrain.model import Terrain
from terrainflight.vehicles.dynamics import PLANNER_INPUT, PLANNER_STATE

S = PLANNER_STATE
U = PLANNER_INPUT


# --------------------------------------------------------------------------- #
# Mission-level entry points (CLI, examples and tests share these)
# --------------------------------------------------------------------------- #
def mission_terrain(mission: Mission) -> Terrain:
    """The terrain a mission is planned on (:func:`terrainflight.terrain.dem.load_terrain`;
    its degraded copy with ``terrain.planning``, :mod:`terrainflight.terrain.degrade`)."""
    from terrainflight.terrain.degrade import planning_terrain
    from terrainflight.terrain.dem import load_terrain

    return planning_terrain(mission, load_terrain(mission))


def mission_waypoints(mission: Mission, terrain: Terrain) -> np.ndarray:
    """Local waypoints (K+1, 2) [m] of a mission on its terrain."""
    if terrain.waypoints_local is not None:
        return np.asarray(terrain.waypoints_local, float)
    return terrain.to_local(mission.waypoints.points, mission.waypoints.crs)


def plan_mission(
    mission: Mission,
    terrain: Terrain | None = None,
    progress: Callable[[int, float, float], None] | None = None,
) -> Plan:
    """Plan a mission (does not raise on non-convergence; check ``plan.status``)."""
    terrain = mission_terrain(mission) if terrain is None else terrain
    wp = mission_waypoints(mission, terrain)
    # h- raised by the planning DEM's vertical uncertainty (terrain.uncertainty_m)
    altitude = planning_altitude(mission, terrain)
    planner = TrajectoryPlanner(terrain, mission.vehicle_params(), altitude, mission.planner, progress)
    plan = planner.solve(wp)
    plan.mission = mission.model_dump(mode="json")
    return plan


def write_failed_iterate(plan: Plan, out_dir: str | Path) -> Path:
    """Save a failed plan's last iterate and diagnosis to ``out_dir/failed_iterate.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "failed_iterate.json"
    data = {
        "status": plan.status,
        "diagnosis": _jsonable(plan.diagnosis),
        "solver": _jsonable(plan.solver),
        "nodes_per_segment": plan.nodes_per_segment,
        "waypoints_local_m": plan.waypoints.tolist(),
        "state_layout": list(S.labels),
        "input_layout": list(U.labels),
        "t": _jsonable(plan.t),
        "x": _jsonable(plan.x),
        "u": _jsonable(plan.u),
    }
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")
    return path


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
    plan.write(out_dir)
    return plan


def require_ok(plan: Plan, out_dir: str | Path) -> Plan:
    """Return ``plan`` if it can be flown; else save its last iterate and raise.

    Raises
    ------
    MethodFailure
        With the solver's diagnosis, after ``out_dir/failed_iterate.json`` is written.
    """
    if not plan.ok:
        path = write_failed_iterate(plan, out_dir)
        diag = plan.diagnosis or {}
        raise MethodFailure(
            f"trajectory optimization failed: {diag.get('message', plan.status)}; last iterate in {path}"
        )
    return plan
