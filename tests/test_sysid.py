"""System identification of the attitude inner loop (sysid.py, `terrainflight identify`).

Tiers: the discrete simulation against continuous-time solutions; recovery of known
parameters from noisy simulated data; fits on the real PX4 logs beside the repository
(VAF, physical ranges, tau ordered by the logged attitude gains); the written vehicle
file used by a mission, the MPC and the planner models; error cases through the CLI.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import struct
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.signal
import yaml
from typer.testing import CliRunner

from terrainflight.app.cli import app
from terrainflight.config import load_mission
from terrainflight.errors import InputError
from terrainflight.io.identify import run_identify
from terrainflight.vehicles import sysid
from terrainflight.vehicles.dynamics import (
    MPC_INPUT,
    MPC_PARAM,
    MPC_STATE,
    PLANNER_INPUT,
    PLANNER_STATE,
    mpc_model,
    planner_model,
    rk4_step,
)
from terrainflight.vehicles.params import FRIENDS_HEXACOPTER, FRIENDS_PAPER
from terrainflight.vehicles.sysid.models import _second_order_discrete

DEG = math.pi / 180


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
def random_steps(rng: np.random.Generator, n: int, dt: float, amp_deg: float = 20.0) -> np.ndarray:
    """Piecewise-constant command: random levels held for 0.3..1.5 s [rad]."""
    u = np.empty(n)
    k = 0
    while k < n:
        hold = int(rng.uniform(0.3, 1.5) / dt)
        u[k : k + hold] = rng.uniform(-amp_deg, amp_deg) * DEG
        k += hold
    return u


def continuous_truth(
    u: np.ndarray, dt: float, num: list[float], den: list[float], delay_s: float = 0.0
) -> np.ndarray:
    """Response of the continuous transfer function num/den to the held command ``u``.

    Computed independently of sysid: scipy.signal.lsim on a 20x finer grid, with the
    delay applied on that fine grid, then sampled at the command's instants.
    """
    sub = 20
    fine = np.repeat(u, sub)
    shift = round(delay_s / (dt / sub))
    if shift:
        fine = np.concatenate([np.full(shift, fine[0]), fine[:-shift]])
    t_fine = np.arange(len(fine)) * dt / sub
    _, y, _ = scipy.signal.lsim((num, den), fine, t_fine, interp=False)
    return y[::sub]


def write_csv(path: Path, t: np.ndarray, cmd: np.ndarray, att: np.ndarray) -> Path:
    return sysid.write_csv_log(path, t, cmd, att)


_ULOG_TYPES = {"uint64_t": "Q", "float": "f", "bool": "?"}


def write_ulog(path: Path, topics: dict, params: dict | None = None, start_us: int = 1_000_000) -> Path:
    """A minimal ULog file: ``topics = {name: ([(type, field, count), ...], rows)}``."""
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", start_us))

    def msg(kind: str, payload: bytes) -> None:
        out.extend(struct.pack("<HB", len(payload), ord(kind)) + payload)

    msg("B", bytes(40))
    for name, (fields, _) in topics.items():
        spec = "".join(f"{t}[{n}] {f};" if n > 1 else f"{t} {f};" for t, f, n in fields)
        msg("F", f"{name}:{spec}".encode())
    for key, value in (params or {}).items():
        k = f"float {key}".encode()
        msg("P", bytes([len(k)]) + k + struct.pack("<f", value))
    for i, name in enumerate(topics):
        msg("A", struct.pack("<BH", 0, i) + name.encode())
    for i, (fields, rows) in enumerate(topics.values()):
        fmt = "<" + "".join(_ULOG_TYPES[t] * n for t, _, n in fields)
        for row in rows:
            msg("D", struct.pack("<H", i) + struct.pack(fmt, *row))
    path.write_bytes(bytes(out))
    return path


def euler_to_quat_ned(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.column_stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def synthetic_ulog(
    path: Path,
    *,
    landed: list[tuple[float, bool]] | None = None,
    with_setpoint: bool = True,
    thrust: float | None = None,
    duration_s: float = 40.0,
    seed: int = 3,
) -> Path:
    """A ULog of a first-order roll/pitch loop (K 1, tau 0.2 s) in PX4's NED/FRD convention."""
    rng = np.random.default_rng(seed)
    dt = 0.02
    n = int(duration_s / dt)
    t_us = 1_000_000 + (np.arange(n) * dt * 1e6).astype(np.int64)
    roll_sp, pitch_sp = random_steps(rng, n, dt), random_steps(rng, n, dt)
    yaw_sp = np.linspace(0.0, 4.0, n)  # wraps past pi in the ENU frame
    lag = [1.0 - math.exp(-dt / 0.2)], [1.0, -math.exp(-dt / 0.2)]
    roll = scipy.signal.lfilter([0.0, *lag[0]], lag[1], roll_sp)
    pitch = scipy.signal.lfilter([0.0, *lag[0]], lag[1], pitch_sp)
    q = euler_to_quat_ned(roll, pitch, yaw_sp)
    q_d = euler_to_quat_ned(roll_sp, pitch_sp, yaw_sp)
    topics: dict = {
        "vehicle_attitude": (
            [("uint64_t", "timestamp", 1), ("float", "q", 4)],
            [(int(a), *b) for a, b in zip(t_us, q, strict=True)],
        )
    }
    if with_setpoint:
        rows = [(int(a) + 300, *b, 0.0, 0.0, -(thrust or 0.5)) for a, b in zip(t_us, q_d, strict=True)]
        topics["vehicle_attitude_setpoint"] = (
            [("uint64_t", "timestamp", 1), ("float", "q_d", 4), ("float", "thrust_body", 3)],
            rows,
        )
    if landed is not None:
        topics["vehicle_land_detected"] = (
            [("uint64_t", "timestamp", 1), ("bool", "landed", 1)],
            [(1_000_000 + int(s * 1e6), flag) for s, flag in landed],
        )
    return write_ulog(path, topics, params={"MC_ROLL_P": 5.0, "MC_PITCH_P": 5.0})


