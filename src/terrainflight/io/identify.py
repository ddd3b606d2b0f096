"""The ``terrainflight identify`` path: a log in, a vehicle file, its JSON report and the plot out.

It sits in ``io`` because it writes the figure (:mod:`terrainflight.io.sysid_figures`) and
reads a terrainflight flight folder (:mod:`terrainflight.io.flight_files`) as well as a
PX4 ULog or a CSV log; the identification itself is :mod:`terrainflight.vehicles.sysid`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

import numpy as np

from terrainflight._util.files import atomic_write_text
from terrainflight.errors import InputError
from terrainflight.io.flight_files import FLIGHT_LOGS, flight_log_file, read_flight_log
from terrainflight.io.sysid_figures import plot_fit
from terrainflight.vehicles.sysid import (
    AttitudeLog,
    DragData,
    DragFit,
    DragOptions,
    Identification,
    IdentifyOptions,
    attitude_log_from_columns,
    identify,
    load_log,
    parse_window,
    read_drag_ulog,
)

_ULOG_MAGIC = b"ULog\x01\x12\x35"
_XYZ = ("x", "y", "z")
_RPY = ("roll", "pitch", "yaw")


def _is_ulog(path: Path) -> bool:
    """Whether ``path`` starts with the ULog file magic (a CSV log has no drag data)."""
    with path.open("rb") as fh:
        return fh.read(len(_ULOG_MAGIC)) == _ULOG_MAGIC


def read_flight_folder(folder: str | Path, rate_hz: float | None = None) -> tuple[AttitudeLog, DragData]:
    """Read a terrainflight flight folder's log (``flight.parquet`` or ``flight.csv``) for identify.

    The attitude fit takes ``roll_cmd, pitch_cmd, yaw_cmd`` and the true ``roll, pitch, yaw``
    (the columns of the CSV format, :func:`~terrainflight.vehicles.sysid.read_csv`); the drag
    estimate takes what the vehicle knew, as a PX4 log holds it: the estimated velocity and
    attitude (``vx_est.., roll_est..``; the true ones in a log without them), differentiated
    for the specific force, and the collective thrust setpoint ``thrust_cmd`` per unit mass
    (the rotors follow it within the motor lag). ``airborne`` marks the flight.

    Raises
    ------
    InputError
        No flight log in the folder, or a needed column missing.
    """
    folder = Path(folder)
    path = flight_log_file(folder)
    if path is None:
        raise InputError(f"{folder}: no flight log ({' or '.join(FLIGHT_LOGS)}) in the folder")
    names = ["t", "airborne", "thrust_cmd", *(f"{a}_cmd" for a in _RPY), *_RPY, "vx", "vy", "vz"]
    cols = read_flight_log(path, required=names)
    t = np.asarray(cols["t"], float)
    airborne = np.asarray(cols["airborne"], float)
    att_log = attitude_log_from_columns(
        t,
        np.column_stack([cols[f"{a}_cmd"] for a in _RPY]),
        np.column_stack([cols[a] for a in _RPY]),
        airborne,
        str(folder),
        rate_hz,
        where="flight log",
    )
    est = all(c in cols for c in ("vx_est", "vy_est", "vz_est", "roll_est", "pitch_est", "yaw_est"))
    suffix = "_est" if est else ""
    drag_data = DragData.from_velocity(
        t,
        np.column_stack([cols[a + suffix] for a in _RPY]),
        np.column_stack([cols[f"v{a}{suffix}"] for a in _XYZ]),
        np.asarray(cols["thrust_cmd"], float),
        np.nan_to_num(airborne, nan=0.0) >= 0.5,
        str(folder),
        thrust_from="thrust_cmd",
    )
    return att_log, drag_data


def run_identify(
    log_path: str | Path,
    out: str | Path,
    *,
    window: str | tuple[float, float] | None = None,
    options: IdentifyOptions | None = None,
    preset: str = "friends-hexacopter",
    plot: str | Path | Literal[False] | None = None,
    base: str | Path | None = None,
    drag_options: DragOptions | None = None,
) -> Identification:
    """Read a log, identify, write the vehicle file, a detailed JSON report and (by default) the plot.

    Beside ``out`` it writes ``<stem>_fit.json`` (:meth:`Identification.to_json` with
    ``detail=True``) and ``<stem>_fit.png``. A ULog or a flight folder also gives the
    rotor-drag estimate (:func:`~terrainflight.vehicles.sysid.fit_drag`); the vehicle file
    gets its ``drag_coefficient`` only when the estimate is accepted. A ULog without the
    drag's topics gives a refused estimate with the reason, not an error.

    Parameters
    ----------
    log_path : str or Path
        ULog, CSV log, or a flight folder (``flight.parquet``).
    out : str or Path
        Vehicle parameter YAML to write.
    window : str or (start, end), optional
        ``"START:END"`` or a tuple [s]; default automatic.
    options : IdentifyOptions, optional
    preset : str
        Base vehicle preset.
    plot : path, None or False
        PNG to write; None: ``<out stem>_fit.png`` beside ``out``; False: no plot.
    base : str or Path, optional
        Base vehicle (preset name or vehicle file) instead of ``preset``; see :func:`identify`.
    drag_options : DragOptions, optional
        Settings of the drag estimate.

    Returns
    -------
    Identification
    """
    opt = options or IdentifyOptions()
    out = Path(out)
    if out.exists() and out.is_dir():
        raise InputError(f"{out}: --out must be a file path (VEHICLE.yaml), not a folder")
    win = parse_window(window) if isinstance(window, str) else window
    log_path = Path(log_path)
    drag_data: DragData | None = None
    drag_refused: DragFit | None = None
    if log_path.is_dir():
        log, drag_data = read_flight_folder(log_path, opt.rate_hz)
    else:
        log = load_log(log_path, opt.rate_hz)
        if _is_ulog(log_path):
            try:
                drag_data = read_drag_ulog(log_path, drag_options)
            except InputError as exc:
                drag_refused = DragFit(False, str(exc), source=str(log_path))
    result = identify(log, win, opt, preset, base=base, drag_data=drag_data, drag_options=drag_options)
    if drag_refused is not None:
        result = dataclasses.replace(result, drag=drag_refused)
    result.write_vehicle_file(out)
    atomic_write_text(
        out.with_name(f"{out.stem}_fit.json"), json.dumps(result.to_json(detail=True), indent=2) + "\n"
    )
    if plot is not False:
        plot_fit(result, plot if plot is not None else out.with_name(f"{out.stem}_fit.png"))
    return result
