"""Closed-loop checks of the RTI NMPC (and the EKF feeding it) on the MPC model as plant.

The plant in these tests is :func:`vehicle.mpc_model` itself, integrated with
RK4 at the 50 Hz control rate, so any tracking error comes from the
controller (and, in the force tests, from the estimator), not from model
mismatch; the 6-DOF plant is the simulator's business.
"""

from __future__ import annotations

import logging
import math
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from terrainflight import vehicles as V
from terrainflight._util.jit import CACHE_ENV
from terrainflight.config import ControllerConfig
from terrainflight.control import ekf as ekf_module
from terrainflight.control import nmpc as nmpc_module
from terrainflight.control.ekf import EKF_MEASUREMENT, DisturbanceEKF
from terrainflight.control.nmpc import NMPC, Command, HoverReference, StepStatus
from terrainflight.control.qp import QP_BACKENDS, QpBackendUnavailable
from terrainflight.control.qp import hpipm as qp_hpipm
from terrainflight.control.qp.riccati import RiccatiFirstQp
from terrainflight.vehicles.dynamics import MPC_MODEL, mpc_model_numbers
from terrainflight.vehicles.mismatch import mismatched_vehicles
from terrainflight.vehicles.params import VehicleParams

P = V.FRIENDS_HEXACOPTER
LIM = P.mpc_limits
TILT = math.radians(LIM.tilt_max_deg)
DT = 0.02  # control period [s], 50 Hz
PLANT = V.rk4_step(V.mpc_model(P), DT, 2)


def _step_plant(x: np.ndarray, cmd: Command, f_true: np.ndarray) -> np.ndarray:
    p = V.MPC_PARAM.pack(f_ext=f_true, yaw_cmd=cmd.yaw_cmd)
    return np.asarray(PLANT(x, cmd.mpc_input(), p), dtype=float).ravel()


@pytest.fixture
def fresh_build() -> Iterator[None]:
    """The NMPC's functions are built afresh in the test (not taken from the process's cache),
    and whatever the test built is forgotten after it."""
    nmpc_module.clear_compiled()
    yield
    nmpc_module.clear_compiled()


def _assert_in_bounds(cmd: Command) -> None:
    assert LIM.thrust_min_mps2 - 1e-9 <= cmd.thrust_mps2 <= LIM.thrust_max_mps2 + 1e-9
    assert abs(cmd.roll_cmd) <= TILT + 1e-9
    assert abs(cmd.pitch_cmd) <= TILT + 1e-9
    assert 0.0 <= cmd.thrust_normalized <= 1.0


