"""Faults over MAVLink (issue 26 item 3): injected into `terrainflight sitl` as PX4 takes them,
reported as PX4 reports them, and `terrainflight offboard` reacting.

The SITL runs the hexacopter of the gentle-slope mission of ``test_link``; every client is a real
one over UDP on the loopback (pymavlink, MAVSDK's ``failure`` plugin).
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from terrainflight.link.esc_messages import (
    ESC_INFO_FIELDS,
    ESC_STATUS_FIELDS,
    crc_extra,
    esc_info,
    esc_status,
)
from terrainflight.link.fault_watch import FaultWatch
from terrainflight.link.px4 import LOITER, MainMode, mavlink, param_value_to_wire
from terrainflight.sim.log import FlightLog
from test_link import Client, flat_files, free_port, read_json, start, start_sitl, stop

pytestmark = [pytest.mark.integration, pytest.mark.xdist_group("sitl")]

__all__ = ["flat_files"]  # the module-scoped plan fixture, shared with test_link

M = mavlink
INJECT_AFTER_OFFBOARD_S = 4.0
"""Vehicle time from OFFBOARD accepted to the injection (hand-over done, the plan being flown) [s]."""
DETECT_WITHIN_S = 1.0
"""The bridge sees a fault within this vehicle time of its injection (SYS_STATUS at 5 Hz, the simulator's
rotor-failure detector within 0.3 s, LOCAL_POSITION_NED at 30 Hz) [s]."""
ESC_FAILURE_OVER_CURRENT = 1
"""``ESC_FAILURE_FLAGS`` bit of common.xml (this pymavlink's ``common`` has neither the enum nor ESC_INFO)."""
MIN_AGL_M = 2.0
"""Lowest height above the clearance surface, truth, from the injection to the landing (the mission's
window is 2.5..3.5 m; the fault climb goes up from there) [m]."""


def _set_failure_enabled(client: Client, value: int) -> None:
    """PARAM_SET ``SYS_FAILURE_EN`` (INT32, bytewise as PX4) and wait for its PARAM_VALUE."""
    client.params.pop("SYS_FAILURE_EN", None)
    wire = param_value_to_wire(value, M.MAV_PARAM_TYPE_INT32)
    client.conn.mav.param_set_send(1, 1, b"SYS_FAILURE_EN", wire, M.MAV_PARAM_TYPE_INT32)
    client.until(lambda: "SYS_FAILURE_EN" in client.params, 5, "SYS_FAILURE_EN echoed")


def _inject(client: Client, unit: int, kind: int, instance: int) -> int:
    return client.command(M.MAV_CMD_INJECT_FAILURE, unit, kind, instance, retries=2, timeout=6.0)


def _vehicle_t(client: Client) -> float:
    return client.msgs["ATTITUDE_QUATERNION"].time_boot_ms / 1000.0  # type: ignore[attr-defined]


def _health(client: Client) -> int:
    s = client.msgs["SYS_STATUS"]
    return int(s.onboard_control_sensors_health)  # type: ignore[attr-defined]


class FaultClient(Client):
    """The test client, keeping every STATUSTEXT and the latest ESC message of each batch."""

    def __init__(self, port: int) -> None:
        super().__init__(port)
        self.texts: list[str] = []
        self.esc: dict[tuple[str, int], Any] = {}

    def receive(self, kind: str, msg: Any) -> None:
        super().receive(kind, msg)
        if kind == "STATUSTEXT":
            self.texts.append(str(msg.text))
        elif kind in ("ESC_INFO", "ESC_STATUS"):
            self.esc[(kind, int(msg.index))] = msg


# --------------------------------------------------------------------------- #
# the SITL alone: the command, its gate, the reports
# --------------------------------------------------------------------------- #
def test_sitl_takes_inject_failure_as_px4_and_reports_motor_and_gps_faults(
    flat_files: tuple[Path, Path], tmp_path: Path
) -> None:
    mission_path, _ = flat_files
    port = free_port()
    client = FaultClient(port)
    sitl = start_sitl(mission_path, tmp_path, [port], 120, ["--speed", "2"])
    try:
        client.until(
            lambda: all(
                k in client.msgs for k in ("SYS_STATUS", "ESTIMATOR_STATUS", "ESC_INFO", "ESC_STATUS")
            ),
            30,
            "status messages",
        )
        present = int(client.msgs["SYS_STATUS"].onboard_control_sensors_present)  # type: ignore[attr-defined]
        assert present & M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS and present & M.MAV_SYS_STATUS_SENSOR_GPS
        assert _health(client) & M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        assert not client.msgs["ESTIMATOR_STATUS"].flags & M.ESTIMATOR_GPS_GLITCH  # type: ignore[attr-defined]
        # SYS_FAILURE_EN is 0 by default: PX4's MAVLink receiver answers DENIED
        client.conn.mav.param_request_read_send(1, 1, b"SYS_FAILURE_EN", -1)
        client.until(lambda: "SYS_FAILURE_EN" in client.params, 5, "SYS_FAILURE_EN")
        assert client.params["SYS_FAILURE_EN"] == 0
        motor_off = (M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, 2)
        assert _inject(client, *motor_off) == M.MAV_RESULT_DENIED
        _set_failure_enabled(client, 1)
        # airborne, holding
        assert client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert client.command(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
        client.until(
            lambda: (
                client.mode == LOITER
                and client.msgs["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_IN_AIR  # type: ignore[attr-defined]
            ),
            40,
            "take-off done",
        )
        z_before = client.msgs["LOCAL_POSITION_NED"].z  # type: ignore[attr-defined]
        # what the simulator does not model is UNSUPPORTED, as PX4's injectors answer it
        assert _inject(client, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, 0) == M.MAV_RESULT_UNSUPPORTED
        assert _inject(client, M.FAILURE_UNIT_SENSOR_BARO, M.FAILURE_TYPE_OFF, 0) == M.MAV_RESULT_UNSUPPORTED
        # motor 2 off: the failure detector sees it, SYS_STATUS clears MOTOR_OUTPUTS, a STATUSTEXT says it
        t_inject = _vehicle_t(client)
        assert _inject(client, *motor_off) == M.MAV_RESULT_ACCEPTED
        client.until(
            lambda: not _health(client) & M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS, 5, "MOTOR_OUTPUTS unhealthy"
        )
        assert _vehicle_t(client) - t_inject <= DETECT_WITHIN_S
        client.until(lambda: any(t.startswith("Motor failure detected") for t in client.texts), 3, "text")
        assert "Motor failure detected: motor 2" in client.texts
        # its ESC went offline at the injection, its telemetry reads 0 (PX4's FailureInjector)
        info, esc = client.esc[("ESC_INFO", 0)], client.esc[("ESC_STATUS", 0)]
        assert info.count == 6 and info.info == 0b111101 and list(info.failure_flags) == [0] * 4
        assert esc.rpm[1] == 0 and esc.voltage[1] == 0.0 and esc.current[1] == 0.0
        assert min(esc.rpm[0], esc.rpm[2], esc.rpm[3]) > 1000 and esc.voltage[0] > 10.0
        assert client.esc[("ESC_INFO", 4)].info == 0b111101
        # the hexacopter flies on five rotors, holding its height
        client.pump(3.0)
        assert client.mode == LOITER
        assert abs(client.msgs["LOCAL_POSITION_NED"].z - z_before) < 1.0  # type: ignore[attr-defined]
        # GPS wrong: the estimator flags a glitch and GPS is unhealthy until GPS ok
        assert _inject(client, M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_WRONG, 0) == M.MAV_RESULT_ACCEPTED
        client.until(
            lambda: bool(client.msgs["ESTIMATOR_STATUS"].flags & M.ESTIMATOR_GPS_GLITCH),  # type: ignore[attr-defined]
            4,
            "ESTIMATOR_GPS_GLITCH",
        )
        est = client.msgs["ESTIMATOR_STATUS"]
        assert not est.flags & M.ESTIMATOR_POS_HORIZ_ABS and est.pos_horiz_ratio > 1.0  # type: ignore[attr-defined]
        assert not _health(client) & M.MAV_SYS_STATUS_SENSOR_GPS
        assert _inject(client, M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_OK, 0) == M.MAV_RESULT_ACCEPTED
        client.until(
            lambda: not client.msgs["ESTIMATOR_STATUS"].flags & M.ESTIMATOR_GPS_GLITCH,  # type: ignore[attr-defined]
            4,
            "glitch cleared",
        )
        client.until(lambda: bool(_health(client) & M.MAV_SYS_STATUS_SENSOR_GPS), 2, "GPS healthy")
        assert client.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
        assert sitl.wait(90) == 0
    finally:
        stop(sitl)
        client.close()
    truth = read_json(tmp_path / "sitl" / "flight.json")
    assert truth["exit_status"] == "complete", truth["reason"]
    kinds = {e["kind"] for e in truth["events"]}
    assert {"fault", "fault_detected", "decision"} <= kinds
    assert any(e["detail"] == "mixer reallocated without rotor 1" for e in truth["events"])
    injected = truth["sitl"]["failures_injected"]
    assert [(i["unit"], i["type"], i["instance"]) for i in injected] == [
        motor_off,
        (M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_WRONG, 0),
        (M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_OK, 0),
    ]


def test_mavsdk_failure_plugin_is_disabled_until_sys_failure_en_then_stops_a_motor(
    flat_files: tuple[Path, Path], tmp_path: Path
) -> None:
    pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.failure import FailureAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.plugins.failure import FailureError, FailureResult, FailureType, FailureUnit

    mission_path, _ = flat_files
    port, p_client = free_port(), free_port()
    client = Client(p_client)
    sitl = start_sitl(mission_path, tmp_path, [port, p_client], 90, ["--speed", "2"])

    async def scenario() -> tuple[FailureResult, FailureResult]:
        mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await mav.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mav.first_autopilot(timeout_s=40.0)
        assert system is not None, "MAVSDK found no autopilot"
        failure, param = FailureAsync(system), ParamAsync(system)
        try:
            await failure.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 1)
            refused = FailureResult.SUCCESS
        except FailureError as exc:
            refused = exc.result
        await param.set_param_int("SYS_FAILURE_EN", 1)
        assert await param.get_param_int("SYS_FAILURE_EN") == 1
        # the plugin reads SYS_FAILURE_EN when it is created (a later change set by this client
        # does not reach the first one): a fresh one sees it enabled
        accepted = await FailureAsync(system).inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 1)
        return refused, accepted

    try:
        refused, accepted = asyncio.run(asyncio.wait_for(scenario(), 120))
        client.until(lambda: "HEARTBEAT" in client.msgs, 10, "heartbeat")
    finally:
        stop(sitl)
        client.close()
    # MAVSDK reads SYS_FAILURE_EN (an INT32 parameter) and does not send the command while it is 0
    # (DISABLED); when that read has not come back yet it sends it and the vehicle refuses (DENIED)
    assert refused in (FailureResult.DISABLED, FailureResult.DENIED)
    assert accepted == FailureResult.SUCCESS
    truth = read_json(tmp_path / "sitl" / "flight.json")
    assert [(i["unit"], i["type"], i["instance"]) for i in truth["sitl"]["failures_injected"]] == [
        (M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, 1)
    ]


# --------------------------------------------------------------------------- #
# the bridge reacting during an offboard flight
# --------------------------------------------------------------------------- #
def _fly_and_inject(
    flat_files: tuple[Path, Path], tmp_path: Path, unit: int, kind: int, instance: int
) -> tuple[dict, dict, float]:
    """Fly the plan with the bridge (lockstep SITL); inject the failure ``INJECT_AFTER_OFFBOARD_S`` into
    OFFBOARD from a second client; return the bridge's and the SITL's ``flight.json`` and the vehicle
    time of the injection [s]."""
    mission_path, plan_dir = flat_files
    p_bridge, p_client = free_port(), free_port()
    client = Client(p_client)
    sitl = start_sitl(mission_path, tmp_path, [p_bridge, p_client], 200, ["--speed", "0", "--lockstep"])
    bridge = start(
        [
            "offboard", str(plan_dir), "--connect", f"udpin:127.0.0.1:{p_bridge}",
            "--out", str(tmp_path / "bridge"), "--clock", "vehicle",
        ],
        tmp_path / "bridge.log",
    )  # fmt: skip
    try:
        client.until(lambda: client.mode is not None, 60, "heartbeat")
        _set_failure_enabled(client, 1)
        client.until(
            lambda: client.mode is not None and client.mode.main == MainMode.OFFBOARD, 240, "OFFBOARD"
        )
        t_off = _vehicle_t(client)
        client.until(lambda: _vehicle_t(client) >= t_off + INJECT_AFTER_OFFBOARD_S, 120, "the plan flown")
        t_inject = _vehicle_t(client)
        assert _inject(client, unit, kind, instance) == M.MAV_RESULT_ACCEPTED
        # exit 1: the flight ended 'aborted' (the plan was not flown to its end), the vehicle safe
        assert bridge.wait(300) == 1, (tmp_path / "bridge.log").read_text()[-3000:]
        assert sitl.wait(120) == 0
    finally:
        stop(bridge)
        stop(sitl)
        client.close()
    return (
        read_json(tmp_path / "bridge" / "flight.json"),
        read_json(tmp_path / "sitl" / "flight.json"),
        t_inject,
    )


def _check_response(bridge: dict, truth: dict, tmp_path: Path, t_inject: float, kinds: set[str]) -> None:
    """Detected in time, the trajectory stopped, climbed, held and landed clear of the terrain."""
    events = bridge["events"]
    detected = [e for e in events if e["kind"] == "fault_detected"]
    assert len(detected) == 1 and detected[0]["detail"].split(":")[0] in kinds, detected
    latency = detected[0]["t_vehicle"] - t_inject
    assert 0.0 <= latency <= DETECT_WITHIN_S, latency
    decision = next(e for e in events if e["kind"] == "decision")
    assert decision["detail"].startswith("stop the trajectory; climb")
    assert bridge["exit_status"] == "aborted" and bridge["reason"].endswith("; landed"), bridge["reason"]
    names = [p["name"] for p in bridge["phases"]]
    assert names[-2:] == ["fault_hold", "land"]
    # no setpoint after the detection: the SITL's offboard ended there
    assert truth["exit_status"] == "complete", truth["reason"]
    s = FlightLog.read(tmp_path / "sitl")
    after = s["t"] >= t_inject
    airborne = after & (s["airborne"] > 0.5) & ~s.rows_in(["land", "landed"])
    assert float(np.min(s["agl"][airborne])) >= MIN_AGL_M
    assert s.mode[-1] == "landed"
    b = FlightLog.read(tmp_path / "bridge")
    follow_or_handover = b.rows_in(["handover", "follow"])
    assert float(np.nanmax(b["t_vehicle"][follow_or_handover])) <= detected[0]["t_vehicle"] + 0.05


def test_bridge_climbs_holds_and_lands_when_a_motor_of_the_hexacopter_fails(
    flat_files: tuple[Path, Path], tmp_path: Path
) -> None:
    bridge, truth, t_inject = _fly_and_inject(
        flat_files, tmp_path, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, 3
    )
    _check_response(bridge, truth, tmp_path, t_inject, {"motor", "esc"})
    assert any(e["detail"] == "mixer reallocated without rotor 2" for e in truth["events"])


def test_bridge_climbs_holds_and_lands_on_a_gps_jump(flat_files: tuple[Path, Path], tmp_path: Path) -> None:
    bridge, truth, t_inject = _fly_and_inject(
        flat_files, tmp_path, M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_WRONG, 0
    )
    _check_response(bridge, truth, tmp_path, t_inject, {"gps", "position", "estimator"})


# --------------------------------------------------------------------------- #
# the messages and the watch without a vehicle
# --------------------------------------------------------------------------- #
def test_esc_messages_have_mavgens_wire_format_and_crc(tmp_path: Path) -> None:
    """ESC_INFO / ESC_STATUS as added to the dialect agree with what pymavlink's generator makes of
    their common.xml definitions (CRC extra, wire length), and survive a pack/decode round trip."""
    from pymavlink.generator import mavparse

    fields = {"ESC_INFO": ESC_INFO_FIELDS, "ESC_STATUS": ESC_STATUS_FIELDS}
    body = "".join(
        f'<message id="{290 + k}" name="{name}"><description>-</description>'
        + "".join(
            f'<field type="{t}{f"[{n}]" if n else ""}" name="{f}">-</field>' for f, t, n in fields[name]
        )
        + "</message>"
        for k, name in enumerate(fields)
    )
    xml = tmp_path / "esc.xml"
    xml.write_text(f'<?xml version="1.0"?><mavlink><version>3</version><messages>{body}</messages></mavlink>')
    parsed = {m.name: m for m in mavparse.MAVXML(str(xml), mavparse.PROTOCOL_2_0).message}
    for name, f in fields.items():
        cls = M.mavlink_map[parsed[name].id]
        assert cls.crc_extra == parsed[name].crc_extra == crc_extra(name, f)
        assert cls.unpacker.size == parsed[name].wire_length
    assert (parsed["ESC_INFO"].crc_extra, parsed["ESC_STATUS"].crc_extra) == (251, 10)
    mav = M.MAVLink(None, 1, 1)
    back = mav.decode(bytearray(esc_info(M, 4, 1234, 7, 6, 0b101111, [0, 1, 0, 0]).pack(mav)))
    assert (back.get_type(), back.index, back.count, back.info, back.failure_flags) == (
        "ESC_INFO",
        4,
        6,
        0b101111,
        [0, 1, 0, 0],
    )
    back = mav.decode(
        bytearray(esc_status(M, 0, 99, [1, -2, 3, 4], [16.0, 0.0, 16.5, 1.0], [1, 0, 2, 3]).pack(mav))
    )
    assert (back.get_type(), back.rpm, back.voltage, back.current) == (
        "ESC_STATUS",
        [1, -2, 3, 4],
        [16.0, 0.0, 16.5, 1.0],
        [1.0, 0.0, 2.0, 3.0],
    )


def test_fault_watch_reports_only_what_became_unhealthy_after_start() -> None:
    stamped = lambda msg: SimpleNamespace(msg=msg, wall=time.monotonic())  # noqa: E731
    bits = M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS

    def sys_status(health: int) -> SimpleNamespace:
        return stamped(
            SimpleNamespace(
                onboard_control_sensors_present=bits,
                onboard_control_sensors_enabled=bits,
                onboard_control_sensors_health=health,
            )
        )

    def esc_info(info: int, flags: list[int], index: int = 0) -> SimpleNamespace:
        return stamped(SimpleNamespace(index=index, count=6, info=info, failure_flags=flags))

    watch = FaultWatch()
    last = {
        "SYS_STATUS": sys_status(bits & ~M.MAV_SYS_STATUS_SENSOR_GPS),
        "ESC_INFO": esc_info(0b111111, [0] * 4),
    }
    assert watch.check(last, 1.0) is None  # before start: nothing
    watch.start(last)  # GPS unhealthy already (no fix yet): the vehicle's normal state
    assert watch.check(last, 1.0) is None
    # the message of ESCs 5-6 also says ESC 3 is offline: `info` is the bitmask of all of them
    last["ESC_INFO"] = esc_info(0b111011, [0] * 4, index=4)
    fault = watch.check(last, 2.0)
    assert fault is not None and (fault.kind, fault.detail, fault.t_vehicle) == (
        "esc",
        "ESC_INFO: ESC 3 offline",
        2.0,
    )
    last["ESC_INFO"] = esc_info(0b111111, [0, ESC_FAILURE_OVER_CURRENT, 0, 0])
    fault = watch.check(last, 3.0)
    assert fault is not None and fault.detail == "ESC_INFO: ESC 2 failure flags 0x0001"
    last["ESC_INFO"] = esc_info(0b111111, [0] * 4)
    last["SYS_STATUS"] = sys_status(
        bits & ~M.MAV_SYS_STATUS_SENSOR_GPS & ~M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    )
    fault = watch.check(last, 4.0)
    assert fault is not None and (fault.kind, fault.detail) == (
        "motor",
        "SYS_STATUS: motor outputs unhealthy",
    )
    last["SYS_STATUS"] = sys_status(bits & ~M.MAV_SYS_STATUS_SENSOR_GPS)
    last["ESTIMATOR_STATUS"] = stamped(SimpleNamespace(flags=M.ESTIMATOR_ATTITUDE | M.ESTIMATOR_GPS_GLITCH))
    fault = watch.check(last, 5.0)
    assert fault is not None and (fault.kind, fault.detail) == ("gps", "ESTIMATOR_STATUS: GPS glitch")
