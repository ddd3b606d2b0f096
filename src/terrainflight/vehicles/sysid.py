"""Identification of the attitude inner-loop models from flight logs.

The MPC uses a first-order model per attitude axis (Eq. 3,
``eta_dot = (K eta_cmd - eta) / tau``) and the planner and EKF a second-order one
(Eq. 4, ``eta_ddot = -2 xi omega eta_dot + omega^2 (K eta_cmd - eta)``). This module
fits both, per axis, to a flight log by output-error least squares: the model is
simulated with the logged attitude setpoints, and the parameters (optionally with a
pure input delay) minimize the difference between simulated and logged attitude.

Pipeline
--------
1. :func:`load_log` reads a PX4 ULog (``vehicle_attitude_setpoint`` and
   ``vehicle_attitude``, each on its own timestamps) or a plain CSV with the
   columns ``t, roll_cmd, pitch_cmd, yaw_cmd, roll, pitch, yaw`` and puts both
   onto one uniform grid (:class:`AttitudeLog`): the setpoint zero-order held,
   the attitude linearly interpolated, yaw unwrapped.
2. :func:`select_window` picks the longest airborne stretch (from
   ``vehicle_land_detected``, or from the thrust setpoint when that topic is
   missing), minus margins after take-off and before landing.
3. :func:`identify` fits each axis (:func:`fit_axis`), computes VAF and NRMSE,
   parameter standard deviations from the Jacobian at the optimum, and a
   cross-validation (refit on the first part of the window, evaluate on the
   held-back rest); :class:`Identification` turns the result into the
   ``vehicle:`` mapping of a mission file.

The simulation is an exact zero-order-hold discretization evaluated with
:func:`scipy.signal.lfilter`, so one model evaluation over a minute of log costs
tens of microseconds.

Frames: PX4 logs NED/FRD quaternions; they are converted to the package's ENU/FLU
Z-Y-X Euler angles (``roll``, ``-pitch``, ``pi/2 - yaw``). The models are odd in
their input, so the sign changes leave K, tau, omega and xi unchanged.
CSV files are taken to be in the package's convention already (radians).

Numerics here never import matplotlib; :func:`plot_fit` imports it lazily for the
command line.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import scipy.optimize
import scipy.signal

from terrainflight._util.files import atomic_write, atomic_write_text
from terrainflight.errors import InputError, MethodFailure
from terrainflight.vehicles.params import PRESETS, VehicleParams, load_vehicle_file, resolve_vehicle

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

FIRST_ORDER_PARAMS: tuple[str, ...] = ("K", "tau")
SECOND_ORDER_PARAMS: tuple[str, ...] = ("K", "omega", "xi")

# Bounds of the least-squares search: wide enough for any multirotor inner loop,
# tight enough to keep the search away from degenerate models.
_BOUNDS: dict[str, tuple[float, float]] = {
    "K": (0.05, 20.0),  # [-]
    "tau": (0.005, 10.0),  # [s]
    "omega": (0.2, 200.0),  # [rad/s]
    "xi": (0.05, 10.0),  # [-]
    "delay": (0.0, 1.0),  # [s]; the upper bound is replaced by options.max_delay_s
}


# --------------------------------------------------------------------------- #
# Options and results
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class IdentifyOptions:
    """Settings of :func:`identify` (units in the names).

    Attributes
    ----------
    fit_delay : bool
        Fit a pure input delay alongside each model; otherwise the delay is 0 and
        its effect is absorbed by the lag (what the delay-free MPC model needs).
    max_delay_s : float
        Upper bound of the fitted delay [s].
    validation_fraction : float
        Share of the window, at its end, held back for cross-validation [-].
    min_excitation_deg : float
        Smallest standard deviation of an axis' command for it to be fitted [deg].
    min_vaf : float
        Smallest variance-accounted-for of a fit whose parameters are used [-].
    min_explained : float
        Smallest share of the error of the trivial prediction ``attitude = command``
        that a used model must explain (:attr:`ModelFit.explained`) [-].
    max_rel_std : float
        Largest standard deviation of a used parameter relative to its value [-].
    takeoff_margin_s, landing_margin_s : float
        Margins cut from the airborne stretch after take-off and before landing [s].
    block_s, quiet_fraction : float
        Block length [s] and relative command level [-] that trim quiet ends off the
        automatic window (:func:`select_window`).
    min_window_s : float
        Shortest usable window [s].
    rate_hz : float or None
        Grid rate of the resampled log; default: the rate of the attitude topic [Hz].
    """

    fit_delay: bool = False
    max_delay_s: float = 0.3
    validation_fraction: float = 0.3
    min_excitation_deg: float = 0.5
    min_vaf: float = 0.5
    min_explained: float = 0.3
    max_rel_std: float = 1.0
    takeoff_margin_s: float = 2.5
    landing_margin_s: float = 1.0
    block_s: float = 2.0
    quiet_fraction: float = 0.25
    min_window_s: float = 3.0
    rate_hz: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.validation_fraction < 0.9:
            raise InputError(f"validation_fraction must be in (0, 0.9), got {self.validation_fraction}")
        if self.max_delay_s <= 0:
            raise InputError(f"max_delay_s must be positive, got {self.max_delay_s}")
        if self.rate_hz is not None and self.rate_hz <= 0:
            raise InputError(f"rate_hz must be positive, got {self.rate_hz}")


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


@dataclass(frozen=True)
class ModelFit:
    """One model fitted to one axis.

    Attributes
    ----------
    order : int
        1 (K, tau) or 2 (K, omega, xi).
    params : dict
        Fitted values: ``K`` [-], ``tau`` [s] or ``omega`` [rad/s] and ``xi`` [-],
        and ``delay`` [s] (0 when not fitted).
    std : dict
        Standard deviation of each fitted parameter, from the Jacobian at the
        optimum, inflated for the residuals' autocorrelation (same units).
    vaf : float
        Variance accounted for on the whole window, ``1 - var(e) / var(y)`` [-].
    nrmse : float
        ``rms(e) / std(y)`` on the whole window [-].
    vaf_validation : float
        VAF on the held-back part of a refit on the first part (NaN if too short).
    nrmse_validation : float
        NRMSE on the held-back part of that refit.
    explained : float
        ``1 - SSE / SSE_0``: the share of the squared error of the trivial
        prediction ``attitude = command`` (SSE_0) that the model removes [-].
    at_bound : tuple of str
        Parameters that ended on a search bound (a sign of a poor model).
    converged : bool
        Whether the least-squares solver met its tolerances (not its evaluation limit).
    simulated : ndarray, shape (n,)
        The model's response over the window with the fitted parameters [rad].
    validation_note : str
        Why ``vaf_validation`` is NaN: the held-back part is too short, or its command
        does not move enough to validate anything ("" when it was computed).
    """

    order: int
    params: dict[str, float]
    std: dict[str, float]
    vaf: float
    nrmse: float
    vaf_validation: float
    nrmse_validation: float
    explained: float
    at_bound: tuple[str, ...]
    converged: bool
    simulated: np.ndarray = field(repr=False)
    validation_note: str = ""
    """Why there is no validation VAF ("" when there is one)."""

    def summary(self, detail: bool = False) -> dict[str, Any]:
        """The JSON entry of this fit: parameters, ``delay`` and ``vaf``.

        With ``detail``, also ``nrmse``, ``vaf_validation``, ``nrmse_validation``,
        ``explained``, ``at_bound`` and ``std`` (per fitted parameter).
        """
        names = FIRST_ORDER_PARAMS if self.order == 1 else SECOND_ORDER_PARAMS
        out: dict[str, Any] = {k: _num(self.params[k]) for k in names}
        out["delay"] = _num(self.params["delay"])
        out["vaf"] = _num(self.vaf)
        if detail:
            out["nrmse"] = _num(self.nrmse)
            out["vaf_validation"] = _num(self.vaf_validation)
            if self.validation_note:
                out["validation_note"] = self.validation_note
            out["nrmse_validation"] = _num(self.nrmse_validation)
            out["explained"] = _num(self.explained)
            out["at_bound"] = list(self.at_bound)
            out["converged"] = self.converged
            out["std"] = {k: _num(v) for k, v in self.std.items()}
        return out


@dataclass(frozen=True)
class AxisFit:
    """Both models of one axis and whether their parameters are used.

    Attributes
    ----------
    axis : str
        ``roll``, ``pitch`` or ``yaw``.
    excitation_deg : float
        Standard deviation of the axis' command over the window [deg].
    first_order, second_order : ModelFit or None
        None when the axis was not fitted (too little excitation).
    identified_first, identified_second : bool
        Whether each model passed the quality gate (VAF, bounds).
    reason_first, reason_second : str
        Why a model was rejected ("" when it was not).
    """

    axis: str
    excitation_deg: float
    first_order: ModelFit | None
    second_order: ModelFit | None
    identified_first: bool
    identified_second: bool
    reason_first: str = ""
    reason_second: str = ""


@dataclass(frozen=True)
class Identification:
    """Result of :func:`identify`.

    Attributes
    ----------
    status : str
        ``ok`` (every axis identified with both models) or ``partial``.
    window_s : tuple of float
        Fitting window ``(start, end)`` [s since the log start].
    axes : dict of str to AxisFit
    log : AttitudeLog
        The samples of the window.
    preset : str
        The base vehicle as given: a preset name or the path of a vehicle file; its
        values stand in for unidentified axes, and its airframe and limits are the
        identified vehicle's.
    options : IdentifyOptions
    base_params : VehicleParams
        The base vehicle, resolved.
    """

    status: Literal["ok", "partial"]
    window_s: tuple[float, float]
    axes: dict[str, AxisFit]
    log: AttitudeLog
    preset: str
    options: IdentifyOptions
    base_params: VehicleParams

    def to_json(self, detail: bool = False) -> dict[str, Any]:
        """``{"roll": {"first_order": {...}, "second_order": {...}}, ..., "window_s": [a, b]}``.

        Exactly the structure of issue 6: first-order entries ``K, tau, delay, vaf``,
        second-order entries ``K, omega, xi, delay, vaf``; a model that was not fitted
        is ``null``. With ``detail`` (the ``*_fit.json`` report beside the vehicle
        file) every entry also carries the quality figures and standard deviations
        of :meth:`ModelFit.summary`, whether it was ``used`` and why not, plus
        ``status``, ``log``, ``grid_hz``, ``preset`` and ``options`` at the top.
        """
        out: dict[str, Any] = {}
        for name in AXES:
            ax = self.axes[name]
            entry: dict[str, Any] = {}
            for key, fit, used, reason in (
                ("first_order", ax.first_order, ax.identified_first, ax.reason_first),
                ("second_order", ax.second_order, ax.identified_second, ax.reason_second),
            ):
                if fit is None:
                    entry[key] = {"used": False, "reason": reason} if detail else None
                    continue
                entry[key] = fit.summary(detail)
                if detail:
                    entry[key].update(used=used, reason=reason)
            if detail:
                entry["excitation_deg"] = _num(ax.excitation_deg)
            out[name] = entry
        out["window_s"] = [round(self.window_s[0], 3), round(self.window_s[1], 3)]
        if detail:
            out["status"] = self.status
            out["log"] = str(self.log.source)
            out["grid_hz"] = _num(1.0 / self.log.dt)
            out["preset"] = self.preset
            out["options"] = {k: getattr(self.options, k) for k in self.options.__dataclass_fields__}
        return out

    def kept_from_preset(self) -> list[str]:
        """One line per (axis, model) whose preset value is kept, with the reason."""
        lines = []
        kept = "preset value kept" if self.preset in PRESETS else "base vehicle's value kept"
        for name in AXES:
            ax = self.axes[name]
            if not ax.identified_first:
                lines.append(f"{name} first order (mpc_attitude): {ax.reason_first}; {kept}")
            if not ax.identified_second:
                lines.append(f"{name} second order (planner_attitude): {ax.reason_second}; {kept}")
        return lines

    def validation_notes(self) -> list[str]:
        """One line per axis whose validation VAF could not be computed, with the reason."""
        lines = []
        for name in AXES:
            f1 = self.axes[name].first_order
            if f1 is not None and f1.validation_note:
                lines.append(f"{name}: {f1.validation_note}")
        return lines

    def summary_lines(self) -> list[str]:
        """A short human-readable table of the fits, one line per axis and model."""
        a, b = self.window_s
        lines = [f"window {a:.2f}-{b:.2f} s ({len(self.log.t)} samples at {1 / self.log.dt:.1f} Hz)"]
        for name in AXES:
            ax = self.axes[name]
            if ax.first_order is None or ax.second_order is None:
                lines.append(f"  {name:<5}  not fitted: {ax.reason_first}")
                continue
            f1, f2 = ax.first_order, ax.second_order
            p1, p2 = f1.params, f2.params
            lines.append(
                f"  {name:<5}  1st  K {p1['K']:.3f}  tau {p1['tau']:.3f} s  delay {p1['delay']:.3f} s"
                f"  VAF {f1.vaf:.3f} ({_val(f1)}){'' if ax.identified_first else '  [not used]'}"
            )
            lines.append(
                f"  {'':<5}  2nd  K {p2['K']:.3f}  omega {p2['omega']:.2f} rad/s  xi {p2['xi']:.3f}"
                f"  delay {p2['delay']:.3f} s  VAF {f2.vaf:.3f} ({_val(f2)})"
                f"{'' if ax.identified_second else '  [not used]'}"
            )
        return lines

    def base_spec(self, relative_to: str | Path | None = None) -> dict[str, str]:
        """``{preset: NAME}`` or ``{file: PATH}`` of the base; a file path relative to
        the folder ``relative_to`` when given (where the vehicle file goes)."""
        if self.preset in PRESETS:
            return {"preset": self.preset}
        path = Path(self.preset).expanduser().resolve()
        if relative_to is not None:
            return {"file": Path(os.path.relpath(path, Path(relative_to).resolve())).as_posix()}
        return {"file": path.as_posix()}

    def vehicle_spec(self, relative_to: str | Path | None = None) -> dict[str, Any]:
        """The mission-file ``vehicle`` mapping: the base plus the identified inner loops.

        The base (a preset or a vehicle file, see :meth:`base_spec`) brings the airframe
        and the limits; the file stores only what was identified on top of it (the base's
        values on axes that could not be identified, see :meth:`kept_from_preset`).
        """
        base = self.base_params
        K1, tau = list(base.mpc_attitude.K), list(base.mpc_attitude.tau)
        K2, om, xi = (
            list(base.planner_attitude.K),
            list(base.planner_attitude.omega),
            list(base.planner_attitude.xi),
        )
        for i, name in enumerate(AXES):
            ax = self.axes[name]
            if ax.identified_first and ax.first_order is not None:
                K1[i], tau[i] = ax.first_order.params["K"], ax.first_order.params["tau"]
            if ax.identified_second and ax.second_order is not None:
                p = ax.second_order.params
                K2[i], om[i], xi[i] = p["K"], p["omega"], p["xi"]
        r = lambda v: [round(float(x), 4) for x in v]  # noqa: E731
        return {
            **self.base_spec(relative_to),
            "name": f"{base.name} (identified from {Path(self.log.source).name})",
            "mpc_attitude": {"K": r(K1), "tau": r(tau)},
            "planner_attitude": {"K": r(K2), "omega": r(om), "xi": r(xi)},
        }

    def vehicle_params(self) -> VehicleParams:
        """The base vehicle with the identified inner loops."""
        return resolve_vehicle(self.vehicle_spec())

    def vehicle_yaml(self, relative_to: str | Path | None = None) -> str:
        """Text of the vehicle parameter file, with a comment header on the fit.

        ``relative_to``: the folder the file goes to (a base file is referred to from there).
        """
        import yaml

        a, b = self.window_s
        head = [
            "Vehicle parameters identified by `terrainflight identify`",
            f"log: {Path(self.log.source).name}, window {a:.2f}-{b:.2f} s, grid {1 / self.log.dt:.1f} Hz",
            f"base: {self.preset} (airframe and limits; identified values below replace its attitude models)",
            "use in a mission file as   vehicle: {file: THIS_FILE.yaml}   (overrides may follow)",
        ]
        for name in AXES:
            ax = self.axes[name]
            f1, f2 = ax.first_order, ax.second_order
            if f1 is not None:
                head.append(
                    f"{name}: first order K={f1.params['K']:.4f} tau={f1.params['tau']:.4f} s "
                    f"delay={f1.params['delay']:.3f} s VAF={f1.vaf:.3f} ({_val(f1, 'validation')})"
                )
            if f2 is not None:
                p = f2.params
                head.append(
                    f"{name}: second order K={p['K']:.4f} omega={p['omega']:.3f} rad/s xi={p['xi']:.3f} "
                    f"delay={p['delay']:.3f} s VAF={f2.vaf:.3f} ({_val(f2, 'validation')})"
                )
        head += [f"NOT IDENTIFIED: {line}" for line in self.kept_from_preset()]
        head += [f"NOT VALIDATED: {line}" for line in self.validation_notes()]
        body = yaml.safe_dump(self.vehicle_spec(relative_to), sort_keys=False, default_flow_style=None)
        return "".join(f"# {line}\n" for line in head) + body

    def write_vehicle_file(self, path: str | Path) -> Path:
        """Write :meth:`vehicle_yaml` atomically (temp file, then rename)."""
        path = Path(path)
        atomic_write_text(path, self.vehicle_yaml(relative_to=path.parent))
        return path


def _val(fit: ModelFit, word: str = "val") -> str:
    """``val 0.987``, or ``val n/a`` with the reason folded into :meth:`Identification.validation_notes`."""
    return f"{word} {fit.vaf_validation:.3f}" if math.isfinite(fit.vaf_validation) else f"{word} n/a"


def _num(x: float) -> float | None:
    """A JSON-friendly float: rounded, NaN as None."""
    x = float(x)
    return None if not math.isfinite(x) else round(x, 6)


# --------------------------------------------------------------------------- #
# Reading logs
# --------------------------------------------------------------------------- #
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


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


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
    cmd_g[:, 2] = att_g[:, 2] + _wrap(cmd_g[:, 2] - att_g[:, 2])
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
    data = data[~np.isnan(data[:, : len(CSV_COLUMNS)]).any(axis=1)]
    if len(data) < 10:
        raise InputError(f"{path}: CSV log has only {len(data)} complete rows")
    if not np.isfinite(data[:, : len(CSV_COLUMNS)]).all():
        raise InputError(f"{path}: CSV log has infinite values")
    airborne_raw = np.nan_to_num(data[:, -1], nan=0.0) >= 0.5 if has_airborne else None
    t_raw = data[:, 0]
    steps = np.diff(t_raw)
    if (steps <= 0).any():
        row = int(np.flatnonzero(steps <= 0)[0]) + 2
        raise InputError(f"{path}: column t is not increasing (data row {row})")
    dt = 1.0 / rate_hz if rate_hz else float(np.median(steps))
    if rate_hz is None and np.allclose(steps, dt, rtol=1e-6, atol=1e-9):
        t = t_raw
        cmd, att = data[:, 1:4].copy(), data[:, 4:7].copy()
        att[:, 2] = np.unwrap(att[:, 2])
        cmd[:, 2] = att[:, 2] + _wrap(cmd[:, 2] - att[:, 2])
    else:
        t = _grid(t_raw[0], t_raw[-1], dt)
        cmd, att = _on_grid(t, t_raw, data[:, 1:4], t_raw, data[:, 4:7])
    if airborne_raw is None:
        return AttitudeLog(t=t, cmd=cmd, att=att, airborne=np.ones(len(t), dtype=bool), source=str(path))
    airborne = _hold(t_raw, airborne_raw, t) if len(t) != len(t_raw) else airborne_raw
    return AttitudeLog(
        t=t, cmd=cmd, att=att, airborne=airborne, source=str(path), airborne_from="airborne column"
    )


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


# --------------------------------------------------------------------------- #
# Window selection
# --------------------------------------------------------------------------- #
def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges ``[i, j)`` where ``mask`` is True."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def select_window(log: AttitudeLog, options: IdentifyOptions | None = None) -> tuple[float, float]:
    """The fitting window: the longest airborne stretch, without the margins and quiet ends.

    Quiet ends are trimmed: the stretch is cut into blocks of ``options.block_s``; a
    block is active when the roll or pitch command's standard deviation in it reaches
    ``options.quiet_fraction`` of that axis' standard deviation over the stretch (and
    ``min_excitation_deg``). The window runs from the first to the last active block, so
    a long hover before or after the manoeuvres does not dilute the fit nor fill the
    cross-validation part. Quiet stretches in the middle stay.

    Parameters
    ----------
    log : AttitudeLog
    options : IdentifyOptions, optional

    Returns
    -------
    (start, end) : tuple of float
        Seconds since the log start.

    Raises
    ------
    InputError
        No airborne part, or none long enough once the margins are cut.
    """
    opt = options or IdentifyOptions()
    runs = _runs(log.airborne)
    where = f"{log.source}: "
    if not runs:
        raise InputError(f"{where}no airborne part in the log (from {log.airborne_from})")
    best: tuple[float, float] | None = None
    for i, j in runs:
        start, end = float(log.t[i]), float(log.t[j - 1])
        if log.airborne_from != "csv":
            start += opt.takeoff_margin_s
            end -= opt.landing_margin_s
        if end - start >= opt.min_window_s and (best is None or end - start > best[1] - best[0]):
            best = (start, end)
    if best is None:
        longest = max(float(log.t[j - 1] - log.t[i]) for i, j in runs)
        raise InputError(
            f"{where}no airborne stretch long enough: longest {longest:.1f} s, "
            f"needs {opt.min_window_s:.1f} s plus margins (from {log.airborne_from})"
        )
    return _trim_quiet_ends(log, best, opt)


def _trim_quiet_ends(
    log: AttitudeLog, window: tuple[float, float], opt: IdentifyOptions
) -> tuple[float, float]:
    part = log.between(*window)
    cmd = part.cmd[:, :2]
    level = cmd.std(axis=0)
    axes = level >= math.radians(opt.min_excitation_deg)
    block = max(round(opt.block_s / part.dt), 2)
    n_blocks = len(part.t) // block
    if not axes.any() or n_blocks < 2:
        return window
    floor = np.maximum(opt.quiet_fraction * level, math.radians(opt.min_excitation_deg))
    active = [
        bool(np.any((cmd[k * block : (k + 1) * block].std(axis=0) >= floor) & axes)) for k in range(n_blocks)
    ]
    first = active.index(True)
    last = n_blocks - 1 - active[::-1].index(True)
    start = window[0] if first == 0 else float(part.t[first * block])
    end = window[1] if last == n_blocks - 1 else float(part.t[min((last + 1) * block, len(part.t) - 1)])
    return (start, end) if end - start >= opt.min_window_s else window


def parse_window(text: str) -> tuple[float, float]:
    """Parse ``START:END`` (seconds since the log start).

    Raises
    ------
    InputError
        Malformed text or ``END <= START``.
    """
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start, end = float(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(f"--window: expected START:END in seconds, got {text!r}") from None
    if not (math.isfinite(start) and math.isfinite(end)) or end <= start:
        raise InputError(f"--window: END must be after START, got {text!r}")
    return start, end


# --------------------------------------------------------------------------- #
# Models: exact zero-order-hold discretizations, evaluated with lfilter
# --------------------------------------------------------------------------- #
def delayed(u: np.ndarray, dt: float, delay: float) -> np.ndarray:
    """The input ``u`` delayed by ``delay`` seconds, linearly interpolated between samples.

    Parameters
    ----------
    u : ndarray, shape (n,)
    dt : float
        Sample spacing [s].
    delay : float
        Delay [s], >= 0; samples before the start take ``u[0]``.

    Returns
    -------
    ndarray, shape (n,)
    """
    if delay <= 0.0:
        return u
    k = np.arange(len(u)) - delay / dt
    return np.interp(k, np.arange(len(u)), u)


def _first_order_filters(dt: float, tau: float) -> tuple[float, float]:
    """Pole ``a`` and unit-gain input weight ``1 - a`` of the ZOH first-order lag."""
    a = math.exp(-dt / tau)
    return a, 1.0 - a


def simulate_first_order(
    cmd: np.ndarray, y0: float, dt: float, K: float, tau: float, delay: float = 0.0
) -> np.ndarray:
    """Response of Eq. 3 on one axis, exact for a command held between samples.

    ``y[k+1] = a y[k] + (1 - a) K u[k - delay]`` with ``a = exp(-dt / tau)``.

    Parameters
    ----------
    cmd : ndarray, shape (n,)
        Command [rad].
    y0 : float
        Attitude at the first sample [rad].
    dt : float
        Sample spacing [s].
    K, tau, delay : float
        Gain [-], time constant [s], input delay [s].

    Returns
    -------
    ndarray, shape (n,)
        Attitude [rad].
    """
    forced, free = _first_order_parts(delayed(cmd, dt, delay), y0, dt, tau)
    return K * forced + free


def _first_order_parts(u: np.ndarray, y0: float, dt: float, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit-gain forced response and free response (the output is linear in K)."""
    a, b = _first_order_filters(dt, tau)
    forced = scipy.signal.lfilter([0.0, b], [1.0, -a], u)
    free = y0 * a ** np.arange(len(u))
    return forced, free


