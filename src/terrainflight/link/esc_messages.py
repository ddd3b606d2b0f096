"""``ESC_INFO`` (290) and ``ESC_STATUS`` (291) of MAVLink's ``common.xml``, for the pymavlink dialect.

The pinned pymavlink's generated ``common`` module has neither message (nor the
``ESC_FAILURE_FLAGS`` / ``ESC_CONNECTION_TYPE`` enums), although PX4 streams both
(``src/modules/mavlink/streams/ESC_INFO.hpp``, ``ESC_STATUS.hpp``). The classes here are
built the way mavgen builds a message from its XML definition: fields on the wire sorted by
type size (stable), arrays expanded, the CRC extra over the name and the wire-ordered
fields' types, names and array lengths (``pymavlink.generator.mavparse.message_checksum``).
:func:`register` adds them to a dialect module's ``mavlink_map`` so that its ``MAVLink``
decodes them; ``link.mav.send(esc_info(...))`` sends one.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from types import ModuleType
from typing import Any

from pymavlink.generator.mavcrc import x25crc

_TYPES = {
    "uint64_t": (8, "Q"),
    "uint32_t": (4, "I"),
    "int32_t": (4, "i"),
    "float": (4, "f"),
    "uint16_t": (2, "H"),
    "int16_t": (2, "h"),
    "uint8_t": (1, "B"),
}
"""MAVLink base types: size [bytes] and ``struct`` code."""

ESC_INFO_ID = 290
ESC_STATUS_ID = 291
ESC_INFO_FIELDS = (
    ("index", "uint8_t", 0),
    ("time_usec", "uint64_t", 0),
    ("counter", "uint16_t", 0),
    ("count", "uint8_t", 0),
    ("connection_type", "uint8_t", 0),
    ("info", "uint8_t", 0),
    ("failure_flags", "uint16_t", 4),
    ("error_count", "uint32_t", 4),
    ("temperature", "int16_t", 4),
)
"""``ESC_INFO`` as ``common.xml`` declares it: (name, base type, array length or 0)."""
ESC_STATUS_FIELDS = (
    ("index", "uint8_t", 0),
    ("time_usec", "uint64_t", 0),
    ("rpm", "int32_t", 4),
    ("voltage", "float", 4),
    ("current", "float", 4),
)
"""``ESC_STATUS`` as ``common.xml`` declares it."""
ESC_BATCH = 4
"""ESCs per message (the arrays' length); more ESCs take more messages (``index`` 0, 4, ...)."""
TEMPERATURE_UNKNOWN = 32767
"""``ESC_INFO.temperature`` when the ESC gives none (INT16_MAX) [cdegC]."""


def crc_extra(name: str, fields: Sequence[tuple[str, str, int]]) -> int:
    """mavgen's CRC extra of a message without extension fields (``fields`` in declaration order)."""
    crc = x25crc()
    crc.accumulate_str(name + " ")
    for fname, ftype, n in _wire(fields):
        crc.accumulate_str(ftype + " ")
        crc.accumulate_str(fname + " ")
        if n:
            crc.accumulate([n])
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


def _wire(fields: Sequence[tuple[str, str, int]]) -> list[tuple[str, str, int]]:
    return sorted(fields, key=lambda f: -_TYPES[f[1]][0])


def _message_class(
    dialect: ModuleType, msg_id: int, name: str, fields: Sequence[tuple[str, str, int]]
) -> type:
    """A ``MAVLink_message`` subclass of ``dialect`` for one message, as mavgen generates it."""
    wire = _wire(fields)
    names = [f[0] for f in fields]
    fmt = "<" + "".join(f"{n}{_TYPES[t][1]}" if n else _TYPES[t][1] for _, t, n in wire)
    offsets, pos = {}, 0
    for fname, ftype, n in wire:
        offsets[fname] = pos
        pos += _TYPES[ftype][0] * max(n, 1)
    extra = crc_extra(name, fields)
    unpacker = struct.Struct(fmt)
    base = dialect.MAVLink_message

    def init(self: Any, *values: Any) -> None:
        base.__init__(self, msg_id, name)
        self._fieldnames = names
        self._instance_field = "index"
        self._instance_offset = offsets["index"]
        for fname, value in zip(names, values, strict=True):
            setattr(self, fname, value)

    def pack(self: Any, mav: Any, force_mavlink1: bool = False) -> bytes:
        flat: list[Any] = []
        for fname, _, n in wire:
            value = getattr(self, fname)
            flat.extend(value[:n] if n else [value])
        return self._pack(mav, extra, unpacker.pack(*flat), force_mavlink1=force_mavlink1)

    attrs = {
        "id": msg_id,
        "msgname": name,
        "fieldnames": names,
        "ordered_fieldnames": [f[0] for f in wire],
        "fieldtypes": [f[1] for f in fields],
        "fielddisplays_by_name": {},
        "fieldenums_by_name": {},
        "fieldunits_by_name": {},
        "native_format": bytearray(fmt.encode()),
        "orders": [wire.index(f) for f in fields],
        "lengths": [max(n, 1) for _, _, n in wire],
        "array_lengths": [n for _, _, n in wire],
        "crc_extra": extra,
        "unpacker": unpacker,
        "instance_field": "index",
        "instance_offset": offsets["index"],
        "__init__": init,
        "pack": pack,
    }
    return type(f"MAVLink_{name.lower()}_message", (base,), attrs)


def register(dialect: ModuleType) -> None:
    """Add ``ESC_INFO`` and ``ESC_STATUS`` to ``dialect`` (a pymavlink dialect module) where it lacks them."""
    for msg_id, name, fields in (
        (ESC_INFO_ID, "ESC_INFO", ESC_INFO_FIELDS),
        (ESC_STATUS_ID, "ESC_STATUS", ESC_STATUS_FIELDS),
    ):
        if msg_id in dialect.mavlink_map:
            continue
        cls = _message_class(dialect, msg_id, name, fields)
        dialect.mavlink_map[msg_id] = cls
        setattr(dialect, cls.__name__, cls)
        setattr(dialect, f"MAVLINK_MSG_ID_{name}", msg_id)


def esc_info(
    dialect: ModuleType,
    index: int,
    time_usec: int,
    counter: int,
    count: int,
    online: int,
    failure_flags: Sequence[int] = (0, 0, 0, 0),
) -> Any:
    """One ``ESC_INFO`` of ``dialect`` (registered): ESCs ``index .. index + 3`` of ``count``, the online
    bitmask of all of them (``info``), no error counts, temperature not given."""
    return dialect.mavlink_map[ESC_INFO_ID](
        index, time_usec, counter & 0xFFFF, count, 0, online & 0xFF, list(failure_flags), [0] * ESC_BATCH,
        [TEMPERATURE_UNKNOWN] * ESC_BATCH,
    )  # fmt: skip


def esc_status(
    dialect: ModuleType,
    index: int,
    time_usec: int,
    rpm: Sequence[int],
    voltage: Sequence[float],
    current: Sequence[float],
) -> Any:
    """One ``ESC_STATUS`` of ``dialect`` (registered): ESCs ``index .. index + 3``."""
    return dialect.mavlink_map[ESC_STATUS_ID](index, time_usec, list(rpm), list(voltage), list(current))
