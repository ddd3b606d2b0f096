"""The MAVLink link over real UDP on the loopback: `terrainflight sitl` and `terrainflight offboard`.

Every vehicle and bridge runs in its own process on its own free port (bound
to port 0 first), so the tests run in parallel; every wait is bounded.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from terrainflight.link.frames import attitude_setpoint_quat
from terrainflight.link.px4 import LOITER, OFFBOARD, MainMode, Px4Mode, connect, mavlink

# one SITL or bridge at a time: two of them on one loaded machine starve each other of the
# loopback and the CPU the vehicle needs to answer in time
pytestmark = [pytest.mark.integration, pytest.mark.xdist_group("sitl")]

M = mavlink
REPO = Path(__file__).resolve().parents[1]

FLAT_MISSION = {
    "name": "link-slope",
    "terrain": {"synthetic": {"kind": "slope", "slope_deg": 3.0, "size_m": [60, 40], "resolution_m": 2.0}},
    "waypoints": {"crs": "local", "points": [[-6, 0], [6, 2]]},
    "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 3.5},
    "wind": {"mean_mps": [2.0, 0.0, 0.0], "turbulence": "light", "seed": 2},
    "simulation": {"seed": 4},
}


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def subprocess_env() -> dict[str, str]:
    """The environment of a child ``terrainflight`` process: this checkout's sources first on its path."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), env.get("PYTHONPATH", "")])
    return env