def _second_order_discrete(dt: float, omega: float, xi: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH transition matrix Ad (2, 2) and unit-gain input vector Bd (2,) of Eq. 4.

    ``Ad = expm(A dt)`` in closed form for the 2x2 companion matrix ``A``:
    ``exp(s dt) (c I + g (A - s I))`` (the exponential folded into c and g) with ``s = -xi omega``, ``q^2 = omega^2 (xi^2 - 1)``,
    ``c = cosh(q dt)``, ``g = sinh(q dt) / q`` (cos and sin for ``xi < 1``, a series near
    ``xi = 1``). ``Bd = (I - Ad) x_ss`` with the unit steady state ``x_ss = (1, 0)``.
    """
    A = np.array([[0.0, 1.0], [-(omega**2), -2.0 * xi * omega]])
    s = -xi * omega
    q2 = omega**2 * (xi**2 - 1.0)
    z2 = q2 * dt * dt
    if abs(z2) < 1e-6:
        e = math.exp(s * dt)
        c, g = e * (1.0 + z2 / 2.0 + z2 * z2 / 24.0), e * dt * (1.0 + z2 / 6.0 + z2 * z2 / 120.0)
    elif q2 > 0:  # overdamped: both exponents negative, no overflow
        q = math.sqrt(q2)
        ep, em = math.exp((s + q) * dt), math.exp((s - q) * dt)
        c, g = 0.5 * (ep + em), 0.5 * (ep - em) / q
    else:
        wd, e = math.sqrt(-q2), math.exp(s * dt)
        c, g = e * math.cos(wd * dt), e * math.sin(wd * dt) / wd
    Ad = c * np.eye(2) + g * (A - s * np.eye(2))
    Bd = np.array([1.0 - Ad[0, 0], -Ad[1, 0]])
    return Ad, Bd


def _second_order_parts(
    u: np.ndarray, y0: float, rate0: float, dt: float, omega: float, xi: float
) -> tuple[np.ndarray, np.ndarray]:
    """Unit-gain forced response and free response from ``(y0, rate0)`` of Eq. 4."""
    Ad, Bd = _second_order_discrete(dt, omega, xi)
    a1, a2 = -np.trace(Ad), float(np.linalg.det(Ad))
    b1 = Bd[0]
    b2 = Ad[0] @ Bd - np.trace(Ad) * Bd[0]
    den = [1.0, a1, a2]
    forced = scipy.signal.lfilter([0.0, b1, b2], den, u)
    x0 = np.array([y0, rate0])
    zi = np.array([x0[0], Ad[0] @ x0 + a1 * x0[0]])
    free, _ = scipy.signal.lfilter([0.0, 0.0, 0.0], den, np.zeros_like(u), zi=zi)
    return forced, free


def simulate_second_order(
    cmd: np.ndarray,
    y0: float,
    rate0: float,
    dt: float,
    K: float,
    omega: float,
    xi: float,
    delay: float = 0.0,
) -> np.ndarray:
    """Response of Eq. 4 on one axis, exact for a command held between samples.

    Parameters
    ----------
    cmd : ndarray, shape (n,)
        Command [rad].
    y0, rate0 : float
        Attitude [rad] and its rate [rad/s] at the first sample.
    dt : float
        Sample spacing [s].
    K, omega, xi, delay : float
        Gain [-], natural frequency [rad/s], damping ratio [-], input delay [s].

    Returns
    -------
    ndarray, shape (n,)
        Attitude [rad].
    """
    forced, free = _second_order_parts(delayed(cmd, dt, delay), y0, rate0, dt, omega, xi)
    return K * forced + free


# --------------------------------------------------------------------------- #
# Fitting
# --------------------------------------------------------------------------- #
def vaf(measured: np.ndarray, simulated: np.ndarray) -> float:
    """Variance accounted for, ``1 - var(y - y_sim) / var(y)`` [-] (1 is perfect)."""
    v = float(np.var(measured))
    return float("nan") if v <= 0 else 1.0 - float(np.var(measured - simulated)) / v


def nrmse(measured: np.ndarray, simulated: np.ndarray) -> float:
    """``rms(y - y_sim) / std(y)`` [-] (0 is perfect)."""
    s = float(np.std(measured))
    return float("nan") if s <= 0 else float(np.sqrt(np.mean((measured - simulated) ** 2))) / s


def _explained(measured: np.ndarray, cmd: np.ndarray, simulated: np.ndarray) -> float:
    """``1 - SSE(model) / SSE(attitude = command)`` [-]."""
    sse0 = float(np.sum((measured - cmd) ** 2))
    return float("nan") if sse0 <= 0 else 1.0 - float(np.sum((measured - simulated) ** 2)) / sse0


def _initial_rate(y: np.ndarray, dt: float) -> float:
    """Rate at the first sample from a least-squares line through the first 5 samples [rad/s]."""
    m = min(5, len(y))
    return float(np.polyfit(np.arange(m) * dt, y[:m], 1)[0])


class _AxisProblem:
    """Output-error residuals of one model on one axis; parameters in the order of ``names``."""

    def __init__(self, order: int, cmd: np.ndarray, y: np.ndarray, dt: float, fit_delay: bool) -> None:
        self.order, self.cmd, self.y, self.dt, self.fit_delay = order, cmd, y, dt, fit_delay
        self.y0 = float(y[0])
        self.rate0 = _initial_rate(y, dt)
        self.names: tuple[str, ...] = (FIRST_ORDER_PARAMS if order == 1 else SECOND_ORDER_PARAMS) + (
            ("delay",) if fit_delay else ()
        )

    def parts(self, shape: Sequence[float], delay: float) -> tuple[np.ndarray, np.ndarray]:
        u = delayed(self.cmd, self.dt, delay)
        if self.order == 1:
            return _first_order_parts(u, self.y0, self.dt, shape[0])
        return _second_order_parts(u, self.y0, self.rate0, self.dt, shape[0], shape[1])

    def simulate(self, p: np.ndarray) -> np.ndarray:
        delay = float(p[-1]) if self.fit_delay else 0.0
        forced, free = self.parts(p[1 : 1 + self.order], delay)
        return p[0] * forced + free

    def residual(self, p: np.ndarray) -> np.ndarray:
        return self.simulate(p) - self.y

    def best_gain(self, shape: Sequence[float], delay: float) -> tuple[float, float]:
        """Least-squares K for fixed shape parameters (the response is linear in K); and its SSE."""
        forced, free = self.parts(shape, delay)
        target = self.y - free
        den = float(forced @ forced)
        K = float(forced @ target) / den if den > 0 else 1.0
        K = min(max(K, _BOUNDS["K"][0]), _BOUNDS["K"][1])
        e = K * forced - target
        return K, float(e @ e)


def _start_points(problem: _AxisProblem, max_delay: float, tau_hint: float | None) -> np.ndarray:
    """Best point of a coarse grid over the shape parameters (and delay), K solved linearly."""
    delays = np.linspace(0.0, max_delay, 4) if problem.fit_delay else np.array([0.0])
    if problem.order == 1:
        shapes = [(tau,) for tau in np.geomspace(0.02, 2.0, 24)]
    else:
        base = 1.0 / tau_hint if tau_hint else 5.0
        shapes = [
            (om, xi) for om in base * np.geomspace(0.5, 6.0, 10) for xi in (0.3, 0.5, 0.7, 0.9, 1.2, 1.8)
        ]
    best: tuple[float, np.ndarray] | None = None
    for d in delays:
        for shape in shapes:
            K, sse = problem.best_gain(shape, float(d))
            if best is None or sse < best[0]:
                best = (sse, np.array([K, *shape] + ([float(d)] if problem.fit_delay else [])))
    assert best is not None
    return best[1]


def _bounds(names: Sequence[str], max_delay: float) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([_BOUNDS[n][0] for n in names])
    hi = np.array([max_delay if n == "delay" else _BOUNDS[n][1] for n in names])
    return lo, hi


def _solve(problem: _AxisProblem, max_delay: float, tau_hint: float | None) -> scipy.optimize.OptimizeResult:
    lo, hi = _bounds(problem.names, max_delay)
    x0 = np.clip(_start_points(problem, max_delay, tau_hint), lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    res = scipy.optimize.least_squares(
        problem.residual,
        x0,
        bounds=(lo, hi),
        method="trf",
        x_scale="jac",
        xtol=1e-10,
        ftol=1e-10,
        max_nfev=400,
    )
    if not np.all(np.isfinite(res.x)):
        raise MethodFailure(f"{problem.order}-order fit diverged (non-finite parameters)")
    return res


def _std_devs(res: scipy.optimize.OptimizeResult, n: int, on_bound: np.ndarray) -> np.ndarray:
    """Parameter standard deviations from ``J^T J`` at the optimum.

    The residuals of an output-error fit are strongly autocorrelated, which makes
    the textbook ``s^2 (J^T J)^-1`` far too optimistic; it is scaled by the
    variance inflation ``(1 + rho) / (1 - rho)`` of an AR(1) process with the
    residuals' lag-one autocorrelation ``rho``. Parameters on a bound (``on_bound``,
    e.g. a delay of 0) are held fixed there: they get NaN and leave the others'
    covariance alone.
    """
    r, J = res.fun, res.jac
    free = ~on_bound
    std = np.full(J.shape[1], np.nan)
    if not free.any():
        return std
    Jf = J[:, free]
    s2 = float(r @ r) / max(n - Jf.shape[1], 1)
    rho = float(np.clip(np.corrcoef(r[:-1], r[1:])[0, 1], 0.0, 0.99)) if n > 3 and np.std(r) > 0 else 0.0
    cov = np.linalg.pinv(Jf.T @ Jf) * s2 * (1 + rho) / (1 - rho)
    std[free] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return std


def fit_model(
    order: int,
    cmd: np.ndarray,
    y: np.ndarray,
    dt: float,
    *,
    fit_delay: bool = False,
    max_delay_s: float = 0.3,
    validation_fraction: float = 0.3,
    tau_hint: float | None = None,
    min_excitation_deg: float = 0.0,
) -> ModelFit:
    """Fit Eq. 3 (``order=1``) or Eq. 4 (``order=2``) to one axis by output-error least squares.

    Parameters
    ----------
    order : int
        1 or 2.
    cmd, y : ndarray, shape (n,)
        Command and measured attitude on a uniform grid [rad].
    dt : float
        Grid spacing [s].
    fit_delay : bool
        Also fit a pure input delay in ``[0, max_delay_s]`` [s].
    validation_fraction : float
        Share of the samples, at the end, for the cross-validation refit.
    tau_hint : float, optional
        A first-order time constant that seeds the second-order start grid [s].
    min_excitation_deg : float
        Command standard deviation the held-back part needs to be validated on [deg];
        below it the validation VAF is NaN and ``validation_note`` says why (a VAF on an
        unexcited part measures noise, not the model).

    Returns
    -------
    ModelFit
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order}")
    n = len(y)
    problem = _AxisProblem(order, cmd, y, dt, fit_delay)
    res = _solve(problem, max_delay_s, tau_hint)
    sim = problem.simulate(res.x)
    lo, hi = _bounds(problem.names, max_delay_s)
    on_bound = (res.x <= lo + 1e-6 * (hi - lo)) | (res.x >= hi - 1e-6 * (hi - lo))
    std = _std_devs(res, n, on_bound)
    at_bound = tuple(name for name, b in zip(problem.names, on_bound, strict=True) if b and name != "delay")
    params = {name: float(v) for name, v in zip(problem.names, res.x, strict=True)}
    params.setdefault("delay", 0.0)
    # Cross-validation: refit on the first part, run that model freely over the whole window
    # (so the held-back part starts from the model's own state) and score the held-back part.
    split = round(n * (1.0 - validation_fraction))
    vaf_v = nrmse_v = float("nan")
    note = ""
    held_std = math.degrees(float(np.std(cmd[split:]))) if n - split >= 2 else 0.0
    if not (split >= 20 and n - split >= 20):
        note = f"held-back part of {n - split} samples too short to validate on"
    elif held_std < min_excitation_deg:
        note = (
            f"held-back part (last {validation_fraction:.0%} of the window) not excited: command std "
            f"{held_std:.2f} deg below {min_excitation_deg:.2f} deg, so no validation VAF"
        )
    else:
        est = _AxisProblem(order, cmd[:split], y[:split], dt, fit_delay)
        res_e = _solve(est, max_delay_s, tau_hint)
        full = _AxisProblem(order, cmd, y, dt, fit_delay)
        sim_v = full.simulate(res_e.x)[split:]
        vaf_v, nrmse_v = vaf(y[split:], sim_v), nrmse(y[split:], sim_v)
    return ModelFit(
        order=order,
        params=params,
        std={name: float(s) for name, s in zip(problem.names, std, strict=True)},
        vaf=vaf(y, sim),
        nrmse=nrmse(y, sim),
        vaf_validation=vaf_v,
        nrmse_validation=nrmse_v,
        explained=_explained(y, cmd, sim),
        at_bound=at_bound,
        converged=bool(res.status > 0),
        simulated=sim,
        validation_note=note,
    )