def one_line_exit_2(args: list[str], needle: str) -> None:
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, (result.exit_code, result.output, result.stderr)
    lines = [ln for ln in result.stderr.strip().splitlines() if ln]
    assert len(lines) == 1, result.stderr
    assert needle in lines[0], lines[0]
    assert "Traceback" not in result.output + result.stderr


# --------------------------------------------------------------------------- #
# the discrete models are the continuous ones, exactly, for held commands
# --------------------------------------------------------------------------- #
def test_first_order_simulation_is_exact_for_held_commands():
    rng = np.random.default_rng(0)
    dt, K, tau = 0.02, 0.93, 0.17
    u = random_steps(rng, 1500, dt)
    truth = continuous_truth(u, dt, [K / tau], [1.0, 1.0 / tau])
    sim = sysid.simulate_first_order(u, 0.0, dt, K, tau)
    assert np.max(np.abs(sim - truth)) < 1e-4 * np.max(np.abs(truth))
    # free response from an initial attitude
    free = sysid.simulate_first_order(np.zeros(200), 0.3, dt, K, tau)
    assert np.allclose(free, 0.3 * np.exp(-np.arange(200) * dt / tau), atol=1e-12)


@pytest.mark.parametrize("xi", [0.4, 0.9, 1.0, 2.5])
def test_second_order_simulation_is_exact_for_held_commands(xi):
    rng = np.random.default_rng(1)
    dt, K, om = 0.02, 0.97, 6.2
    u = random_steps(rng, 1500, dt)
    truth = continuous_truth(u, dt, [K * om**2], [1.0, 2 * xi * om, om**2])
    sim = sysid.simulate_second_order(u, 0.0, 0.0, dt, K, om, xi)
    assert np.max(np.abs(sim - truth)) < 1e-4 * np.max(np.abs(truth))
    # free response from (attitude, rate) against lsim with an initial state
    t = np.arange(300) * dt
    ss = scipy.signal.StateSpace([[0, 1], [-(om**2), -2 * xi * om]], [[0], [K * om**2]], [[1, 0]], [[0]])
    _, y_free, _ = scipy.signal.lsim(ss, np.zeros_like(t), t, X0=[0.2, -1.0])
    sim_free = sysid.simulate_second_order(np.zeros_like(t), 0.2, -1.0, dt, K, om, xi)
    assert np.max(np.abs(sim_free - y_free)) < 1e-9


def test_sysid_models_equal_the_package_dynamics():
    """The identified parameters mean in sysid what they mean in mpc_model and planner_model."""
    params = FRIENDS_HEXACOPTER
    dt = 0.01
    rng = np.random.default_rng(2)
    cmd = random_steps(rng, 300, dt, amp_deg=15.0)
    # MPC model (Eq. 3): roll channel with a held roll command
    step = rk4_step(mpc_model(params), dt, n_sub=4)
    x = MPC_STATE.pack(p=np.zeros(3), v=np.zeros(3), eta=np.zeros(3))
    p = MPC_PARAM.pack(f_ext=np.zeros(3), yaw_cmd=np.zeros(1))
    roll = []
    for c in cmd:
        roll.append(x[MPC_STATE.idx("roll")])
        u = MPC_INPUT.pack(thrust=np.array([9.81]), att_cmd=np.array([c, 0.0]))
        x = np.asarray(step(x, u, p)).ravel()
    K, tau = params.mpc_attitude.K[0], params.mpc_attitude.tau[0]
    assert np.max(np.abs(np.array(roll) - sysid.simulate_first_order(cmd, 0.0, dt, K, tau))) < 1e-6
    # planner model (Eq. 4): pitch channel
    step = rk4_step(planner_model(params), dt, n_sub=4)
    x = np.zeros(PLANNER_STATE.size)
    pitch = []
    for c in cmd:
        pitch.append(x[PLANNER_STATE.idx("pitch")])
        u = PLANNER_INPUT.pack(thrust=np.array([9.81]), eta_cmd=np.array([0.0, c, 0.0]), a=np.zeros(3))
        x = np.asarray(step(x, u)).ravel()
    pa = params.planner_attitude
    ref = sysid.simulate_second_order(cmd, 0.0, 0.0, dt, pa.K[1], pa.omega[1], pa.xi[1])
    assert np.max(np.abs(np.array(pitch) - ref)) < 1e-6


