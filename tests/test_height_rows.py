"""The height rows a node carries (issue 25 item 6): no ``height_max`` row where h+ above the ground
below cannot bind or where there is no h+, with the same plan as with every row."""

from __future__ import annotations

import numpy as np
import pytest

from terrainflight.config import mission_from_dict
from terrainflight.planning.mission import flight_terrain
from terrainflight.planning.nlp import TrajectoryPlanner


def _hills(max_m: float | None, solver: str = "ipopt") -> dict:
    return {
        "name": "hills-footprint",
        "terrain": {
            "synthetic": {"kind": "hills", "size_m": [80, 60], "resolution_m": 1.0},
            "footprint": {"enabled": True, "radius_m": 0.45, "margin_m": 0.2},
        },
        "waypoints": {"crs": "local", "points": [[-25.0, -10.0], [0.0, 8.0], [25.0, -5.0]]},
        "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": max_m},
        "planner": {"nodes_per_segment": 40, "solver": solver},
    }


def _planner(d: dict) -> tuple[TrajectoryPlanner, np.ndarray]:
    mission = mission_from_dict(d)
    terrain = flight_terrain(mission)
    return TrajectoryPlanner(
        terrain, mission.vehicle_params(), mission.altitude, mission.planner
    ), terrain.waypoints_local


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_rows_left_out_where_h_plus_cannot_bind_give_the_same_plan(
    solver: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    pl, wp = _planner(_hills(3.5, solver))
    lean = pl.solve(wp)
    assert lean.ok
    dropped = lean.iterate.shape.no_max
    assert len(dropped) > 0.5 * sum(lean.nodes_per_segment)  # most nodes: a 1 m window, gentle hills
    assert len(lean.solver.attempts) == 1  # h+ held at every node without its row: no re-solve
    kinds = lean.solver.constraints
    # the same NLP with every row
    full_pl, _ = _planner(_hills(3.5, solver))
    monkeypatch.setattr(
        full_pl.assessment, "unbinding_nodes", lambda positions: np.zeros(positions.shape[0], bool)
    )
    full = full_pl.solve(wp)
    assert full.ok and full.iterate.shape.no_max == ()
    assert full.solver.constraints == kinds + len(dropped)
    assert lean.solver.iterations == full.solver.iterations
    np.testing.assert_allclose(lean.x, full.x, atol=1e-6)
    np.testing.assert_allclose(lean.t, full.t, atol=1e-6)
    # and h+ holds above the ground below at every node, dropped row or not
    x, y, z = lean.x[1:, 0], lean.x[1:, 1], lean.x[1:, 2]
    assert np.max(z - pl.terrain.height(x, y)) <= 3.5 + 1e-6


def test_no_h_plus_no_height_max_row() -> None:
    pl, wp = _planner(_hills(None))
    nlp = pl.nlp_for(pl.nodes_per_segment(wp), soft=False)
    kinds = set(nlp.index.g_kind.tolist())
    assert "height_min" in kinds and "height_max" not in kinds
    assert pl.solve(wp).ok
