"""Issue 24: the paper's sharp-corner path in 4 m/s wind on vehicles whose drag or mass is off.

The simulated vehicle's rotor drag is 3x and 1/3x the modelled one, or its mass +-20 %; the
controller and the EKF keep the nominal parameters. Three vehicles (the hexacopter, the
x500 and the 0.5 kg ``quad-0.5kg``) with the EKF settings docs/ekf.md gives for a vehicle
whose drag and mass are not known (``force_noise_mps2: 8``). The EKF must never
re-initialize, and the flight completes with the tracking error within 3 cm -- except with
3x drag on the hexacopter and the small quad: holding 4 m/s of wind and flying into it then
takes more than the presets' 30 deg NMPC tilt limit (the quad, 0.12 s/m, needs 24 deg to
hold the mean wind alone and is blown back to the ground), so the test checks that the tilt
command is what saturates, not the estimator. docs/ekf.md gives the measured matrix, and
what these two cases do at PX4's 45 deg.

The full matrix (12 flights, a few minutes) is ``slow``; two of its flights run by default.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import pytest

from terrainflight.config import mission_from_dict
from terrainflight.control.references import PolynomialReference
from terrainflight.flight.fly import fly_mission
from terrainflight.flight.polynomial import POLYNOMIAL_TEST
from terrainflight.planning.mission import flight_terrain
from terrainflight.vehicles.params import resolve_vehicle

VEHICLES: dict[str, Any] = {"hexa": "friends-hexacopter", "x500": "x500-quad", "quad05": "quad-0.5kg"}
MISMATCHES: dict[str, dict[str, float]] = {
    "drag3": {"drag_scale": 3.0},
    "drag1/3": {"drag_scale": 1.0 / 3.0},
    "mass1.2": {"mass_scale": 1.2},
    "mass0.8": {"mass_scale": 0.8},
}
UNKNOWN_VEHICLE_EKF = {"force_noise_mps2": 8.0}
"""docs/ekf.md's EKF settings for a vehicle whose drag and mass are not known."""

TILT_LIMITED = {("hexa", "drag3"), ("quad05", "drag3")}
"""Cases beyond the vehicle's tilt authority (checked to saturate, not bounded to 3 cm)."""

DEFAULT_RUN = {("x500", "drag3"), ("quad05", "mass1.2")}


def _fly(vehicle: str, mismatch: str) -> tuple[Any, np.ndarray, PolynomialReference]:
    mission = mission_from_dict(
        {
            **POLYNOMIAL_TEST,
            "vehicle": VEHICLES[vehicle],
            "simulation": {**POLYNOMIAL_TEST["simulation"], "mismatch": MISMATCHES[mismatch]},
            "controller": {"ekf": UNKNOWN_VEHICLE_EKF},
        }
    )
    reference = PolynomialReference.paper_test(height_m=mission.altitude.desired_m)
    log = fly_mission(mission, reference, flight_terrain(mission))
    return log, log.rows_in(["follow"]), reference


def _cases() -> list[Any]:
    out = []
    for v in VEHICLES:
        for m in MISMATCHES:
            marks = () if (v, m) in DEFAULT_RUN else (pytest.mark.slow,)
            out.append(pytest.param(v, m, id=f"{v}-{m}", marks=marks))
    return out


@pytest.mark.integration
@pytest.mark.parametrize(("vehicle", "mismatch"), _cases())
def test_sharp_corners_with_unknown_drag_or_mass(
    vehicle: str, mismatch: str, caplog: pytest.LogCaptureFixture
) -> None:
    """The flight completes with <= 3 cm max tracking error over the follow phase (or, beyond
    the tilt authority, the tilt command saturates), and the EKF never re-initializes."""
    with caplog.at_level(logging.WARNING, logger="terrainflight.control.ekf"):
        log, rows, reference = _fly(vehicle, mismatch)
    assert not [r for r in caplog.records if "re-initialized" in r.getMessage()]
    if (vehicle, mismatch) in TILT_LIMITED:
        tilt = math.radians(resolve_vehicle(VEHICLES[vehicle]).mpc_limits.tilt_max_deg)
        cmd = np.maximum(np.abs(log["roll_cmd"][rows]), np.abs(log["pitch_cmd"][rows]))
        assert float(cmd.max()) >= tilt - 1e-3  # the tilt limit, not the estimate, bounds it
        return
    assert log.exit_status.value == "complete", log.reason
    assert rows.sum() >= 0.95 * reference.duration * 50.0
    err = log.tracking_error()[rows]
    assert float(np.max(err)) <= 0.03
