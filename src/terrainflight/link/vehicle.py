"""The companion computer's view of a PX4 vehicle over one MAVLink link.

:class:`VehicleLink` keeps the latest of each message the bridge needs
(heartbeat, local position, odometry, attitude, home, landed state, parameter
values, command acknowledgements, the health and estimator status) with the
wall-clock time it arrived, queues the vehicle's ``STATUSTEXT`` lines, sends
the companion's own heartbeat at 1 Hz, and runs commands with PX4's
retransmission habit (a bounded number of tries, each waiting for the ACK).
Everything here is bounded in time.

Whatever the autopilot's side sends, the link keeps only samples that make
sense (:func:`sample_problem`): a position, velocity, attitude or home that is
not finite or out of range, a landed state or mode that does not exist, an
undecodable or truncated packet is rejected with a log line and counted
(``VehicleLink.rejected``), and the previous sample stays; the bridge then
sees the telemetry age grow and aborts to a hold when it is too old.
"""

from __future__ import annotations

import math
import select
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from terrainflight._util.rotations import quat_to_rotation
from terrainflight.link.frames import frd_to_flu, ned_to_enu, quat_ned_frd_to_enu_flu
from terrainflight.link.px4 import (
    AUTOPILOT_COMPONENT,
    ONBOARD_COMPONENT,
    Px4Mode,
    connect,
    finite,
    mavlink,
    param_value_from_wire,
)

M = mavlink
MAX_LOCAL_M = 1.0e5
"""A local position farther than this from the origin is nonsense [m]."""
MAX_SPEED_MPS = 100.0
"""A velocity faster than this is nonsense [m/s]."""
MAX_RATE_RADPS = 50.0
"""A body rate faster than this is nonsense [rad/s]."""
QUAT_NORM_TOL = 0.1
"""A quaternion whose norm differs from 1 by more than this is nonsense [-]."""
PX4_MAIN_MODES = range(1, 11)
"""PX4's main modes, MANUAL (1) to TERMINATION (10) (``px4_custom_mode.h``)."""
MAX_TEXTS = 100
"""``STATUSTEXT`` lines kept until taken (later ones are dropped) [-]."""
LANDED_STATES = range(M.MAV_LANDED_STATE_UNDEFINED, M.MAV_LANDED_STATE_LANDING + 1)


def _vector_ok(values: Any, limit: float) -> bool:
    a = np.asarray(values, float)
    return bool(np.all(np.isfinite(a)) and float(np.linalg.norm(a)) <= limit)


def _quat_ok(q: Any) -> bool:
    a = np.asarray(q, float)
    return bool(np.all(np.isfinite(a)) and abs(float(np.linalg.norm(a)) - 1.0) <= QUAT_NORM_TOL)


def sample_problem(msg: Any) -> str | None:
    """What is wrong with a message the bridge uses (None: usable).

    Checks the fields the bridge reads: positions, velocities, quaternions and
    rates finite and in range, home on the globe, a landed state and PX4 main
    mode that exist, a finite parameter value.
    """
    kind = msg.get_type()
    if kind == "LOCAL_POSITION_NED":
        if not _vector_ok([msg.x, msg.y, msg.z], MAX_LOCAL_M) or not _vector_ok(
            [msg.vx, msg.vy, msg.vz], MAX_SPEED_MPS
        ):
            return "position or velocity not finite or out of range"
    elif kind == "ODOMETRY":
        if not _vector_ok([msg.x, msg.y, msg.z], MAX_LOCAL_M) or not _vector_ok(
            [msg.vx, msg.vy, msg.vz], MAX_SPEED_MPS
        ):
            return "position or velocity not finite or out of range"
        if not _quat_ok(msg.q):
            return "quaternion not finite or not of unit norm"
    elif kind == "ATTITUDE_QUATERNION":
        if not _quat_ok([msg.q1, msg.q2, msg.q3, msg.q4]):
            return "quaternion not finite or not of unit norm"
        if not _vector_ok([msg.rollspeed, msg.pitchspeed, msg.yawspeed], MAX_RATE_RADPS):
            return "body rates not finite or out of range"
    elif kind == "HOME_POSITION":
        if not (abs(msg.latitude) <= 90e7 and abs(msg.longitude) <= 180e7):
            return "home off the globe"
        if not _vector_ok([msg.x, msg.y, msg.z], MAX_LOCAL_M):
            return "home's local position not finite or out of range"
    elif kind == "EXTENDED_SYS_STATE":
        if int(msg.landed_state) not in LANDED_STATES:
            return f"landed state {msg.landed_state} does not exist"
    elif kind == "HEARTBEAT":
        if msg.autopilot == M.MAV_AUTOPILOT_PX4 and msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            main = (int(msg.custom_mode) >> 16) & 0xFF
            if main not in PX4_MAIN_MODES:
                return f"PX4 main mode {main} does not exist"
    elif kind == "PARAM_VALUE":
        if not finite(float(msg.param_value)):
            return "parameter value not finite"
    return None


