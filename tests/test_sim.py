"""Closed-loop simulation: hover, take-off, landing, offboard loss, collision, estimate, log files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from terrainflight.config import SimulationConfig, SyntheticTerrain, WindConfig
from terrainflight.io.flight_files import read_flight_log
from terrainflight.sim.autopilot import Mode, OffboardSetpoint, StateEstimate
from terrainflight.sim.log import LOG_COLUMNS, ExitStatus, FlightLog, LogInfo
from terrainflight.sim.simulator import (
    AttitudeCommand,
    Hold,
    Idle,
    Land,
    Offboard,
    PositionOffboard,
    Simulator,
    Takeoff,
)
from terrainflight.sim.wind import Wind
from terrainflight.terrain.model import Terrain
from terrainflight.terrain.surface import Surface
from terrainflight.terrain.synthetic import synthetic_grid
from terrainflight.vehicles.dynamics import hover_state, multirotor_state, rotation_matrix
from terrainflight.vehicles.params import FRIENDS_HEXACOPTER, GRAVITY

P = FRIENDS_HEXACOPTER
STILL = SimulationConfig()  # default estimate noise (5 mm, 1 cm/s, 2 mrad)
EXACT = SimulationConfig(position_noise_m=0.0, velocity_noise_mps=0.0, attitude_noise_rad=0.0)


def make_terrain(**spec: object) -> Terrain:
    grid = synthetic_grid(SyntheticTerrain(**spec))
    surface = Surface(grid)
    return Terrain(grid, surface, surface, source=f"synthetic:{spec['kind']}")


@pytest.fixture(scope="module")
def flat() -> Terrain:
    return make_terrain(kind="flat", size_m=(60.0, 60.0), resolution_m=1.0, base_m=120.0)


def airborne(position: tuple[float, float, float]) -> np.ndarray:
    return hover_state(multirotor_state(6), np.array(position), 0.0, P)


def deviation(
    log: FlightLog, target: tuple[float, float, float], rows: np.ndarray | None = None
) -> np.ndarray:
    d = np.column_stack([log["x"] - target[0], log["y"] - target[1], log["z"] - target[2]])
    err = np.linalg.norm(d, axis=1)
    return err if rows is None else err[rows]


# --------------------------------------------------------------------------- #
# hover
# --------------------------------------------------------------------------- #
def test_position_hold_hovers_within_a_centimetre(flat: Terrain) -> None:
    target = (2.0, -1.0, 125.0)
    sim = Simulator(P, flat, None, STILL, start_state=airborne(target))
    sim.run_phase("hold", Hold(20.0))
    log = sim.finish()
    assert log.exit_status is ExitStatus.COMPLETE
    assert np.max(deviation(log, target)) < 0.01
    assert np.all(log["airborne"] == 1.0)


def test_offboard_position_controller_hovers_within_a_centimetre() -> None:
    target = (0.0, 0.0, 50.0)
    sim = Simulator(P, None, None, STILL, start_state=airborne(target))
    sim.run_phase("hover", Offboard(PositionOffboard(P, target), duration_s=20.0))
    log = sim.finish()
    assert np.max(deviation(log, target)) < 0.01
    assert len(log) > 0 and all(m == "offboard" for m in log.mode)
    # the reference the controller reports is logged
    np.testing.assert_allclose(log["z_ref"], 50.0)
    assert log.summarize().tracking.max_m < 0.01


# --------------------------------------------------------------------------- #
# ground, take-off, landing
# --------------------------------------------------------------------------- #
def test_vehicle_rests_on_the_ground_before_take_off(flat: Terrain) -> None:
    sim = Simulator(P, flat, None, STILL, start_xy=(3.0, 4.0))
    sim.run_phase("wait", Idle(2.0))
    log = sim.finish()
    assert log.exit_status is ExitStatus.COMPLETE
    np.testing.assert_allclose(log["z"], 120.0, atol=1e-9)
    assert np.all(log["airborne"] == 0.0) and np.all(log["rotor_max"] == 0.0)


def test_take_off_climbs_to_the_height_above_terrain(flat: Terrain) -> None:
    sim = Simulator(P, flat, None, STILL, start_xy=(3.0, 4.0))
    rec = sim.run_phase("takeoff", Takeoff(3.0))
    assert rec.status == "done"
    assert rec.end < 8.0  # 3 m at 1 m/s plus settling
    sim.run_phase("hold", Hold(3.0))
    log = sim.finish()
    hold = log.rows_in(["hold"])
    assert np.all(np.abs(log["agl"][hold] - 3.0) < 0.05)
    settled = hold & (log["t"] > rec.end + 2.0)
    assert np.all(np.abs(log["agl"][settled] - 3.0) < 0.02)
    # vertical: no horizontal drift while climbing
    assert np.max(np.hypot(log["x"] - 3.0, log["y"] - 4.0)) < 0.05
    # no overshoot worth mentioning
    assert np.max(log["agl"]) < 3.15


def test_land_touches_down_and_disarms(flat: Terrain) -> None:
    sim = Simulator(P, flat, None, STILL, start_state=airborne((5.0, 5.0, 126.0)))
    rec = sim.run_phase("land", Land(xy=(6.0, 5.0)))
    assert rec.status == "done", rec.reason
    sim.run_phase("after", Idle(1.0))
    log = sim.finish()
    assert log.exit_status is ExitStatus.COMPLETE
    assert sim.autopilot.mode is Mode.LANDED and not sim.autopilot.armed
    assert log["z"][-1] == pytest.approx(120.0, abs=1e-9)
    assert math.hypot(log["x"][-1] - 6.0, log["y"][-1] - 5.0) < 0.1
    assert log["rotor_max"][-1] < 1.0  # rotors spun down
    # touchdown was slow, and the descent began only over the landing point
    assert np.min(log["vz"]) > -1.1
    descending = log["vz"] < -0.2
    assert np.all(np.hypot(log["x"][descending] - 6.0, log["y"][descending] - 5.0) < 0.35)
    assert any("touchdown" in e["detail"] for e in log.events)


def test_full_cycle_takeoff_offboard_land_is_complete(flat: Terrain) -> None:
    sim = Simulator(P, flat, None, STILL, start_xy=(0.0, 0.0))
    sim.run_phase("takeoff", Takeoff(3.0))
    t0 = sim.t

    def ref(t: float) -> tuple[np.ndarray, np.ndarray, float]:
        s = min(0.5 * (t - t0), 3.0)
        return np.array([s, 0.0, 123.0]), np.array([0.5 if s < 3.0 else 0.0, 0.0, 0.0]), 0.0

    sim.run_phase("track", Offboard(PositionOffboard(P, ref), duration_s=9.0))
    sim.run_phase("land", Land())
    log = sim.finish()
    assert log.exit_status is ExitStatus.COMPLETE
    assert [p.name for p in log.phases] == ["takeoff", "track", "land"]
    assert all(p.status == "done" for p in log.phases)
    assert math.hypot(log["x"][-1] - 3.0, log["y"][-1]) < 0.15


# --------------------------------------------------------------------------- #
# failsafe, collision
# --------------------------------------------------------------------------- #
def test_offboard_loss_switches_to_position_hold() -> None:
    t_loss = 3.0
    target = (0.0, 0.0, 50.0)
    inner = PositionOffboard(P, target)

    def flaky(t: float, est: StateEstimate) -> OffboardSetpoint | None:
        return inner(t, est) if t < t_loss else None

    sim = Simulator(P, None, None, STILL, start_state=airborne(target))
    sim.run_phase("offboard", Offboard(flaky, duration_s=10.0))
    log = sim.finish()
    switch = [e for e in log.events if "timeout" in e["detail"]]
    assert len(switch) == 1
    # the last setpoint came at t_loss - 0.02; PX4-like timeout 0.5 s, checked at the estimate rate
    assert t_loss - 0.02 + 0.5 <= switch[0]["t"] <= t_loss + 0.5 + 0.02
    after = log["t"] > switch[0]["t"]
    assert after.any() and all(log.mode[i] == "hold" for i in np.flatnonzero(after))
    assert np.max(deviation(log, target, after)) < 0.05


def test_flight_into_a_wall_crashes() -> None:
    wall = make_terrain(
        kind="wall", size_m=(60.0, 40.0), resolution_m=0.5, height_m=7.0, width_m=0.9, position_m=10.0
    )
    sim = Simulator(P, wall, None, STILL)
    sim.run_phase("takeoff", Takeoff(3.0))
    t0 = sim.t

    def ref(t: float) -> tuple[np.ndarray, np.ndarray, float]:
        return np.array([min(t - t0, 20.0), 0.0, 3.0]), np.array([1.0, 0.0, 0.0]), 0.0

    rec = sim.run_phase("track", Offboard(PositionOffboard(P, ref), duration_s=30.0))
    log = sim.finish()
    assert log.exit_status is ExitStatus.CRASHED
    assert rec.status == "crashed"
    assert rec.end < 15.0
    crash = next(e for e in log.events if e["kind"] == "crash")
    assert "hit the terrain" in crash["detail"]
    # stopped at the wall, not beyond it
    assert 8.0 < log["x"][-1] < 10.0
    assert log["agl"][-1] < 0.0


def test_falling_onto_the_ground_in_offboard_is_a_crash(flat: Terrain) -> None:
    def cut(t: float, est: StateEstimate) -> OffboardSetpoint:
        return OffboardSetpoint(0.0, 0.0, 0.0, thrust_mps2=2.0)

    sim = Simulator(P, flat, None, STILL, start_state=airborne((0.0, 0.0, 125.0)))
    rec = sim.run_phase("drop", Offboard(cut, duration_s=10.0))
    assert rec.status == "crashed"
    assert sim.finish().exit_status is ExitStatus.CRASHED


def test_phase_time_limit_ends_as_timeout() -> None:
    never = Offboard(PositionOffboard(P, (0.0, 0.0, 50.0)), until=lambda s: False, max_duration_s=1.0)
    sim = Simulator(P, None, None, STILL, start_state=airborne((0.0, 0.0, 50.0)))
    sim.run([("wait", never), ("hold", Hold(1.0))])
    log = sim.finish()
    assert log.exit_status is ExitStatus.TIMEOUT
    assert [p.status for p in log.phases] == ["timeout"]


# --------------------------------------------------------------------------- #
# estimate and wind
# --------------------------------------------------------------------------- #
def test_estimate_carries_bias_and_delay() -> None:
    cfg = EXACT.model_copy(update={"estimate_delay_s": 0.1, "position_bias_m": (0.3, 0.0, -0.2)})
    speed = 1.0
    x0 = airborne((0.0, 0.0, 50.0))
    x0[multirotor_state(6).sl("v")] = [speed, 0.0, 0.0]
    sim = Simulator(P, None, None, cfg, start_state=x0)
    ref = lambda t: (np.array([speed * t, 0.0, 50.0]), np.array([speed, 0.0, 0.0]), 0.0)  # noqa: E731
    sim.run_phase("fly", Offboard(PositionOffboard(P, ref), duration_s=4.0))
    log = sim.finish()
    late = log["t"] > 2.0
    # estimate = true position 0.1 s ago + bias; at 1 m/s that lags 0.1 m in x
    lag = log["x"][late] - (log["x_est"][late] - 0.3)
    np.testing.assert_allclose(lag, speed * 0.1, atol=0.01)
    np.testing.assert_allclose(log["z_est"][late] - log["z"][late], -0.2, atol=0.01)


def test_estimate_noise_has_the_configured_spread() -> None:
    cfg = SimulationConfig(position_noise_m=0.02, velocity_noise_mps=0.05, seed=5)
    sim = Simulator(P, None, None, cfg, start_state=airborne((0.0, 0.0, 50.0)))
    sim.run_phase("hold", Hold(10.0))
    log = sim.finish()
    e = log["x_est"] - log["x"]
    assert np.std(e) == pytest.approx(0.02, rel=0.15)
    assert np.std(log["vz_est"] - log["vz"]) == pytest.approx(0.05, rel=0.15)


def test_true_external_force_is_the_wind_drag() -> None:
    wind = Wind(mean_mps=(4.0, -2.0, 0.0))
    sim = Simulator(P, None, wind, EXACT, start_state=airborne((0.0, 0.0, 50.0)))
    sim.run_phase("hold", Hold(15.0))
    log = sim.finish()
    late = log["t"] > 10.0
    # rotor drag of the wind in the body x-y plane: F = T c_d R diag(1, 1, 0) R^T w, T = m * thrust
    af = P.airframe
    for i in np.flatnonzero(late)[::25]:
        R = rotation_matrix(np.array([log["roll"][i], log["pitch"][i], log["yaw"][i]]))
        T = af.mass_kg * log["thrust_cmd"][i]
        expected = T * af.drag_coefficient * R @ np.diag([1.0, 1.0, 0.0]) @ R.T @ np.array([4.0, -2.0, 0.0])
        f = np.array([log["fx_true"][i], log["fy_true"][i], log["fz_true"][i]])
        np.testing.assert_allclose(f, expected, rtol=0.02, atol=0.01)
    # roughly T c_d |w| horizontally for a near-level hover
    f_xy = np.column_stack([log["fx_true"], log["fy_true"]])[late].mean(axis=0)
    np.testing.assert_allclose(
        f_xy, af.mass_kg * GRAVITY * af.drag_coefficient * np.array([4.0, -2.0]), rtol=0.03
    )
    # the position loop's integrator rejects it
    assert np.max(deviation(log, (0.0, 0.0, 50.0), late)) < 0.03


def test_turbulent_hover_is_seeded_and_reproducible() -> None:
    cfg = WindConfig(mean_mps=(3.0, 0.0, 0.0), turbulence="light", seed=11)
    runs = []
    for _ in range(2):
        sim_cfg = SimulationConfig(max_duration_s=6.0, seed=2)
        wind = Wind.from_config(cfg, 1.0 / sim_cfg.plant_rate_hz, sim_cfg.max_duration_s)
        sim = Simulator(P, None, wind, sim_cfg, start_state=airborne((0.0, 0.0, 50.0)))
        sim.run_phase("hold", Hold(5.0))
        runs.append(sim.finish())
    np.testing.assert_array_equal(runs[0]["x"], runs[1]["x"])
    assert np.std(runs[0]["wind_x"]) > 0.1
    assert runs[0].summarize().wind["turbulence"]["model"].startswith("dryden")


# --------------------------------------------------------------------------- #
# observer, log files, configuration errors
# --------------------------------------------------------------------------- #
def test_observer_runs_in_every_phase_and_fills_the_log(flat: Terrain) -> None:
    seen: list[tuple[float, str]] = []

    def observer(t: float, est: StateEstimate, cmd: AttitudeCommand) -> LogInfo:
        seen.append((t, cmd.mode.value))
        return LogInfo(force_estimate=np.array([1.0, 2.0, 3.0]), extra={"ekf_ok": 1.0})

    ticks: list[float] = []
    sim = Simulator(P, flat, None, STILL, observer=observer, progress=lambda s: ticks.append(s.t))
    sim.run_phase("wait", Idle(0.5))
    sim.run_phase("takeoff", Takeoff(2.0))
    sim.run_phase("hold", Hold(2.0))
    log = sim.finish()
    assert {m for _, m in seen} >= {"idle", "takeoff", "hold"}
    np.testing.assert_allclose(np.diff(ticks), 1.0)  # progress once per simulated second
    assert len(seen) == len(log)
    np.testing.assert_allclose(log["fy_est"], 2.0)
    np.testing.assert_allclose(log["ekf_ok"], 1.0)
    # the hover thrust command is logged in m/s^2
    hold = log["t"] > log.phases[-1].end - 0.5
    assert np.mean(log["thrust_cmd"][hold]) == pytest.approx(GRAVITY, rel=0.03)


def test_flight_files_follow_the_contract(tmp_path, flat: Terrain) -> None:
    def ctrl(t: float, est: StateEstimate) -> OffboardSetpoint:
        sp = inner(t, est)
        return OffboardSetpoint(
            sp.roll,
            sp.pitch,
            sp.yaw,
            thrust_mps2=sp.thrust_mps2,
            reference=sp.reference,
            force_estimate=np.zeros(3),
            solve_time_s=0.002,
            extra={"qp_iter": 3.0},
        )

    inner = PositionOffboard(P, (0.0, 0.0, 123.0))
    sim = Simulator(P, flat, Wind(mean_mps=(2.0, 0.0, 0.0)), STILL)
    sim.run([("takeoff", Takeoff(3.0)), ("track", Offboard(ctrl, duration_s=2.0)), ("land", Land())])
    log = sim.finish()
    js, cs = log.write(tmp_path, desired_agl_m=3.0, tracking_phases=["track"], summary={"mission": "test"})
    data = json.loads(js.read_text())
    for key in ("exit_status", "phases", "tracking", "agl", "mpc", "ekf", "sim", "wind"):
        assert key in data
    assert data["exit_status"] == "complete" and data["mission"] == "test"
    assert data["mpc"]["solve_time_ms"]["p50"] == pytest.approx(2.0)
    assert data["mpc"]["failures"] == 0
    assert data["rotors"]["saturated_fraction"] == 0.0
    assert data["sim"]["real_time_factor"] > 0
    assert data["ekf"]["force_rms_error_n"] == pytest.approx(2 * 2.02 * 9.81 * 0.03, rel=0.1)
    assert {p["name"] for p in data["phases"]} == {"takeoff", "track", "land"}
    header = list(read_flight_log(cs))
    required = (
        "t,phase,x,y,z,vx,vy,vz,roll,pitch,yaw,x_est,y_est,z_est,x_ref,y_ref,z_ref,"
        "thrust_cmd,roll_cmd,pitch_cmd,yaw_cmd,fx_est,fy_est,fz_est,fx_true,fy_true,fz_true,terrain_z,agl"
    ).split(",")
    assert set(required) <= set(header)
    assert "qp_iter" in header
    assert not list(tmp_path.glob(".*tmp"))  # atomic writes leave nothing behind
    back = FlightLog.read(tmp_path)
    assert back.exit_status is ExitStatus.COMPLETE and len(back) == len(log)
    np.testing.assert_allclose(back["x"], log["x"], rtol=1e-5, atol=1e-5)
    assert back.phase == log.phase
    assert len(LOG_COLUMNS) == len({c for c, _, _ in LOG_COLUMNS})


def test_rates_must_divide_the_plant_rate() -> None:
    with pytest.raises(ValueError, match="control_rate_hz"):
        Simulator(P, None, None, STILL, control_rate_hz=30.0)
    with pytest.raises(ValueError, match="estimate_rate_hz"):
        Simulator(P, None, None, SimulationConfig(estimate_rate_hz=150.0))


def test_hand_over_without_setpoint_aborts() -> None:
    sim = Simulator(P, None, None, STILL, start_state=airborne((0.0, 0.0, 50.0)))
    sim.run([("track", Offboard(lambda t, est: None, duration_s=1.0)), ("hold", Hold(1.0))])
    log = sim.finish()
    assert log.exit_status is ExitStatus.ABORTED
    assert "no setpoint" in log.reason


def test_simulator_from_a_mission_file() -> None:
    from terrainflight.config import mission_from_dict

    mission = mission_from_dict(
        {
            "terrain": {"synthetic": {"kind": "flat", "size_m": [40.0, 40.0], "base_m": 10.0}},
            "waypoints": {"crs": "local", "points": [[0.0, 0.0], [10.0, 0.0]]},
            "wind": {"mean_mps": [3.0, 0.0, 0.0], "turbulence": "light", "seed": 2},
            "controller": {"rate_hz": 100.0},
            "simulation": {"max_duration_s": 30.0},
        }
    )
    terrain = make_terrain(kind="flat", size_m=(40.0, 40.0), base_m=10.0)
    sim = Simulator.from_mission(mission, terrain, start_xy=(1.0, 2.0))
    assert sim.control_rate_hz == 100.0
    assert sim.wind.turbulence is not None
    # Dryden scales at the desired height (3 m: clamped to the model's 10 ft)
    assert sim.wind.turbulence.params.length[2] == pytest.approx(3.048)
    np.testing.assert_allclose(sim.state[:3], [1.0, 2.0, 10.0], atol=1e-9)
    log = sim.run([("takeoff", Takeoff(mission.altitude.desired_m)), ("land", Land())])
    assert log.exit_status is ExitStatus.COMPLETE
    assert np.diff(log["t"][:3]) == pytest.approx(0.01)


def test_offboard_loss_in_wind_hands_over_without_a_bump() -> None:
    """Hold starts from the offboard controller's tilt against the wind, so it barely moves."""
    t_loss = 8.0
    target = (0.0, 0.0, 50.0)
    inner = PositionOffboard(P, target)

    def flaky(t: float, est: StateEstimate) -> OffboardSetpoint | None:
        return inner(t, est) if t < t_loss else None

    sim = Simulator(P, None, Wind(mean_mps=(5.0, 2.0, 0.0)), STILL, start_state=airborne(target))
    sim.run_phase("offboard", Offboard(flaky, duration_s=14.0))
    log = sim.finish()
    switch = next(e["t"] for e in log.events if "timeout" in e["detail"])
    i = int(np.searchsorted(log["t"], switch))
    here = (log["x"][i], log["y"][i], log["z"][i])
    after = log["t"] > switch
    # hold keeps the position of the switch (with a zeroed integrator this wind pushed it 0.46 m away)
    assert np.max(deviation(log, here, after)) < 0.03
    assert abs(sim.autopilot.position.integral[0]) > 1.0  # it does carry the wind compensation