def _gate(fit: ModelFit, options: IdentifyOptions) -> str:
    """Why a fit's parameters should not be used ("" if they can)."""
    if not fit.converged:
        return "least squares stopped at its evaluation limit without converging"
    if not math.isfinite(fit.vaf) or fit.vaf < options.min_vaf:
        return f"VAF {fit.vaf:.2f} below {options.min_vaf:.2f}"
    if fit.explained < options.min_explained:
        return (
            f"model explains {max(fit.explained, -9.99):.2f} of the error left by attitude = command "
            f"(needs {options.min_explained:.2f}): no lag to identify (does the setpoint follow the attitude?)"
        )
    if "xi" in fit.at_bound and fit.params["xi"] >= _BOUNDS["xi"][1] * 0.999:
        return "xi at its upper bound: the response is first-order-like, Eq. 4 cannot be identified from it"
    if fit.at_bound:
        return f"{', '.join(fit.at_bound)} at the search bound (model structure does not fit)"
    loose = [k for k, v in fit.params.items() if k != "delay" and fit.std[k] > options.max_rel_std * abs(v)]
    if loose:
        k = loose[0]
        return f"{k} poorly determined ({fit.params[k]:.3g} +- {fit.std[k]:.2g})"
    return ""


def fit_axis(name: str, cmd: np.ndarray, y: np.ndarray, dt: float, options: IdentifyOptions) -> AxisFit:
    """Fit both models to one axis, or skip it when the command barely moves.

    Parameters
    ----------
    name : str
        Axis name.
    cmd, y : ndarray, shape (n,)
        Command and measured attitude [rad].
    dt : float
        Grid spacing [s].
    options : IdentifyOptions

    Returns
    -------
    AxisFit
    """
    excitation = math.degrees(float(np.std(cmd)))
    if excitation < options.min_excitation_deg:
        why = f"command std {excitation:.2f} deg below {options.min_excitation_deg:.2f} deg (too little excitation)"
        return AxisFit(name, excitation, None, None, False, False, why, why)
    kw = dict(
        fit_delay=options.fit_delay,
        max_delay_s=options.max_delay_s,
        validation_fraction=options.validation_fraction,
        min_excitation_deg=options.min_excitation_deg,
    )
    f1 = fit_model(1, cmd, y, dt, **kw)  # type: ignore[arg-type]
    f2 = fit_model(2, cmd, y, dt, tau_hint=f1.params["tau"], **kw)  # type: ignore[arg-type]
    r1, r2 = _gate(f1, options), _gate(f2, options)
    return AxisFit(name, excitation, f1, f2, not r1, not r2, r1, r2)