def start(args: list[str], log: Path, ignore_sigint: bool = False) -> subprocess.Popen[bytes]:
    """``terrainflight ARGS`` in a child process; ``ignore_sigint`` starts it as a shell starts a
    background job, with SIGINT ignored (the child inherits that)."""
    fh = log.open("wb")
    return subprocess.Popen(
        [sys.executable, "-m", "terrainflight", *args],
        stdout=fh,
        stderr=subprocess.STDOUT,
        env=subprocess_env(),
        preexec_fn=(lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if ignore_sigint else None,
    )


def start_sitl(
    mission_path: Path, tmp_path: Path, ports: list[int], timeout_s: int, extra: list[str] | None = None
) -> subprocess.Popen[bytes]:
    """``terrainflight sitl`` with one link per port, its output in ``tmp_path / "sitl"``, its log beside it."""
    links = [a for port in ports for a in ("--listen", f"udpout:127.0.0.1:{port}")]
    args = ["sitl", str(mission_path), *links, "--out", str(tmp_path / "sitl"), "--timeout", str(timeout_s)]
    args.append("--exit-on-land")  # the tests wait for the vehicle to end after its landing
    return start([*args, *(extra or [])], tmp_path / "sitl.log")


def stop(proc: subprocess.Popen[bytes], timeout: float = 20.0) -> int:
    """SIGINT (the SITL writes its log), then wait; kill if it does not end."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


class Client:
    """A raw pymavlink ground station on its own udpin port (the test's eyes and hands)."""

    def __init__(self, port: int) -> None:
        self.conn = connect(f"udpin:127.0.0.1:{port}", 190, system=245)
        self.hb: object | None = None
        self.msgs: dict[str, object] = {}
        self.acks: dict[int, int] = {}
        self.params: dict[str, float] = {}

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            msg = self.conn.recv_msg()
            if msg is None:
                if time.monotonic() >= end:
                    return
                time.sleep(0.002)
                continue
            if msg.get_srcComponent() != 1:
                continue
            self.receive(msg.get_type(), msg)

    def receive(self, kind: str, msg: Any) -> None:
        """Keep one message of the autopilot: the latest of each kind, the ACKs and parameters."""
        self.msgs[kind] = msg
        if kind == "COMMAND_ACK":
            self.acks[int(msg.command)] = int(msg.result)
        elif kind == "PARAM_VALUE":
            self.params[msg.param_id] = float(msg.param_value)

    def until(self, cond: Callable[[], bool], timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < end, f"timed out waiting for {what}"
            self.pump(0.02)

    @property
    def mode(self) -> Px4Mode | None:
        hb = self.msgs.get("HEARTBEAT")
        return None if hb is None else Px4Mode.from_custom_mode(hb.custom_mode)  # type: ignore[attr-defined]

    def command(self, cmd: int, *p: float, timeout: float = 3.0, retries: int = 0) -> int:
        """Send ``COMMAND_LONG`` and wait for its ACK; with ``retries``, resend it (confirmation
        counted up, as the MAVLink command protocol does) when no ACK came within its share of
        ``timeout`` [s]."""
        self.acks.pop(cmd, None)
        params = [*p, *([math.nan] * (7 - len(p)))]
        for confirmation in range(retries + 1):
            self.conn.mav.command_long_send(1, 1, cmd, confirmation, *params)
            try:
                self.until(lambda: cmd in self.acks, timeout / (retries + 1), f"ACK of command {cmd}")
                break
            except AssertionError:
                if confirmation == retries:
                    raise
        return self.acks[cmd]

    def set_mode(self, mode: Px4Mode) -> int:
        return self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode.main, mode.sub)

    def setpoint(self, thrust: float, yaw_enu: float = 0.0) -> None:
        q = attitude_setpoint_quat(0.0, 0.0, yaw_enu)
        self.conn.mav.set_attitude_target_send(0, 1, 1, 7, [float(c) for c in q], 0, 0, 0, thrust)

    def close(self) -> None:
        self.conn.close()


@pytest.fixture(scope="module")
def flat_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The gentle-slope mission file and its plan folder (plan.json, trajectory.csv, terrain.npz)."""
    from terrainflight.config import mission_from_dict
    from terrainflight.flight import require_ok
    from terrainflight.io.plan_files import write_plan
    from terrainflight.planning.mission import mission_terrain, plan_mission

    folder = tmp_path_factory.mktemp("link_flat")
    mission_path = folder / "mission.yaml"
    mission_path.write_text(yaml.safe_dump(FLAT_MISSION))
    mission = mission_from_dict(FLAT_MISSION, source=mission_path)
    plan = require_ok(plan_mission(mission, mission_terrain(mission)), folder / "plan")
    write_plan(plan, folder / "plan")
    return mission_path, folder / "plan"


def read_json(path: Path) -> dict:
    return json.loads(path.read_text())


# --------------------------------------------------------------------------- #
# the SITL alone, driven by a raw MAVLink client
# --------------------------------------------------------------------------- #
def test_sitl_accepts_offboard_on_a_fresh_setpoint_as_px4_and_holds_on_loss(
    flat_files: tuple[Path, Path], tmp_path: Path
) -> None:
    mission_path, _ = flat_files
    port = free_port()
    client = Client(port)
    sitl = start_sitl(mission_path, tmp_path, [port], 90)
    try:
        client.until(lambda: client.mode is not None, 30, "the vehicle's heartbeat")
        hb = client.msgs["HEARTBEAT"]
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        client.conn.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
        client.until(lambda: "MPC_THR_HOVER" in client.params, 5, "MPC_THR_HOVER")
        hover = client.params["MPC_THR_HOVER"]
        assert 0.05 < hover < 0.95
        # refused on the ground without any setpoint (PX4's offboardCheck: no offboard signal)
        assert client.set_mode(OFFBOARD) == M.MAV_RESULT_TEMPORARILY_REJECTED
        assert client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert client.command(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
        client.until(
            lambda: (
                client.mode == LOITER
                and client.msgs["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_IN_AIR
            ),  # type: ignore[attr-defined]
            30,
            "take-off done (AUTO.LOITER, in air)",
        )
        yaw_ned = client.msgs["ATTITUDE_QUATERNION"]
        q = [yaw_ned.q1, yaw_ned.q2, yaw_ned.q3, yaw_ned.q4]  # type: ignore[attr-defined]
        yaw_enu = math.pi / 2 - math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
        # 0.5 s of setpoints, then 1.5 s of silence: the last one is older than COM_OF_LOSS_T, refused
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.5:
            client.setpoint(hover, yaw_enu)
            client.pump(0.05)
        client.pump(1.5)
        assert client.set_mode(OFFBOARD) == M.MAV_RESULT_TEMPORARILY_REJECTED
        # a fresh setpoint is enough, as on PX4 (no streaming time required)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.2:
            client.setpoint(hover, yaw_enu)
            client.pump(0.05)
        assert client.set_mode(OFFBOARD) == M.MAV_RESULT_ACCEPTED
        t1 = time.monotonic()
        while time.monotonic() - t1 < 1.5:
            client.setpoint(hover, yaw_enu)
            client.pump(0.05)
        assert client.mode is not None and client.mode.main == MainMode.OFFBOARD
        # stop the setpoints: the vehicle holds on its own (COM_OF_LOSS_T = 1 s)
        client.until(lambda: client.mode == LOITER, 4.0, "hold after setpoint loss")
        assert client.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
        assert sitl.wait(60) == 0
    finally:
        stop(sitl)
        client.close()
    truth = read_json(tmp_path / "sitl" / "flight.json")
    assert truth["exit_status"] == "complete", truth["reason"]
    assert truth["sitl"]["offboard_rejections"] == 2
    (loss,) = truth["sitl"]["offboard_losses"]
    assert 0.9 <= loss["t"] - loss["last_setpoint_t"] <= 1.1
    names = [p["name"] for p in truth["phases"]]
    assert names == ["ground", "takeoff", "hold", "offboard", "hold", "land", "landed"]


def test_offboard_with_a_plan_far_from_the_vehicle_exits_2_before_arming(
    flat_files: tuple[Path, Path], tmp_path: Path
) -> None:
    mission_path, plan_dir = flat_files
    port = free_port()
    out = tmp_path / "bridge"
    sitl = start_sitl(mission_path, tmp_path, [port], 60, ["--start", "20,-12"])
    try:
        res = subprocess.run(
            [
                sys.executable,
                "-m",
                "terrainflight",
                "offboard",
                str(plan_dir),
                "--connect",
                f"udpin:127.0.0.1:{port}",
                "--out",
                str(out),
                "--connect-timeout",
                "30",
            ],
            capture_output=True,
            text=True,
            timeout=90,
            env=subprocess_env(),
        )
    finally:
        stop(sitl)
    assert res.returncode == 2, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("terrainflight: error: pre-flight: the plan starts") and "from the vehicle" in last
    assert "Traceback" not in res.stderr
    assert not out.exists() or not any(out.iterdir())
    truth = read_json(tmp_path / "sitl" / "flight.json")
    assert not any(e["detail"] == "armed" for e in truth["events"])
    assert all(p["name"] == "ground" for p in truth["phases"])


# --------------------------------------------------------------------------- #
# bridge and SITL together
# --------------------------------------------------------------------------- #
def start_sitl_and_bridge(
    mission_path: Path,
    plan_dir: Path,
    tmp_path: Path,
    p_bridge: int,
    p_client: int,
    extra_sitl: list[str] | None = None,
) -> tuple[subprocess.Popen[bytes], subprocess.Popen[bytes]]:
    """``terrainflight sitl`` with a link to the bridge and one to a client, and the bridge on the first.

    Outputs in ``tmp_path / "sitl"`` and ``tmp_path / "bridge"``, logs beside them.
    """
    sitl = start_sitl(mission_path, tmp_path, [p_bridge, p_client], 120, extra_sitl)
    bridge = start(
        [
            "offboard",
            str(plan_dir),
            "--connect",
            f"udpin:127.0.0.1:{p_bridge}",
            "--out",
            str(tmp_path / "bridge"),
        ],
        tmp_path / "bridge.log",
    )
    return sitl, bridge


@contextlib.contextmanager
def _fly_until_offboard(
    mission_path: Path, plan_dir: Path, tmp_path: Path, extra_sitl: list[str] | None = None
) -> Iterator[tuple[subprocess.Popen[bytes], subprocess.Popen[bytes], Client]]:
    """Start SITL (bridge link + a client link) and bridge; yield once the client sees OFFBOARD."""
    p_bridge, p_client = free_port(), free_port()
    client = Client(p_client)
    sitl, bridge = start_sitl_and_bridge(mission_path, plan_dir, tmp_path, p_bridge, p_client, extra_sitl)
    try:
        client.until(
            lambda: client.mode is not None and client.mode.main == MainMode.OFFBOARD, 90, "OFFBOARD"
        )
        yield sitl, bridge, client
    finally:
        stop(bridge)
        stop(sitl)
        client.close()


@pytest.mark.slow
def test_killing_the_bridge_mid_flight_makes_the_sitl_hold(
    flat_files: tuple[Path, Path], tmp_path: Path
) -> None:
    mission_path, plan_dir = flat_files
    with _fly_until_offboard(mission_path, plan_dir, tmp_path) as (sitl, bridge, client):
        client.pump(1.5)
        bridge.kill()
        killed = time.monotonic()
        bridge.wait(10)
        client.until(lambda: client.mode == LOITER, 4.0, "hold after the bridge died")
        # the heartbeat comes at 1 Hz: the mode is seen up to 1 s after the switch
        assert time.monotonic() - killed < 1.5 + 1.0 + 0.3
        assert client.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
        assert sitl.wait(60) == 0
    truth = read_json(tmp_path / "sitl" / "flight.json")
    assert truth["exit_status"] == "complete", truth["reason"]
    (loss,) = truth["sitl"]["offboard_losses"]
    assert loss["t"] - loss["last_setpoint_t"] <= 1.5
    assert truth["agl"]["min_m"] > 2.0


@pytest.mark.slow
def test_bridge_aborts_to_hold_when_telemetry_stops(flat_files: tuple[Path, Path], tmp_path: Path) -> None:
    mission_path, plan_dir = flat_files
    with _fly_until_offboard(mission_path, plan_dir, tmp_path) as (sitl, bridge, client):
        client.pump(1.0)
        sitl.send_signal(signal.SIGSTOP)  # the vehicle falls silent (its clock stops too)
        try:
            code = bridge.wait(20)
        finally:
            sitl.send_signal(signal.SIGCONT)
        assert code == 1
        # the bridge's hold command waited in the vehicle's socket: it holds at once
        client.until(lambda: client.mode == LOITER, 3.0, "hold commanded by the bridge")
        assert client.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
        assert sitl.wait(60) == 0
    flight = read_json(tmp_path / "bridge" / "flight.json")
    assert flight["exit_status"] == "aborted"
    assert flight["reason"].startswith("telemetry stale")
    assert any(e["kind"] == "abort" for e in flight["events"])
    truth = read_json(tmp_path / "sitl" / "flight.json")
    assert any("AUTO.LOITER commanded" in e["detail"] for e in truth["events"])
    assert truth["sitl"]["offboard_losses"] == []  # it held on the command, not on a timeout


# --------------------------------------------------------------------------- #
# the whole flight: bridge vs in-process
# --------------------------------------------------------------------------- #
@pytest.mark.slow
def test_demo_sized_mission_over_udp_tracks_within_twice_the_in_process_flight(tmp_path: Path) -> None:
    from terrainflight.flight import demo_mission, fly_mission, require_ok, summarize_flight
    from terrainflight.io.plan_files import write_plan
    from terrainflight.planning.mission import mission_terrain, plan_mission
    from terrainflight.sim.log import FlightLog

    mission = demo_mission(short=True)
    terrain = mission_terrain(mission)
    plan = require_ok(plan_mission(mission, terrain), tmp_path / "plan")
    write_plan(plan, tmp_path / "plan")
    data = mission.model_dump(mode="json")
    data.pop("source")
    data["terrain"]["dem"] = str(mission.dem_path())
    (tmp_path / "mission.yaml").write_text(yaml.safe_dump(data))
    inproc = summarize_flight(mission, plan, fly_mission(mission, plan, terrain))
    assert inproc.exit_status == "complete"

    port = free_port()
    sitl = start_sitl(tmp_path / "mission.yaml", tmp_path, [port], 300, ["--speed", "0", "--lockstep"])
    try:
        bridge = subprocess.run(
            [
                sys.executable,
                "-m",
                "terrainflight",
                "offboard",
                str(tmp_path / "plan"),
                "--connect",
                f"udpin:127.0.0.1:{port}",
                "--out",
                str(tmp_path / "bridge"),
                "--clock",
                "vehicle",
            ],
            capture_output=True,
            text=True,
            timeout=400,
            env=subprocess_env(),
        )
        assert bridge.returncode == 0, bridge.stderr[-2000:]
        assert sitl.wait(120) == 0
    finally:
        stop(sitl)
    truth = read_json(tmp_path / "sitl" / "flight.json")
    assert truth["exit_status"] == "complete", truth["reason"]
    names = [p["name"] for p in truth["phases"]]
    assert names[:2] == ["ground", "takeoff"] and "offboard" in names and names[-2:] == ["land", "landed"]
    # tracking on the SITL's truth at the bridge's reference times
    b, s = FlightLog.read(tmp_path / "bridge"), FlightLog.read(tmp_path / "sitl")
    rows = b.rows_in(["follow"])
    tv = b["t_vehicle"][rows]
    true_p = np.column_stack([np.interp(tv, s["t"], s[a]) for a in "xyz"])
    ref = np.column_stack([b[f"{a}_ref"][rows] for a in "xyz"])
    err = np.linalg.norm(true_p - ref, axis=1)
    rms = float(np.sqrt(np.mean(err**2)))
    assert tv[-1] - tv[0] >= plan.duration - 0.5
    assert rms <= 2.0 * inproc.tracking.rms_m, (rms, inproc.tracking.rms_m)
    # no terrain violation: the truth stays inside the height window after hand-over
    off = s.rows_in(["offboard"]) & (s["airborne"] > 0.5)
    assert float(np.min(s["agl"][off])) >= mission.altitude.min_m - 0.3
    # the bridge's folder is a result folder: report and export work on it
    for args in (
        ["report", str(tmp_path / "bridge")],
        ["export", str(tmp_path / "bridge"), "--format", "kml"],
    ):
        res = subprocess.run(
            [sys.executable, "-m", "terrainflight", *args],
            capture_output=True,
            text=True,
            timeout=300,
            env=subprocess_env(),
        )
        assert res.returncode == 0, res.stderr[-2000:]


# --------------------------------------------------------------------------- #
# bad input: one line, exit 2, nothing written
# --------------------------------------------------------------------------- #
def test_bad_input_is_one_line_and_exit_2(flat_files: tuple[Path, Path], tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from terrainflight.app.cli import app

    mission_path, plan_dir = flat_files
    runner = CliRunner()
    cases = [
        (
            ["offboard", str(tmp_path / "nope"), "--out", str(tmp_path / "o1")],
            "folder or plan file not found",
        ),
        (["offboard", str(plan_dir), "--out", str(tmp_path / "o2"), "--end", "crash"], "--end"),
        (["offboard", str(plan_dir), "--out", str(tmp_path / "o3"), "--connect", "bogus:xyz"], "bogus:xyz"),
        (["sitl", str(mission_path), "--out", str(tmp_path / "o4"), "--start", "3;4"], "--start"),
        (["sitl", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o5")], "missing.yaml"),
    ]
    for args, needle in cases:
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        lines = [line for line in res.output.strip().splitlines() if line]
        assert len(lines) == 1 and lines[0].startswith("terrainflight: error:") and needle in lines[0], lines
        assert not any(tmp_path.glob("o*/flight.json"))


def test_sigint_ends_a_sitl_started_as_a_background_job_and_its_log_is_written(
    flat_files: tuple[Path, Path], tmp_path: Path
) -> None:
    """A shell's background job ignores SIGINT; the SITL takes it anyway: it ends and writes its log."""
    mission_path, _ = flat_files
    port = free_port()
    args = [
        "sitl",
        str(mission_path),
        "--listen",
        f"udpout:127.0.0.1:{port}",
        "--out",
        str(tmp_path / "sitl"),
    ]
    sitl = start([*args, "--timeout", "60"], tmp_path / "sitl.log", ignore_sigint=True)
    try:
        deadline = time.monotonic() + 60
        while "vehicle ready" not in (tmp_path / "sitl.log").read_text() and time.monotonic() < deadline:
            assert sitl.poll() is None, (tmp_path / "sitl.log").read_text()
            time.sleep(0.2)
        time.sleep(1.0)
        sitl.send_signal(signal.SIGINT)
        code = sitl.wait(30)
    finally:
        if sitl.poll() is None:
            sitl.kill()
    assert code == 1, (tmp_path / "sitl.log").read_text()  # stopped before a landing: aborted
    truth = read_json(tmp_path / "sitl" / "flight.json")
    assert truth["exit_status"] == "aborted" and "interrupted" in truth["reason"]