def test_log_time_is_strictly_increasing_across_phases(flat: Terrain) -> None:
    sim = Simulator(P, flat, None, STILL)
    log = sim.run([("wait", Idle(0.2)), ("takeoff", Takeoff(1.0)), ("hold", Hold(0.5)), ("land", Land())])
    assert log.exit_status is ExitStatus.COMPLETE
    steps = np.diff(log["t"])
    np.testing.assert_allclose(steps, 1.0 / sim.control_rate_hz, rtol=1e-9)
    assert [p.name for p in log.phases] == ["wait", "takeoff", "hold", "land"]
    # phases tile the flight
    for a, b in zip(log.phases[:-1], log.phases[1:], strict=True):
        assert a.end == b.start


@pytest.mark.slow
def test_terrain_following_over_the_scenario_1_dem(dem_dir) -> None:
    """PID offboard flight along the first segment of scenario 1, 3 m above the clearance surface."""
    from pathlib import Path

    from terrainflight.config import load_mission
    from terrainflight.planning.mission import flight_terrain

    mission = load_mission(Path(__file__).resolve().parents[1] / "examples" / "scenario1_ned.yaml")
    mission = mission.model_copy(update={"wind": WindConfig(mean_mps=(3.0, 0.0, 0.0), turbulence="light")})
    terrain = flight_terrain(mission)
    wp = terrain.waypoints_local
    sim = Simulator.from_mission(mission, terrain)
    sim.run_phase("takeoff", Takeoff(3.0))
    a, b = wp[0], wp[1]
    length = float(np.linalg.norm(b - a))
    u = (b - a) / length
    t0 = sim.t

    def ref(t: float) -> tuple[np.ndarray, np.ndarray, float]:
        s = min(t - t0, length)
        xy = a + u * s
        z = float(terrain.clearance_height(*xy)) + 3.0
        return np.array([xy[0], xy[1], z]), np.r_[u if s < length else 0 * u, 0.0], 0.0

    sim.run_phase("track", Offboard(PositionOffboard(P, ref), duration_s=length + 3.0))
    sim.run_phase("land", Land())
    log = sim.finish()
    assert log.exit_status is ExitStatus.COMPLETE
    summary = log.summarize(desired_agl_m=3.0, agl_phases=["track"], tracking_phases=["track"])
    assert summary.agl.min_m > 2.5  # inside the paper's window
    assert summary.agl.max_m < 3.5
    assert math.hypot(log["x"][-1] - b[0], log["y"][-1] - b[1]) < 0.5


