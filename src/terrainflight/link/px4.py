"""PX4's MAVLink conventions that both ends of the link rely on.

* ``HEARTBEAT.custom_mode`` packs PX4's main mode into byte 2 and its sub
  mode into byte 3; ``MAV_CMD_DO_SET_MODE`` carries them unpacked as
  param2 / param3 with ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` in param1.
* Identities: the autopilot is component 1 (``MAV_COMP_ID_AUTOPILOT1``), a
  companion computer component 191 (``MAV_COMP_ID_ONBOARD_COMPUTER``).
* Parameters used here: ``MPC_THR_HOVER`` (hover thrust, 0..1),
  ``COM_OF_LOSS_T`` (offboard setpoint loss time [s]), ``COM_OBL_RC_ACT``
  (what to do on loss), ``MIS_TAKEOFF_ALT`` (take-off height [m]).

Opening connections (:func:`connect`) also lives here: MAVLink 2 from the
first packet with the ``common`` dialect on each link (pymavlink's process-wide
dialect left alone), and a ``udpout`` socket bound to the loopback so that
nothing listens on other interfaces. The dialect gets ``ESC_INFO`` and
``ESC_STATUS`` where pymavlink lacks them (:mod:`~terrainflight.link.esc_messages`).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from terrainflight.errors import InputError
from terrainflight.link.esc_messages import register

register(mavlink)  # ESC_INFO / ESC_STATUS, which this pymavlink's common module lacks

# ``mavlink``: the MAVLink 2 ``common`` dialect module (message classes and enums), used by
# every link this package opens, whatever pymavlink's process-wide dialect is.

AUTOPILOT_COMPONENT = 1
ONBOARD_COMPONENT = 191
VEHICLE_SYSTEM = 1


class MainMode(IntEnum):
    """PX4 main modes (``custom_mode`` byte 2)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoMode(IntEnum):
    """PX4 AUTO sub modes (``custom_mode`` byte 3)."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


@dataclass(frozen=True)
class Px4Mode:
    """A PX4 flight mode: main mode and (for AUTO) sub mode."""

    main: int
    sub: int = 0

    @property
    def custom_mode(self) -> int:
        """The packed ``HEARTBEAT.custom_mode``."""
        return (self.main << 16) | (self.sub << 24)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Px4Mode:
        """Unpack ``HEARTBEAT.custom_mode``."""
        return cls((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)

    @property
    def name(self) -> str:
        """PX4's name, e.g. ``OFFBOARD``, ``AUTO.LOITER``."""
        try:
            main = MainMode(self.main).name
        except ValueError:
            return f"MODE{self.main}.{self.sub}"
        if self.main == MainMode.AUTO:
            try:
                return f"AUTO.{AutoMode(self.sub).name}"
            except ValueError:
                return f"AUTO.{self.sub}"
        return main


OFFBOARD = Px4Mode(MainMode.OFFBOARD)
POSCTL = Px4Mode(MainMode.POSCTL)
TAKEOFF = Px4Mode(MainMode.AUTO, AutoMode.TAKEOFF)
LOITER = Px4Mode(MainMode.AUTO, AutoMode.LOITER)
LAND = Px4Mode(MainMode.AUTO, AutoMode.LAND)
MISSION_AUTO = Px4Mode(MainMode.AUTO, AutoMode.MISSION)
RTL = Px4Mode(MainMode.AUTO, AutoMode.RTL)


def finite(*values: float) -> bool:
    """Whether every value is a finite int or float (a MAVLink float field that can be used)."""
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def for_autopilot(msg: Any) -> bool:
    """Whether a message is addressed to the autopilot (system 1 / component 1, or broadcast).

    Messages without target fields count as addressed to everyone.
    """
    return getattr(msg, "target_system", 1) in (0, VEHICLE_SYSTEM) and getattr(
        msg, "target_component", 1
    ) in (0, AUTOPILOT_COMPONENT)


def param_value_to_wire(value: float, param_type: int) -> float:
    """PX4's bytewise parameter encoding: an INT32 travels as its bits in the float field."""
    if param_type == mavlink.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def param_value_from_wire(wire: float, param_type: int) -> float:
    """Inverse of :func:`param_value_to_wire`."""
    if param_type == mavlink.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", float(wire)))[0])
    return float(wire)


def connect(url: str, component: int, system: int = VEHICLE_SYSTEM) -> Any:
    """Open a pymavlink connection (common dialect) as ``system``/``component``.

    ``udpin:HOST:PORT`` listens (it can reply only after it has heard from its
    peer); ``udpout:HOST:PORT`` sends, from a socket bound to 127.0.0.1 when
    the destination is the loopback.

    Raises
    ------
    InputError
        A URL pymavlink cannot open.
    """
    try:
        conn = mavutil.mavlink_connection(
            url, source_system=system, source_component=component, autoreconnect=True
        )
    except (OSError, ValueError) as exc:
        raise InputError(f"connection {url!r}: {exc}") from None
    # MAVLink 2 with the common dialect on this link only: pymavlink's own ways (the MAVLINK20
    # variable, set_dialect, its switch on the first v2 packet) change the dialect of the
    # whole process, which other pymavlink users in it (mission file readers) do not expect
    conn.mav = mavlink.MAVLink(conn, srcSystem=system, srcComponent=component)
    conn.mav.robust_parsing = True
    conn.WIRE_PROTOCOL_VERSION = mavlink.WIRE_PROTOCOL_VERSION
    conn.first_byte = False
    if url.startswith("udpout:") and url.split(":")[1] in ("127.0.0.1", "localhost"):
        conn.port.bind(("127.0.0.1", 0))
    return conn


def bound_port(conn: Any) -> int | None:
    """The local UDP port of a connection (e.g. after ``udpin:127.0.0.1:0``), or None."""
    port = getattr(conn, "port", None)
    try:
        return int(port.getsockname()[1])  # type: ignore[union-attr]
    except (AttributeError, OSError):
        return None
