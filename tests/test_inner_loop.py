"""The compiled inner loop flies the same flights as the Python reference route.

Both routes perform the same floating-point operations in the same order (the
compiled route's CasADi expressions follow the Python code operation by
operation; the C code is built without fused multiply-add), so the flights
agree to the last bit in practice. The tolerance below, 1e-9 in every logged
state column, leaves room only for a libm that rounds a transcendental
function differently in C than Python's ``math`` does; any difference in the
laws themselves (a missed clamp, a wrong sub-step order, a skipped estimate)
shows up as millimetres to metres.
"""

from __future__ import annotations

import numpy as np
import pytest

from terrainflight.config import SimulationConfig, SyntheticTerrain, WindConfig
from terrainflight.sim.autopilot import Autopilot, Mode, OffboardSetpoint, StateEstimate
from terrainflight.sim.inner_loop import CompiledInnerLoop
from terrainflight.sim.log import ExitStatus, FlightLog
from terrainflight.sim.simulator import Hold, Land, Offboard, Plant, PositionOffboard, Simulator, Takeoff
from terrainflight.sim.wind import Wind
from terrainflight.terrain.model import Terrain
from terrainflight.terrain.surface import Surface
from terrainflight.terrain.synthetic import synthetic_grid
from terrainflight.vehicles.dynamics import hover_state, multirotor_state
from terrainflight.vehicles.params import FRIENDS_HEXACOPTER

P = FRIENDS_HEXACOPTER
TOL = 1e-9
"""Agreement of the two routes in every state column of the log [m, m/s, rad, rad/s]."""
STATE_COLUMNS = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "p_rate", "q_rate", "r_rate")


def _terrain() -> Terrain:
    grid = synthetic_grid(SyntheticTerrain(kind="hills", size_m=(80.0, 80.0), resolution_m=1.0, base_m=100.0))
    surface = Surface(grid)
    return Terrain(grid, surface, surface, source="synthetic:hills")


def _fly(
    route: str, terrain: Terrain | None, push: bool = False, control_rate_hz: float = 50.0, **cfg: object
) -> tuple[FlightLog, Simulator]:
    """Take off, a 2 m step and a turn on the PID offboard controller, hold, land."""
    sim_cfg = SimulationConfig(max_duration_s=60.0, seed=4, inner_loop=route, **cfg)
    wind = Wind.from_config(
        WindConfig(mean_mps=(2.0, 1.0, 0.0), turbulence="light", seed=3),
        1.0 / sim_cfg.plant_rate_hz,
        sim_cfg.duration_limit_s(),
    )
    extra = (lambda t: np.array([0.5 * np.sin(t), 0.0, -1.0])) if push else None
    sim = Simulator(
        P, terrain, wind, sim_cfg, control_rate_hz=control_rate_hz, start_xy=(10.0, 10.0), extra_force=extra
    )
    sim.run_phase("takeoff", Takeoff(3.0))
    start = sim.estimate.p.copy()
    t0 = sim.t

    def ref(t: float) -> tuple[np.ndarray, np.ndarray, float]:
        return start + np.array([2.0, -1.0, 0.5]), np.zeros(3), 0.4 if t - t0 > 2.0 else 0.0

    sim.run_phase("step", Offboard(PositionOffboard(P, ref), duration_s=6.0))
    sim.run_phase("hold", Hold(2.0))
    sim.run_phase("land", Land())
    return sim.finish(), sim


def _assert_same(a: FlightLog, b: FlightLog) -> None:
    assert a.exit_status is b.exit_status
    assert [(p.name, p.status, p.end) for p in a.phases] == [(p.name, p.status, p.end) for p in b.phases]
    assert a.mode == b.mode
    assert len(a["t"]) == len(b["t"])
    more = (
        "x_est",
        "z_est",
        "roll_est",
        "thrust_cmd",
        "roll_cmd",
        "fx_true",
        "fz_true",
        "rotor_min",
        "rotor_max",
    )
    for col in (*STATE_COLUMNS, *more):
        np.testing.assert_allclose(a[col], b[col], rtol=0, atol=TOL, err_msg=col)


@pytest.fixture(scope="module")
def hills() -> Terrain:
    return _terrain()


def test_compiled_route_is_taken_and_reported(hills: Terrain) -> None:
    log, sim = _fly("compiled", hills)
    assert sim.inner_loop in ("compiled", "interpreted")
    assert log.meta["inner_loop"] == sim.inner_loop
    assert log.exit_status is ExitStatus.COMPLETE
    assert log.meta["plant_autopilot_time_s"] > 0


def test_takeoff_step_hold_land_in_turbulence_is_the_same_flight(hills: Terrain) -> None:
    compiled, _ = _fly("compiled", hills)
    python, sim = _fly("python", hills)
    assert sim.inner_loop == "python"
    assert python.exit_status is ExitStatus.COMPLETE
    _assert_same(compiled, python)