def test_take_off_and_land_on_a_slope() -> None:
    slope = make_terrain(kind="slope", size_m=(60.0, 60.0), resolution_m=1.0, slope_deg=15.0)
    sim = Simulator(P, slope, None, STILL, start_xy=(4.0, 0.0))
    z0 = float(slope.clearance_height(4.0, 0.0))
    log = sim.run([("takeoff", Takeoff(3.0)), ("hold", Hold(2.0)), ("land", Land())])
    assert log.exit_status is ExitStatus.COMPLETE, log.reason
    assert log["z"][-1] == pytest.approx(z0, abs=0.02)
    assert np.max(np.abs(log["agl"][log.rows_in(["hold"])] - 3.0)) < 0.05


def test_extra_force_enters_the_plant_and_the_true_force_log() -> None:
    push = np.array([0.0, 1.0, -2.0])
    sim = Simulator(P, None, None, EXACT, start_state=airborne((0.0, 0.0, 50.0)), extra_force=lambda t: push)
    sim.run_phase("hold", Hold(10.0))
    log = sim.finish()
    late = log["t"] > 4.0
    f = np.column_stack([log["fx_true"], log["fy_true"], log["fz_true"]])[late]
    np.testing.assert_allclose(f, np.tile(push, (f.shape[0], 1)), atol=1e-9)
    # the hold rejects it (slowly: the PI loop's integrator mode is ~3 s): more thrust, back near the spot
    assert np.mean(log["thrust_cmd"][late]) == pytest.approx(GRAVITY + 2.0 / P.airframe.mass_kg, rel=0.02)
    err = deviation(log, (0.0, 0.0, 50.0))
    assert np.max(err[log["t"] > 9.0]) < 0.02
    assert np.max(err[log["t"] > 9.0]) < 0.2 * np.max(err)


