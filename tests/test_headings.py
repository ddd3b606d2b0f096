"""Tracking is the same for every heading: lines flown east, north, west (yaw at +-pi) and south.

The measured yaw is wrapped to [-pi, pi); on a west-bound line it flips between +pi and
-pi at almost every other step. Before the NMPC re-based its warm start on the measured
yaw's branch, the west-bound line tracked three times worse than the east-bound one
(RMS 4.8 against 1.5 cm, max 12.7 against 3.0 cm, a QP failure).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from terrainflight.config import ControllerConfig, mission_from_dict
from terrainflight.control.nmpc import NMPC, HoverReference, StepStatus
from terrainflight.control.references import PolynomialReference
from terrainflight.flight import fly_mission
from terrainflight.planning.mission import flight_terrain
from terrainflight.vehicles import FRIENDS_HEXACOPTER, MPC_STATE

HEADINGS_DEG = (0.0, 90.0, 180.0, -90.0)


def _fly_line(heading_deg: float) -> dict[str, float]:
    """A 24 m rest-to-rest line at ``heading_deg`` in a 4 m/s cross-wind from the left."""
    psi = math.atan2(math.sin(math.radians(heading_deg)), math.cos(math.radians(heading_deg)))
    c, s = math.cos(psi), math.sin(psi)
    mission = mission_from_dict(
        {
            "name": f"line-{heading_deg:g}",
            "terrain": {"synthetic": {"kind": "flat", "size_m": [60, 60], "resolution_m": 2.0}},
            "waypoints": {"crs": "local", "points": [[0, 0], [8, 8]]},
            # the same aerodynamics for every heading: the wind turns with the line
            "wind": {"mean_mps": [4.0 * s, -4.0 * c, 0.0], "turbulence": "light", "seed": 3},
            "simulation": {"seed": 5},
        }
    )
    h = mission.altitude.desired_m
    a = np.array([-12.0 * c, -12.0 * s, h])
    b = np.array([12.0 * c, 12.0 * s, h])
    log = fly_mission(mission, PolynomialReference([a, b], speed_mps=2.0, yaw=psi), flight_terrain(mission))
    summary = log.summarize(tracking_phases=["follow"])
    flips = int(np.sum(np.abs(np.diff(log["yaw_est"][log.rows_in(["follow"])])) > math.pi))
    return {
        "exit": log.exit_status.value,
        "rms": summary.tracking.rms_m,
        "max": summary.tracking.max_m,
        "failures": summary.mpc.failures,
        "flips": flips,
    }


def test_lines_in_every_direction_track_alike() -> None:
    """West-bound (yaw at +-pi, the estimate wrapping) tracks as east, north and south do.

    Cross-wind turned with the line, so the four flights differ only in heading: each
    tracks within 1.25x of the east-bound RMS and max (turbulence is a fixed seed, but
    its axes meet the vehicle differently), and no QP fails.
    """
    res = {hd: _fly_line(hd) for hd in HEADINGS_DEG}
    assert res[180.0]["flips"] > 10, (
        "the west-bound estimate must straddle +-pi for this test to mean anything"
    )
    east = res[0.0]
    for hd, r in res.items():
        assert r["exit"] == "complete", (hd, r)
        assert r["failures"] == 0, (hd, r)
        assert r["rms"] <= 1.25 * east["rms"], (hd, r, east)
        assert r["max"] <= 1.25 * east["max"], (hd, r, east)
        assert r["max"] <= 0.05, (hd, r)


def test_warm_start_follows_the_measured_yaw_across_pi() -> None:
    """A yaw estimate that flips between +pi and -pi gives the same commands as one that does not."""
    ref = HoverReference((0.0, 0.0, 3.0), yaw=math.pi)
    a = NMPC(FRIENDS_HEXACOPTER, ControllerConfig(), ref)
    b = NMPC(FRIENDS_HEXACOPTER, ControllerConfig(), ref)
    for k in range(10):
        xa = MPC_STATE.pack(p=[0.05, -0.03, 3.0], v=[0.2, 0.1, 0.0], eta=[0.05, -0.02, math.pi - 1e-3])
        xb = xa.copy()
        if k % 2:
            xb[MPC_STATE.idx("yaw")] -= 2 * math.pi
        ca_, cb = a.step(k * 0.02, xa), b.step(k * 0.02, xb)
        assert cb.status is StepStatus.OK
        np.testing.assert_allclose(cb.mpc_input(), ca_.mpc_input(), atol=1e-9)


if __name__ == "__main__":  # pragma: no cover - figures for docs
    for hd in HEADINGS_DEG:
        print(hd, _fly_line(hd))
    pytest.main([__file__])
