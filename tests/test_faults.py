"""Faults survived (issue 26): a rotor out, a GPS jump, an estimate delay spike, a gust beyond authority.

Each fault is flown on the hexacopter over the short demo mission, the fault timed from the
start of the follow phase; the asserted outcomes are the time to detect, the lowest height
above the clearance surface before the landing and whether the vehicle landed or continued.
The quadrotor's rotor failure is detected and reported; its outcome is what it is (a crash).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from terrainflight.campaign.run import measure
from terrainflight.campaign.spec import apply_factors
from terrainflight.config import FaultsConfig, SimulationConfig, mission_from_dict
from terrainflight.flight import demo_mission, fly_mission
from terrainflight.io.plan_files import write_plan
from terrainflight.io.report.html import build_report
from terrainflight.planning.mission import flight_terrain, plan_mission
from terrainflight.sim.autopilot import Mixer
from terrainflight.sim.log import ExitStatus, FlightLog
from terrainflight.sim.simulator import Offboard, PositionOffboard, Simulator, Takeoff
from terrainflight.vehicles.airframes import allocation_matrix
from terrainflight.vehicles.params import FRIENDS_HEXACOPTER, X500_QUAD

FAULT_T = 4.0
"""Fault time after the start of the follow phase [s]."""


@pytest.fixture(scope="module")
def short():
    mission = demo_mission(short=True)
    terrain = flight_terrain(mission)
    plan = plan_mission(mission, terrain)
    assert plan.ok, plan.diagnosis
    return mission, terrain, plan


def _fly(short, faults: dict, vehicle: str | None = None) -> FlightLog:
    mission, terrain, plan = short
    data = mission.model_dump()
    data.pop("source")
    data["simulation"]["faults"] = faults
    if vehicle is not None:
        data["vehicle"] = vehicle
    return fly_mission(mission_from_dict(data, source=mission.source), plan, terrain)


def _events(log: FlightLog, kind: str) -> list[dict]:
    return [e for e in log.events if e["kind"] == kind]


def _follow_start(log: FlightLog) -> float:
    return next(p.start for p in log.phases if p.name == "follow")


def _min_height_before_landing(log: FlightLog) -> float:
    """Lowest height above the clearance surface from the follow phase to the start of the landing [m]."""
    phase = np.asarray(log.phase)
    keep = np.isin(phase, ["follow", "fault_hold"])
    d = log.data
    return float(np.min(d["z"][keep] - d["clearance_z"][keep]))


def _landed(log: FlightLog) -> bool:
    return log.exit_status is ExitStatus.COMPLETE and log.mode[-1] == "landed"


def _row(short, log: FlightLog) -> dict:
    """The campaign's row of a flight (``campaign.run.measure``): outcome, detection, counters."""
    mission, _, plan = short
    return measure(mission, plan, log)


def test_mixer_without_a_rotor_gives_the_wrench_where_it_fits() -> None:
    af = FRIENDS_HEXACOPTER.airframe
    mixer = Mixer(FRIENDS_HEXACOPTER, 0.0, failed=(2,))
    A = allocation_matrix(af)
    wrench = np.array([af.mass_kg * 9.81, 0.05, -0.03, 0.1])
    mix = mixer.allocate(wrench[0], wrench[1:])
    assert mix.rotor_speeds[2] == 0.0
    np.testing.assert_allclose(A @ mix.thrusts, wrench, atol=1e-9)
    assert np.all(mix.thrusts <= mixer.f_max + 1e-9) and np.all(mix.thrusts >= 0.0)
    # a yaw torque the five rotors cannot give: roll/pitch and the collective stay whole, yaw is given up
    mix = mixer.allocate(wrench[0], [0.05, -0.03, -0.3])
    got = A @ mix.thrusts
    np.testing.assert_allclose(got[:3], wrench[:3], atol=1e-9)
    assert mix.yaw_scale == 0.0


