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


def test_check_refuses_the_same_wind_and_the_console_script_warns_in_one_line(tmp_path: Path) -> None:
    """``check`` refuses what ``fly`` would refuse; a warning is one ``terrainflight: warning:`` line.

    The warning runs through the installed console script (``python -m terrainflight``, the
    same ``main``), where Python would otherwise print the file, line and category.
    """
    import subprocess
    import sys

    _one_line_exit_2(["check", str(_write(tmp_path, wind={"mean_mps": [20.0, 15.0, 0.0]}))], "32.4 deg")
    path = _write(tmp_path, wind={"mean_mps": [14.0, 0.0, 0.0]})
    r = subprocess.run(
        [sys.executable, "-m", "terrainflight", "check", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert (
        lines[0].startswith("terrainflight: warning: wind.mean_mps: 14.0 m/s") and "little margin" in lines[0]
    )
    assert "WindWarning" not in r.stderr and ".py" not in r.stderr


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


@pytest.mark.slow
def test_strong_wind_severe_turbulence_mission_completes_with_a_warning(tmp_path: Path) -> None:
    """The issue's case: 14 m/s mean wind, severe turbulence. It timed out in take-off after 60 s;
    now it is warned about, takes off in about 8 s and completes (measured: tracking RMS 6.5 cm,
    max 24 cm, landed 14 cm from the waypoint)."""
    from terrainflight.flight import run_fly

    mission = mission_from_dict(
        {
            "terrain": {"synthetic": {"kind": "flat", "size_m": [80, 80], "resolution_m": 2.0}},
            "waypoints": {"crs": "local", "points": [[-10, 0], [10, 0]]},
            "wind": {"mean_mps": [14.0, 0.0, 0.0], "turbulence": "severe", "seed": 3},
        }
    )
    with pytest.warns(WindWarning, match="little margin"):
        result = run_fly(mission, tmp_path, report=False)
    s = result.summary
    assert s.exit_status == "complete", s.reason
    takeoff = next(p for p in s.phases if p.name == "takeoff")
    assert takeoff.status == "done" and takeoff.end - takeoff.start < 12.0
    assert s.agl.min_m >= 2.5 and s.extra["landing_error_m"] < 0.5
