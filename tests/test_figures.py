"""The figures the README and docs state, each checked against a fresh run.

One rule for every tolerance here: the runs are seeded (wind, turbulence,
estimate noise) and the solvers are deterministic, so on one build a figure
repeats to the last bit (``test_demo_is_deterministic`` checks that). A figure
printed with its last digit in unit ``u`` is checked to within ``0.7 u`` of
the printed value: half a unit is the rounding of the figure itself, the
remaining fifth of a unit is left for floating-point drift between builds of
numpy, BLAS and casadi. A change of the method that would make the printed
figure false fails here; one that only moves a digit below the printed one
does not.

The full demo (276 s of flight) runs once per session (``resultdata.demo_run``,
its tests grouped on one ``-n 2`` worker); the polynomial test runs once with
and once without the EKF.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from resultdata import DEMO_RUN, demo_run
from terrainflight.config import load_mission
from terrainflight.io.flight_files import FlightSummary
from terrainflight.planning.mission import plan_mission
from terrainflight.sim.log import ExitStatus
from terrainflight.vehicles.dynamics import PLANNER_STATE
from terrainflight.vehicles.params import FRIENDS_HEXACOPTER, FRIENDS_PAPER

pytestmark = pytest.mark.integration

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SLACK = 0.7  # units of the printed figure's last digit: 0.5 rounding + 0.2 drift between builds


def assert_figure(value: float, printed: float, unit: float, what: str) -> None:
    """``value`` is the figure printed as ``printed`` (last digit in ``unit``), see the module text."""
    assert abs(value - printed) <= SLACK * unit, f"{what}: measured {value:.6g}, printed {printed:g}"


# --------------------------------------------------------------------------- #
# polynomial path with sharp corners, 4 m/s wind (README: 3.2 cm max, 1.7 cm RMS;
# without the EKF 42 cm max, 22 cm RMS; the paper 20 cm max)
# --------------------------------------------------------------------------- #
def _polynomial(use_ekf: bool) -> tuple[float, float, float]:
    from terrainflight.flight import polynomial_test

    log, ref = polynomial_test(use_ekf=use_ekf)
    assert log.exit_status is ExitStatus.COMPLETE, log.reason
    rows = log.rows_in(["follow"])
    assert rows.sum() >= 0.95 * ref.duration * 50.0  # the whole path was flown at 50 Hz
    err = log.tracking_error()[rows]
    return float(np.max(err)), float(np.sqrt(np.mean(err**2))), float(np.mean(log["fx_true"][rows]))


def test_polynomial_test_with_the_ekf() -> None:
    e_max, e_rms, fx = _polynomial(use_ekf=True)
    assert_figure(100 * e_max, 3.2, 0.1, "max error [cm]")
    assert_figure(100 * e_rms, 1.7, 0.1, "RMS error [cm]")
    assert e_max < 0.20  # the paper's 20 cm
    assert fx > 1.0  # the wind really acted (mean true force along it above 1 N)


def test_polynomial_test_without_the_ekf() -> None:
    e_max, e_rms, _ = _polynomial(use_ekf=False)
    assert_figure(100 * e_max, 42.0, 1.0, "max error without EKF [cm]")
    assert_figure(100 * e_rms, 22.0, 1.0, "RMS error without EKF [cm]")


# --------------------------------------------------------------------------- #
# the demo (README: complete; tracking RMS 1.8 cm, max 4.8 cm; height above the ground below
# 2.99-3.21 m, above the clearance surface 2.59-3.00 m; landed 6 cm from the waypoint;
# 2 segments, 276 s)
# --------------------------------------------------------------------------- #
@pytest.fixture
def demo() -> FlightSummary:
    out, result = demo_run()
    assert result.ok, result.log.reason
    assert (out / "flight.json").is_file()
    return result.summary


@DEMO_RUN
def test_demo_figures(demo: FlightSummary) -> None:
    assert demo.exit_status == "complete"
    assert demo.extra["plan"]["status"] == "optimal"
    assert_figure(demo.extra["plan"]["duration_s"], 276.0, 1.0, "planned flight time [s]")
    assert_figure(100 * demo.tracking.rms_m, 1.8, 0.1, "tracking RMS [cm]")
    assert_figure(100 * demo.tracking.max_m, 4.8, 0.1, "tracking max [cm]")
    assert_figure(demo.agl.ground_min_m, 2.99, 0.01, "lowest height above the ground below [m]")
    assert_figure(demo.agl.ground_max_m, 3.21, 0.01, "highest height above the ground below [m]")
    assert_figure(demo.agl.min_m, 2.59, 0.01, "lowest height above the clearance surface [m]")
    assert_figure(demo.agl.max_m, 3.00, 0.01, "highest height above the clearance surface [m]")
    assert_figure(100 * demo.extra["landing_error_m"], 6.0, 1.0, "landing error [cm]")
    # inside the window the README gives (h- = 2.5 m above the clearance surface, h+ = 3.5 m
    # above the ground below), with no MPC failure
    assert 2.5 <= demo.agl.min_m and demo.agl.ground_max_m <= 3.5
    assert demo.mpc.failures == 0


# --------------------------------------------------------------------------- #
# plans (README: scenario 1 at 3.00-3.02 m above the ground below at the nodes, 2.62-2.97 m
# above the clearance surface, dense re-check 2.62 m; the wall: low k_TF 32 s, high k_TF 45 s
# holding 2.95-3.06 m)
# --------------------------------------------------------------------------- #
def test_scenario_1_plan_figures(dem_dir: Path) -> None:
    plan = plan_mission(load_mission(EXAMPLES / "scenario1_ned.yaml"))
    assert plan.status == "optimal"
    z = plan.x[1:, PLANNER_STATE.idx("z")]
    ground, clear = z - plan.terrain_z[1:], z - plan.clearance_z[1:]
    assert_figure(ground.min(), 3.00, 0.01, "lowest height above the ground below at the nodes [m]")
    assert_figure(ground.max(), 3.02, 0.01, "highest height above the ground below at the nodes [m]")
    assert_figure(clear.min(), 2.62, 0.01, "lowest height above the clearance surface at the nodes [m]")
    assert_figure(clear.max(), 2.97, 0.01, "highest height above the clearance surface at the nodes [m]")
    assert_figure(plan.agl.dense_min_m, 2.62, 0.01, "dense re-check [m]")


@pytest.mark.parametrize(("name", "duration_s"), [("wall_low_ktf", 32.0), ("wall_high_ktf", 45.0)])
def test_wall_plan_figures(name: str, duration_s: float) -> None:
    plan = plan_mission(load_mission(EXAMPLES / f"{name}.yaml"))
    assert plan.status == "optimal"
    assert_figure(plan.duration, duration_s, 1.0, f"{name} flight time [s]")
    if name == "wall_high_ktf":
        assert_figure(plan.agl.min_m, 2.95, 0.01, "lowest height above the wall's terrain [m]")
        assert_figure(plan.agl.max_m, 3.06, 0.01, "highest height above the wall's terrain [m]")
    else:  # arcs over the wall: far above 3 m on top of it, never below h- = 2.5 m
        assert plan.agl.min_m >= 2.5 - 1e-6 and plan.agl.max_m > 6.0


# --------------------------------------------------------------------------- #
# vehicle (README: the preset's first-order tau agrees with the paper's Table 2 within
# 5 %: roll 4.2 %, pitch 3.0 %, yaw 2.6 %)
# --------------------------------------------------------------------------- #
def test_preset_time_constants_against_table_2() -> None:
    ours = np.array(FRIENDS_HEXACOPTER.mpc_attitude.tau)
    paper = np.array(FRIENDS_PAPER.mpc_attitude.tau)  # Table 2 verbatim
    np.testing.assert_allclose(paper, [0.143, 0.165, 0.302])
    rel = 100 * np.abs(ours / paper - 1)
    assert np.all(rel <= 5.0)
    for axis, value, printed in zip(("roll", "pitch", "yaw"), rel, (4.2, 3.0, 2.6), strict=True):
        assert_figure(value, printed, 0.1, f"{axis} tau against Table 2 [%]")


# --------------------------------------------------------------------------- #
# make test-slow: whole missions
# --------------------------------------------------------------------------- #
@pytest.mark.slow
@DEMO_RUN
def test_demo_is_deterministic(demo: FlightSummary, tmp_path: Path) -> None:
    """The premise of the tolerances above: the seeded demo flown again gives the same figures."""
    from terrainflight.flight import demo_mission, run_fly

    again = run_fly(demo_mission(), tmp_path, report=False).summary
    for section, key in (("tracking", "rms_m"), ("tracking", "max_m"), ("agl", "min_m"), ("agl", "max_m")):
        assert getattr(getattr(again, section), key) == getattr(getattr(demo, section), key), (section, key)
    assert again.extra["landing_error_m"] == demo.extra["landing_error_m"]


@pytest.mark.slow
def test_scenario_1_full_mission(dem_dir: Path, tmp_path: Path) -> None:
    """README: scenario 1 flown in closed loop is complete and lands within 0.5 m of the last waypoint."""
    from terrainflight.flight import run_fly

    mission = load_mission(EXAMPLES / "scenario1_ned.yaml")
    s = run_fly(mission, tmp_path, report=True).summary
    assert s.exit_status == "complete", s.reason
    assert s.extra["landing_error_m"] <= 0.5
    assert s.agl.min_m >= mission.altitude.min_m and s.agl.max_m <= mission.altitude.max_m
    assert s.mpc.failures == 0
    assert (tmp_path / "report.html").is_file()