# --------------------------------------------------------------------------- #
# recovery of known parameters from noisy simulated data
# --------------------------------------------------------------------------- #
def within(value: float, truth: float, rel: float = 0.05) -> bool:
    return abs(value - truth) <= rel * abs(truth)


@pytest.fixture(scope="module")
def simulated_csv(tmp_path_factory) -> tuple[Path, dict]:
    """60 s at 50 Hz: roll first order, pitch second order, yaw first order; 0.2 deg noise."""
    rng = np.random.default_rng(42)
    dt, n = 0.02, 3000
    t = np.arange(n) * dt
    truth = {
        "roll": {"K": 0.95, "tau": 0.15},
        "pitch": {"K": 0.98, "omega": 6.0, "xi": 0.9},
        "yaw": {"K": 1.0, "tau": 0.30},
    }
    cmd = np.column_stack(
        [random_steps(rng, n, dt), random_steps(rng, n, dt), random_steps(rng, n, dt, 60.0)]
    )
    r, p, y = truth["roll"], truth["pitch"], truth["yaw"]
    att = np.column_stack(
        [
            continuous_truth(cmd[:, 0], dt, [r["K"] / r["tau"]], [1.0, 1.0 / r["tau"]]),
            continuous_truth(
                cmd[:, 1], dt, [p["K"] * p["omega"] ** 2], [1.0, 2 * p["xi"] * p["omega"], p["omega"] ** 2]
            ),
            continuous_truth(cmd[:, 2], dt, [y["K"] / y["tau"]], [1.0, 1.0 / y["tau"]]),
        ]
    )
    att += rng.normal(0.0, 0.2 * DEG, att.shape)
    # yaw about 160 deg (K = 1 makes the offset harmless); the file holds it wrapped to +-180 deg
    cmd[:, 2] += 2.8
    att[:, 2] += 2.8
    wrap = lambda a: np.angle(np.exp(1j * a))  # noqa: E731
    assert np.ptp(wrap(att[:, 2])) > 6.0  # it does cross +-pi
    cmd_file, att_file = cmd.copy(), att.copy()
    cmd_file[:, 2], att_file[:, 2] = wrap(cmd[:, 2]), wrap(att[:, 2])
    path = write_csv(tmp_path_factory.mktemp("sim") / "steps.csv", t, cmd_file, att_file)
    return path, truth


def test_known_parameters_recovered_within_5_percent(simulated_csv):
    path, truth = simulated_csv
    result = sysid.identify(sysid.load_log(path))
    roll = result.axes["roll"].first_order
    pitch = result.axes["pitch"].second_order
    yaw = result.axes["yaw"].first_order
    assert roll is not None and pitch is not None and yaw is not None
    for name in ("K", "tau"):
        assert within(roll.params[name], truth["roll"][name]), (name, roll.params)
        assert within(yaw.params[name], truth["yaw"][name]), (name, yaw.params)
    for name in ("K", "omega", "xi"):
        assert within(pitch.params[name], truth["pitch"][name]), (name, pitch.params)
    # the confidence estimate covers the error
    for fit, axis in ((roll, "roll"), (pitch, "pitch")):
        for name, value in truth[axis].items():
            assert abs(fit.params[name] - value) <= 3 * fit.std[name], (axis, name, fit.params, fit.std)
    assert roll.vaf > 0.99 and roll.vaf_validation > 0.99 and pitch.vaf > 0.99
    assert result.axes["roll"].identified_first and result.axes["pitch"].identified_second
    # the whole CSV is airborne: the window is the whole file
    assert result.window_s == pytest.approx((0.0, 59.98))


@pytest.mark.parametrize("order", [1, 2])
def test_delay_recovered(order):
    rng = np.random.default_rng(7 + order)
    dt, n, delay = 0.02, 3000, 0.045
    u = random_steps(rng, n, dt)
    if order == 1:
        truth = {"K": 0.9, "tau": 0.12}
        num, den = [0.9 / 0.12], [1.0, 1.0 / 0.12]
    else:
        truth = {"K": 1.02, "omega": 8.0, "xi": 0.7}
        num, den = [1.02 * 64.0], [1.0, 2 * 0.7 * 8.0, 64.0]
    y = continuous_truth(u, dt, num, den, delay_s=delay) + rng.normal(0.0, 0.2 * DEG, n)
    fit = sysid.fit_model(order, u, y, dt, fit_delay=True, max_delay_s=0.2)
    for name, value in truth.items():
        assert within(fit.params[name], value), (name, fit.params)
    assert abs(fit.params["delay"] - delay) < 0.005
    # without the delay term the lag absorbs it and the fit is visibly worse
    plain = sysid.fit_model(order, u, y, dt, fit_delay=False)
    assert plain.params["delay"] == 0.0
    assert plain.nrmse > 1.5 * fit.nrmse