@dataclass(frozen=True)
class RolloutReference:
    """A dynamically consistent reference: the planner model driven by smooth inputs.

    Stands in for a planned trajectory (same layouts and ``sample``/``duration``
    interface as the planner's ``Plan``); states come from an RK4 rollout of
    :func:`vehicle.planner_model` on a 10 ms grid and are interpolated linearly.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray

    @classmethod
    def build(cls, duration: float = 16.0, h: float = 0.01) -> RolloutReference:
        f = V.rk4_step(V.planner_model(P), h)
        ts = np.arange(0.0, duration + h / 2, h)
        xs = np.zeros((ts.size, V.PLANNER_STATE.size))
        us = np.zeros((ts.size, V.PLANNER_INPUT.size))
        xs[0] = V.hover_state(V.PLANNER_STATE, [0.0, 0.0, 3.0])
        for i, t in enumerate(ts):
            # speeds stay below ~1.5 m/s per axis, inside the MPC's soft bound of 2 m/s
            roll = 0.045 * math.sin(0.7 * t)
            pitch = 0.05 * math.sin(0.8 * t)
            thrust = V.GRAVITY / (math.cos(roll) * math.cos(pitch)) + 0.4 * math.sin(0.9 * t)
            us[i] = V.PLANNER_INPUT.pack(thrust=thrust, eta_cmd=[roll, pitch, 0.4 * math.sin(0.3 * t)])
            if i + 1 < ts.size:
                xs[i + 1] = np.asarray(f(xs[i], us[i]), dtype=float).ravel()
        return cls(ts, xs, us)

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        tc = min(max(t, 0.0), self.duration)
        k = min(int(tc / (self.t[1] - self.t[0])), self.t.size - 2)
        w = (tc - self.t[k]) / (self.t[k + 1] - self.t[k])
        return (1 - w) * self.x[k] + w * self.x[k + 1], (1 - w) * self.u[k] + w * self.u[k + 1]


@pytest.fixture(scope="module")
def mpc() -> NMPC:
    """One controller for the tests that only need the default settings (reset per test)."""
    return NMPC(P, ControllerConfig())


def test_hover_from_2m_offset_inputs_in_bounds(mpc: NMPC) -> None:
    mpc.reset()
    mpc.set_reference(HoverReference((0.0, 0.0, 3.0), yaw=0.3))
    x = V.MPC_STATE.pack(p=[2.0, 0.0, 3.0], eta=[0.0, 0.0, 0.3])
    errors = []
    for i in range(int(8.0 / DT)):
        cmd = mpc.step(i * DT, x, np.zeros(3))
        assert cmd.status is StepStatus.OK
        _assert_in_bounds(cmd)
        x = _step_plant(x, cmd, np.zeros(3))
        errors.append(np.linalg.norm(x[V.MPC_STATE.sl("p")] - [0.0, 0.0, 3.0]))
        # soft bounds: the speed limit may be touched, not run through
        assert np.all(np.abs(x[V.MPC_STATE.sl("v")][:2]) <= LIM.vxy_max_mps + 0.05)
    assert errors[-1] < 0.005
    assert max(errors[int(5.0 / DT) :]) < 0.02
    assert mpc.stats.qp_failures == 0
    assert mpc.stats.solve_time_ms()["max"] > 0


def test_offset_saturates_inputs_but_stays_feasible(mpc: NMPC) -> None:
    """A 2 m offset in every axis asks for more than the bounds allow; the QP stays feasible."""
    mpc.reset()
    mpc.set_reference(HoverReference((0.0, 0.0, 0.0)))
    x = V.MPC_STATE.pack(p=[2.0, -2.0, 2.0], v=[2.5, 0.0, 0.0])  # above the speed bound
    saturated = False
    for i in range(int(6.0 / DT)):
        cmd = mpc.step(i * DT, x, np.zeros(3))
        assert cmd.status is StepStatus.OK
        _assert_in_bounds(cmd)
        saturated |= abs(cmd.roll_cmd) > TILT - 1e-3 or abs(cmd.pitch_cmd) > TILT - 1e-3
        x = _step_plant(x, cmd, np.zeros(3))
    assert saturated
    assert np.linalg.norm(x[V.MPC_STATE.sl("p")]) < 0.05


def test_tracking_rollout_reference_rms_below_2cm(mpc: NMPC) -> None:
    """The reference runs one horizon (2 s) past the evaluated window: the rollout does not
    end at rest, so its held end point is not a trajectory to be tracked (a plan's is)."""
    ref = RolloutReference.build(duration=18.0)
    mpc.reset()
    mpc.set_reference(ref)
    xr0, _ = ref.sample(0.0)
    x = np.r_[xr0[V.PLANNER_STATE.sl("p")], xr0[V.PLANNER_STATE.sl("v")], xr0[V.PLANNER_STATE.sl("eta")]]
    err = []
    t = 0.0
    while t < ref.duration - mpc.N * mpc.dt:
        cmd = mpc.step(t, x, np.zeros(3))
        _assert_in_bounds(cmd)
        x = _step_plant(x, cmd, np.zeros(3))
        t += DT
        xr, _ = ref.sample(t)
        err.append(np.linalg.norm(x[V.MPC_STATE.sl("p")] - xr[V.PLANNER_STATE.sl("p")]))
    assert np.max(np.abs(ref.x[:, V.PLANNER_STATE.sl("v")])) < 0.9 * LIM.vxy_max_mps
    err = np.asarray(err)
    rms = float(np.sqrt(np.mean(err**2)))
    travelled = np.linalg.norm(ref.x[-1, :3] - ref.x[0, :3])
    assert travelled > 5.0  # the reference really moves
    assert rms < 0.02, f"tracking RMS {rms:.4f} m"
    assert mpc.stats.qp_failures == 0


def _hover_with_force(use_ff: bool, duration: float = 10.0, seed: int = 3):
    """Hover at the origin under a constant 3 N side force; EKF in the loop."""
    cfg = ControllerConfig()
    ctrl = NMPC(P, cfg, HoverReference((0.0, 0.0, 0.0)))
    ekf = DisturbanceEKF(P, cfg.ekf)
    rng = np.random.default_rng(seed)
    f_true = np.array([0.0, 3.0, 0.0])
    x = V.MPC_STATE.pack()
    noise = np.r_[[0.005] * 3, [0.01] * 3, [0.002] * 3]
    ekf.reset(measurement=x)
    u_prev = None
    f_hist, p_hist = [], []
    for i in range(int(duration / DT)):
        z = x + rng.normal(0.0, noise)  # MPC_STATE and EKF_MEASUREMENT share p, v, eta
        if u_prev is not None:
            ekf.predict(u_prev, DT)
        ekf.update(z)
        cmd = ctrl.step(i * DT, ekf.x, ekf.f_ext if use_ff else np.zeros(3))
        u_prev = cmd.ekf_input()
        x = _step_plant(x, cmd, f_true)
        f_hist.append(ekf.f_ext)
        p_hist.append(x[V.MPC_STATE.sl("p")].copy())
    return np.asarray(f_hist), np.asarray(p_hist), f_true


def test_force_estimate_and_feed_forward() -> None:
    assert EKF_MEASUREMENT.labels == V.MPC_STATE.labels
    f_ff, p_ff, f_true = _hover_with_force(use_ff=True)
    t = np.arange(len(f_ff)) * DT + DT
    rel = np.linalg.norm(f_ff - f_true, axis=1) / np.linalg.norm(f_true)
    outside = t[rel > 0.10]
    t_conv = float(outside[-1]) if outside.size else 0.0
    assert t_conv < 3.0, f"force estimate leaves the 10 % band until t = {t_conv:.2f} s"
    steady = slice(int(6.0 / DT), None)
    err_ff = float(np.max(np.linalg.norm(p_ff[steady], axis=1)))
    assert err_ff < 0.02

    _, p_no, _ = _hover_with_force(use_ff=False)
    err_no = float(np.mean(np.linalg.norm(p_no[steady], axis=1)))
    assert err_no > 0.05
    assert err_no > 5 * err_ff


def test_nan_force_falls_back_then_recovers(mpc: NMPC, caplog: pytest.LogCaptureFixture) -> None:
    mpc.reset()
    mpc.set_reference(HoverReference((0.0, 0.0, 0.0)))
    x = V.MPC_STATE.pack(p=[0.5, 0.0, 0.0])
    statuses = []
    with caplog.at_level(logging.WARNING, logger="terrainflight.control.nmpc"):
        for i in range(int(5.0 / DT)):
            f = np.full(3, np.nan) if 20 <= i < 23 else np.zeros(3)
            cmd = mpc.step(i * DT, x, f)
            statuses.append(cmd.status)
            _assert_in_bounds(cmd)
            x = _step_plant(x, cmd, np.zeros(3))
    assert statuses[20:23] == [StepStatus.FALLBACK] * 3
    assert all(s is StepStatus.OK for s in statuses[23:])
    assert mpc.stats.fallbacks == 3 and mpc.stats.reinits == 0
    assert sum("fallback" in r.getMessage() for r in caplog.records) == 3
    assert np.linalg.norm(x[V.MPC_STATE.sl("p")]) < 0.01


def test_forced_qp_failure_reinitializes_and_run_continues(caplog: pytest.LogCaptureFixture) -> None:
    """One IPM iteration cannot converge: every QP fails, the fallback chain keeps the loop alive."""
    cfg = ControllerConfig(qp_max_iter=1, max_consecutive_failures=4)
    # HPIPM on every step (the Riccati recursion would solve these QPs exactly, without iterations)
    ctrl = NMPC(P, cfg, HoverReference((0.0, 0.0, 1.0)), qp_backend="hpipm")
    x = V.hover_state(V.MPC_STATE, [0.2, 0.0, 1.0])
    statuses = []
    with caplog.at_level(logging.WARNING, logger="terrainflight.control.nmpc"):
        for i in range(40):
            cmd = ctrl.step(i * DT, x, np.zeros(3))
            statuses.append(cmd.status)
            _assert_in_bounds(cmd)
            assert np.all(np.isfinite(cmd.mpc_input()))
            x = _step_plant(x, cmd, np.zeros(3))
    assert StepStatus.OK not in statuses
    assert statuses[:4] == [StepStatus.FALLBACK] * 3 + [StepStatus.HOVER]
    hover = [c for c, s in enumerate(statuses) if s is StepStatus.HOVER]
    assert len(hover) == 10 and ctrl.stats.reinits == 10
    assert ctrl.stats.fallbacks == 30 and ctrl.stats.qp_failures == 40
    assert len([r for r in caplog.records if r.name == "terrainflight.control.nmpc"]) == 40
    assert np.all(np.isfinite(x))


def test_nan_state_estimate_is_a_failure_not_a_crash(mpc: NMPC) -> None:
    mpc.reset()
    mpc.set_reference(HoverReference((0.0, 0.0, 0.0)))
    x = V.MPC_STATE.pack()
    mpc.step(0.0, x, np.zeros(3))
    cmd = mpc.step(DT, np.full(9, np.nan), np.zeros(3))
    assert cmd.status is StepStatus.FALLBACK
    assert np.all(np.isfinite(cmd.mpc_input()))
    assert mpc.step(2 * DT, x, np.zeros(3)).status is StepStatus.OK


def test_yaw_wraps_across_pi(mpc: NMPC) -> None:
    """State at yaw -pi+0.1, reference at pi-0.1: a 0.2 rad turn, not a full circle."""
    mpc.reset()
    mpc.set_reference(HoverReference((0.0, 0.0, 0.0), yaw=math.pi - 0.1))
    x = V.MPC_STATE.pack(eta=[0.0, 0.0, -math.pi + 0.1])
    cmd = mpc.step(0.0, x, np.zeros(3))
    assert cmd.status is StepStatus.OK
    assert abs(cmd.yaw_cmd - (math.pi - 0.1)) < 1e-9
    yaw_pred = mpc.predicted_states()[:, V.MPC_STATE.idx("yaw")]
    assert np.all(np.abs(yaw_pred - (-math.pi + 0.1)) < 0.25)
    assert abs(cmd.roll_cmd) < 1e-3 and abs(cmd.pitch_cmd) < 1e-3


def test_hover_thrust_mapping(mpc: NMPC) -> None:
    # the default hover thrust is the airframe's: weight over maximum thrust
    assert mpc.config.hover_thrust is None
    assert mpc.normalized_thrust(V.GRAVITY) == pytest.approx(
        mpc.params.airframe.mass_kg
        * V.GRAVITY
        / (6 * mpc.params.airframe.thrust_constant * mpc.params.airframe.rotor_speed_max**2)
    )
    assert mpc.normalized_thrust(0.0) == 0.0
    assert mpc.normalized_thrust(1e3) == 1.0


def test_input_and_state_layouts_of_prediction(mpc: NMPC) -> None:
    mpc.reset()
    mpc.set_reference(HoverReference((1.0, 0.0, 0.0)))
    x = V.MPC_STATE.pack()
    for i in range(10):  # a few real-time iterations close the shooting gaps of the first guess
        cmd = mpc.step(i * DT, x, np.zeros(3))
        x = _step_plant(x, cmd, np.zeros(3))
    mpc.step(10 * DT, x, np.zeros(3))
    X, U = mpc.predicted_states(), mpc.predicted_inputs()
    assert X.shape == (mpc.N + 1, V.MPC_STATE.size) and U.shape == (mpc.N, V.MPC_INPUT.size)
    np.testing.assert_allclose(X[0], x, atol=1e-6)
    # the prediction obeys the linearized dynamics it came from: RK4 of the model, up to RTI error
    F = V.rk4_step(V.mpc_model(P), mpc.dt)
    gap = max(
        np.linalg.norm(np.asarray(F(X[k], U[k], V.MPC_PARAM.pack()), dtype=float).ravel() - X[k + 1])
        for k in range(mpc.N)
    )
    assert gap < 0.01
    assert X[-1, 0] > 0.9  # arriving at the goal x = 1 within the horizon


_OTHER_BACKENDS = [name for name in QP_BACKENDS if name != "hpipm"]
"""The QP back-ends compared with HPIPM called directly (the default)."""


def _nmpc_with(backend: str, config: ControllerConfig, ref: HoverReference) -> NMPC:
    """An NMPC on exactly the QP back-end ``backend`` (skipped where it cannot run; the Riccati
    recursion runs only compiled)."""
    if backend == "hpipm-riccati":
        config = config.model_copy(update={"jit": True})
    try:
        ctrl = NMPC(P, config, ref, qp_backend=backend)
    except QpBackendUnavailable as exc:
        pytest.skip(f"QP back-end {backend}: {exc}")
    assert ctrl.qp_backend == backend
    return ctrl


@pytest.mark.parametrize("backend", _OTHER_BACKENDS)
def test_every_qp_backend_agrees_with_direct_hpipm_in_closed_loop(backend: str) -> None:
    """Default settings, 25 steps: the commands of every back-end are the direct HPIPM's."""
    ref = HoverReference((1.0, -0.5, 0.5))
    cmds = {}
    for name in ("hpipm", backend):
        ctrl = _nmpc_with(name, ControllerConfig(), ref)
        x = V.MPC_STATE.pack()
        out = []
        for i in range(25):
            cmd = ctrl.step(i * DT, x, np.array([0.5, 0.0, 0.0]))
            assert cmd.status is StepStatus.OK
            out.append(cmd.mpc_input())
            x = _step_plant(x, cmd, np.zeros(3))
        cmds[name] = np.asarray(out)
    np.testing.assert_allclose(cmds["hpipm"], cmds[backend], atol=2e-3)


def test_terminal_weight_is_symmetric_positive_definite(mpc: NMPC) -> None:
    p = mpc.terminal_weight
    np.testing.assert_allclose(p, p.T, atol=1e-9)
    assert np.linalg.eigvalsh(p).min() > 0
    # Riccati weight exceeds the stage weight on position (cost-to-go of the whole tail)
    assert p[0, 0] > mpc.config.weights.position[0]


def test_tracking_planned_trajectory_rms_below_2cm(mpc: NMPC) -> None:
    """The planner's own Plan (5 deg slope, three waypoints) as the reference."""
    from terrainflight.config import mission_from_dict
    from terrainflight.planning.mission import plan_mission

    mission = mission_from_dict(
        {
            "terrain": {
                "synthetic": {"kind": "slope", "size_m": [120, 120], "resolution_m": 2.0, "slope_deg": 5}
            },
            "waypoints": {"crs": "local", "points": [[-20, -10], [0, 8], [20, 0]]},
            "planner": {"nodes_per_segment": 40},
        }
    )
    plan = plan_mission(mission)
    assert plan.ok, plan.status
    mpc.reset()
    mpc.set_reference(plan)
    xr0, _ = plan.sample(0.0)
    x = np.r_[xr0[V.PLANNER_STATE.sl("p")], xr0[V.PLANNER_STATE.sl("v")], xr0[V.PLANNER_STATE.sl("eta")]]
    err = []
    t = 0.0
    while t < plan.duration:
        cmd = mpc.step(t, x, np.zeros(3))
        _assert_in_bounds(cmd)
        x = _step_plant(x, cmd, np.zeros(3))
        t += DT
        xr, _ = plan.sample(t)
        err.append(np.linalg.norm(x[V.MPC_STATE.sl("p")] - xr[V.PLANNER_STATE.sl("p")]))
    rms = float(np.sqrt(np.mean(np.square(err))))
    assert rms < 0.02, f"tracking RMS {rms:.4f} m"
    assert mpc.stats.qp_failures == 0


def test_jit_and_interpreted_linearization_agree(mpc: NMPC) -> None:
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler: there is no JIT build to compare with the interpreted one")
    assert mpc.jit_active  # with a compiler the fixture's NMPC is compiled: the comparison is real
    # the back-end's whole preparation is one compiled function, the plain one interpreted
    assert qp_hpipm._preparation(mpc._core.structure)[0].class_name() == "External"
    plain = NMPC(P, ControllerConfig(jit=False), HoverReference((1.0, 2.0, 3.0), yaw=0.5))
    assert qp_hpipm._preparation(plain._core.structure)[0].class_name() == "MXFunction"
    mpc.reset()
    mpc.set_reference(HoverReference((1.0, 2.0, 3.0), yaw=0.5))
    x = V.MPC_STATE.pack(v=[0.3, -0.2, 0.1], eta=[0.05, -0.02, 0.4])
    for i in range(3):
        a = mpc.step(i * DT, x, np.array([0.5, -1.0, 0.2]))
        b = plain.step(i * DT, x, np.array([0.5, -1.0, 0.2]))
        np.testing.assert_allclose(a.mpc_input(), b.mpc_input(), atol=1e-8)
        x = _step_plant(x, a, np.zeros(3))
    assert not plain.jit_active


def test_default_reference_is_hover_at_the_first_state() -> None:
    ctrl = NMPC(P, ControllerConfig(jit=False))
    x = V.MPC_STATE.pack(p=[3.0, -1.0, 2.0], eta=[0.0, 0.0, 1.2])
    x0 = x.copy()
    for i in range(int(2.0 / DT)):
        cmd = ctrl.step(i * DT, x, np.zeros(3))
        assert cmd.status is StepStatus.OK
        x = _step_plant(x, cmd, np.zeros(3))
    ref = ctrl.reference
    assert isinstance(ref, HoverReference)
    np.testing.assert_allclose(ref.position, x0[:3])
    assert ref.yaw == pytest.approx(1.2)
    assert np.linalg.norm(x[:3] - x0[:3]) < 0.01


def test_soft_bounds_keep_the_qp_feasible_far_outside_them(mpc: NMPC) -> None:
    """Speeds and tilt well beyond Table 2's limits: the slacks absorb it, every QP solves."""
    mpc.reset()
    mpc.set_reference(HoverReference((0.0, 0.0, 0.0)))
    x = V.MPC_STATE.pack(v=[4.0, -3.5, -4.0], eta=[0.8, -0.7, 0.0])
    for i in range(int(4.0 / DT)):
        cmd = mpc.step(i * DT, x, np.zeros(3))
        assert cmd.status is StepStatus.OK
        _assert_in_bounds(cmd)
        x = _step_plant(x, cmd, np.zeros(3))
    v = x[V.MPC_STATE.sl("v")]
    assert np.all(np.abs(v[:2]) <= LIM.vxy_max_mps) and abs(v[2]) <= LIM.vz_max_mps
    assert np.all(np.abs(x[V.MPC_STATE.sl("eta")][:2]) <= TILT)


def test_px4_quaternion_is_the_same_rotation_in_ned_frd() -> None:
    enu_to_ned = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    flu_to_frd = np.diag([1.0, -1.0, -1.0])
    rng = np.random.default_rng(5)
    for _ in range(20):
        roll, pitch, yaw = rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-math.pi, math.pi)
        cmd = Command(0.0, V.GRAVITY, 0.5, roll, pitch, yaw, StepStatus.OK, 0.0, 0.0, 0)
        q = cmd.quaternion_ned_frd()
        assert np.linalg.norm(q) == pytest.approx(1.0)
        r_enu_flu = V.rotation_matrix(np.array([roll, pitch, yaw]))
        expected = enu_to_ned @ r_enu_flu @ flu_to_frd.T
        np.testing.assert_allclose(V.quat_to_rotation(q), expected, atol=1e-12)