def _default_say(line: str) -> None:
    print(f"offboard: {line}", file=sys.stderr, flush=True)


@dataclass
class Stamped:
    """A received message and the wall-clock (monotonic) time it arrived [s]."""

    msg: Any
    wall: float


class VehicleLink:
    """One MAVLink link to an autopilot (system 1, component 1).

    Parameters
    ----------
    url : str
        pymavlink connection string (e.g. ``udpin:127.0.0.1:14540``, ``/dev/ttyUSB0,921600``).
    say : callable, optional
        ``say(line)`` for the log lines of rejected samples (default: stderr).
    """

    def __init__(self, url: str, say: Callable[[str], None] | None = None) -> None:
        self.url = url
        self.say = say or _default_say
        self.conn = connect(url, ONBOARD_COMPONENT)
        self.rejected: dict[str, int] = {}
        """Rejected packets and samples by message type (``malformed``: undecodable)."""
        self.last: dict[str, Stamped] = {}
        self.acks: dict[int, Stamped] = {}
        self.params: dict[str, float] = {}
        self.texts: list[tuple[int, str]] = []
        """``STATUSTEXT`` (severity, text) received and not yet taken by :meth:`take_texts`."""
        self.target_system = 1
        self._hb_next = 0.0

    # -- receiving ---------------------------------------------------------------- #
    def pump(self, timeout_s: float = 0.0) -> int:
        """Receive what has arrived, waiting up to ``timeout_s`` for the first packet; count of messages."""
        now = time.monotonic()
        if now >= self._hb_next:
            self._hb_next = now + 1.0
            self.heartbeat()
        port = getattr(self.conn, "port", None)
        if timeout_s > 0 and port is not None and hasattr(port, "fileno"):
            select.select([port], [], [], timeout_s)
        elif timeout_s > 0:
            time.sleep(timeout_s)
        n = 0
        for _ in range(1000):
            try:
                msg = self.conn.recv_msg()
            except Exception as exc:  # whatever arrives, a bad packet is one rejection
                self._reject("malformed", f"undecodable packet ({type(exc).__name__}: {exc})")
                continue
            if msg is None:
                break
            n += 1
            try:
                self._store(msg)
            except Exception as exc:
                self._reject(msg.get_type(), f"unreadable fields ({type(exc).__name__}: {exc})")
        return n

    def _reject(self, kind: str, detail: str) -> None:
        count = self.rejected.get(kind, 0) + 1
        self.rejected[kind] = count
        if count <= 3 or count % 1000 == 0:
            self.say(f"rejected {kind} from the vehicle ({count}x): {detail}")

    def _store(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._reject("malformed", "bad frame")
            return
        if msg.get_srcComponent() != AUTOPILOT_COMPONENT:
            return
        problem = sample_problem(msg)
        if problem is not None:
            self._reject(kind, problem)
            return
        now = time.monotonic()
        if kind == "HEARTBEAT":
            if msg.autopilot == M.MAV_AUTOPILOT_INVALID:
                return
            self.target_system = msg.get_srcSystem()
        elif kind == "COMMAND_ACK":
            self.acks[int(msg.command)] = Stamped(msg, now)
            return
        elif kind == "PARAM_VALUE":
            self.params[msg.param_id] = param_value_from_wire(msg.param_value, msg.param_type)
        elif kind == "STATUSTEXT" and len(self.texts) < MAX_TEXTS:
            self.texts.append((int(msg.severity), str(msg.text)))
        self.last[kind] = Stamped(msg, now)

    def take_texts(self) -> list[tuple[int, str]]:
        """The ``STATUSTEXT`` lines received since the last call."""
        out, self.texts = self.texts, []
        return out

    def age(self, kind: str) -> float:
        """Seconds since the last ``kind`` message arrived (inf if never)."""
        s = self.last.get(kind)
        return math.inf if s is None else time.monotonic() - s.wall

    def wait_for(self, kinds: tuple[str, ...], timeout_s: float) -> bool:
        """Pump until every message in ``kinds`` has arrived at least once, at most ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if all(k in self.last for k in kinds):
                return True
            self.pump(0.05)
        return all(k in self.last for k in kinds)

    # -- state -------------------------------------------------------------------- #
    @property
    def mode(self) -> Px4Mode | None:
        """The vehicle's PX4 mode from its last heartbeat."""
        hb = self.last.get("HEARTBEAT")
        return None if hb is None else Px4Mode.from_custom_mode(int(hb.msg.custom_mode))

    @property
    def armed(self) -> bool:
        """Armed flag of the last heartbeat."""
        hb = self.last.get("HEARTBEAT")
        return hb is not None and bool(hb.msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def landed_state(self) -> int | None:
        """``EXTENDED_SYS_STATE.landed_state`` (None before the first one)."""
        s = self.last.get("EXTENDED_SYS_STATE")
        return None if s is None else int(s.msg.landed_state)

    @property
    def base_mode(self) -> int:
        """Base mode for DO_SET_MODE: custom-mode flag, plus armed when armed (as MAVSDK sends it)."""
        return M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)

    def local_state(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        """Vehicle time [s], position and velocity (local NED) from LOCAL_POSITION_NED, else ODOMETRY."""
        lpn = self.last.get("LOCAL_POSITION_NED")
        odo = self.last.get("ODOMETRY")
        if lpn is not None and (odo is None or lpn.wall >= odo.wall - 0.1):
            m = lpn.msg
            return m.time_boot_ms / 1000.0, np.array([m.x, m.y, m.z]), np.array([m.vx, m.vy, m.vz])
        if odo is not None and odo.msg.frame_id == M.MAV_FRAME_LOCAL_NED:
            m = odo.msg
            v = np.array([m.vx, m.vy, m.vz])
            if m.child_frame_id == M.MAV_FRAME_BODY_FRD:
                v = np.asarray(quat_to_rotation(np.asarray(m.q, float)), float) @ v
            return m.time_usec / 1e6, np.array([m.x, m.y, m.z]), v
        return None

    def attitude(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        """Vehicle time [s], quaternion body FLU -> ENU and body rates FLU [rad/s]."""
        a = self.last.get("ATTITUDE_QUATERNION")
        if a is None:
            return None
        m = a.msg
        q = quat_ned_frd_to_enu_flu(np.array([m.q1, m.q2, m.q3, m.q4]))
        w = frd_to_flu(np.array([m.rollspeed, m.pitchspeed, m.yawspeed]))
        return m.time_boot_ms / 1000.0, q, w

    def telemetry_age(self) -> float:
        """Age of the older of the position and attitude streams [s]."""
        pos = min(self.age("LOCAL_POSITION_NED"), self.age("ODOMETRY"))
        return max(pos, self.age("ATTITUDE_QUATERNION"))

    # -- sending ------------------------------------------------------------------ #
    def heartbeat(self) -> None:
        """The companion's heartbeat (onboard controller, no autopilot)."""
        self.conn.mav.heartbeat_send(
            M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
        )

    def command(self, cmd: int, *params: float, tries: int = 3, wait_s: float = 1.0) -> int | None:
        """Send COMMAND_LONG ``cmd`` (7 params, missing ones NaN) until acknowledged; the result or None."""
        p = [*params, *([math.nan] * (7 - len(params)))]
        for attempt in range(tries):
            sent = time.monotonic()
            self.conn.mav.command_long_send(self.target_system, AUTOPILOT_COMPONENT, cmd, attempt, *p)
            end = sent + wait_s
            while time.monotonic() < end:
                self.pump(0.02)
                ack = self.acks.get(cmd)
                if ack is not None and ack.wall >= sent:
                    if ack.msg.result == M.MAV_RESULT_IN_PROGRESS:
                        end = time.monotonic() + wait_s
                        continue
                    return int(ack.msg.result)
        return None

    def command_int(
        self,
        cmd: int,
        frame: int,
        p1_4: tuple[float, float, float, float],
        lat: float,
        lon: float,
        alt: float,
    ) -> int | None:
        """Send COMMAND_INT ``cmd`` (latitude/longitude [deg] as degrees * 1e7, ``alt`` [m] in ``frame``)
        up to three times until acknowledged; the result or None."""
        for _ in range(3):
            sent = time.monotonic()
            self.conn.mav.command_int_send(
                self.target_system, AUTOPILOT_COMPONENT, frame, cmd, 0, 0, *p1_4,
                round(lat * 1e7), round(lon * 1e7), float(alt),
            )  # fmt: skip
            while time.monotonic() < sent + 1.0:
                self.pump(0.02)
                ack = self.acks.get(cmd)
                if ack is not None and ack.wall >= sent and ack.msg.result != M.MAV_RESULT_IN_PROGRESS:
                    return int(ack.msg.result)
        return None

    def set_mode(self, mode: Px4Mode, tries: int = 3, wait_s: float = 1.0) -> int | None:
        """MAV_CMD_DO_SET_MODE to a PX4 mode; the ACK result or None."""
        return self.command(
            M.MAV_CMD_DO_SET_MODE, self.base_mode, mode.main, mode.sub, tries=tries, wait_s=wait_s
        )

    def read_param(self, name: str, tries: int = 3, wait_s: float = 1.0) -> float | None:
        """PARAM_REQUEST_READ ``name``; its value or None when the vehicle does not answer."""
        self.params.pop(name, None)
        for _ in range(tries):
            self.conn.mav.param_request_read_send(self.target_system, AUTOPILOT_COMPONENT, name.encode(), -1)
            end = time.monotonic() + wait_s
            while time.monotonic() < end:
                self.pump(0.02)
                if name in self.params:
                    return self.params[name]
        return None

    def request_message(self, msg_id: int) -> None:
        """Ask for one message (MAV_CMD_REQUEST_MESSAGE) without waiting for the ACK."""
        self.conn.mav.command_long_send(
            self.target_system, AUTOPILOT_COMPONENT, M.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, *([math.nan] * 6)
        )

    def send_attitude_target(self, time_boot_ms: int, q_ned: np.ndarray, thrust: float) -> None:
        """SET_ATTITUDE_TARGET: attitude + normalized thrust, body rates ignored (type_mask 7)."""
        ignore_rates = (
            M.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | M.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | M.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
        )
        self.conn.mav.set_attitude_target_send(
            int(time_boot_ms) & 0xFFFFFFFF,
            self.target_system,
            AUTOPILOT_COMPONENT,
            ignore_rates,
            [float(c) for c in q_ned],
            0.0,
            0.0,
            0.0,
            float(thrust),
        )

    def close(self) -> None:
        """Close the link."""
        self.conn.close()


def enu_state(origin: np.ndarray, p_ned: np.ndarray, v_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity in the plan's local ENU frame from local NED about ``origin`` (ENU) [m]."""
    return origin + ned_to_enu(p_ned), ned_to_enu(v_ned)
