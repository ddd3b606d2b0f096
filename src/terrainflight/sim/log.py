"""The flight log: one row per control step, its statistics and its files."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from terrainflight._util.jsonio import jsonable
from terrainflight._util.rotations import as_floats, quat_to_euler
from terrainflight.errors import InputError
from terrainflight.io.flight_files import (
    FLIGHT_JSON,
    FLIGHT_LOGS,
    FLIGHT_PARQUET,
    TEXT_COLUMNS,
    AglSummary,
    EkfSummary,
    FlightSummary,
    MpcSummary,
    PhaseSummary,
    PositionSummary,
    RotorSummary,
    SolveTimeSummary,
    TrackingSummary,
    flight_log_file,
    read_flight_log,
    read_json_object,
    summary_from_json,
    summary_to_json,
    write_flight_json,
    write_flight_log,
)
from terrainflight.sim.autopilot import OffboardSetpoint, StateEstimate
from terrainflight.vehicles.dynamics import RIGID_BODY_STATE


class ExitStatus(StrEnum):
    """Why a simulated flight ended."""

    COMPLETE = "complete"
    """every phase ran to its end."""
    CRASHED = "crashed"
    """the vehicle hit the terrain."""
    ABORTED = "aborted"
    """stopped by the caller or a phase could not start (e.g. no setpoint at hand-over)."""
    TIMEOUT = "timeout"
    """a phase or the whole flight exceeded its time limit."""
    UNSTABLE = "unstable"
    """the state became non-finite or the vehicle turned over."""


@dataclass(frozen=True)
class LogInfo:
    """Diagnostics an observer (e.g. an EKF running in every phase) adds to a log row."""

    reference: np.ndarray | None = None
    force_estimate: np.ndarray | None = None
    extra: Mapping[str, float] = field(default_factory=dict)


@dataclass
class PhaseRecord:
    """One phase of a flight: name, kind, start, end [s], status and reason."""

    name: str
    kind: str
    start: float
    end: float = math.nan
    status: str = "running"
    reason: str = ""

    def as_summary(self) -> PhaseSummary:
        """The phase as ``flight.json`` lists it (``end`` None while running)."""
        end = self.end if math.isfinite(self.end) else None
        return PhaseSummary(self.name, self.kind, self.start, end, self.status, self.reason)


# --------------------------------------------------------------------------- #
# Log
# --------------------------------------------------------------------------- #
LOG_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("t", "s", "time"),
    ("x", "m", "true position east"),
    ("y", "m", "true position north"),
    ("z", "m", "true height (terrain datum)"),
    ("vx", "m/s", "true velocity east"),
    ("vy", "m/s", "true velocity north"),
    ("vz", "m/s", "true velocity up"),
    ("roll", "rad", "true roll"),
    ("pitch", "rad", "true pitch"),
    ("yaw", "rad", "true yaw"),
    ("p_rate", "rad/s", "true body roll rate"),
    ("q_rate", "rad/s", "true body pitch rate"),
    ("r_rate", "rad/s", "true body yaw rate"),
    ("x_est", "m", "estimated position east"),
    ("y_est", "m", "estimated position north"),
    ("z_est", "m", "estimated height"),
    ("vx_est", "m/s", "estimated velocity east"),
    ("vy_est", "m/s", "estimated velocity north"),
    ("vz_est", "m/s", "estimated velocity up"),
    ("roll_est", "rad", "estimated roll"),
    ("pitch_est", "rad", "estimated pitch"),
    ("yaw_est", "rad", "estimated yaw"),
    ("x_ref", "m", "reference east (from the controller)"),
    ("y_ref", "m", "reference north"),
    ("z_ref", "m", "reference height"),
    ("thrust_cmd", "m/s^2", "collective thrust setpoint per unit mass"),
    ("roll_cmd", "rad", "roll setpoint"),
    ("pitch_cmd", "rad", "pitch setpoint"),
    ("yaw_cmd", "rad", "yaw setpoint"),
    ("fx_est", "N", "estimated external force east (from the controller)"),
    ("fy_est", "N", "estimated external force north"),
    ("fz_est", "N", "estimated external force up"),
    ("fx_true", "N", "true external force east (wind through drag + extra force)"),
    ("fy_true", "N", "true external force north"),
    ("fz_true", "N", "true external force up"),
    ("wind_x", "m/s", "air velocity east"),
    ("wind_y", "m/s", "air velocity north"),
    ("wind_z", "m/s", "air velocity up"),
    ("terrain_z", "m", "terrain height under the vehicle"),
    ("clearance_z", "m", "footprint clearance height under the vehicle"),
    ("agl", "m", "height above the footprint clearance surface"),
    ("airborne", "-", "1 in the air, 0 on the ground"),
    ("solve_time_ms", "ms", "controller time for this setpoint"),
    ("controller_ok", "-", "1 setpoint ok, 0 controller fallback, empty no setpoint"),
    ("rotor_min", "rad/s", "slowest rotor"),
    ("rotor_max", "rad/s", "fastest rotor"),
)
"""Numeric columns of the flight log: name, unit, meaning (``phase`` and ``mode`` are text)."""


def _finite(a: np.ndarray) -> np.ndarray:
    return a[np.isfinite(a)]


def _stat(values: np.ndarray, fn: Callable[[np.ndarray], float]) -> float | None:
    v = _finite(np.asarray(values, float))
    return float(fn(v)) if v.size else None


class FlightLog:
    """Everything recorded about one simulated flight.

    Attributes
    ----------
    data : dict of str to numpy.ndarray
        Numeric columns (:data:`LOG_COLUMNS` plus controller extras), one entry per control step.
    phase, mode : list of str
        Phase name and autopilot mode per row.
    phases : list of PhaseRecord
    events : list of dict
        Mode changes, offboard losses, the crash (``t``, ``kind``, ``detail``).
    exit_status : ExitStatus
    reason : str
        One-line diagnosis of why the flight ended.
    meta : dict
        Rates, wall time, real-time factor, wind, vehicle.
    """

    def __init__(
        self,
        data: dict[str, np.ndarray],
        phase: list[str],
        mode: list[str],
        phases: list[PhaseRecord],
        events: list[dict[str, Any]],
        exit_status: ExitStatus,
        reason: str,
        meta: dict[str, Any],
    ) -> None:
        self.data = data
        self.phase = phase
        self.mode = mode
        self.phases = phases
        self.events = events
        self.exit_status = exit_status
        self.reason = reason
        self.meta = meta

    def __len__(self) -> int:
        return len(self.phase)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    @property
    def columns(self) -> list[str]:
        """All column names in file order."""
        return ["t", *TEXT_COLUMNS, *[c for c in self.data if c != "t"]]

    def rows_in(self, phases: Sequence[str] | None) -> np.ndarray:
        """Boolean mask of the rows whose phase is in ``phases`` (all rows for None)."""
        if phases is None:
            return np.ones(len(self), dtype=bool)
        wanted = set(phases)
        return np.array([p in wanted for p in self.phase], dtype=bool)

    def tracking_error(self) -> np.ndarray:
        """Distance from the true position to the reference [m] per row (NaN without reference)."""
        d = np.column_stack([self.data[a] - self.data[f"{a}_ref"] for a in ("x", "y", "z")])
        return np.linalg.norm(d, axis=1)

    def summarize(
        self,
        desired_agl_m: float | None = None,
        tracking_phases: Sequence[str] | None = None,
        agl_phases: Sequence[str] | None = None,
    ) -> FlightSummary:
        """The figures of ``flight.json``.

        Parameters
        ----------
        desired_agl_m : float, optional
            Desired height for ``agl.rms_error_m`` (above the clearance surface) and
            ``agl.ground_rms_error_m`` (above the ground below, what it is desired above) [m].
        tracking_phases : sequence of str, optional
            Phases whose rows enter the tracking statistics (default: all rows with a reference).
        agl_phases : sequence of str, optional
            Phases whose rows enter the height statistics (default: all airborne rows).
        """
        d = self.data
        err = self.tracking_error()
        track_rows = self.rows_in(tracking_phases) & np.isfinite(err)
        agl_rows = self.rows_in(agl_phases) & (d["airborne"] > 0.5)
        agl = d["agl"][agl_rows]
        ground = (d["z"] - d["terrain_z"])[agl_rows]  # above the ground below (the DEM's surface)
        agl_rms = ground_rms = None
        if desired_agl_m is not None and np.isfinite(agl).any():
            agl_rms = float(np.sqrt(np.mean((_finite(agl) - desired_agl_m) ** 2)))
        if desired_agl_m is not None and np.isfinite(ground).any():
            ground_rms = float(np.sqrt(np.mean((_finite(ground) - desired_agl_m) ** 2)))
        solve = _finite(d["solve_time_ms"])
        f_err = np.linalg.norm(
            np.column_stack([d[f"f{a}_est"] - d[f"f{a}_true"] for a in ("x", "y", "z")]), axis=1
        )
        f_err = _finite(f_err)
        ok = _finite(d["controller_ok"])
        flying = d["airborne"] > 0.5
        vmax = self.meta.get("rotor_speed_max")
        saturated = float(np.mean(d["rotor_max"][flying] >= 0.99 * vmax)) if vmax and flying.any() else None
        last = {k: float(d[k][-1]) if len(self) else None for k in ("x", "y", "z")}
        return FlightSummary(
            exit_status=self.exit_status.value,
            reason=self.reason,
            phases=tuple(p.as_summary() for p in self.phases),
            tracking=TrackingSummary(
                rms_m=float(np.sqrt(np.mean(err[track_rows] ** 2))) if track_rows.any() else None,
                max_m=float(np.max(err[track_rows])) if track_rows.any() else None,
                samples=int(track_rows.sum()),
            ),
            agl=AglSummary(
                min_m=_stat(agl, np.min),
                max_m=_stat(agl, np.max),
                rms_error_m=agl_rms,
                desired_m=desired_agl_m,
                min_above_terrain_m=_stat(ground, np.min),
                # above the ground below, what desired_m and h+ refer to; min_m, max_m and
                # rms_error_m above are taken above the footprint clearance surface (h-)
                ground_min_m=_stat(ground, np.min),
                ground_max_m=_stat(ground, np.max),
                ground_rms_error_m=ground_rms,
            ),
            mpc=MpcSummary(
                solve_time_ms=SolveTimeSummary(
                    p50=float(np.percentile(solve, 50)) if solve.size else None,
                    p99=float(np.percentile(solve, 99)) if solve.size else None,
                    max=float(np.max(solve)) if solve.size else None,
                ),
                failures=int(np.sum(ok < 0.5)),
                setpoints=int(ok.size),
            ),
            ekf=EkfSummary(
                force_rms_error_n=float(np.sqrt(np.mean(f_err**2))) if f_err.size else None,
                samples=int(f_err.size),
            ),
            sim=jsonable({k: self.meta[k] for k in self.meta if k not in ("wind", "vehicle")}),
            rotors=RotorSummary(saturated_fraction=saturated),
            wind=jsonable(self.meta.get("wind")),
            vehicle=self.meta.get("vehicle"),
            final_position_m=PositionSummary(**last),
            events=tuple(jsonable(e) for e in self.events),
        )

    @property
    def log_columns(self) -> dict[str, Any]:
        """The log's columns in file order (:attr:`columns`; ``phase`` and ``mode`` as lists of str)."""
        text = {"phase": self.phase, "mode": self.mode}
        return {c: text[c] if c in text else self.data[c] for c in self.columns}

    def write(
        self,
        out_dir: str | Path,
        summary: FlightSummary | Mapping[str, Any] | None = None,
        **summary_kwargs: Any,
    ) -> tuple[Path, Path]:
        """Write ``flight.json`` and the log ``flight.parquet`` into ``out_dir`` (created), atomically.

        Parameters
        ----------
        out_dir : str or Path
        summary : FlightSummary or mapping, optional
            The whole summary to write, or extra top-level keys merged into that of
            :meth:`summarize` (e.g. the mission's own figures).
        **summary_kwargs
            Passed to :meth:`summarize` (without a whole ``summary``).

        Returns
        -------
        (Path, Path)
            The JSON and Parquet files.
        """
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if not isinstance(summary, FlightSummary):
            content = summary_to_json(self.summarize(**summary_kwargs))
            content.update(jsonable(dict(summary or {})))
            summary = summary_from_json(content)
        json_path = write_flight_json(out / FLIGHT_JSON, summary)
        units = {name: unit for name, unit, _ in LOG_COLUMNS}
        log_path = write_flight_log(out / FLIGHT_PARQUET, self.log_columns, units)
        return json_path, log_path

    @classmethod
    def read(cls, out_dir: str | Path) -> FlightLog:
        """Load a log written by :meth:`write` (``flight.json`` and ``flight.parquet``, or an
        older folder's ``flight.csv``)."""
        out = Path(out_dir)
        s = summary_from_json(read_json_object(out / FLIGHT_JSON), str(out / FLIGHT_JSON))
        path = flight_log_file(out)
        if path is None:
            raise InputError(f"{out}: no flight log ({' or '.join(FLIGHT_LOGS)}) beside {FLIGHT_JSON}")
        cols = read_flight_log(path)
        data = {c: v for c, v in cols.items() if c not in TEXT_COLUMNS}
        n = len(cols["t"])
        phase, mode = ([str(v) for v in cols[c]] if c in cols else [""] * n for c in TEXT_COLUMNS)
        phases = [
            PhaseRecord(p.name, p.kind, p.start, math.nan if p.end is None else p.end, p.status, p.reason)
            for p in s.phases
        ]
        meta = dict(s.sim)
        meta["wind"] = s.wind
        meta["vehicle"] = s.vehicle
        return cls(
            data, phase, mode, phases, [dict(e) for e in s.events], ExitStatus(s.exit_status), s.reason, meta
        )