@pytest.mark.parametrize("route", ["compiled", "python"])
def test_rotor_fault_flies_the_same_on_both_routes(route: str) -> None:
    def flight(inner: str) -> tuple[FlightLog, np.ndarray]:
        cfg = SimulationConfig(inner_loop=inner, faults=FaultsConfig(rotor=3, rotor_time_s=9.0))
        sim = Simulator(FRIENDS_HEXACOPTER, None, None, cfg)
        sim.run_phase("takeoff", Takeoff(height_m=4.0))
        sim.run_phase("hold", Offboard(PositionOffboard(FRIENDS_HEXACOPTER, [0.0, 0.0, 4.0]), duration_s=6.0))
        return sim.finish(), sim.state

    log, x = flight(route)
    ref, x_ref = flight("python")
    assert log.events == ref.events
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-9)
    detected = _events(log, "fault_detected")
    assert detected and detected[0]["detail"].startswith("rotor 3:")
    assert 9.0 < detected[0]["t"] <= 9.3
    assert any("reallocated without rotor 3" in e["detail"] for e in _events(log, "decision"))


def test_hexacopter_rotor_out_is_detected_and_lands_clear_of_the_terrain(short) -> None:
    log = _fly(short, {"rotor": 1, "rotor_time_s": FAULT_T})
    t_fault = _follow_start(log) + FAULT_T
    (onset,) = [e for e in _events(log, "fault") if "rotor 1 fails" in e["detail"]]
    assert onset["t"] == pytest.approx(t_fault, abs=0.01)
    detected = _events(log, "fault_detected")[0]
    assert detected["detail"].startswith("rotor 1:")
    assert 0.0 < detected["t"] - t_fault <= 0.3  # docs/faults.md: within 0.3 s
    decisions = [e["detail"] for e in _events(log, "decision")]
    assert any("reallocated without rotor 1" in d for d in decisions)
    assert any(d.startswith("rotor 1 failed: end the mission; climb") for d in decisions)
    assert _min_height_before_landing(log) > 1.5
    assert _landed(log)
    # after the detection the autopilot's own modes fly (hold, land), not the tracker (docs/faults.md)
    after = np.asarray(log.data["t"]) > detected["t"] + 0.05
    assert "offboard" not in set(np.asarray(log.mode)[after])
    row = _row(short, log)
    assert row["outcome"] == "landed" and not row["collision"]
    assert row["fault_detected"] and row["fault_time_s"] == pytest.approx(t_fault, abs=0.01)
    assert row["time_to_detect_s"] == pytest.approx(detected["t"] - onset["t"])
    assert 0.0 < row["time_to_detect_s"] <= 0.3
    assert row["min_height_after_fault_m"] > 1.5
    assert row["qp_failures"] == 0 and row["ekf_reinits"] is not None


def test_quadrotor_rotor_out_is_detected_and_reported(short) -> None:
    log = _fly(short, {"rotor": 1, "rotor_time_s": FAULT_T}, vehicle=X500_QUAD.name)
    t_fault = _follow_start(log) + FAULT_T
    detected = _events(log, "fault_detected")[0]
    assert detected["detail"].startswith("rotor 1:")
    assert 0.0 < detected["t"] - t_fault <= 0.3
    assert any("cannot hold attitude" in e["detail"] for e in _events(log, "decision"))
    # counted honestly: without a rotor the quadrotor does not hold attitude and comes down
    assert log.exit_status in (ExitStatus.CRASHED, ExitStatus.UNSTABLE)
    row = _row(short, log)
    assert row["outcome"] == "crashed" and row["fault_detected"]
    assert 0.0 < row["time_to_detect_s"] <= 0.3