def identify(
    log: AttitudeLog,
    window: tuple[float, float] | None = None,
    options: IdentifyOptions | None = None,
    preset: str = "friends-hexacopter",
    *,
    base: str | Path | None = None,
) -> Identification:
    """Identify the first- and second-order inner-loop models of all three axes.

    Parameters
    ----------
    log : AttitudeLog
        From :func:`load_log`.
    window : (start, end), optional
        Fitting window [s since the log start]; default :func:`select_window`.
    options : IdentifyOptions, optional
    preset : str
        Vehicle preset whose values are kept for unidentified axes.
    base : str or Path, optional
        The vehicle the identified models apply to, instead of ``preset``: a preset
        name or a vehicle file (its airframe and limits are kept; its attitude
        values stand in for unidentified axes).

    Returns
    -------
    Identification

    Raises
    ------
    InputError
        Unknown preset, a window outside the log or too short, no airborne part,
        or a window in which no axis is excited.
    """
    opt = options or IdentifyOptions()
    base_name, base_params = _resolve_base(preset if base is None else base)
    if window is None:
        window = select_window(log, opt)
    else:
        a, b = window
        lo, hi = float(log.t[0]), float(log.t[-1])
        if b <= lo or a >= hi:
            raise InputError(
                f"{log.source}: window {a:g}:{b:g} s lies outside the log ({lo:.1f}..{hi:.1f} s)"
            )
    part = log.between(*window)
    if len(part.t) < 2 or part.duration < opt.min_window_s:
        raise InputError(
            f"{log.source}: window {window[0]:g}:{window[1]:g} s holds {max(part.duration, 0):.1f} s of data; "
            f"needs at least {opt.min_window_s:.1f} s"
        )
    window = (float(part.t[0]), float(part.t[-1]))
    axes = {name: fit_axis(name, part.cmd[:, i], part.att[:, i], part.dt, opt) for i, name in enumerate(AXES)}
    if all(ax.first_order is None for ax in axes.values()):
        worst = max(ax.excitation_deg for ax in axes.values())
        raise InputError(
            f"{log.source}: no excitation in window {window[0]:.1f}:{window[1]:.1f} s: largest command std "
            f"{worst:.2f} deg, needs {opt.min_excitation_deg:.2f} deg"
        )
    complete = all(ax.identified_first and ax.identified_second for ax in axes.values())
    return Identification(
        status="ok" if complete else "partial",
        window_s=window,
        axes=axes,
        log=part,
        preset=base_name,
        options=opt,
        base_params=base_params,
    )