def test_csv_and_json_through_the_cli(simulated_csv, tmp_path):
    path, truth = simulated_csv
    out = tmp_path / "veh" / "identified.yaml"
    result = CliRunner().invoke(app, ["identify", str(path), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output + result.stderr
    data = json.loads(result.stdout)
    assert set(data) == {"roll", "pitch", "yaw", "window_s"}
    for axis in ("roll", "pitch", "yaw"):
        assert set(data[axis]) == {"first_order", "second_order"}
        assert set(data[axis]["first_order"]) == {"K", "tau", "delay", "vaf"}
        assert set(data[axis]["second_order"]) == {"K", "omega", "xi", "delay", "vaf"}
    assert within(data["roll"]["first_order"]["tau"], truth["roll"]["tau"])
    assert len(data["window_s"]) == 2 and data["window_s"][0] < data["window_s"][1]
    assert out.is_file() and (tmp_path / "veh" / "identified_fit.png").stat().st_size > 10_000
    report = json.loads((tmp_path / "veh" / "identified_fit.json").read_text())
    roll = report["roll"]["first_order"]
    assert roll["used"] and roll["vaf_validation"] > 0.99 and roll["std"]["tau"] > 0
    assert report["status"] in ("ok", "partial") and report["grid_hz"] == pytest.approx(50.0)


# --------------------------------------------------------------------------- #
# the real PX4 logs
# --------------------------------------------------------------------------- #
REAL_LOGS = ("ekf_failure", "gps_interference", "esc_status_log")


@functools.cache
def _fits_in(folder: Path) -> dict[str, sysid.Identification]:
    return {name: sysid.identify(sysid.load_log(folder / f"{name}.ulg")) for name in REAL_LOGS}


@pytest.fixture
def real_fits(ulog_dir: Path) -> dict[str, sysid.Identification]:
    """Automatic-window fits of the three real logs (computed once per session)."""
    return _fits_in(ulog_dir)


def test_real_logs_first_order_fit_well(ulog_dir, real_fits):
    # the well-excited logs: ekf_failure (std ~15 deg on both axes) and esc_status_log roll
    for name, axis in (("ekf_failure", "roll"), ("ekf_failure", "pitch"), ("esc_status_log", "roll")):
        fit = real_fits[name].axes[axis].first_order
        assert fit is not None and fit.vaf >= 0.9, (name, axis, fit)
    ekf = real_fits["ekf_failure"]
    for axis in ("roll", "pitch"):
        assert ekf.axes[axis].first_order.vaf_validation >= 0.9  # type: ignore[union-attr]
    # weakly excited or disturbed: lower, but the lag still explains most of the tracking error
    for name, axis in (
        ("gps_interference", "roll"),
        ("gps_interference", "pitch"),
        ("esc_status_log", "pitch"),
    ):
        fit = real_fits[name].axes[axis].first_order
        assert fit is not None and fit.vaf >= 0.7 and fit.explained >= 0.5, (name, axis, fit)


def test_real_logs_parameters_physically_sensible(ulog_dir, real_fits):
    for name, result in real_fits.items():
        for axis in ("roll", "pitch"):
            ax = result.axes[axis]
            assert ax.identified_first, (name, axis, ax.reason_first)
            p = ax.first_order.params  # type: ignore[union-attr]
            assert 0.8 <= p["K"] <= 1.2, (name, axis, p)
            assert 0.05 <= p["tau"] <= 0.5, (name, axis, p)
            if ax.identified_second:
                p2 = ax.second_order.params  # type: ignore[union-attr]
                assert 2.0 <= p2["omega"] <= 40.0 and 0.3 <= p2["xi"] <= 3.0, (name, axis, p2)
        # the automatic window lies inside the airborne part of the flight
        a, b = result.window_s
        assert result.log.airborne.all() and b - a > 20.0


def test_real_logs_tau_ordered_by_attitude_gain(ulog_dir, real_fits):
    """A stiffer attitude P gain (MC_ROLL_P, MC_PITCH_P) gives a faster loop: smaller tau."""
    for axis, gain in (("roll", "MC_ROLL_P"), ("pitch", "MC_PITCH_P")):
        rows = sorted(
            (r.log.params[gain], r.axes[axis].first_order.params["tau"])  # type: ignore[union-attr]
            for r in real_fits.values()
        )
        gains, taus = zip(*rows, strict=True)
        assert len(set(gains)) == 3, gains
        assert all(t1 > t2 for t1, t2 in itertools.pairwise(taus)), (axis, rows)


def test_real_log_window_and_yaw(ulog_dir, real_fits):
    ekf = real_fits["ekf_failure"]
    # takeoff 2.4 s, landing 67.2 s (then a re-takeoff and the attitude failure, excluded);
    # the gentle first seconds (command std ~2 deg against ~15 deg later) are trimmed
    a, b = ekf.window_s
    assert 2.4 < a < 14.0 and 60.0 < b < 67.2
    # in stabilized mode the yaw setpoint follows the yaw: no lag to identify, preset kept
    assert not ekf.axes["yaw"].identified_first
    assert "no lag to identify" in ekf.axes["yaw"].reason_first
    spec = ekf.vehicle_spec()
    assert spec["mpc_attitude"]["tau"][2] == FRIENDS_HEXACOPTER.mpc_attitude.tau[2]
    assert any("yaw first order" in line for line in ekf.kept_from_preset())


def test_explicit_window(ulog_dir):
    log = sysid.load_log(ulog_dir / "ekf_failure.ulg")
    result = sysid.identify(log, sysid.parse_window("5:61"))
    assert result.window_s[0] == pytest.approx(5.0, abs=0.06)
    assert result.window_s[1] == pytest.approx(61.0, abs=0.06)
    assert result.axes["roll"].first_order.vaf > 0.99  # type: ignore[union-attr]


# --------------------------------------------------------------------------- #
# the vehicle file: mission, MPC and planner use the identified values
# --------------------------------------------------------------------------- #
MISSION = {
    "terrain": {"synthetic": {"kind": "flat", "size_m": [100, 100], "resolution_m": 2.0}},
    "waypoints": {"crs": "local", "points": [[-20, 0], [20, 0]]},
}


def test_identified_file_drives_mission_mpc_and_planner(ulog_dir, tmp_path):
    out = tmp_path / "vehicles" / "ekf.yaml"
    result = CliRunner().invoke(
        app, ["identify", str(ulog_dir / "ekf_failure.ulg"), "--out", str(out), "--no-plot"]
    )
    assert result.exit_code == 0, result.output + result.stderr
    assert "preset value kept" in result.stdout  # yaw is not identifiable in this log
    text = out.read_text()
    assert text.startswith("# ") and "NOT IDENTIFIED: yaw" in text
    assert not (tmp_path / "vehicles" / "ekf_fit.png").exists()

    mission = tmp_path / "missions" / "m.yaml"
    mission.parent.mkdir()
    mission.write_text(yaml.safe_dump({**MISSION, "vehicle": {"file": "../vehicles/ekf.yaml"}}))
    vp = load_mission(mission).vehicle_params()
    ident = sysid.identify(sysid.load_log(ulog_dir / "ekf_failure.ulg"))
    f_roll = ident.axes["roll"].first_order
    assert vp.mpc_attitude.tau[0] == pytest.approx(f_roll.params["tau"], abs=1e-4)  # type: ignore[union-attr]
    assert vp.mpc_attitude.K[1] == pytest.approx(ident.axes["pitch"].first_order.params["K"], abs=1e-4)  # type: ignore[union-attr]
    assert vp.mpc_attitude.tau[2] == FRIENDS_HEXACOPTER.mpc_attitude.tau[2]
    # the base's airframe, with the drag estimated from the log (accepted for this log)
    drag = sysid.fit_drag(sysid.read_drag_ulog(ulog_dir / "ekf_failure.ulg"))
    assert drag.accepted
    assert vp.airframe == FRIENDS_HEXACOPTER.airframe.model_copy(
        update={"drag_coefficient": round(drag.drag_coefficient, 5)}
    )
    check = CliRunner().invoke(app, ["check", str(mission)])
    assert check.exit_code == 0, check.output + check.stderr
    assert "identified from ekf_failure.ulg" in check.stdout

    # the MPC model built from the mission's parameters has the identified roll lag
    f = mpc_model(vp)
    x = MPC_STATE.pack(p=np.zeros(3), v=np.zeros(3), eta=np.zeros(3))
    u = MPC_INPUT.pack(thrust=np.array([9.81]), att_cmd=np.array([0.1, 0.0]))
    xdot = np.asarray(f(x, u, np.zeros(MPC_PARAM.size))).ravel()
    K, tau = vp.mpc_attitude.K[0], vp.mpc_attitude.tau[0]
    assert xdot[MPC_STATE.idx("roll")] == pytest.approx(K * 0.1 / tau, rel=1e-9)
    assert isinstance(f, ca.Function)


def test_second_order_values_reach_the_planner(simulated_csv, tmp_path):
    path, truth = simulated_csv
    out = run_identify(path, tmp_path / "sim.yaml", plot=False)
    assert out.axes["pitch"].identified_second and out.axes["roll"].identified_first
    mission = tmp_path / "m.yaml"
    mission.write_text(yaml.safe_dump({**MISSION, "vehicle": {"file": "sim.yaml"}}))
    vp = load_mission(mission).vehicle_params()
    assert within(vp.planner_attitude.omega[1], truth["pitch"]["omega"])
    assert within(vp.planner_attitude.xi[1], truth["pitch"]["xi"])
    f = planner_model(vp)
    x = np.zeros(PLANNER_STATE.size)
    u = PLANNER_INPUT.pack(thrust=np.array([9.81]), eta_cmd=np.array([0.0, 0.1, 0.0]), a=np.zeros(3))
    xdot = np.asarray(f(x, u)).ravel()
    pa = vp.planner_attitude
    assert xdot[PLANNER_STATE.idx("pitch_rate")] == pytest.approx(pa.omega[1] ** 2 * pa.K[1] * 0.1, rel=1e-9)


def test_mission_vehicle_file_errors(tmp_path):
    mission = tmp_path / "m.yaml"
    mission.write_text(yaml.safe_dump({**MISSION, "vehicle": {"file": "missing.yaml"}}))
    with pytest.raises(InputError, match=r"vehicle: .*missing.yaml: vehicle file not found"):
        load_mission(mission)
    mission.write_text(yaml.safe_dump({**MISSION, "vehicle": {"file": "v.yaml", "preset": "x"}}))
    with pytest.raises(InputError, match=r"vehicle: .*either 'preset' or 'file'"):
        load_mission(mission)
    (tmp_path / "bad.yaml").write_text(
        yaml.safe_dump({"mpc_attitude": {"K": [1, 1, 1], "tau": [0.1, -1, 0.3]}})
    )
    mission.write_text(yaml.safe_dump({**MISSION, "vehicle": {"file": "bad.yaml"}}))
    with pytest.raises(InputError, match=r"bad\.yaml"):
        load_mission(mission)


# --------------------------------------------------------------------------- #
# ULog reading details and airborne detection (synthetic ULog files)
# --------------------------------------------------------------------------- #
def test_synthetic_ulog_frames_unwrap_and_land_detector(tmp_path):
    path = synthetic_ulog(tmp_path / "s.ulg", landed=[(0.0, True), (3.0, False), (37.0, True)])
    log = sysid.load_log(path)
    assert log.airborne_from == "vehicle_land_detected"
    assert log.params["MC_ROLL_P"] == 5.0
    assert np.all(np.abs(np.diff(log.att[:, 2])) < 0.1)  # yaw unwrapped
    assert np.all(np.abs(log.cmd[:, 2] - log.att[:, 2]) < 1e-3)
    assert np.ptp(log.att[:, 2]) == pytest.approx(4.0, abs=0.02)  # ENU yaw = pi/2 - NED yaw
    result = sysid.identify(log)
    a, b = result.window_s
    assert a == pytest.approx(3.0 + 2.5, abs=0.03) and b == pytest.approx(37.0 - 1.0, abs=0.03)
    for axis in ("roll", "pitch"):
        p = result.axes[axis].first_order.params  # type: ignore[union-attr]
        assert within(p["tau"], 0.2) and within(p["K"], 1.0), (axis, p)


def test_ulog_without_the_drag_topics_refuses_the_drag_only(tmp_path):
    path = synthetic_ulog(tmp_path / "s.ulg", landed=[(0.0, True), (3.0, False), (37.0, True)])
    result = run_identify(path, tmp_path / "v.yaml", plot=False)
    assert result.drag is not None and not result.drag.accepted
    assert "log has no vehicle_local_position and no accelerometer topic" in result.drag.reason
    assert result.axes["roll"].identified_first  # the attitude fit is not affected
    assert "airframe" not in yaml.safe_load((tmp_path / "v.yaml").read_text())
    assert "NOT IDENTIFIED: drag_coefficient: " in (tmp_path / "v.yaml").read_text()


def test_airborne_from_thrust_without_land_detector(tmp_path):
    log = sysid.load_log(synthetic_ulog(tmp_path / "t.ulg", landed=None, thrust=0.45))
    assert log.airborne_from == "thrust" and log.airborne.all()


# --------------------------------------------------------------------------- #
# errors: exit 2, one line
# --------------------------------------------------------------------------- #
def test_log_without_setpoint_topic(tmp_path):
    path = synthetic_ulog(tmp_path / "nosp.ulg", with_setpoint=False, landed=[(0.0, False)])
    one_line_exit_2(
        ["identify", str(path), "--out", str(tmp_path / "v.yaml")], "no vehicle_attitude_setpoint topic"
    )
    assert not (tmp_path / "v.yaml").exists()


def test_flight_never_airborne(tmp_path):
    path = synthetic_ulog(tmp_path / "ground.ulg", landed=[(0.0, True)])
    one_line_exit_2(["identify", str(path), "--out", str(tmp_path / "v.yaml")], "no airborne part")


def test_airborne_too_short(tmp_path):
    path = synthetic_ulog(tmp_path / "hop.ulg", landed=[(0.0, True), (10.0, False), (15.0, True)])
    one_line_exit_2(
        ["identify", str(path), "--out", str(tmp_path / "v.yaml")], "no airborne stretch long enough"
    )


def test_window_without_excitation(tmp_path):
    t = np.arange(0, 20, 0.02)
    cmd = np.zeros((len(t), 3))
    att = np.random.default_rng(0).normal(0, 0.001, (len(t), 3))
    path = write_csv(tmp_path / "hover.csv", t, cmd, att)
    one_line_exit_2(["identify", str(path), "--out", str(tmp_path / "v.yaml")], "no excitation in window")


def test_unreadable_and_malformed_inputs(tmp_path, simulated_csv):
    out = str(tmp_path / "v.yaml")
    junk = tmp_path / "junk.ulg"
    junk.write_bytes(bytes(range(256)) * 10)
    one_line_exit_2(["identify", str(junk), "--out", out], "not a readable ULog file")
    one_line_exit_2(["identify", str(tmp_path / "none.ulg"), "--out", out], "log file not found")
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("t,roll_cmd,roll\n0,0,0\n")
    one_line_exit_2(["identify", str(bad_csv), "--out", out], "lacks column(s) pitch_cmd")
    path, _ = simulated_csv
    one_line_exit_2(
        ["identify", str(path), "--out", out, "--window", "12-30"], "--window: expected START:END"
    )
    one_line_exit_2(["identify", str(path), "--out", out, "--window", "30:12"], "END must be after START")
    one_line_exit_2(["identify", str(path), "--out", out, "--window", "100:200"], "lies outside the log")
    one_line_exit_2(["identify", str(path), "--out", out, "--window", "1:2.5"], "needs at least 3.0 s")
    one_line_exit_2(["identify", str(path), "--out", str(tmp_path)], "must be a file path")
    one_line_exit_2(["identify", str(path), "--out", out, "--preset", "zeppelin"], "unknown vehicle preset")


@pytest.mark.parametrize(
    "omega,xi,dt",
    [
        (6.0, 0.3, 0.02),
        (6.0, 1.0, 0.02),
        (6.0, 1.0 + 1e-7, 0.02),
        (6.0, 1.0 - 1e-7, 0.02),
        (200.0, 10.0, 1.0),
    ],
)
def test_closed_form_zoh_matches_matrix_exponential(omega, xi, dt):
    import scipy.linalg

    M = np.zeros((3, 3))
    M[:2, :2] = [[0.0, 1.0], [-(omega**2), -2 * xi * omega]]
    M[1, 2] = omega**2
    E = scipy.linalg.expm(M * dt)
    Ad, Bd = _second_order_discrete(dt, omega, xi)
    assert np.allclose(Ad, E[:2, :2], rtol=1e-10, atol=1e-12)
    assert np.allclose(Bd, E[:2, 2], rtol=1e-10, atol=1e-12)


def test_numerics_do_not_import_matplotlib():
    code = (
        "import sys, numpy as np\n"
        "from terrainflight.vehicles import sysid\n"
        "t = np.arange(0, 10, 0.02); u = np.sign(np.sin(t))[:, None] * np.array([0.2, 0.1, 0.3])\n"
        "y = np.column_stack([sysid.simulate_first_order(u[:, i], 0.0, 0.02, 1.0, 0.2) for i in range(3)])\n"
        "log = sysid.AttitudeLog(t=t, cmd=u, att=y, airborne=np.ones(len(t), bool), source='mem')\n"
        "r = sysid.identify(log)\n"
        "assert abs(r.axes['roll'].first_order.params['tau'] - 0.2) < 1e-3\n"
        "assert 'matplotlib' not in sys.modules, 'matplotlib imported'\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_automatic_window_trims_quiet_ends(tmp_path):
    rng = np.random.default_rng(5)
    dt, n = 0.02, 2500  # 50 s: hover 0-10 s, manoeuvres 10-40 s, hover 40-50 s
    t = np.arange(n) * dt
    cmd = np.zeros((n, 3))
    busy = (t >= 10.0) & (t < 40.0)
    cmd[busy, 0] = random_steps(rng, int(busy.sum()), dt)
    cmd[busy, 1] = random_steps(rng, int(busy.sum()), dt)
    att = np.column_stack([sysid.simulate_first_order(cmd[:, i], 0.0, dt, 1.0, 0.2) for i in range(3)])
    att += rng.normal(0.0, 0.1 * DEG, att.shape)
    log = sysid.load_log(write_csv(tmp_path / "hover_steps.csv", t, cmd, att))
    a, b = sysid.select_window(log)
    assert 8.0 <= a <= 10.5 and 39.5 <= b <= 42.0, (a, b)
    result = sysid.identify(log)
    roll = result.axes["roll"].first_order
    assert roll is not None and within(roll.params["tau"], 0.2) and roll.vaf_validation > 0.95


def test_terrainflight_plan_accepts_the_identified_file(simulated_csv, tmp_path):
    path, truth = simulated_csv
    runner = CliRunner()
    res = runner.invoke(app, ["identify", str(path), "--out", str(tmp_path / "sim.yaml"), "--no-plot"])
    assert res.exit_code == 0, res.output + res.stderr
    mission = tmp_path / "m.yaml"
    data = {
        "terrain": {
            "synthetic": {"kind": "flat", "size_m": [100, 100], "resolution_m": 2.0},
            "footprint": {"enabled": False},
        },
        "waypoints": {"crs": "local", "points": [[-15, 0], [15, 0]]},
        "planner": {"nodes_per_segment": 40},
        "vehicle": {"file": "sim.yaml"},
    }
    mission.write_text(yaml.safe_dump(data))
    assert within(load_mission(mission).vehicle_params().planner_attitude.omega[1], truth["pitch"]["omega"])
    res = runner.invoke(app, ["plan", str(mission), "--out", str(tmp_path / "plan"), "--quiet"])
    assert res.exit_code == 0, res.output + res.stderr
    plan = json.loads((tmp_path / "plan" / "plan.json").read_text())
    assert plan["status"] in ("optimal", "acceptable")


def test_simulator_step_responses_identify_to_the_preset(tmp_path):
    """Identified from the simulator's step responses, tau agrees with the paper's Table 2 (the
    ``friends-paper`` preset, not values identified from this same simulator) within 5 %, the
    claim of the README; measured 3.7 / 0.7 / 0.05 % on roll / pitch / yaw."""
    from terrainflight import sim

    for i, axis in enumerate(sysid.AXES):
        csv_path = sim.attitude_step_response(FRIENDS_HEXACOPTER, axis, 0.2).write_csv(
            tmp_path / f"{axis}.csv"
        )
        result = sysid.identify(sysid.load_log(csv_path))
        fit = result.axes[axis]
        assert fit.identified_first and fit.first_order is not None, fit.reason_first
        assert fit.first_order.vaf > 0.98
        assert within(fit.first_order.params["tau"], FRIENDS_PAPER.mpc_attitude.tau[i], rel=0.05), axis
        assert within(fit.first_order.params["K"], 1.0, rel=0.05)
        others = [a for a in sysid.AXES if a != axis]
        assert all(result.axes[a].first_order is None for a in others)  # not excited: not fitted
        assert "too little excitation" in result.axes[others[0]].reason_first


def test_flight_csv_with_airborne_column_and_empty_cells(tmp_path):
    """The simulator's flight.csv: text columns, an airborne flag, no setpoint at first."""
    rng = np.random.default_rng(11)
    dt, n = 0.02, 2000  # 40 s: on the ground 0-5 s and 35-40 s
    t = np.arange(n) * dt
    air = (t >= 5.0) & (t < 35.0)
    cmd = np.zeros((n, 3))
    cmd[air, 0] = random_steps(rng, int(air.sum()), dt)
    cmd[air, 1] = random_steps(rng, int(air.sum()), dt)
    att = np.column_stack([sysid.simulate_first_order(cmd[:, i], 0.0, dt, 0.97, 0.16) for i in range(3)])
    lines = ["t,phase,roll,pitch,yaw,roll_cmd,pitch_cmd,yaw_cmd,airborne"]
    for k in range(n):
        c = ["", "", ""] if t[k] < 2.0 else [f"{v:.9g}" for v in cmd[k]]
        phase = "idle" if t[k] < 5.0 else ("track" if t[k] < 35.0 else "landed")
        lines.append(",".join([f"{t[k]:.9g}", phase, *(f"{v:.9g}" for v in att[k]), *c, str(int(air[k]))]))
    path = tmp_path / "flight.csv"
    path.write_text("\n".join(lines) + "\n")
    log = sysid.load_log(path)
    assert log.airborne_from == "airborne column" and log.t[0] == pytest.approx(2.0)
    a, b = sysid.select_window(log)
    assert 7.4 <= a <= 9.6 and 32.0 <= b <= 34.1, (a, b)
    fit = sysid.identify(log).axes["roll"].first_order
    assert fit is not None and within(fit.params["tau"], 0.16) and within(fit.params["K"], 0.97)
    bad = tmp_path / "bad.csv"
    bad.write_text(path.read_text().replace(",1\n", ",yes\n", 1))
    one_line_exit_2(
        ["identify", str(bad), "--out", str(tmp_path / "v.yaml")], "column airborne: not a number 'yes'"
    )


def test_resampling_rate_barely_changes_the_fit(ulog_dir):
    base = sysid.identify(sysid.load_log(ulog_dir / "ekf_failure.ulg"))
    fine = sysid.identify(sysid.load_log(ulog_dir / "ekf_failure.ulg", rate_hz=100.0))
    assert fine.log.dt == pytest.approx(0.01)
    for axis in ("roll", "pitch"):
        a, b = base.axes[axis].first_order, fine.axes[axis].first_order
        assert a is not None and b is not None
        assert within(b.params["tau"], a.params["tau"]) and within(b.params["K"], a.params["K"])