def timing_meta(
    sim_time_s: float, wall_time_s: float, cpu_time_s: float, controller_time_s: float
) -> dict[str, Any]:
    """The timing entries of a flight's ``meta``: the times [s] and the real-time factors they give
    (None where a time is zero): overall, on the CPU, and of the plant and autopilot alone (the
    wall time less the controller's)."""
    plant_s = wall_time_s - controller_time_s
    return {
        "sim_time_s": sim_time_s,
        "wall_time_s": wall_time_s,
        "real_time_factor": sim_time_s / wall_time_s if wall_time_s > 0 else None,
        "cpu_time_s": cpu_time_s,
        "cpu_real_time_factor": sim_time_s / cpu_time_s if cpu_time_s > 0 else None,
        "controller_time_s": controller_time_s,
        "plant_autopilot_time_s": plant_s,
        "plant_autopilot_real_time_factor": sim_time_s / plant_s if plant_s > 0 else None,
    }


_P, _V, _Q, _W = (RIGID_BODY_STATE.sl(n) for n in ("p", "v", "q", "w_b"))
_R = slice(RIGID_BODY_STATE.size, None)


class LogRecorder:
    """The flight log as it is being flown: one row per control step in the layout of :data:`LOG_COLUMNS`.

    Each row also keeps its phase name, the autopilot mode and the extra columns the controller's
    setpoint and the observer's :class:`LogInfo` carry; :meth:`flight_log` makes the
    :class:`FlightLog` of all rows.
    """

    def __init__(self) -> None:
        self._rows: list[list[float]] = []
        self._phase: list[str] = []
        self._mode: list[str] = []
        self._extras: list[dict[str, float]] = []

    def record(
        self,
        t: float,
        x: np.ndarray,
        est: StateEstimate,
        command: tuple[float, np.ndarray],
        sp: OffboardSetpoint | None,
        sp_rejected: bool,
        info: LogInfo | None,
        external: tuple[np.ndarray, np.ndarray],
        heights: tuple[float, float],
        airborne: bool,
        phase: str,
        mode: str,
    ) -> None:
        """Add the row at ``t`` [s].

        Parameters
        ----------
        t : float
            Time [s].
        x : numpy.ndarray
            True plant state (``multirotor_state`` of the airframe).
        est : StateEstimate
        command : (float, numpy.ndarray)
            Collective thrust per unit mass [m/s^2] and attitude setpoint [rad] the inner loops track.
        sp : OffboardSetpoint or None
            The controller's setpoint of this step, None without one.
        sp_rejected : bool
            Whether the autopilot rejected ``sp`` (non-finite).
        info : LogInfo or None
            The observer's diagnostics of this step; the setpoint's reference and force
            estimate take precedence over its.
        external : (numpy.ndarray, numpy.ndarray)
            True external force [N] and wind [m/s], shape (3,) each.
        heights : (float, float)
            Terrain and clearance surface height under the vehicle [m] (NaN without terrain).
        airborne : bool
        phase, mode : str
            Phase name and autopilot mode.
        """
        ref = sp.reference if sp is not None and sp.reference is not None else None
        f_est = sp.force_estimate if sp is not None and sp.force_estimate is not None else None
        if info is not None:
            ref = info.reference if ref is None else ref
            f_est = info.force_estimate if f_est is None else f_est
        nan3 = (math.nan, math.nan, math.nan)
        ref3 = nan3 if ref is None else as_floats(ref)
        f3 = nan3 if f_est is None else as_floats(f_est)
        f_true, wind = external
        tz, cz = heights
        xa = x.tolist()  # plain floats: the row is built from lists, not array elements
        xl = xa[: _W.stop]
        rotors = xa[_R]
        lo, hi = min(rotors), max(rotors)
        if math.isnan(lo + hi + sum(rotors)):  # NumPy's NaN rules (Python's min and max skip a NaN)
            lo, hi = float(x[_R].min()), float(x[_R].max())
        row = [
            t,
            *xl[_P],
            *xl[_V],
            *quat_to_euler(x[_Q]).tolist(),
            *xl[_W],
            *est.p.tolist(),
            *est.v.tolist(),
            *est.eta.tolist(),
            *ref3,
            command[0],
            *command[1].tolist(),
            *f3,
            *f_true.tolist(),
            *wind.tolist(),
            tz,
            cz,
            xl[2] - cz,
            1.0 if airborne else 0.0,
            math.nan if sp is None or sp.solve_time_s is None else 1e3 * sp.solve_time_s,
            math.nan if sp is None else (1.0 if sp.ok and not sp_rejected else 0.0),
            lo,
            hi,
        ]
        self._rows.append(row)
        self._phase.append(phase)
        self._mode.append(mode)
        extra: dict[str, float] = {}
        if info is not None:
            extra.update(info.extra)
        if sp is not None:
            extra.update(sp.extra)
        self._extras.append(extra)

    def flight_log(
        self,
        phases: list[PhaseRecord],
        events: list[dict[str, Any]],
        status: ExitStatus,
        reason: str,
        meta: dict[str, Any],
    ) -> FlightLog:
        """The :class:`FlightLog` of the rows so far: the :data:`LOG_COLUMNS`, then every extra
        column in the order first seen (NaN in the rows without it)."""
        arr = np.array(self._rows, dtype=float).reshape(-1, len(LOG_COLUMNS))
        data = {name: arr[:, i].copy() for i, (name, _, _) in enumerate(LOG_COLUMNS)}
        keys: list[str] = []
        for e in self._extras:
            keys.extend(k for k in e if k not in keys and k not in data)
        for key in keys:
            data[key] = np.array([e.get(key, math.nan) for e in self._extras], dtype=float)
        return FlightLog(
            data, list(self._phase), list(self._mode), list(phases), list(events), status, reason, meta
        )
