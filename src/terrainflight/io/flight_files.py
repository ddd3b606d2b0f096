"""The flight files of a result folder: their names, the typed figures of ``flight.json``, the log.

One owner for each file a flight leaves (ARCHITECTURE.md, "Contracts"):

* ``flight.json`` -- the figures of the flight as :class:`FlightSummary` (frozen dataclasses,
  units in the field names), written by :func:`write_flight_json` through
  :func:`summary_to_json` and read back by :func:`summary_from_json`; the JSON keys are
  those every earlier version wrote, so an older folder loads.
* ``flight.parquet`` -- the per-step log, one row per control step, the columns and units of
  the simulator's ``LOG_COLUMNS`` (``t`` as float64, the text columns ``phase`` and ``mode``,
  then the numbers as float32, those with a unit other than a length to 19 significant bits,
  NaN where a value is missing), zstd-compressed
  (:func:`write_flight_log`); read back as float64.
* ``flight.csv`` -- the same log as text, as older versions wrote it in place of the Parquet
  file: :func:`read_flight_log` reads either, :func:`write_flight_csv` writes the CSV
  (``terrainflight export DIR --format csv --source log``).

The writers take plain data (columns, summaries), so the simulator's log (``sim``, a
lower layer) delegates to them without ``io`` knowing it.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from terrainflight._util.files import atomic_write, atomic_write_text
from terrainflight._util.jsonio import jsonable
from terrainflight.errors import InputError
from terrainflight.io.sections import section_from_json, section_to_json

FLIGHT_JSON = "flight.json"
FLIGHT_PARQUET = "flight.parquet"
FLIGHT_CSV = "flight.csv"
FLIGHT_LOGS = (FLIGHT_PARQUET, FLIGHT_CSV)
"""The per-step log's file names, in the order they are looked for."""
FLIGHT_REQUIRED = ("t", "x", "y", "z")
TEXT_COLUMNS = ("phase", "mode")
"""Text columns of the log (phase name, autopilot mode); every other column is a number."""

#: the CSV's number format: ten significant digits, an empty cell for NaN
CSV_DIGITS = 10
#: zstd level of the Parquet log (higher levels gain a few per cent for much more time)
PARQUET_ZSTD_LEVEL = 9
#: columns the Parquet log keeps in float64: the time, whose steps must stay exact over hours
#: of flight; every other number is stored in float32 (seven significant digits: 0.25 mm on an
#: elevation of 4 km, 1 mm at 10 km from the local origin, far below what a column measures,
#: for half the bytes of float64, whose low bits of sensor noise do not compress)
FLOAT64_COLUMNS = frozenset({"t"})
#: significant bits the Parquet log keeps of a float32 column whose unit is known and is not a
#: length (speeds, angles, rates, forces, thrust, computation times): 19 of float32's 24, a
#: relative error of at most 2**-19 (2e-6), far below the noise of any such column, whose
#: dropped low bits are that noise and do not compress. Lengths (unit ``m``: positions,
#: heights) keep all 24 bits, since their size is set by the local origin and the terrain's
#: elevation rather than by the signal; so does a column without a stated unit.
SHORT_SIGNIFICAND_BITS = 19
LENGTH_UNIT = "m"


# --------------------------------------------------------------------------- #
# the figures of flight.json
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class PhaseSummary:
    """One phase of a flight as ``flight.json`` lists it.

    Attributes
    ----------
    name, kind : str
        Phase name (``takeoff``, ``follow``, ...) and the kind of phase that ran it.
    start : float
        Start time [s].
    end : float or None
        End time [s]; None while running (a flight cut short).
    status : str
        ``done``, ``running``, ``timeout``, ...
    reason : str
        Why the phase ended (empty when it ran to its end).
    """

    name: str
    kind: str
    start: float
    end: float | None = None
    status: str = "running"
    reason: str = ""


@dataclass(frozen=True)
class TrackingSummary:
    """Distance from the true position to the reference over the tracking rows.

    Attributes
    ----------
    rms_m, max_m : float or None
        RMS and largest distance [m] (None without rows).
    samples : int
        Rows counted.
    """

    rms_m: float | None = None
    max_m: float | None = None
    samples: int = 0