def test_observer_sees_the_setpoint_the_controller_just_sent() -> None:
    """Order at a control step: controller, then observer (its command is applied until the next step)."""
    sent: dict[float, float] = {}
    seen: dict[float, float] = {}

    def ctrl(t: float, est: StateEstimate) -> OffboardSetpoint:
        roll = 0.05 * math.sin(3.0 * t)
        sent[t] = roll
        return OffboardSetpoint(roll, 0.0, 0.0, thrust_mps2=GRAVITY)

    def observer(t: float, est: StateEstimate, cmd: AttitudeCommand) -> None:
        seen[t] = float(cmd.eta[0])

    sim = Simulator(P, None, None, STILL, start_state=airborne((0.0, 0.0, 50.0)), observer=observer)
    sim.run_phase("offboard", Offboard(ctrl, duration_s=1.0))
    assert sim.phase == "offboard"
    common = sorted(set(sent) & set(seen))
    assert len(common) >= 49
    np.testing.assert_allclose([seen[t] for t in common], [sent[t] for t in common], atol=1e-12)


def test_non_finite_setpoints_are_rejected_and_end_in_hold() -> None:
    target = (0.0, 0.0, 50.0)
    inner = PositionOffboard(P, target)

    def broken(t: float, est: StateEstimate) -> OffboardSetpoint:
        sp = inner(t, est)
        return sp if t < 2.0 else OffboardSetpoint(math.nan, 0.0, 0.0, thrust_mps2=sp.thrust_mps2)

    sim = Simulator(P, None, None, STILL, start_state=airborne(target))
    sim.run_phase("offboard", Offboard(broken, duration_s=5.0))
    log = sim.finish()
    assert log.exit_status is ExitStatus.COMPLETE
    assert np.all(np.isfinite(log["x"]))
    assert sim.autopilot.mode is Mode.HOLD and sim.autopilot.rejected_setpoints > 100
    assert log.summarize().mpc.failures == sim.autopilot.rejected_setpoints
    assert sum(e["kind"] == "setpoint" for e in log.events) == 1
    assert np.max(deviation(log, target)) < 0.02