def _resolve_base(base: str | Path) -> tuple[str, VehicleParams]:
    """``(as given, parameters)`` of a base vehicle: a preset name or a vehicle file."""
    text = str(base)
    if text in PRESETS:
        return text, PRESETS[text]
    path = Path(text).expanduser()
    if isinstance(base, Path) or path.suffix.lower() in (".yaml", ".yml") or path.exists():
        return text, load_vehicle_file(path)
    raise InputError(
        f"unknown vehicle preset {text!r}; known: {', '.join(sorted(PRESETS))} (or give a vehicle YAML file)"
    )


# --------------------------------------------------------------------------- #
# Command-line path
# --------------------------------------------------------------------------- #
def plot_fit(result: Identification, path: str | Path) -> Path:
    """Plot measured vs simulated attitude per axis (PNG); imports matplotlib lazily."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    log = result.log
    fig, axs = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    for i, name in enumerate(AXES):
        ax, fit = axs[i], result.axes[name]
        ax.plot(
            log.t, np.degrees(log.cmd[:, i]), color="0.6", lw=0.8, drawstyle="steps-post", label="command"
        )
        ax.plot(log.t, np.degrees(log.att[:, i]), color="k", lw=1.2, label="measured")
        models = (
            (fit.first_order, fit.identified_first, "C0", "1st order"),
            (fit.second_order, fit.identified_second, "C3", "2nd order"),
        )
        for f, used, style, lab in models:
            if f is not None:
                tail = "" if used else " (not used)"
                ax.plot(
                    log.t, np.degrees(f.simulated), color=style, lw=1.0, label=f"{lab}, VAF {f.vaf:.3f}{tail}"
                )
        if fit.first_order is None:
            ax.text(0.01, 0.9, "not identified (too little excitation)", transform=ax.transAxes)
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, ncol=4, framealpha=0.6)
    n_val = round(len(log.t) * (1.0 - result.options.validation_fraction))
    if 0 < n_val < len(log.t):
        for ax in axs:
            ax.axvline(log.t[n_val], color="0.3", ls="--", lw=0.8)
    axs[-1].set_xlabel("time since log start [s]   (dashed: start of the cross-validation part)")
    fig.suptitle(
        f"Attitude inner loop: {Path(log.source).name}, window {result.window_s[0]:.1f}-{result.window_s[1]:.1f} s"
    )
    fig.tight_layout()
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110), binary=True)
    plt.close(fig)
    return path


def run_identify(
    log_path: str | Path,
    out: str | Path,
    *,
    window: str | tuple[float, float] | None = None,
    options: IdentifyOptions | None = None,
    preset: str = "friends-hexacopter",
    plot: str | Path | Literal[False] | None = None,
    base: str | Path | None = None,
) -> Identification:
    """Read a log, identify, write the vehicle file, a detailed JSON report and (by default) the plot.

    Beside ``out`` it writes ``<stem>_fit.json`` (:meth:`Identification.to_json` with
    ``detail=True``) and ``<stem>_fit.png``.

    Parameters
    ----------
    log_path : str or Path
        ULog or CSV log.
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

    Returns
    -------
    Identification
    """
    opt = options or IdentifyOptions()
    out = Path(out)
    if out.exists() and out.is_dir():
        raise InputError(f"{out}: --out must be a file path (VEHICLE.yaml), not a folder")
    win = parse_window(window) if isinstance(window, str) else window
    log = load_log(log_path, opt.rate_hz)
    result = identify(log, win, opt, preset, base=base)
    result.write_vehicle_file(out)
    atomic_write_text(
        out.with_name(f"{out.stem}_fit.json"), json.dumps(result.to_json(detail=True), indent=2) + "\n"
    )
    if plot is not False:
        plot_fit(result, plot if plot is not None else out.with_name(f"{out.stem}_fit.png"))
    return result
