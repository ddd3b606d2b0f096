"""Estimation of the lumped rotor-drag coefficient from a log with horizontal flight.

The model is the rotor drag of :func:`~terrainflight.vehicles.dynamics.multirotor_model`
(Eq. 1): in the body frame the rotors' force per unit mass is ``[0, 0, T]`` plus the drag
``-T c_d (v_rel,x, v_rel,y, 0)``, with ``T`` the collective thrust per unit mass and
``v_rel = R^T (v - w)`` the velocity relative to the air in body axes. What an
accelerometer measures (the specific force ``R^T (a + g e_z)``) is therefore, in the body
plane,

``f_xy = -c_d T (R^T v)_xy + T (R^T (c_d w))_xy``,

which is linear in ``c_d`` and in ``c_d w``. :func:`fit_drag` solves that by linear least
squares, with a steady horizontal wind ``w`` fitted together with ``c_d`` (identifiable
once the vehicle flies in several directions or at several speeds) or a given wind held
fixed (then a wind that is not the given one biases ``c_d``). Measured force and regressors
go through the same zero-phase low-pass filter, which keeps the equation exact (it is
linear with constant coefficients) and removes vibration and differentiation noise.

The fit is refused, with the reason, when the log cannot excite the drag: too little
horizontal air-relative speed variation, or a regressor too ill-conditioned to separate
the drag from the wind. An estimate that is not positive or whose interval is too wide
is reported but not accepted.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal

from terrainflight._util.jsonio import jsonable
from terrainflight.errors import InputError
from terrainflight.vehicles.dynamics import rotation_matrix
from terrainflight.vehicles.params import GRAVITY
from terrainflight.vehicles.sysid.logs import (
    _hold,
    _ned_to_enu_euler,
    _quat_to_euler_ned,
    _sorted_unique,
    _times,
    _topic,
)
from terrainflight.vehicles.sysid.window import _runs

DRAG_ULOG_TOPICS: tuple[str, ...] = (
    "vehicle_attitude",
    "vehicle_local_position",
    "vehicle_acceleration",
    "sensor_combined",
    "vehicle_land_detected",
)
"""ULog topics the drag estimate reads."""


@dataclass(frozen=True)
class DragData:
    """The time series the drag estimate needs, on one uniform grid.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Time since the log start [s], uniform spacing.
    eta : ndarray, shape (n, 3)
        Roll, pitch, yaw [rad], ENU/FLU Z-Y-X.
    v : ndarray, shape (n, 3)
        Velocity over ground, ENU [m/s].
    specific_force : ndarray, shape (n, 3)
        Specific force ``R^T (a + g e_z)`` in body FLU axes [m/s^2] (an accelerometer's reading).
    thrust : ndarray, shape (n,)
        Collective thrust per unit mass [m/s^2].
    airborne : ndarray of bool, shape (n,)
        Whether the vehicle was in the air (and every series valid) at each sample.
    source : str
        File or folder the data came from.
    force_from, thrust_from : str
        Where the specific force and the thrust came from (for the report).
    """

    t: np.ndarray
    eta: np.ndarray
    v: np.ndarray
    specific_force: np.ndarray
    thrust: np.ndarray
    airborne: np.ndarray
    source: str
    force_from: str
    thrust_from: str

    @property
    def dt(self) -> float:
        """Grid spacing [s]."""
        return float(self.t[1] - self.t[0])

    @classmethod
    def from_velocity(
        cls,
        t: np.ndarray,
        eta: np.ndarray,
        v: np.ndarray,
        thrust: np.ndarray,
        airborne: np.ndarray,
        source: str,
        thrust_from: str,
    ) -> DragData:
        """Data of a log without accelerometer: the specific force from the differentiated velocity.

        Samples with a non-finite value count as not airborne (their neighbours' derivative
        too).

        Raises
        ------
        InputError
            ``t`` not uniform (the filter and the derivative assume one spacing).
        """
        t, eta, v = np.asarray(t, float), np.asarray(eta, float), np.asarray(v, float)
        thrust = np.asarray(thrust, float)
        steps = np.diff(t)
        if len(t) < 3 or not np.allclose(steps, steps[0], rtol=1e-3):
            raise InputError(f"{source}: the drag estimate needs a log on a uniform time grid")
        ok = np.isfinite(eta).all(axis=1) & np.isfinite(v).all(axis=1) & np.isfinite(thrust)
        ok &= np.asarray(airborne, bool)
        ok = ok & np.r_[True, ok[:-1]] & np.r_[ok[1:], True]  # the derivative needs both neighbours
        eta0, v0 = np.where(ok[:, None], eta, 0.0), np.where(ok[:, None], v, 0.0)
        accel = np.gradient(v0, float(steps[0]), axis=0)
        force = _to_body(eta0, accel + np.array([0.0, 0.0, GRAVITY]))
        return cls(
            t=t,
            eta=eta0,
            v=v0,
            specific_force=force,
            thrust=np.where(ok, thrust, 0.0),
            airborne=ok,
            source=source,
            force_from="differentiated velocity",
            thrust_from=thrust_from,
        )


@dataclass(frozen=True)
class DragOptions:
    """Settings of :func:`fit_drag` (units in the names).

    Attributes
    ----------
    fit_wind : bool
        Fit a steady horizontal wind together with ``c_d``; otherwise ``wind_mps`` is taken as known.
    wind_mps : tuple of float
        The known wind, ENU [m/s] (used when ``fit_wind`` is False).
    cutoff_hz : float
        Corner of the zero-phase low-pass applied to force and regressors [Hz].
    min_speed_std_mps : float
        Smallest horizontal air-relative speed variation that excites the drag [m/s]: the
        standard deviation of the horizontal velocity (a fitted steady wind does not change
        it), or with a known wind the rms of the horizontal air-relative speed.
    max_condition : float
        Largest condition number of the column-scaled regressor [-].
    max_rel_std : float
        Largest standard deviation of an accepted estimate relative to its value [-].
    takeoff_margin_s, landing_margin_s : float
        Cut from the airborne stretch after take-off and before landing [s].
    min_window_s : float
        Shortest airborne stretch used [s].
    hac_lag_s : float
        Lag window of the autocorrelation-robust (Newey-West) covariance [s].
    rate_hz : float
        Grid rate the ULog topics are resampled to [Hz].
    """

    fit_wind: bool = True
    wind_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cutoff_hz: float = 2.0
    min_speed_std_mps: float = 0.5
    max_condition: float = 30.0
    max_rel_std: float = 0.25
    takeoff_margin_s: float = 2.5
    landing_margin_s: float = 1.0
    min_window_s: float = 5.0
    hac_lag_s: float = 2.0
    rate_hz: float = 50.0


@dataclass(frozen=True)
class DragFit:
    """Result of :func:`fit_drag`.

    Attributes
    ----------
    accepted : bool
        Whether the estimate may go into a vehicle file.
    reason : str
        Why it was refused or not accepted ("" when accepted).
    drag_coefficient : float
        Estimated ``c_d`` [s/m]; NaN when refused before fitting.
    std : float
        Its standard deviation, robust to autocorrelated residuals [s/m].
    ci95 : (float, float)
        95 % confidence interval of ``c_d`` [s/m].
    wind_mps : ndarray, shape (3,)
        The fitted (or given) wind, ENU [m/s].
    wind_fitted : bool
    speed_std_mps : float
        The excitation figure compared with ``min_speed_std_mps`` [m/s].
    condition : float
        Condition number of the column-scaled regressor [-].
    rms_residual_mps2 : float
        Rms of the filtered body-plane force residual [m/s^2].
    window_s : (float, float)
        First and last sample used [s since the log start].
    samples : int
        Samples used (of every airborne stretch fitted).
    source, force_from, thrust_from : str
        Where the data came from.
    options : DragOptions or None
        The settings of the fit (None for an estimate refused before it, e.g. a log without the topics).
    """

    accepted: bool
    reason: str
    drag_coefficient: float = math.nan
    std: float = math.nan
    ci95: tuple[float, float] = (math.nan, math.nan)
    wind_mps: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    wind_fitted: bool = True
    speed_std_mps: float = math.nan
    condition: float = math.nan
    rms_residual_mps2: float = math.nan
    window_s: tuple[float, float] = (math.nan, math.nan)
    samples: int = 0
    source: str = ""
    force_from: str = ""
    thrust_from: str = ""
    options: DragOptions | None = None

    def summary(self) -> dict[str, Any]:
        """The JSON entry of the estimate (NaN as null)."""
        j = lambda x: jsonable(float(x), digits=6)  # noqa: E731
        return {
            "accepted": self.accepted,
            "reason": self.reason,
            "drag_coefficient": j(self.drag_coefficient),
            "std": j(self.std),
            "ci95": [j(self.ci95[0]), j(self.ci95[1])],
            "wind_mps": [j(w) for w in self.wind_mps],
            "wind_fitted": self.wind_fitted,
            "speed_std_mps": j(self.speed_std_mps),
            "condition": j(self.condition),
            "rms_residual_mps2": j(self.rms_residual_mps2),
            "window_s": [j(self.window_s[0]), j(self.window_s[1])],
            "samples": self.samples,
            "force_from": self.force_from,
            "thrust_from": self.thrust_from,
            "options": None if self.options is None else dataclasses.asdict(self.options),
        }

    def summary_line(self) -> str:
        """One line for the command's output."""
        if not math.isfinite(self.drag_coefficient):
            return f"  drag   not estimated: {self.reason}"
        lo, hi = self.ci95
        wind = "fitted" if self.wind_fitted else "given"
        line = (
            f"  drag   c_d {self.drag_coefficient:.4f} s/m  95 % [{lo:.4f}, {hi:.4f}]  wind ({wind}) "
            f"{self.wind_mps[0]:.2f}, {self.wind_mps[1]:.2f} m/s  speed std {self.speed_std_mps:.2f} m/s"
        )
        return line if self.accepted else f"{line}  [not used: {self.reason}]"


def _to_body(eta: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """``R(eta)^T vec`` row by row, shapes (n, 3) -> (n, 3)."""
    rot = np.moveaxis(rotation_matrix(eta.T), -1, 0)  # (n, 3, 3), body to ENU
    return np.einsum("nji,nj->ni", rot, vec)


def _lowpass(x: np.ndarray, dt: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase second-order Butterworth low-pass along the first axis."""
    b, a = scipy.signal.butter(2, min(cutoff_hz * 2.0 * dt, 0.99))
    return scipy.signal.filtfilt(b, a, x, axis=0, padlen=min(3 * max(len(a), len(b)), len(x) - 1))


def _stretches(data: DragData, window: tuple[float, float] | None, opt: DragOptions) -> list[tuple[int, int]]:
    """Index ranges ``[i, j)`` to fit: the airborne runs (in ``window``, or minus the margins)."""
    usable = data.airborne.copy()
    margin_a, margin_b = round(opt.takeoff_margin_s / data.dt), round(opt.landing_margin_s / data.dt)
    if window is not None:
        usable &= (data.t >= window[0]) & (data.t <= window[1])
        margin_a = margin_b = 0
    runs = [(i + margin_a, j - margin_b) for i, j in _runs(usable)]
    return [(i, j) for i, j in runs if (j - i) * data.dt >= opt.min_window_s]


def fit_drag(
    data: DragData, window: tuple[float, float] | None = None, options: DragOptions | None = None
) -> DragFit:
    """Fit the rotor-drag coefficient (and a steady wind) to the body-plane specific force.

    Parameters
    ----------
    data : DragData
    window : (start, end), optional
        Stretch to use [s since the log start]; default every airborne stretch of at least
        ``min_window_s`` once the take-off and landing margins are cut.
    options : DragOptions, optional

    Returns
    -------
    DragFit
        Refused (``accepted`` False, the reason given) when the log cannot excite the drag.
    """
    opt = options or DragOptions()
    meta = {
        "source": data.source,
        "force_from": data.force_from,
        "thrust_from": data.thrust_from,
        "options": opt,
    }
    given_wind = np.asarray(opt.wind_mps, float)
    stretches = _stretches(data, window, opt)
    if not stretches:
        reason = f"no airborne stretch of {opt.min_window_s:.0f} s" + (
            f" in the window {window[0]:g}:{window[1]:g} s"
            if window
            else " after the take-off/landing margins"
        )
        return DragFit(False, reason, wind_fitted=opt.fit_wind, **meta)
    rows = np.concatenate([np.arange(i, j) for i, j in stretches])
    v_h = data.v[rows, :2] - (0.0 if opt.fit_wind else given_wind[:2])
    if opt.fit_wind:
        speed = float(np.sqrt(np.sum(np.var(v_h, axis=0))))
        what = "horizontal air-relative speed std"
    else:
        speed = float(np.sqrt(np.mean(np.sum(v_h**2, axis=1))))
        what = "horizontal air-relative speed rms"
    span = (float(data.t[rows[0]]), float(data.t[rows[-1]]))
    common = {
        "wind_fitted": opt.fit_wind,
        "speed_std_mps": speed,
        "window_s": span,
        "samples": len(rows),
        **meta,
    }
    if speed < opt.min_speed_std_mps:
        return DragFit(
            False,
            f"the log cannot excite the drag: {what} {speed:.2f} m/s < {opt.min_speed_std_mps:.2f} m/s",
            **common,
        )
    parts = [_regression(data, i, j, opt) for i, j in stretches]
    X = np.concatenate([p[0] for p in parts])  # (n, 2, k)
    y = np.concatenate([p[1] for p in parts])  # (n, 2)
    A, rhs = X.reshape(-1, X.shape[-1]), y.reshape(-1)
    scale = np.linalg.norm(A, axis=0)
    condition = float(np.linalg.cond(A / np.where(scale > 0, scale, 1.0)))
    common["condition"] = condition
    if not math.isfinite(condition) or condition > opt.max_condition:
        return DragFit(
            False,
            f"the log cannot excite the drag: regressor ill-conditioned (condition {condition:.0f} > "
            f"{opt.max_condition:.0f}); fly in several directions and at several speeds",
            **common,
        )
    theta, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    std_all = _hac_std([(Xp, yp - Xp @ theta) for Xp, yp in parts], round(opt.hac_lag_s / data.dt))
    resid = y - X @ theta
    cd, std = float(theta[0]), float(std_all[0])
    wind = np.r_[theta[1:] / cd, 0.0] if opt.fit_wind and cd != 0 else given_wind.copy()
    reason = ""
    if cd <= 0:
        reason = f"estimate {cd:.4f} s/m is not positive: the model does not explain the log"
    elif std > opt.max_rel_std * cd:
        reason = f"estimate too uncertain: std {std:.4f} s/m > {opt.max_rel_std:.0%} of {cd:.4f} s/m"
    return DragFit(
        accepted=not reason,
        reason=reason,
        drag_coefficient=cd,
        std=std,
        ci95=(cd - 1.96 * std, cd + 1.96 * std),
        wind_mps=wind,
        rms_residual_mps2=float(np.sqrt(np.mean(resid**2))),
        **common,
    )


def _regression(data: DragData, i: int, j: int, opt: DragOptions) -> tuple[np.ndarray, np.ndarray]:
    """Filtered regressors ``(n, 2, k)`` and body-plane force ``(n, 2)`` of one stretch ``[i, j)``.

    Columns: ``c_d`` (``-T v_air`` in body axes), then with a fitted wind ``c_d w_x`` and
    ``c_d w_y`` (``T R^T e_x``, ``T R^T e_y``).
    """
    eta, thrust = data.eta[i:j], data.thrust[i:j, None]
    air = data.v[i:j] - (0.0 if opt.fit_wind else np.asarray(opt.wind_mps, float))
    cols = [-thrust * _to_body(eta, air)[:, :2]]
    if opt.fit_wind:
        cols += [thrust * _to_body(eta, np.broadcast_to(e, eta.shape))[:, :2] for e in np.eye(3)[:2]]
    X = _lowpass(np.stack(cols, axis=-1), data.dt, opt.cutoff_hz)
    return X, _lowpass(data.specific_force[i:j, :2], data.dt, opt.cutoff_hz)


def _hac_std(parts: list[tuple[np.ndarray, np.ndarray]], lags: int) -> np.ndarray:
    """Newey-West standard deviations of least-squares parameters, residuals autocorrelated.

    The filtered residuals are correlated over many samples, which makes the textbook
    ``s^2 (X^T X)^-1`` far too optimistic; the sandwich ``B^-1 S B^-1`` with the scores'
    autocovariances up to ``lags`` samples (Bartlett weights) is not. Stretches are
    independent of each other.

    Parameters
    ----------
    parts : list of (X, residual)
        Per stretch: regressors, shape (n, 2, k), and residuals, shape (n, 2).
    lags : int
    """
    k = parts[0][0].shape[-1]
    bread, meat = np.zeros((k, k)), np.zeros((k, k))
    for X, resid in parts:
        g = np.einsum("nak,na->nk", X, resid)  # per-sample scores
        bread += np.einsum("nak,naq->kq", X, X)
        meat += g.T @ g
        for lag in range(1, min(lags, len(g) - 1) + 1):
            gamma = g[lag:].T @ g[:-lag]
            meat += (1.0 - lag / (lags + 1)) * (gamma + gamma.T)
    inv = np.linalg.pinv(bread)
    return np.sqrt(np.clip(np.diag(inv @ meat @ inv), 0.0, None))


def _bin_average(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Mean of ``values`` over ``[t_k - dt/2, t_k + dt/2]`` (an anti-alias filter for resampling)."""
    dt = float(t[1] - t[0])
    steps = np.diff(t_src)[:, None]
    integral = np.vstack(
        [np.zeros((1, values.shape[1])), np.cumsum(0.5 * (values[1:] + values[:-1]) * steps, 0)]
    )
    edges = np.concatenate([t - 0.5 * dt, [t[-1] + 0.5 * dt]])
    at = np.column_stack([np.interp(edges, t_src, integral[:, k]) for k in range(values.shape[1])])
    return np.diff(at, axis=0) / dt


def read_drag_ulog(path: str | Path, options: DragOptions | None = None) -> DragData:
    """Read the drag estimate's data from a PX4 ULog.

    Attitude from ``vehicle_attitude.q``, velocity from ``vehicle_local_position``
    (``vx, vy, vz``, NED), the specific force from ``vehicle_acceleration.xyz`` (bias
    corrected, FRD) or else ``sensor_combined.accelerometer_m_s2``, bin-averaged onto a
    uniform grid at ``options.rate_hz``. The thrust per unit mass is the body-z specific
    force: the model's drag has no body-z component, so the accelerometer's z axis
    measures the collective thrust directly (no hover-thrust scaling of the normalized
    thrust setpoint is needed). Airborne from ``vehicle_land_detected`` (all of the log
    without it).

    Raises
    ------
    InputError
        Unreadable file or a needed topic missing.
    """
    from pyulog import ULog

    opt = options or DragOptions()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: log file not found")
    try:
        with contextlib.redirect_stdout(sys.stderr):
            ulog = ULog(str(path), list(DRAG_ULOG_TOPICS))
    except Exception as exc:  # pyulog raises bare Exceptions on corrupt files
        raise InputError(f"{path}: not a readable ULog file ({exc.__class__.__name__}: {exc})") from None

    def series(topic: str, fields: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
        d = _topic(ulog, topic)
        if d is None or not all(f in d.data for f in fields):
            return None
        vals = np.column_stack([d.data[f] for f in fields]).astype(float)
        ok = np.isfinite(vals).all(axis=1)
        t_s, v_s = _sorted_unique(_times(ulog, d)[ok], vals[ok])
        return (t_s, v_s) if len(t_s) >= 10 else None

    att = series("vehicle_attitude", [f"q[{i}]" for i in range(4)])
    vel = series("vehicle_local_position", ["vx", "vy", "vz"])
    acc = series("vehicle_acceleration", [f"xyz[{i}]" for i in range(3)])
    force_from = "vehicle_acceleration"
    if acc is None:
        acc = series("sensor_combined", [f"accelerometer_m_s2[{i}]" for i in range(3)])
        force_from = "sensor_combined"
    missing = [
        n
        for n, found in (
            ("vehicle_attitude", att),
            ("vehicle_local_position", vel),
            ("accelerometer topic (vehicle_acceleration or sensor_combined)", acc),
        )
        if found is None
    ]
    if missing:
        raise InputError(f"{path}: log has no {' and no '.join(missing)}; cannot estimate the drag")
    assert att is not None and vel is not None and acc is not None
    lo = max(att[0][0], vel[0][0], acc[0][0])
    hi = min(att[0][-1], vel[0][-1], acc[0][-1])
    dt = 1.0 / opt.rate_hz
    if hi - lo < 10 * dt:
        raise InputError(f"{path}: attitude, velocity and acceleration overlap for {max(hi - lo, 0):.1f} s")
    t = lo + dt * np.arange(math.floor((hi - lo) / dt + 1e-9) + 1)
    t = t[(t - 0.5 * dt >= acc[0][0]) & (t + 0.5 * dt <= acc[0][-1])]
    eta_ned = _quat_to_euler_ned(att[1])
    eta_ned[:, 2] = np.unwrap(eta_ned[:, 2])
    eta = _ned_to_enu_euler(np.column_stack([np.interp(t, att[0], eta_ned[:, k]) for k in range(3)]))
    v_ned = np.column_stack([np.interp(t, vel[0], vel[1][:, k]) for k in range(3)])
    v = np.column_stack([v_ned[:, 1], v_ned[:, 0], -v_ned[:, 2]])
    f_frd = _bin_average(acc[0], acc[1], t)
    force = np.column_stack([f_frd[:, 0], -f_frd[:, 1], -f_frd[:, 2]])
    land = _topic(ulog, "vehicle_land_detected")
    if land is not None and "landed" in land.data:
        t_land, landed = _sorted_unique(_times(ulog, land), land.data["landed"].astype(bool))
        airborne = ~_hold(t_land, landed, t) & (t >= t_land[0])
    else:
        airborne = np.ones(len(t), dtype=bool)
    return DragData(
        t=t,
        eta=eta,
        v=v,
        specific_force=force,
        thrust=force[:, 2].copy(),
        airborne=airborne,
        source=str(path),
        force_from=force_from,
        thrust_from="body-z specific force",
    )
