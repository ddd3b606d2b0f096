"""Reading flight logs into :class:`AttitudeLog`: PX4 ULog and the plain CSV format.

:func:`load_log` reads a PX4 ULog (``vehicle_attitude_setpoint`` and
``vehicle_attitude``, each on its own timestamps) or a plain CSV with the columns
``t, roll_cmd, pitch_cmd, yaw_cmd, roll, pitch, yaw`` and puts both onto one uniform
grid: the setpoint zero-order held, the attitude linearly interpolated, yaw unwrapped.
Whether the vehicle is airborne comes from ``vehicle_land_detected``, or from the
thrust setpoint when that topic is missing (CSV: the ``airborne`` column, or all of it).

Frames: PX4 logs NED/FRD quaternions; they are converted to the package's ENU/FLU
Z-Y-X Euler angles (``roll``, ``-pitch``, ``pi/2 - yaw``). The models are odd in
their input, so the sign changes leave K, tau, omega and xi unchanged.
CSV files are taken to be in the package's convention already (radians).
"""

from __future__ import annotations

import contextlib
import csv
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from terrainflight._util.angles import wrap_angles
from terrainflight._util.files import atomic_write_text
from terrainflight.errors import InputError

AXES: tuple[str, str, str] = ("roll", "pitch", "yaw")
"""Attitude axes in the order of every (n, 3) array here."""

CSV_COLUMNS: tuple[str, ...] = ("t", "roll_cmd", "pitch_cmd", "yaw_cmd", "roll", "pitch", "yaw")
"""Columns of the plain CSV log format [s, rad]."""

ULOG_TOPICS: tuple[str, ...] = (
    "vehicle_attitude",
    "vehicle_attitude_setpoint",
    "vehicle_land_detected",
    "vehicle_thrust_setpoint",
)


@dataclass(frozen=True)
class AttitudeLog:
    """Attitude commands and attitude on one uniform time grid.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Time since the log's first timestamp [s], uniform spacing.
    cmd : ndarray, shape (n, 3)
        Commanded roll, pitch, yaw [rad] (zero-order held), yaw unwrapped.
    att : ndarray, shape (n, 3)
        Estimated roll, pitch, yaw [rad], yaw unwrapped.
    airborne : ndarray of bool, shape (n,)
        Whether the vehicle was in the air at each sample.
    source : str
        File the log came from.
    params : dict
        Autopilot parameters stored in the log (empty for CSV).
    airborne_from : str
        What ``airborne`` was derived from (``vehicle_land_detected``, ``thrust``, ``csv``).
    """

    t: np.ndarray
    cmd: np.ndarray
    att: np.ndarray
    airborne: np.ndarray
    source: str
    params: Mapping[str, float] = field(default_factory=dict)
    airborne_from: str = "csv"

    @property
    def dt(self) -> float:
        """Grid spacing [s]."""
        return float(self.t[1] - self.t[0])

    @property
    def duration(self) -> float:
        """Time spanned [s]."""
        return float(self.t[-1] - self.t[0])

    def between(self, start: float, end: float) -> AttitudeLog:
        """The samples with ``start <= t <= end`` [s]."""
        keep = (self.t >= start - 1e-9) & (self.t <= end + 1e-9)
        return AttitudeLog(
            t=self.t[keep],
            cmd=self.cmd[keep],
            att=self.att[keep],
            airborne=self.airborne[keep],
            source=self.source,
            params=self.params,
            airborne_from=self.airborne_from,
        )