_TIGHT = ControllerConfig(qp_tol=1e-8, qp_max_iter=200, jit=False)
"""Settings for comparing QP backends: every solver converged far below the compared 1e-6."""

_SOFT_ACTIVE = V.MPC_STATE.pack(v=[2.6, -2.4, 0.3], eta=[0.7, -0.65, 0.2])
"""vx, vy above 2 m/s, roll and pitch above 30 deg: several soft bounds active at once."""


def _assert_soft_bounds_active(ctrl: NMPC) -> None:
    X = ctrl.predicted_states()[1:-1]  # nodes with soft bounds
    assert np.any(np.abs(X[:, V.MPC_STATE.idx("vx")]) > LIM.vxy_max_mps + 0.05)
    assert np.any(np.abs(X[:, V.MPC_STATE.idx("vy")]) > LIM.vxy_max_mps + 0.05)
    assert np.any(np.abs(X[:, V.MPC_STATE.idx("roll")]) > TILT + 1e-3)
    assert np.any(np.abs(X[:, V.MPC_STATE.idx("pitch")]) > TILT + 1e-3)


@pytest.mark.parametrize("backend", _OTHER_BACKENDS)
def test_every_qp_backend_solves_the_same_qp_with_soft_bounds_active(backend: str) -> None:
    """Direct HPIPM and every other back-end (qpOASES, casadi-conic HPIPM) on the same prepared
    QP: one solution.

    Several soft bounds are violated at once, where penalizing each row's violation (HPIPM's soft
    bounds) and penalizing one shared slack per group would be different problems.
    """
    ref = HoverReference((0.0, 0.0, 0.0), yaw=0.4)
    direct, other = _nmpc_with("hpipm", _TIGHT, ref), _nmpc_with(backend, _TIGHT, ref)
    for ctrl in (direct, other):
        assert ctrl.step(0.0, _SOFT_ACTIVE, np.array([0.5, -0.3, 0.0])).status is StepStatus.OK
    _assert_soft_bounds_active(direct)
    np.testing.assert_allclose(other.predicted_states(), direct.predicted_states(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(other.predicted_inputs(), direct.predicted_inputs(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("backend", _OTHER_BACKENDS)
@pytest.mark.parametrize("x0", [V.MPC_STATE.pack(v=[0.3, 0.0, -0.2], eta=[0.02, -0.03, 0.1]), _SOFT_ACTIVE])
def test_direct_hpipm_agrees_with_every_qp_backend_in_closed_loop(x0: np.ndarray, backend: str) -> None:
    """The stage-wise QP HPIPM solves directly and the sparse QP of every other back-end: one
    solution at every step of a closed loop, every state and input, soft bounds inactive or active."""
    ref = HoverReference((0.2, -0.1, 0.1), yaw=0.3)
    direct, conic = _nmpc_with("hpipm", _TIGHT, ref), _nmpc_with(backend, _TIGHT, ref)
    x = x0.copy()
    for i in range(30):
        a = direct.step(i * DT, x, np.array([0.5, -0.3, 0.0]))
        b = conic.step(i * DT, x, np.array([0.5, -0.3, 0.0]))
        assert a.status is StepStatus.OK and b.status is StepStatus.OK
        if i == 0 and x0 is _SOFT_ACTIVE:
            _assert_soft_bounds_active(direct)
        np.testing.assert_allclose(direct.predicted_states(), conic.predicted_states(), rtol=0, atol=1e-6)
        np.testing.assert_allclose(direct.predicted_inputs(), conic.predicted_inputs(), rtol=0, atol=1e-6)
        x = _step_plant(x, a, np.zeros(3))


def test_direct_hpipm_solution_obeys_the_prepared_qp(mpc: NMPC) -> None:
    """The QP data HPIPM reads through its pointers is the QP solved: gaps closed, input bounds
    of Table 2 kept and reached, the terminal weight rotated into the terminal heading."""
    yaw_ref = 0.7
    mpc.reset()
    mpc.set_reference(HoverReference((6.0, -4.0, 1.0), yaw=yaw_ref))  # far: the tilt saturates
    x = V.MPC_STATE.pack(v=[0.5, -0.2, 0.1])
    for i in range(5):
        cmd = mpc.step(i * DT, x, np.array([0.3, 0.0, 0.0]))
        x = _step_plant(x, cmd, np.zeros(3))
    mpc.prepare(5 * DT, np.array([0.3, 0.0, 0.0]), float(x[V.MPC_STATE.idx("yaw")]))
    qp = mpc.prepared_qp()
    assert qp is not None
    assert mpc.feedback(x).status is StepStatus.OK
    X, U = mpc.predicted_states(), mpc.predicted_inputs()
    np.testing.assert_allclose(X[0], x, atol=1e-12)
    gaps = [X[k + 1] - (qp["A"][k] @ X[k] + qp["B"][k] @ U[k] + qp["b"][k]) for k in range(mpc.N)]
    assert np.abs(gaps).max() < 1e-6
    # the bounds HPIPM enforced are Table 2's: the tilt commands run into them, not past them
    tilt_cmd = np.abs(U[:, 1:])
    assert tilt_cmd.max() == pytest.approx(TILT, abs=1e-6)
    assert np.all(U[:, 0] >= LIM.thrust_min_mps2 - 1e-6) and np.all(U[:, 0] <= LIM.thrust_max_mps2 + 1e-6)
    # terminal weight: x' P x with the horizontal position and velocity errors taken in the heading frame
    c, s = math.cos(yaw_ref), math.sin(yaw_ref)
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world -> heading
    to_heading = np.zeros((9, 9))
    to_heading[0:3, 0:3] = to_heading[3:6, 3:6] = rot
    to_heading[6:9, 6:9] = np.eye(3)
    p0 = mpc.terminal_weight
    np.testing.assert_allclose(qp["P"], to_heading.T @ p0 @ to_heading, rtol=0, atol=1e-9 * np.abs(p0).max())
    assert np.abs(qp["P"] - p0).max() > 1e-2 * np.abs(p0).max()  # the rotation did something


def test_reference_table_lookups_equal_direct_samples() -> None:
    """A reference with sample_many is sampled once on the control grid; lookups equal samples."""

    @dataclass
    class Vectorized:
        inner: RolloutReference
        calls: int = 0

        @property
        def duration(self) -> float:
            return self.inner.duration

        def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
            return self.inner.sample(t)

        def sample_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            self.calls += 1
            pairs = [self.inner.sample(float(tk)) for tk in np.atleast_1d(t)]
            return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])

    ref = Vectorized(RolloutReference.build(duration=4.0))
    ctrl = NMPC(P, ControllerConfig(jit=False), ref)
    assert ref.calls == 1  # the table is built with the reference, not in the first (timed) step
    node_times = np.arange(ctrl.N + 1) * ctrl.dt
    for t, on_grid in ((0.0, True), (0.02 * 37, True), (3.0, True), (3.9, True), (0.013, False)):
        calls = ref.calls
        xs, us = ctrl.reference_nodes(t)
        assert ref.calls - calls == (0 if on_grid else 1)  # only off-grid times are sampled again
        pairs = [ref.inner.sample(float(tk)) for tk in np.minimum(t + node_times, ref.duration)]
        xs_direct, us_direct = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
        np.testing.assert_allclose(xs, xs_direct, atol=1e-12)
        np.testing.assert_allclose(us, us_direct, atol=1e-12)
    other = Vectorized(RolloutReference.build(duration=2.0))
    ctrl.set_reference(other)
    assert other.calls == 1
    ctrl.step(0.0, np.zeros(V.MPC_STATE.size))
    assert other.calls == 1


def test_absurd_finite_estimate_fails_once_then_recovers(mpc: NMPC) -> None:
    """A finite but absurd estimate (1e300 m) makes one QP fail; its NaN must not outlive it.

    HPIPM writes its (NaN) solution, slacks and multipliers into the arrays it starts the next
    solve from; unless they are cleared every later QP fails too.
    """
    mpc.reset()
    mpc.set_reference(HoverReference((0.0, 0.0, 1.0)))
    x = V.hover_state(V.MPC_STATE, [0.1, 0.0, 1.0])
    statuses = []
    for i in range(30):
        x_est = x.copy()
        if i == 5:
            x_est[V.MPC_STATE.idx("x")] = 1e300
        cmd = mpc.step(i * DT, x_est, np.zeros(3))
        statuses.append(cmd.status)
        _assert_in_bounds(cmd)
        x = _step_plant(x, cmd, np.zeros(3))
    assert statuses[:5] == [StepStatus.OK] * 5
    assert statuses[5] is not StepStatus.OK
    first_ok = next(i for i in range(6, 30) if statuses[i] is StepStatus.OK)
    assert first_ok <= 5 + mpc.config.max_consecutive_failures + 1
    assert all(s is StepStatus.OK for s in statuses[first_ok:])
    # and reset() right after such a failure leaves a controller whose next step solves
    mpc.step(30 * DT, np.r_[1e300, x[1:]], np.zeros(3))
    mpc.reset()
    assert mpc.step(0.0, x, np.zeros(3)).status is StepStatus.OK


def test_reset_forgets_the_dual_warm_start() -> None:
    """After reset() (taken with soft bounds active) the first QP is solved exactly as by a fresh controller."""
    ref = HoverReference((1.0, -0.5, 0.5), yaw=0.2)
    used = NMPC(P, ControllerConfig(jit=False), ref)
    x = V.MPC_STATE.pack(v=[3.5, 0.0, 0.0], eta=[0.3, 0.0, 0.0])  # soft bounds active: slacks > 0
    for i in range(3):
        cmd = used.step(i * DT, x, np.zeros(3))
        assert cmd.status is StepStatus.OK
        x = _step_plant(x, cmd, np.zeros(3))
    assert used.predicted_states()[1, V.MPC_STATE.idx("vx")] > LIM.vxy_max_mps  # the reset comes mid-way
    used.reset()
    fresh = NMPC(P, ControllerConfig(jit=False), ref)
    a, b = used.step(0.0, x, np.zeros(3)), fresh.step(0.0, x, np.zeros(3))
    assert a.status is StepStatus.OK and b.status is StepStatus.OK
    assert a.qp_iterations == b.qp_iterations
    np.testing.assert_allclose(used.predicted_inputs(), fresh.predicted_inputs(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(used.predicted_states(), fresh.predicted_states(), rtol=0, atol=1e-12)


def test_jit_scratch_files_stay_out_of_the_working_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fresh_build: None
) -> None:
    """CasADi's JIT sources and objects go to a private temporary folder, removed once compiled."""
    if shutil.which("gcc") is None:
        pytest.skip("no C compiler (gcc): nothing is JIT-compiled here")
    work, scratch = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    scratch.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    params = P.model_copy(update={"name": "jit-scratch-test"})  # not in the EKF's per-vehicle cache
    ekf = DisturbanceEKF(params)
    ctrl = NMPC(params, ControllerConfig(), HoverReference((0.0, 0.0, 1.0)))
    assert ekf.jit_active and ctrl.jit_active
    assert list(work.iterdir()) == [] and list(scratch.iterdir()) == []
    x = V.hover_state(V.MPC_STATE, [0.0, 0.0, 1.0])
    ekf.reset(measurement=x)
    assert ekf.step(V.EKF_INPUT.pack(thrust=V.GRAVITY), DT, x).accepted  # the loaded code still runs
    assert ctrl.step(0.0, ekf.x, ekf.f_ext).status is StepStatus.OK


def test_hpipm_library_lacking_an_entry_point_falls_back_to_casadi_conic(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """A libhpipm without one of the functions the direct path calls: a warning, not a crash."""
    real = qp_hpipm._load_hpipm()
    if real is None:
        pytest.skip("libhpipm cannot be called directly here")

    class Lacking:
        """The real library with one entry point taken away (as in another HPIPM release)."""

        def __getattr__(self, name: str) -> object:
            if name == "d_ocp_qp_ipm_arg_set_tol_comp":
                raise AttributeError(name)
            return getattr(real, name)

    monkeypatch.setattr(qp_hpipm, "_load_hpipm", Lacking)
    with caplog.at_level(logging.WARNING, logger="terrainflight.control"):
        ctrl = NMPC(P, ControllerConfig(jit=False), HoverReference((0.0, 0.0, 1.0)))
    assert ctrl.qp_backend == "hpipm-casadi"
    warnings = [r.getMessage() for r in caplog.records if r.name.startswith("terrainflight.control")]
    assert len(warnings) == 1 and "\n" not in warnings[0] and "casadi's HPIPM" in warnings[0]
    x = V.hover_state(V.MPC_STATE, [0.3, 0.0, 1.0])
    for i in range(5):
        cmd = ctrl.step(i * DT, x, np.zeros(3))
        assert cmd.status is StepStatus.OK
        x = _step_plant(x, cmd, np.zeros(3))


def test_without_a_callable_hpipm_library_the_default_falls_back_to_casadi_conic(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """No libhpipm to call directly: ``qp_solver = "hpipm"`` runs casadi-conic HPIPM, the very
    back-end asked for by name, and says so in one line; asked for by name, direct HPIPM raises."""
    monkeypatch.setattr(qp_hpipm, "_load_hpipm", lambda: None)
    ref = HoverReference((0.2, -0.1, 0.1), yaw=0.3)
    with caplog.at_level(logging.WARNING, logger="terrainflight.control"):
        ctrl = NMPC(P, _TIGHT, ref)
    assert ctrl.qp_backend == "hpipm-casadi"
    warnings = [r.getMessage() for r in caplog.records if r.name.startswith("terrainflight.control")]
    assert len(warnings) == 1 and "casadi's HPIPM" in warnings[0]
    with pytest.raises(QpBackendUnavailable):
        NMPC(P, _TIGHT, ref, qp_backend="hpipm")
    named = NMPC(P, _TIGHT, ref, qp_backend="hpipm-casadi")
    x = V.MPC_STATE.pack(v=[0.3, 0.0, -0.2])
    a, b = ctrl.step(0.0, x, np.zeros(3)), named.step(0.0, x, np.zeros(3))
    assert a.status is StepStatus.OK and b.status is StepStatus.OK
    np.testing.assert_array_equal(a.mpc_input(), b.mpc_input())


def test_without_a_c_compiler_both_fall_back_with_one_line_warnings(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, fresh_build: None
) -> None:
    """No compiler on PATH: the EKF step and the NMPC linearization run interpreted, each says so in
    one line (not CasADi's multi-line trace), and no scratch file is left behind."""
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.setenv(CACHE_ENV, "")  # and no library compiled before
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    params = P.model_copy(update={"name": "no-compiler-test"})
    # the EKF shares its compiled functions per filter model within a process: start from none
    ekf_module._build_filter_functions.cache_clear()
    with caplog.at_level(logging.WARNING):
        ekf = DisturbanceEKF(params)
        ctrl = NMPC(params, ControllerConfig(), HoverReference((0.0, 0.0, 1.0)))
    assert not ekf.jit_active and not ctrl.jit_active
    msgs = [r.getMessage() for r in caplog.records if "JIT compilation unavailable" in r.getMessage()]
    assert len(msgs) == 2 and all("\n" not in m and "Compilation failed" in m for m in msgs)
    assert list(tmp_path.iterdir()) == []
    assert ctrl.step(0.0, V.hover_state(V.MPC_STATE, [0.0, 0.0, 1.0])).status is StepStatus.OK


# --------------------------------------------------------------------------- #
# Built once: the vehicle's numbers are parameters of the compiled functions
# --------------------------------------------------------------------------- #
def _closed_loop(ctrl: NMPC, steps: int) -> np.ndarray:
    """Commands (thrust, roll, pitch, yaw) of a closed loop on the nominal plant under a force."""
    x = V.MPC_STATE.pack(v=[0.4, 0.0, -0.2], eta=[0.05, 0.0, 0.3])
    f = np.array([1.5, -2.0, 0.3])
    out = []
    for i in range(steps):
        cmd = ctrl.step(i * DT, x, f)
        assert cmd.status is StepStatus.OK
        out.append(np.r_[cmd.mpc_input(), cmd.yaw_cmd])
        x = _step_plant(x, cmd, f)
    return np.array(out)


def _mismatched() -> VehicleParams:
    """The NMPC's model of a vehicle with a slower, weaker attitude loop and other limits."""
    _, model = mismatched_vehicles(P, tau_scale=1.3, gain_scale=0.9)
    limits = model.mpc_limits.model_copy(update={"thrust_max_mps2": 14.0, "tilt_max_deg": 25.0})
    airframe = model.airframe.model_copy(update={"mass_kg": 2.3, "drag_coefficient": 0.05})
    return model.model_copy(update={"mpc_limits": limits, "airframe": airframe})


def test_an_nmpc_of_other_numbers_reuses_the_compiled_functions() -> None:
    """Mass, drag, K, tau and limits are parameters: a second NMPC compiles nothing, and its
    numbers do enter (its commands are not the first one's)."""
    ref = HoverReference((2.0, -1.0, 1.5), yaw=0.4)
    first = NMPC(P, ControllerConfig(), ref)
    builds = nmpc_module.core_builds()
    other = NMPC(_mismatched(), ControllerConfig(), ref)
    assert nmpc_module.core_builds() == builds
    assert other.stage_function is first.stage_function
    assert other.jit_active == first.jit_active
    a, b = _closed_loop(first, 20), _closed_loop(other, 20)
    assert np.abs(a - b).max() > 1e-3
    assert b[:, 0].max() <= 14.0 + 1e-9 and np.abs(b[:, 1:3]).max() <= math.radians(25.0) + 1e-9
    # another horizon is another structure: built anew
    NMPC(P, ControllerConfig(horizon=12, jit=False), ref)
    assert nmpc_module.core_builds() == builds + 1


@pytest.mark.parametrize("jit", [False, True])
def test_reused_functions_fly_as_freshly_built_ones(jit: bool) -> None:
    """An NMPC on functions built for another vehicle flies exactly as one built for its own."""
    ref = HoverReference((2.0, -1.0, 1.5), yaw=0.4)
    cfg = ControllerConfig(jit=jit)
    NMPC(P, cfg)  # the functions exist, built for the nominal vehicle
    reused = _closed_loop(NMPC(_mismatched(), cfg, ref), 150)
    nmpc_module.clear_compiled()
    fresh = _closed_loop(NMPC(_mismatched(), cfg, ref), 150)
    np.testing.assert_allclose(reused, fresh, rtol=0, atol=1e-12)


def test_the_parametric_linearization_is_the_models(fresh_build: None) -> None:
    """The compiled stage with a vehicle's numbers is the linearization of ``mpc_model`` of that
    vehicle (the model written once), to rounding."""
    rng = np.random.default_rng(3)
    for params in (P, _mismatched()):
        ctrl = NMPC(params, ControllerConfig(jit=False))
        F = V.rk4_step(V.mpc_model(params), ctrl.dt)
        xs, us, ps = ca.SX.sym("x", 9), ca.SX.sym("u", 3), ca.SX.sym("p", 4)
        xn = F(xs, us, ps)
        lin = ca.Function("lin", [xs, us, ps], [ca.jacobian(xn, xs), ca.jacobian(xn, us), xn])
        m = mpc_model_numbers(params)
        for _ in range(20):
            x = rng.normal(size=9)
            u = np.r_[V.GRAVITY, 0.0, 0.0] + rng.normal(size=3)
            p = rng.normal(size=4)
            a, b, c = (np.asarray(v, dtype=float) for v in ctrl.stage_function(x, u, p, m))
            a0, b0, xn0 = (np.asarray(v, dtype=float) for v in lin(x, u, p))
            np.testing.assert_allclose(a, a0, rtol=1e-14, atol=1e-15)
            np.testing.assert_allclose(b, b0, rtol=1e-14, atol=1e-15)
            np.testing.assert_allclose(c.ravel(), (a0 @ x + b0 @ u - xn0.ravel()), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("vehicle", ["nominal", "mismatched"])
def test_commands_are_those_of_the_model_with_its_numbers_built_in(
    vehicle: str, monkeypatch: pytest.MonkeyPatch, fresh_build: None
) -> None:
    """The same closed loop with the numbers as parameters and with the vehicle's own
    ``mpc_model`` (its numbers constants of the code, as the NMPC was built before they
    became parameters)."""
    params = P if vehicle == "nominal" else _mismatched()
    ref = HoverReference((2.0, -1.0, 1.5), yaw=0.4)
    as_parameters = _closed_loop(NMPC(params, ControllerConfig(), ref), 150)

    def built_in() -> ca.Function:
        x, u, p, m = ca.SX.sym("x", 9), ca.SX.sym("u", 3), ca.SX.sym("p", 4), ca.SX.sym("m", MPC_MODEL.size)
        return ca.Function("mpc_ode_m", [x, u, p, m], [V.mpc_model(params)(x, u, p)])

    monkeypatch.setattr(nmpc_module, "mpc_model_parametric", built_in)
    nmpc_module.clear_compiled()
    constants = _closed_loop(NMPC(params, ControllerConfig(), ref), 150)
    # the two differ in the last bit of some Jacobian entries (constants fold differently);
    # through the interior-point QP (solved to qp_tol) that grows to 1e-11 .. 1e-9 here, so
    # the bound is the one the JIT-compiled and the interpreted linearization are held to
    np.testing.assert_allclose(as_parameters, constants, rtol=0, atol=1e-8)


def test_the_riccati_back_end_solves_the_unbounded_steps_itself_and_the_bounded_ones_with_hpipm() -> None:
    """From far outside the soft bounds the first steps bind (HPIPM solves them); once in
    steady tracking no bound binds and the recursion's solution is the one kept -- the same
    solution as direct HPIPM's at every step (converged far below the compared 1e-6)."""
    ref = HoverReference((0.2, -0.1, 0.1), yaw=0.3)
    tight = _TIGHT.model_copy(update={"jit": True})
    direct, ric = _nmpc_with("hpipm", tight, ref), _nmpc_with("hpipm-riccati", tight, ref)
    assert isinstance(ric._qp, RiccatiFirstQp)
    x = _SOFT_ACTIVE.copy()
    paths = []
    for i in range(80):
        before = ric.stats.riccati_steps
        a = direct.step(i * DT, x, np.array([0.5, -0.3, 0.0]))
        b = ric.step(i * DT, x, np.array([0.5, -0.3, 0.0]))
        assert a.status is StepStatus.OK and b.status is StepStatus.OK
        paths.append(ric.stats.riccati_steps > before)
        np.testing.assert_allclose(ric.predicted_inputs(), direct.predicted_inputs(), rtol=0, atol=1e-6)
        x = _step_plant(x, a, np.zeros(3))
    assert not paths[0]  # the soft bounds bind at the start: HPIPM
    assert all(paths[-30:])  # steady tracking: every QP solved by the recursion
    assert ric.stats.riccati_steps == sum(paths) and direct.stats.riccati_steps == 0


def test_the_default_qp_back_end_is_the_riccati_recursion_with_hpipm_when_compiled() -> None:
    ref = HoverReference((0.0, 0.0, 1.0))
    assert NMPC(P, ControllerConfig(), ref).qp_backend == "hpipm-riccati"
    assert NMPC(P, ControllerConfig(jit=False), ref).qp_backend == "hpipm"
    assert NMPC(P, ControllerConfig(riccati_first=False), ref).qp_backend == "hpipm"