@dataclass(frozen=True)
class AglSummary:
    """Heights of the airborne rows counted (those of ``agl_phases``).

    Attributes
    ----------
    min_m, max_m : float or None
        Lowest and highest height above the footprint clearance surface (h-) [m].
    rms_error_m : float or None
        RMS of that height minus ``desired_m`` [m].
    desired_m : float or None
        Desired height [m].
    min_above_terrain_m : float or None
        Lowest height above the ground below the centre (the DEM's surface) [m].
    ground_min_m, ground_max_m : float or None
        Lowest and highest height above the ground below [m], what ``desired_m`` refers to.
    ground_rms_error_m : float or None
        RMS of the height above the ground minus ``desired_m`` [m].
    """

    min_m: float | None = None
    max_m: float | None = None
    rms_error_m: float | None = None
    desired_m: float | None = None
    min_above_terrain_m: float | None = None
    ground_min_m: float | None = None
    ground_max_m: float | None = None
    ground_rms_error_m: float | None = None


@dataclass(frozen=True)
class SolveTimeSummary:
    """Controller time per setpoint [ms]: median, 99th percentile, largest (None without setpoints)."""

    p50: float | None = None
    p99: float | None = None
    max: float | None = None


@dataclass(frozen=True)
class MpcSummary:
    """The controller's setpoints.

    Attributes
    ----------
    solve_time_ms : SolveTimeSummary
        Time per setpoint [ms].
    failures : int
        Setpoints the controller fell back on.
    setpoints : int
        Setpoints asked for.
    """

    solve_time_ms: SolveTimeSummary = field(default_factory=SolveTimeSummary)
    failures: int = 0
    setpoints: int = 0


@dataclass(frozen=True)
class EkfSummary:
    """The external-force estimate against the true force.

    Attributes
    ----------
    force_rms_error_n : float or None
        RMS of the norm of the force error [N].
    samples : int
        Rows counted.
    phases : tuple of str or None
        The phases counted; None (and no key in the JSON) for all rows.
    """

    force_rms_error_n: float | None = None
    samples: int = 0
    phases: tuple[str, ...] | None = field(default=None, metadata={"omit_none": True})


@dataclass(frozen=True)
class RotorSummary:
    """Rotor saturation: the airborne fraction of rows with a rotor at >= 99 % of its top speed."""

    saturated_fraction: float | None = None


@dataclass(frozen=True)
class PositionSummary:
    """A position in the local frame [m] (None for an empty log)."""

    x: float | None = None
    y: float | None = None
    z: float | None = None


@dataclass(frozen=True)
class FlightSummary:
    """The figures of one flight, the content of ``flight.json``.

    Attributes
    ----------
    exit_status : str
        ``complete``, ``crashed``, ``aborted``, ``timeout`` or ``unstable``.
    reason : str
        One-line diagnosis of why the flight ended.
    phases : tuple of PhaseSummary
    tracking : TrackingSummary
    agl : AglSummary
    mpc : MpcSummary
    ekf : EkfSummary
    sim : mapping
        The simulator's figures (rates [Hz], wall and CPU time [s], real-time factors, ...),
        as the flight's source recorded them.
    rotors : RotorSummary
    wind : mapping or None
        The wind model's own summary.
    vehicle : str or None
        Vehicle name.
    final_position_m : PositionSummary
    events : tuple of mapping
        Mode changes, offboard losses, the crash (``t`` [s], ``kind``, ``detail``).
    extra : mapping
        Further top-level keys in file order (the mission's ``landing_error_m``, ``plan``,
        ``altitude``; a bridge's ``link``, ...), JSON data.
    """

    exit_status: str
    reason: str = ""
    phases: tuple[PhaseSummary, ...] = ()
    tracking: TrackingSummary = field(default_factory=TrackingSummary)
    agl: AglSummary = field(default_factory=AglSummary)
    mpc: MpcSummary = field(default_factory=MpcSummary)
    ekf: EkfSummary = field(default_factory=EkfSummary)
    sim: Mapping[str, Any] = field(default_factory=dict)
    rotors: RotorSummary = field(default_factory=RotorSummary)
    wind: Mapping[str, Any] | None = None
    vehicle: str | None = None
    final_position_m: PositionSummary = field(default_factory=PositionSummary)
    events: tuple[Mapping[str, Any], ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict, metadata={"spread": True})


