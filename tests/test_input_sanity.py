"""Missions refused or warned about before anything is planned or flown: heights, wind."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from terrainflight.app.cli import app
from terrainflight.config import mission_from_dict
from terrainflight.errors import InputError
from terrainflight.sim.authority import WindWarning, check_wind, hold_in_wind
from terrainflight.vehicles.params import FRIENDS_HEXACOPTER as P
from terrainflight.vehicles.params import GRAVITY

FLAT = {
    "terrain": {"synthetic": {"kind": "flat", "size_m": [60, 60], "resolution_m": 2.0}},
    "waypoints": {"crs": "local", "points": [[0, 0], [10, 0]]},
}


def _write(tmp_path: Path, **extra: object) -> Path:
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({**FLAT, **extra}))
    return path


def _one_line_exit_2(args: list[str], *needles: str) -> None:
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.output, r.output
    for n in needles:
        assert n in lines[0], lines[0]


def test_height_above_the_legal_ceiling_is_refused(tmp_path: Path) -> None:
    path = _write(tmp_path, altitude={"desired_m": 1.0e9, "min_m": 2.5, "max_m": None})
    _one_line_exit_2(
        ["check", str(path)], "desired_m (1e+09 m) is above max_agl_m (120 m", "altitude.max_agl_m"
    )
    out = tmp_path / "out"
    _one_line_exit_2(["plan", str(path), "--out", str(out)], "max_agl_m")
    assert not out.exists()  # nothing half-written
    with pytest.raises(InputError, match="max_m"):
        mission_from_dict({**FLAT, "altitude": {"desired_m": 100.0, "min_m": 90.0, "max_m": 130.0}})


def test_the_ceiling_can_be_raised() -> None:
    m = mission_from_dict(
        {**FLAT, "altitude": {"desired_m": 150.0, "min_m": 140.0, "max_m": 160.0, "max_agl_m": 200.0}}
    )
    assert m.altitude.desired_m == 150.0 and m.altitude.max_agl_m == 200.0
    assert mission_from_dict(FLAT).altitude.max_agl_m == 120.0


def test_wind_the_vehicle_cannot_hold_is_refused_before_planning(tmp_path: Path) -> None:
    path = _write(tmp_path, wind={"mean_mps": [20.0, 15.0, 0.0]})
    out = tmp_path / "out"
    # 25 m/s needs 32.4 deg of tilt; the MPC's limit is 30 deg
    _one_line_exit_2(["fly", str(path), "--out", str(out)], "wind.mean_mps: 25.0 m/s", "32.4 deg", "30 deg")
    assert not out.exists()


def test_strong_wind_warns_with_the_figures() -> None:
    with pytest.warns(
        WindWarning, match=r"14\.0 m/s of mean wind needs 21\.4 deg .* 22\.6 deg flying into it"
    ):
        hold = check_wind(P, (14.0, 0.0, 0.0))
    assert hold.tilt_deg == pytest.approx(21.36, abs=0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the demo's 4 m/s passes silently
        assert check_wind(P, (4.0, 0.0, 0.0)).tilt_deg == pytest.approx(6.80, abs=0.01)


def test_hold_in_wind_balances_the_rotor_drag() -> None:
    """sin(theta) = c_d w cos^2(theta) and T cos(theta) (1 + c_d w sin(theta)) = g, by substitution."""
    import math

    c_d = P.airframe.drag_coefficient
    for w in (0.0, 3.0, 12.0, 24.0):
        h = hold_in_wind(P, w)
        th = math.radians(h.tilt_deg)
        assert math.sin(th) == pytest.approx(c_d * w * math.cos(th) ** 2, abs=1e-12)
        assert h.thrust_mps2 * math.cos(th) * (1 + c_d * w * math.sin(th)) == pytest.approx(
            GRAVITY, rel=1e-12
        )