def test_take_off_in_strong_wind_and_severe_turbulence_completes_near_its_height() -> None:
    """14 m/s mean wind, severe turbulence: the climb reaches 3 m but never settles within the
    autopilot's 5 cm; the take-off completes once it has stayed within 0.75 m for 3 s."""
    from terrainflight.sim.simulator import TAKEOFF_BAND, TAKEOFF_HOLD_S

    ground = make_terrain(kind="flat", size_m=(200.0, 200.0), resolution_m=2.0, base_m=100.0)
    cfg = SimulationConfig(max_duration_s=40.0, seed=1)
    wind = Wind.from_config(
        WindConfig(mean_mps=(14.0, 0.0, 0.0), turbulence="severe", seed=4),
        1.0 / cfg.plant_rate_hz,
        cfg.max_duration_s,
        3.0,
    )
    sim = Simulator(P, ground, wind, cfg)
    rec = sim.run_phase("takeoff", Takeoff(3.0, max_duration_s=30.0))
    log = sim.finish()
    assert rec.status == "done", rec.reason
    assert "not settled" in rec.reason  # the new criterion ended it, not the 5 cm one
    assert rec.end < 12.0  # 3 m at 1 m/s, then 3 s near the height (it timed out at 60 s before)
    last = log["t"] > rec.end - TAKEOFF_HOLD_S
    assert np.all(np.abs(log["z_est"][last] - 103.0) < TAKEOFF_BAND * 3.0)
    assert np.all(log["agl"][last] > 2.25)


def test_hold_in_wind_gives_the_simulator_s_tilt() -> None:
    """The pre-flight wind check's steady tilt is the one the simulated vehicle takes in that wind."""
    from terrainflight.sim.authority import hold_in_wind

    w = 10.0
    sim = Simulator(P, None, Wind(mean_mps=(w, 0.0, 0.0)), EXACT, start_state=airborne((0.0, 0.0, 50.0)))
    sim.run_phase("hold", Hold(15.0))
    log = sim.finish()
    late = log["t"] > 12.0
    tilt = np.degrees(np.arccos(np.cos(log["roll"][late]) * np.cos(log["pitch"][late])))
    expected = hold_in_wind(P, w)
    assert np.mean(tilt) == pytest.approx(expected.tilt_deg, abs=0.2)
    assert np.mean(log["thrust_cmd"][late]) == pytest.approx(expected.thrust_mps2, rel=0.01)