def summary_to_json(summary: FlightSummary) -> dict[str, Any]:
    """``summary`` as the JSON object of ``flight.json`` (strict JSON data, NaN as None).

    The keys are those of the dataclass fields in their order, then ``extra``'s.
    """
    return section_to_json(summary)  # type: ignore[no-any-return]


def summary_from_json(data: Mapping[str, Any], where: str = FLIGHT_JSON) -> FlightSummary:
    """The :class:`FlightSummary` of a ``flight.json`` object (the inverse of :func:`summary_to_json`).

    Keys an older file lacks take the field's default; keys this version does not know
    are kept in ``extra``.

    Raises
    ------
    InputError
        No ``exit_status``, or a section that is not of the expected JSON type.
    """
    if "exit_status" not in data:
        raise InputError(f"{where}: missing 'exit_status'")
    return section_from_json(FlightSummary, data, where)  # type: ignore[no-any-return]


def write_flight_json(path: str | Path, content: FlightSummary | Mapping[str, Any]) -> Path:
    """Write ``flight.json`` (a summary, or its JSON object) atomically; returns ``path``."""
    data = summary_to_json(content) if isinstance(content, FlightSummary) else jsonable(content)
    return atomic_write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def read_json_object(path: str | Path) -> dict[str, Any]:
    """The JSON object of a file such as ``flight.json`` (or ``plan.json``).

    Raises
    ------
    InputError
        Unreadable, not JSON, or not an object (the message names the file).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON (line {exc.lineno})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc.__class__.__name__})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object at the top level")
    return data


# --------------------------------------------------------------------------- #
# the per-step log
# --------------------------------------------------------------------------- #
def flight_log_file(folder: str | Path) -> Path | None:
    """The folder's per-step log, ``flight.parquet`` or (older folders) ``flight.csv``; None if neither."""
    for name in FLIGHT_LOGS:
        p = Path(folder) / name
        if p.is_file():
            return p
    return None


def _is_text(name: str, values: Any) -> bool:
    return name in TEXT_COLUMNS or (isinstance(values, np.ndarray) and values.dtype == object)


def round_significand(values: np.ndarray, bits: int) -> np.ndarray:
    """float32 ``values`` rounded to ``bits`` significant bits (of 24), to nearest, ties away
    from zero; NaN, infinities and a number that would round past the largest float32 are kept.

    Parameters
    ----------
    values : numpy.ndarray of float32
    bits : int
        Significant bits kept, 1 to 24.

    Returns
    -------
    numpy.ndarray of float32
        Same shape; ``|rounded - values| <= 2**-bits * |values|``.
    """
    drop = 24 - bits
    if drop <= 0:
        return values
    raw = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32)
    keep = np.uint32((0xFFFFFFFF << drop) & 0xFFFFFFFF)
    rounded = ((raw + np.uint32(1 << (drop - 1))) & keep).view(np.float32)  # carries into the exponent
    return np.where(np.isfinite(values) & np.isfinite(rounded), rounded, values)


def _table(columns: Mapping[str, Any], units: Mapping[str, str] | None = None) -> pa.Table:
    arrays, schema_fields = [], []
    for name, values in columns.items():
        unit = (units or {}).get(name)
        if _is_text(name, values):
            arr = pa.array([str(v) for v in values], type=pa.string())
        elif name in FLOAT64_COLUMNS:
            arr = pa.array(np.asarray(values, dtype=np.float64), type=pa.float64())
        else:
            numbers = np.asarray(values, dtype=np.float32)
            if unit and unit != LENGTH_UNIT:
                numbers = round_significand(numbers, SHORT_SIGNIFICAND_BITS)
            arr = pa.array(numbers, type=pa.float32())
        meta = {b"unit": unit.encode()} if unit else None
        arrays.append(arr)
        schema_fields.append(pa.field(name, arr.type, metadata=meta))
    return pa.Table.from_arrays(arrays, schema=pa.schema(schema_fields))


