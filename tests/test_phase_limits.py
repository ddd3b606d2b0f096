"""Phase limits of a mission flight are derived from the plan, with stated margins."""

from __future__ import annotations

import numpy as np
import pytest

from terrainflight.config import mission_from_dict
from terrainflight.control.references import PolynomialReference
from terrainflight.flight import FOLLOW_SETTLE_S, GROUND_S, fly_mission, phase_limits
from terrainflight.planning.mission import flight_terrain
from terrainflight.sim.autopilot import AutopilotGains


@pytest.mark.parametrize("plan_s", [30.0, 600.0, 3130.0, 7000.0])
def test_limits_grow_with_the_plan(plan_s: float) -> None:
    """Follow = plan + the settle margin; the flight's limit covers every phase at its limit."""
    lim = phase_limits(plan_s, takeoff_height_m=3.0, land_height_m=3.0, land_distance_m=0.0)
    assert lim.follow_s == pytest.approx(plan_s + FOLLOW_SETTLE_S)
    assert lim.flight_s == pytest.approx(
        GROUND_S + lim.takeoff_s + lim.handover_s + lim.follow_s + lim.land_s
    )
    assert lim.flight_s > plan_s + 60.0


def test_climb_limits_cover_twice_the_nominal_time() -> None:
    """A 100 m take-off at the autopilot's climb speed gets at least twice its nominal time."""
    g = AutopilotGains()
    lim = phase_limits(60.0, takeoff_height_m=100.0, land_height_m=100.0, land_distance_m=50.0)
    assert lim.takeoff_s >= 2.0 * 100.0 / g.takeoff_speed
    assert lim.land_s >= 2.0 * (50.0 / g.vel_max_xy + 100.0 / g.land_speed)


@pytest.mark.slow
def test_a_plan_longer_than_600_s_completes() -> None:
    """A 620 s line (the old fixed cap was 600 s for the whole flight) flies to completion."""
    mission = mission_from_dict(
        {
            "terrain": {"synthetic": {"kind": "flat", "size_m": [60, 60], "resolution_m": 2.0}},
            "waypoints": {"crs": "local", "points": [[0, 0], [8, 8]]},
            "wind": {"mean_mps": [2.0, 0.0, 0.0], "turbulence": "light", "seed": 3},
            "simulation": {"seed": 5},
        }
    )
    h = mission.altitude.desired_m
    ref = PolynomialReference([(-28.0, 0.0, h), (28.0, 0.0, h)], speed_mps=56.0 * (35.0 / 16.0) / 620.0)
    assert ref.duration > 600.0
    log = fly_mission(mission, ref, flight_terrain(mission))
    assert log.exit_status.value == "complete", log.reason
    follow = next(p for p in log.phases if p.name == "follow")
    assert follow.end - follow.start == pytest.approx(ref.duration, abs=FOLLOW_SETTLE_S)
    assert np.isfinite(log.summarize(tracking_phases=["follow"]).tracking.max_m)
