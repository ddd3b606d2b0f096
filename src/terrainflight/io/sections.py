"""Summary dataclasses to and from JSON: the one rule for the typed sections of the result files.

A result file's figures are frozen dataclasses (``flight.json``'s
:class:`~terrainflight.io.flight_files.FlightSummary`, ``plan.json``'s sections of
:class:`~terrainflight.planning.plan.Plan`); :func:`section_to_json` writes one with its field
names as keys, :func:`section_from_json` reads it back, taking defaults for keys an older file
lacks. Field metadata says what a key needs beyond its value: ``omit_none`` (no key while
None), ``spread`` (a mapping whose keys are written beside the fields).
"""

from __future__ import annotations

import types
import typing
from collections.abc import Mapping
from dataclasses import fields, is_dataclass
from typing import Any

from terrainflight._util.jsonio import jsonable
from terrainflight.errors import InputError


def section_to_json(obj: Any) -> Any:
    """A summary dataclass (or a tuple of them, or plain data) as strict JSON data, NaN as None.

    The keys are the fields' names in their order; a field with ``metadata={"omit_none": True}``
    is left out while None (a key older files never had), one with ``metadata={"spread": True}``
    (a mapping) adds its keys after the fields (keys this version does not know, kept).
    """
    if is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        for f in fields(obj):
            v = getattr(obj, f.name)
            if f.metadata.get("omit_none") and v is None:
                continue
            if f.metadata.get("spread"):
                out.update({str(k): jsonable(x) for k, x in v.items()})
                continue
            out[f.name] = section_to_json(v)
        return out
    if isinstance(obj, tuple):
        return [section_to_json(v) for v in obj]
    return jsonable(obj)


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _dataclass_in(hint: Any) -> type | None:
    """The dataclass a field's type names (``X`` or ``X | None``), or None."""
    args = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    for a in args:
        if isinstance(a, type) and is_dataclass(a):
            return a
    return None


def section_from_json(cls: type, data: Any, where: str) -> Any:
    """The ``cls`` dataclass of a JSON object (the inverse of :func:`section_to_json`).

    Keys an older file lacks take the field's default; keys the class does not know go to its
    ``spread`` field if it has one and are dropped otherwise. Nested dataclasses (``X`` or
    ``X | None``) and tuples of them are read in turn.

    Raises
    ------
    InputError
        ``data`` (or a nested section) not a JSON object, a list field not a list, or a
        required field missing; ``where`` names the section in the message.
    """
    if not isinstance(data, Mapping):
        raise InputError(f"{where}: expected a JSON object, got {type(data).__name__}")
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for f in fields(cls):
        if f.metadata.get("spread"):
            known = {g.name for g in fields(cls)}
            kwargs[f.name] = {k: v for k, v in data.items() if k not in known}
            continue
        if f.name not in data:
            continue  # an older file without this key: the field's default
        v = data[f.name]
        hint = hints[f.name]
        sub = _dataclass_in(hint)
        if sub is not None and v is not None:
            v = section_from_json(sub, v, f"{where}.{f.name}")
        elif _is_tuple(hint) and v is not None:
            if not isinstance(v, list):
                raise InputError(f"{where}.{f.name}: expected a JSON list")
            item = _item_type(hint)
            v = tuple(
                section_from_json(item, x, f"{where}.{f.name}[{i}]") if item is not None else x
                for i, x in enumerate(v)
            )
        kwargs[f.name] = v
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise InputError(f"{where}: {exc}") from None


def _tuples_in(hint: Any) -> list[Any]:
    return [t for t in (hint, *typing.get_args(hint)) if typing.get_origin(t) is tuple]


def _is_tuple(hint: Any) -> bool:
    """Whether a field's type is ``tuple[...]`` (or ``tuple[...] | None``)."""
    return bool(_tuples_in(hint))


def _item_type(hint: Any) -> type | None:
    """The dataclass of a ``tuple[X, ...]`` field's items, or None for plain JSON items."""
    for t in _tuples_in(hint):
        args = typing.get_args(t)
        if args and isinstance(args[0], type) and is_dataclass(args[0]):
            return args[0]
    return None