def write_flight_log(
    path: str | Path, columns: Mapping[str, Any], units: Mapping[str, str] | None = None
) -> Path:
    """Write the per-step log as Parquet, atomically.

    Parameters
    ----------
    path : str or Path
        Target file (``DIR/flight.parquet``).
    columns : mapping of str to array-like
        Columns in file order, all of one length: :data:`TEXT_COLUMNS` (and object arrays)
        as strings, :data:`FLOAT64_COLUMNS` as float64, every other column as float32 (NaN
        where a value is missing).
    units : mapping of str to str, optional
        Unit of each column, stored in the column's Parquet metadata (``unit``).

    Returns
    -------
    Path
    """
    table = _table(columns, units)
    numbers = [n for n, v in columns.items() if not _is_text(n, v)]
    return atomic_write(
        path,
        lambda fh: pq.write_table(
            table,
            fh,
            compression="zstd",
            compression_level=PARQUET_ZSTD_LEVEL,
            use_dictionary=[n for n in columns if n not in numbers],
            use_byte_stream_split=numbers,
        ),
        binary=True,
    )


def _columns_of(table: pa.Table) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, col in zip(table.column_names, table.columns, strict=True):
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            out[name] = np.array(col.fill_null("").to_pylist(), dtype=object)
        elif pa.types.is_null(col.type):  # a CSV column with every cell empty
            out[name] = np.full(len(col), math.nan)
        else:
            out[name] = col.cast(pa.float64()).fill_null(math.nan).to_numpy()
    return out


def read_flight_log(path: str | Path, required: Sequence[str] = FLIGHT_REQUIRED) -> dict[str, np.ndarray]:
    """Read a per-step log, Parquet or (older folders) CSV, into columns.

    Parameters
    ----------
    path : str or Path
        ``flight.parquet`` or ``flight.csv`` (chosen by the suffix).
    required : sequence of str, optional
        Columns that must be there, numeric.

    Returns
    -------
    dict of str to numpy.ndarray
        Columns in file order: numbers as float arrays (NaN for an empty cell), text columns
        (``phase``, ``mode``) as object arrays of str.

    Raises
    ------
    InputError
        Unreadable file, no rows, a missing or non-numeric required column (the message
        names the file and the column).
    """
    path = Path(path)
    try:
        if path.suffix == ".csv":
            with path.open(newline="") as fh:
                header = next(csv.reader(fh), [])
            # every column but the text ones is a number (an empty cell is NaN), however many
            # leading rows are empty (no reference before the hand-over)
            types_ = {c: pa.string() if c in TEXT_COLUMNS else pa.float64() for c in header}
            table = pacsv.read_csv(
                path,
                convert_options=pacsv.ConvertOptions(strings_can_be_null=False, column_types=types_),
            )
        else:
            table = pq.read_table(path)
    except FileNotFoundError:
        raise InputError(f"{path}: not found") from None
    except (OSError, UnicodeDecodeError, pa.ArrowException) as exc:
        raise InputError(
            f"{path}: cannot read ({exc.__class__.__name__}: {str(exc).splitlines()[0]})"
        ) from None
    if table.num_rows == 0:
        raise InputError(f"{path}: no data rows")
    cols = _columns_of(table)
    for name in required:
        if name not in cols:
            raise InputError(f"{path}: missing column {name!r}")
        if cols[name].dtype == object:
            raise InputError(f"{path}: column {name!r} is not numeric")
    return cols


def _csv_cells(values: Any, text: bool) -> list[str]:
    if text:
        return [str(v) for v in values]
    return ["" if not math.isfinite(v) else f"{v:.{CSV_DIGITS}g}" for v in np.asarray(values, float).tolist()]


def csv_lines(columns: Mapping[str, Any]) -> Iterable[str]:
    """The log as the lines of ``flight.csv``: the header, then a row per step (no line ends)."""
    names = list(columns)
    yield ",".join(names)
    cells = [_csv_cells(columns[n], _is_text(n, columns[n])) for n in names]
    for row in zip(*cells, strict=True):
        yield ",".join(row)


def write_flight_csv(path: str | Path, columns: Mapping[str, Any]) -> Path:
    """Write the log in the text format of ``flight.csv`` (numbers to :data:`CSV_DIGITS` digits), atomically."""

    def write(fh: Any) -> None:
        for line in csv_lines(columns):
            fh.write(line + "\n")

    return atomic_write(path, write)