def test_estimate_delay_bias_gyro_noise_and_a_push_are_the_same_flight(hills: Terrain) -> None:
    errors = {
        "estimate_delay_s": 0.02,
        "position_bias_m": (0.1, 0.0, -0.05),
        "attitude_bias_rad": (0.01, -0.01, 0.02),
        "gyro_noise_rps": 0.01,
    }
    _assert_same(_fly("compiled", hills, True, **errors)[0], _fly("python", hills, True, **errors)[0])
    delayed = {"estimate_delay_s": 0.0125, "position_bias_m": (0.1, 0.0, -0.05)}  # no gyro noise: long calls
    _assert_same(_fly("compiled", hills, **delayed)[0], _fly("python", hills, **delayed)[0])


def test_a_control_rate_that_is_no_multiple_of_the_estimate_rate_is_the_same_flight(hills: Terrain) -> None:
    """40 Hz control on 100 Hz estimates: a control step falls between estimate steps and reads
    the estimate made two plant steps before it, which the compiled route skipped inside its call."""
    compiled, _ = _fly("compiled", hills, control_rate_hz=40.0)
    python, _ = _fly("python", hills, control_rate_hz=40.0)
    assert np.allclose(np.diff(python["t"][:5]), 0.025)
    _assert_same(compiled, python)


def test_a_crash_and_an_offboard_timeout_are_the_same_flight() -> None:
    def flights(route: str) -> FlightLog:
        cfg = SimulationConfig(max_duration_s=30.0, seed=1, inner_loop=route)
        x0 = hover_state(multirotor_state(6), np.array([0.0, 0.0, 6.0]), 0.0, P)
        sim = Simulator(P, _terrain_flat(), None, cfg, start_state=x0)
        pid = PositionOffboard(P, (0.0, 0.0, 6.0))

        def flaky(t: float, est: StateEstimate) -> OffboardSetpoint | None:
            return pid(t, est) if t < 1.0 else None  # then the timeout switches to hold

        def cut(t: float, est: StateEstimate) -> OffboardSetpoint:
            return OffboardSetpoint(roll=0.0, pitch=0.0, yaw=0.0, thrust_mps2=0.0)  # falls

        sim.run_phase("a", Offboard(flaky, duration_s=3.0))
        sim.run_phase("b", Offboard(cut, duration_s=10.0))
        return sim.finish()

    compiled, python = flights("compiled"), flights("python")
    assert python.exit_status is ExitStatus.CRASHED
    assert any(e["kind"] == "mode" and "timeout" in e["detail"] for e in python.events)
    assert compiled.events == python.events
    _assert_same(compiled, python)


def _terrain_flat() -> Terrain:
    grid = synthetic_grid(SyntheticTerrain(kind="flat", size_m=(40.0, 40.0), resolution_m=1.0, base_m=0.0))
    surface = Surface(grid)
    return Terrain(grid, surface, surface, source="synthetic:flat")


@pytest.mark.parametrize("jit", [False, True])
def test_one_call_equals_the_autopilot_and_plant_step_by_step(jit: bool) -> None:
    dt = 1.0 / 400.0
    x0 = hover_state(multirotor_state(6), np.zeros(3), 0.3, P)
    x0[10:13] = [0.4, -0.3, 0.2]
    aps = [Autopilot(P), Autopilot(P)]
    for ap in aps:
        ap.mode = Mode.OFFBOARD
        ap.q_sp = (0.6, 0.6, -0.4, 0.3444)
        ap.thrust_sp = (
            110.0  # near full thrust: saturates the mixer: the desaturation and the frozen integrator run
        )
    plant = Plant(P, dt)
    loop = CompiledInnerLoop(aps[0], plant.step_function, dt, 8, ("test-step",), jit=jit)
    rng = np.random.default_rng(0)
    loop.inp[:] = 0.0
    loop.inp[:, 0:3] = 3.0 * rng.standard_normal((8, 3))
    loop.inp[:, 6:9] = 0.01 * rng.standard_normal((8, 3))
    loop.run(x0, 8, np.array([1.0, 0.0, 0.0, 0.0]))
    loop.store(7)
    plant.x[:] = x0
    saturated = False
    for j in range(8):
        plant.u[:] = aps[1].rotor_commands(plant.x[6:10], plant.x[10:13] + loop.inp[j, 6:9], dt)
        plant.p[:] = loop.inp[j, 0:6]
        plant.step()
        np.testing.assert_allclose(loop.X[j], plant.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(loop.U[j], plant.u, rtol=0, atol=1e-9)
        mix = aps[1].last_mix
        assert mix is not None
        saturated |= mix.thrust_shifted or mix.rp_scale < 1.0 or mix.yaw_scale < 1.0
    assert saturated
    assert aps[0].last_mix is not None and aps[1].last_mix is not None
    assert aps[0].last_mix.rp_scale == pytest.approx(aps[1].last_mix.rp_scale, abs=1e-12)
    assert aps[0].last_mix.yaw_scale == pytest.approx(aps[1].last_mix.yaw_scale, abs=1e-12)
    np.testing.assert_allclose(aps[0]._rate_int, aps[1]._rate_int, rtol=0, atol=1e-12)
    np.testing.assert_allclose(aps[0]._dw_filt, aps[1]._dw_filt, rtol=0, atol=1e-9)