def test_gps_jump_is_rejected_by_the_ekf_and_switches_to_hold(short) -> None:
    log = _fly(short, {"gps_jump_m": 6.0, "gps_jump_heading_deg": 90.0, "gps_jump_time_s": FAULT_T})
    t_fault = _follow_start(log) + FAULT_T
    detected = _events(log, "fault_detected")
    assert detected[0]["detail"] == "position estimate jumped 6.0 m"
    assert detected[0]["t"] - t_fault <= 0.03
    assert any(
        e["kind"] == "mode" and e["detail"].startswith("hold: position estimate jumped") for e in log.events
    )
    assert len(detected) == 2  # the jump and its end
    (ekf,) = _events(log, "ekf")
    rejected = int(ekf["detail"].split("gate ")[1].split(",")[0])
    reinit = int(ekf["detail"].rsplit(" ", 1)[1])
    assert rejected > 0
    # a jump outlasting the gate's patience re-initializes position, velocity and attitude from the
    # measurement, once at the jump and once at its end; the force estimate is kept (below)
    assert reinit <= 2
    # the force estimate is kept across the jump (no reset to zero)
    d = log.data
    before = np.searchsorted(d["t"], t_fault - 0.05)
    after = np.searchsorted(d["t"], t_fault + 1.0)
    f0, f1 = (
        np.hypot(d["fx_est"][before], d["fy_est"][before]),
        np.hypot(d["fx_est"][after], d["fy_est"][after]),
    )
    assert f0 > 1.0 and abs(f1 - f0) < 0.5 * f0
    # the vehicle held physically still while the estimate jumped
    k = (d["t"] > t_fault + 0.5) & (d["t"] < t_fault + 4.5)
    assert np.ptp(d["y"][k]) < 1.0
    assert _min_height_before_landing(log) > 1.5
    assert _landed(log)
    # the campaign's row counts the same as the ekf event
    row = _row(short, log)
    assert row["outcome"] == "landed" and row["time_to_detect_s"] <= 0.03
    assert (row["ekf_rejections"], row["ekf_reinits"]) == (rejected, reinit)
    assert row["min_height_after_fault_m"] > 1.5


def test_estimate_delay_spike_is_flown_through(short) -> None:
    log = _fly(short, {"delay_spike_s": 0.15, "delay_time_s": FAULT_T, "delay_duration_s": 1.0})
    faults = [e["detail"] for e in _events(log, "fault")]
    assert faults[0].startswith("estimate delay spike") and faults[1] == "estimate delay spike ends"
    assert not _events(log, "fault_detected")
    assert _min_height_before_landing(log) > 1.5
    assert log.exit_status is ExitStatus.COMPLETE and "land" in [p.name for p in log.phases]  # continued
    row = _row(short, log)
    assert row["outcome"] == "continued" and not row["fault_detected"] and row["time_to_detect_s"] is None
    assert row["min_height_after_fault_m"] > 1.5


def test_gust_beyond_authority_holds_and_lands_without_sliding_into_the_slope(short, tmp_path) -> None:
    log = _fly(short, {"gust_mps": 25.0, "gust_time_s": FAULT_T, "gust_duration_s": 6.0})
    t_fault = _follow_start(log) + FAULT_T
    detected = _events(log, "fault_detected")
    assert detected and detected[0]["detail"].startswith("wind beyond authority")
    assert detected[0]["t"] - t_fault <= 5.0
    assert any(
        d["detail"].startswith("wind beyond authority: end the mission; climb")
        for d in _events(log, "decision")
    )
    assert _min_height_before_landing(log) > 1.5
    assert _landed(log)
    # the decisions are in flight.json and on the report's first screen
    write_plan(short[2], tmp_path)
    log.write(tmp_path)
    saved = json.loads((tmp_path / "flight.json").read_text())
    assert [e for e in saved["events"] if e["kind"] == "decision"]
    page = build_report(tmp_path).read_text()
    first = page.split('id="summary-tables"')[0]
    assert 'id="fault-events"' in first and "wind beyond authority: end the mission" in first


def test_campaign_fault_factors_reach_simulation_faults() -> None:
    base = demo_mission(short=True).model_dump(mode="json")
    base.pop("source")
    values = {
        "fault_rotor": 4.7,
        "fault_rotor_time_s": 12.5,
        "fault_gps_jump_m": 3.0,
        "fault_gps_jump_time_s": 2.0,
    }
    m = mission_from_dict(apply_factors(base, values, seed=5))
    f = m.simulation.faults
    assert (f.rotor, f.rotor_time_s, f.gps_jump_m, f.gps_jump_time_s) == (4, 12.5, 3.0, 2.0)
    assert f.delay_time_s is None and f.gust_time_s is None