def _quat_to_euler_ned(q: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles of quaternions ``(w, x, y, z)``, shape (n, 4) -> (n, 3) [rad]."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def _ned_to_enu_euler(eta: np.ndarray) -> np.ndarray:
    """PX4 NED/FRD Euler angles to ENU/FLU ones, shape (n, 3) [rad]."""
    return np.column_stack([eta[:, 0], -eta[:, 1], 0.5 * np.pi - eta[:, 2]])


def _grid(t_lo: float, t_hi: float, dt: float) -> np.ndarray:
    n = math.floor((t_hi - t_lo) / dt + 1e-9) + 1
    return t_lo + dt * np.arange(n)


def _hold(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Zero-order hold of samples ``values`` at ``t_src`` onto ``t`` (previous sample)."""
    idx = np.clip(np.searchsorted(t_src, t, side="right") - 1, 0, len(t_src) - 1)
    return values[idx]


def _on_grid(
    t: np.ndarray, t_cmd: np.ndarray, cmd: np.ndarray, t_att: np.ndarray, att: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Commands held and attitude interpolated onto ``t``; yaw unwrapped, command yaw beside attitude yaw.

    Grid sample ``k`` carries the command in force at the middle of ``[t_k, t_k+1)``, the value
    that holds over most of the interval the discrete model applies it to. (Autopilots publish
    the setpoint just after the attitude sample that triggered it; holding the value in force at
    ``t_k`` itself would add one sample of delay.)
    """
    att = att.copy()
    att[:, 2] = np.unwrap(att[:, 2])
    att_g = np.column_stack([np.interp(t, t_att, att[:, i]) for i in range(3)])
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.0
    cmd_g = _hold(t_cmd, cmd, t + 0.5 * dt)
    # The command's yaw takes the turn count of the measured yaw (they differ by < pi).
    cmd_g[:, 2] = att_g[:, 2] + wrap_angles(cmd_g[:, 2] - att_g[:, 2])
    return cmd_g, att_g


def _topic(ulog: Any, name: str) -> Any | None:
    found = [d for d in ulog.data_list if d.name == name]
    if not found:
        return None
    return min(found, key=lambda d: d.multi_id)


def _times(ulog: Any, data: Any) -> np.ndarray:
    """Topic timestamps as seconds since the log start (robust to stamps before it)."""
    return (data.data["timestamp"].astype(np.int64) - np.int64(ulog.start_timestamp)) * 1e-6


def _sorted_unique(t: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    return (t[keep], *(a[order][keep] for a in arrays))


def read_ulog(path: str | Path, rate_hz: float | None = None) -> AttitudeLog:
    """Read attitude setpoints and attitude from a PX4 ULog file.

    Parameters
    ----------
    path : str or Path
        The ``.ulg`` file.
    rate_hz : float, optional
        Grid rate; default the rate of ``vehicle_attitude`` [Hz].

    Returns
    -------
    AttitudeLog
        In the package's ENU/FLU Euler convention.

    Raises
    ------
    InputError
        Unreadable file, or a needed topic or field missing.
    """
    from pyulog import ULog

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: log file not found")
    try:
        # pyulog prints its parse warnings; keep stdout clean for --json
        with contextlib.redirect_stdout(sys.stderr):
            ulog = ULog(str(path), list(ULOG_TOPICS))
    except Exception as exc:  # pyulog raises bare Exceptions on corrupt files
        raise InputError(f"{path}: not a readable ULog file ({exc.__class__.__name__}: {exc})") from None

    att_d = _topic(ulog, "vehicle_attitude")
    sp_d = _topic(ulog, "vehicle_attitude_setpoint")
    missing = [n for n, d in (("vehicle_attitude", att_d), ("vehicle_attitude_setpoint", sp_d)) if d is None]
    if missing:
        raise InputError(
            f"{path}: log has no {' and no '.join(missing)} topic; cannot identify the attitude loop"
        )
    assert att_d is not None and sp_d is not None
    if not all(f"q[{i}]" in att_d.data for i in range(4)):
        raise InputError(f"{path}: vehicle_attitude has no quaternion q")

    t_att, q = _sorted_unique(_times(ulog, att_d), np.column_stack([att_d.data[f"q[{i}]"] for i in range(4)]))
    att = _ned_to_enu_euler(_quat_to_euler_ned(q))

    sp = sp_d.data
    t_sp_raw = _times(ulog, sp_d)
    if all(k in sp for k in ("roll_body", "pitch_body", "yaw_body")) and np.isfinite(sp["roll_body"]).any():
        eta_sp = np.column_stack([sp["roll_body"], sp["pitch_body"], sp["yaw_body"]]).astype(float)
    elif all(f"q_d[{i}]" in sp for i in range(4)):
        eta_sp = _quat_to_euler_ned(np.column_stack([sp[f"q_d[{i}]"] for i in range(4)]).astype(float))
    else:
        raise InputError(
            f"{path}: vehicle_attitude_setpoint has neither q_d nor roll_body/pitch_body/yaw_body"
        )
    ok = np.isfinite(eta_sp).all(axis=1)
    t_sp, eta_sp = _sorted_unique(t_sp_raw[ok], eta_sp[ok])
    cmd = _ned_to_enu_euler(eta_sp)
    if len(t_att) < 10 or len(t_sp) < 10:
        raise InputError(f"{path}: too few attitude samples ({len(t_att)}) or setpoints ({len(t_sp)})")

    dt = 1.0 / rate_hz if rate_hz else float(np.median(np.diff(t_att)))
    t = _grid(max(t_att[0], t_sp[0]), min(t_att[-1], t_sp[-1]), dt)
    if len(t) < 10:
        raise InputError(f"{path}: setpoints and attitude overlap for less than 10 samples")
    cmd_g, att_g = _on_grid(t, t_sp, cmd, t_att, att)

    land = _topic(ulog, "vehicle_land_detected")
    if land is not None and "landed" in land.data:
        t_land, landed = _sorted_unique(_times(ulog, land), land.data["landed"].astype(bool))
        airborne = ~_hold(t_land, landed, t)
        airborne &= t >= t_land[0]  # unknown before the first land-detector message
        source = "vehicle_land_detected"
    else:
        airborne = _thrust_airborne(ulog, t, t_sp_raw, sp)
        source = "thrust"
    params = {k: float(v) for k, v in ulog.initial_parameters.items()}
    return AttitudeLog(
        t=t, cmd=cmd_g, att=att_g, airborne=airborne, source=str(path), params=params, airborne_from=source
    )


def _thrust_airborne(ulog: Any, t: np.ndarray, t_sp: np.ndarray, sp: Mapping[str, np.ndarray]) -> np.ndarray:
    """Airborne where the collective thrust setpoint exceeds 40 % of its airborne median."""
    thr_d = _topic(ulog, "vehicle_thrust_setpoint")
    if thr_d is not None and "xyz[2]" in thr_d.data:
        tt, thr = _sorted_unique(_times(ulog, thr_d), -thr_d.data["xyz[2]"].astype(float))
    elif "thrust_body[2]" in sp:
        tt, thr = _sorted_unique(t_sp, -np.asarray(sp["thrust_body[2]"], dtype=float))
    elif "thrust" in sp:
        tt, thr = _sorted_unique(t_sp, np.asarray(sp["thrust"], dtype=float))
    else:
        return np.zeros_like(t, dtype=bool)
    high = thr[thr > 0.05]
    if len(high) == 0:
        return np.zeros_like(t, dtype=bool)
    return _hold(tt, thr, t) > 0.4 * float(np.median(high))


def read_csv(path: str | Path, rate_hz: float | None = None) -> AttitudeLog:
    """Read a CSV log with the header ``t, roll_cmd, pitch_cmd, yaw_cmd, roll, pitch, yaw``.

    Time in seconds, angles in radians (ENU/FLU Z-Y-X). Other columns are ignored,
    except ``airborne`` (1 in the air, 0 on the ground, as in the simulator's
    ``flight.csv``): with it the automatic window keeps to the airborne part (with the
    take-off and landing margins), without it the whole file counts as airborne. Rows
    with an empty cell in a needed column (no setpoint yet) are skipped. Non-uniform
    time stamps are resampled (commands held, attitude interpolated) at ``rate_hz``
    or the median spacing.

    Raises
    ------
    InputError
        Unreadable file, a missing column, a non-numeric value or non-increasing time.
    """
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            reader = csv.reader(fh)
            header = [h.strip() for h in next(reader, [])]
            rows = [r for r in reader if r and any(c.strip() for c in r)]
    except FileNotFoundError:
        raise InputError(f"{path}: log file not found") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read CSV log ({exc.__class__.__name__})") from None
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise InputError(
            f"{path}: CSV log lacks column(s) {', '.join(missing)} (needs {', '.join(CSV_COLUMNS)})"
        )
    has_airborne = "airborne" in header
    cols = [header.index(c) for c in (*CSV_COLUMNS, *(("airborne",) if has_airborne else ()))]

    def cell(row: list[str], i: int, line: int) -> float:
        text = row[i].strip() if i < len(row) else ""
        try:
            return float(text) if text else math.nan
        except ValueError:
            raise InputError(f"{path}: column {header[i]}: not a number {text!r} (data row {line})") from None

    data = np.array([[cell(r, i, k + 1) for i in cols] for k, r in enumerate(rows)], dtype=float).reshape(
        len(rows), len(cols)
    )
    airborne = data[:, -1] if has_airborne else None
    return attitude_log_from_columns(
        data[:, 0], data[:, 1:4], data[:, 4:7], airborne, str(path), rate_hz, where="CSV log"
    )


def attitude_log_from_columns(
    t: np.ndarray,
    cmd: np.ndarray,
    att: np.ndarray,
    airborne: np.ndarray | None,
    source: str,
    rate_hz: float | None = None,
    *,
    where: str = "log",
    airborne_from: str = "airborne column",
) -> AttitudeLog:
    """An :class:`AttitudeLog` of columns in the package's convention (the CSV and the flight log).

    Rows with NaN in ``t``, ``cmd`` or ``att`` (no setpoint yet) are skipped; non-uniform time
    is resampled (commands held, attitude interpolated) at ``rate_hz`` or the median spacing.

    Parameters
    ----------
    t : ndarray, shape (n,)
        Time [s].
    cmd, att : ndarray, shape (n, 3)
        Commanded and actual roll, pitch, yaw [rad], ENU/FLU Z-Y-X.
    airborne : ndarray, shape (n,), or None
        1 in the air, 0 on the ground (NaN counts as ground); None: all airborne.
    source : str
        File or folder the columns came from (for messages).
    rate_hz : float, optional
        Grid rate [Hz].
    where : str
        What the columns are, for messages.
    airborne_from : str
        What ``airborne`` is, for the window's messages.

    Raises
    ------
    InputError
        Fewer than 10 complete rows, infinite values or non-increasing time.
    """
    data = np.column_stack([t, cmd, att]).astype(float)
    keep = ~np.isnan(data).any(axis=1)
    data = data[keep]
    if len(data) < 10:
        raise InputError(f"{source}: {where} has only {len(data)} complete rows")
    if not np.isfinite(data).all():
        raise InputError(f"{source}: {where} has infinite values")
    airborne_raw = (
        None if airborne is None else np.nan_to_num(np.asarray(airborne, float)[keep], nan=0.0) >= 0.5
    )
    t_raw = data[:, 0]
    steps = np.diff(t_raw)
    if (steps <= 0).any():
        row = int(np.flatnonzero(steps <= 0)[0]) + 2
        raise InputError(f"{source}: column t is not increasing (data row {row})")
    dt = 1.0 / rate_hz if rate_hz else float(np.median(steps))
    if rate_hz is None and np.allclose(steps, dt, rtol=1e-6, atol=1e-9):
        t = t_raw
        cmd, att = data[:, 1:4].copy(), data[:, 4:7].copy()
        att[:, 2] = np.unwrap(att[:, 2])
        cmd[:, 2] = att[:, 2] + wrap_angles(cmd[:, 2] - att[:, 2])
    else:
        t = _grid(t_raw[0], t_raw[-1], dt)
        cmd, att = _on_grid(t, t_raw, data[:, 1:4], t_raw, data[:, 4:7])
    if airborne_raw is None:
        return AttitudeLog(t=t, cmd=cmd, att=att, airborne=np.ones(len(t), dtype=bool), source=source)
    on_grid = _hold(t_raw, airborne_raw, t) if len(t) != len(t_raw) else airborne_raw
    return AttitudeLog(t=t, cmd=cmd, att=att, airborne=on_grid, source=source, airborne_from=airborne_from)


def write_csv_log(path: str | Path, t: np.ndarray, cmd: np.ndarray, att: np.ndarray) -> Path:
    """Write attitude commands and attitude in the CSV format :func:`read_csv` reads.

    For the simulator's step responses and other autopilots' logs.

    Parameters
    ----------
    path : str or Path
        File to write (atomically).
    t : ndarray, shape (n,)
        Time [s], increasing.
    cmd, att : ndarray, shape (n, 3)
        Commanded and actual roll, pitch, yaw [rad], ENU/FLU Z-Y-X.

    Returns
    -------
    Path
    """
    t, cmd, att = np.asarray(t, float), np.asarray(cmd, float), np.asarray(att, float)
    if cmd.shape != (len(t), 3) or att.shape != (len(t), 3):
        raise ValueError(f"cmd and att must have shape ({len(t)}, 3), got {cmd.shape} and {att.shape}")
    rows = np.column_stack([t, cmd, att])
    lines = [",".join(CSV_COLUMNS)] + [",".join(f"{v:.9g}" for v in row) for row in rows]
    path = Path(path)
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def load_log(path: str | Path, rate_hz: float | None = None) -> AttitudeLog:
    """Read a flight log: ``.ulg`` through pyulog, ``.csv`` as the plain CSV format.

    Other suffixes are tried as ULog first, then as CSV.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return read_csv(path, rate_hz)
    if suffix in (".ulg", ".ulog"):
        return read_ulog(path, rate_hz)
    if not path.is_file():
        raise InputError(f"{path}: log file not found")
    try:
        return read_ulog(path, rate_hz)
    except InputError as exc:
        if "not a readable ULog" not in str(exc):
            raise
    try:
        return read_csv(path, rate_hz)
    except InputError:
        raise InputError(
            f"{path}: neither a ULog file nor a CSV log with columns {', '.join(CSV_COLUMNS)}"
        ) from None
