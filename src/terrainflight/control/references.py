"""Reference trajectories and the adapters that turn flat outputs into NMPC references.

The NMPC tracks anything with ``sample(t) -> (x, u)`` (planner state
:data:`~terrainflight.vehicles.dynamics.PLANNER_STATE` and input
:data:`~terrainflight.vehicles.dynamics.PLANNER_INPUT`), ``sample_many`` and
``duration`` (the :class:`~terrainflight.control.nmpc.Reference` protocol), as a
:class:`~terrainflight.planning.plan.Plan` does. This module builds such references
from what a user usually has -- position, velocity, acceleration and heading over time:

* :func:`flat_attitude` and :func:`flat_reference` -- the differential-flatness map of
  a multirotor (thrust and attitude from the acceleration, Euler rates from the jerk);
* :class:`SampledReference` -- sampled ``(t, p, v, a, yaw)`` arrays, interpolated;
* :class:`CallableReference` -- a function of time (finite or infinite duration);
* :func:`load_reference_csv` -- a CSV with ``t,x,y,z`` and optional velocity,
  acceleration and yaw columns (``trajectory.csv`` of a plan is one);
* :func:`as_reference` -- any of these, a ``Plan``, or a path, as a reference;
* :class:`PolynomialReference` -- the sharp-cornered test path of the paper's Sec. 5.3.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from terrainflight.errors import InputError
from terrainflight.vehicles.dynamics import PLANNER_INPUT, PLANNER_STATE
from terrainflight.vehicles.params import GRAVITY

# 7th-order rest-to-rest blend s(tau), tau in [0, 1]: s, s', s'', s''' vanish at both ends
_BLEND = np.array([0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0])

_G_E_Z = np.array([0.0, 0.0, GRAVITY])


def _blend(tau: np.ndarray, order: int) -> np.ndarray:
    coeffs = np.polynomial.polynomial.polyder(_BLEND, order) if order else _BLEND
    return np.polynomial.polynomial.polyval(tau, coeffs)


# --------------------------------------------------------------------------- #
# Differential flatness
# --------------------------------------------------------------------------- #
def _rows3(a: Any, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (3,) or (m, 3), got {np.shape(a)}")
    return arr


def flat_attitude(
    acceleration: Any,
    yaw: Any,
    jerk: Any | None = None,
    yaw_rate: Any | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Thrust, attitude and Euler rates that realize an acceleration (differential flatness).

    A multirotor without drag accelerates by ``a = T z_b - g e_z``: the mass-normalized
    thrust vector is ``a + g e_z``, its norm is the thrust and its direction the body z
    axis. With the heading ``yaw`` this fixes Z-Y-X Euler angles (ENU/FLU): pitch tilts
    the thrust forward in the heading frame, roll sideways. The Euler rates follow
    analytically from the jerk and the yaw rate.

    Parameters
    ----------
    acceleration : array-like, shape (3,) or (m, 3)
        Acceleration, ENU [m/s^2].
    yaw : float or array-like, shape (m,)
        Heading [rad].
    jerk : array-like, shape (3,) or (m, 3), optional
        Time derivative of the acceleration [m/s^3]; zero if omitted.
    yaw_rate : float or array-like, shape (m,), optional
        Heading rate [rad/s]; zero if omitted.

    Returns
    -------
    thrust : numpy.ndarray, shape (m,)
        Mass-normalized collective thrust [m/s^2].
    eta : numpy.ndarray, shape (m, 3)
        Roll, pitch, yaw [rad].
    eta_rate : numpy.ndarray, shape (m, 3)
        Their time derivatives [rad/s].
    """
    a = _rows3(acceleration, "acceleration")
    m = a.shape[0]
    yaw = np.broadcast_to(np.asarray(yaw, dtype=float), (m,))
    j = np.zeros((m, 3)) if jerk is None else np.broadcast_to(_rows3(jerk, "jerk"), (m, 3))
    r = np.zeros(m) if yaw_rate is None else np.broadcast_to(np.asarray(yaw_rate, float), (m,))
    f = a + _G_E_Z
    cy, sy = np.cos(yaw), np.sin(yaw)
    # thrust vector in the heading frame, and its derivative (the frame turns with yaw)
    fx = cy * f[:, 0] + sy * f[:, 1]
    fy = -sy * f[:, 0] + cy * f[:, 1]
    fz = f[:, 2]
    dfx = cy * j[:, 0] + sy * j[:, 1] + r * fy
    dfy = -sy * j[:, 0] + cy * j[:, 1] - r * fx
    dfz = j[:, 2]
    h2 = np.maximum(fx * fx + fz * fz, 1e-300)
    h = np.sqrt(h2)
    pitch = np.arctan2(fx, fz)
    roll = np.arctan2(-fy, h)
    dpitch = (fz * dfx - fx * dfz) / h2
    dh = (fx * dfx + fz * dfz) / h
    droll = (fy * dh - h * dfy) / np.maximum(fy * fy + h2, 1e-300)
    thrust = np.sqrt(fx * fx + fy * fy + fz * fz)
    eta = np.column_stack([roll, pitch, yaw])
    eta_rate = np.column_stack([droll, dpitch, r])
    return thrust, eta, eta_rate


def flat_reference(
    position: Any,
    velocity: Any,
    acceleration: Any,
    yaw: Any,
    jerk: Any | None = None,
    yaw_rate: Any | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Planner states and inputs (the NMPC's reference rows) of flat outputs.

    Parameters
    ----------
    position, velocity, acceleration : array-like, shape (3,) or (m, 3)
        ENU [m], [m/s], [m/s^2].
    yaw : float or array-like, shape (m,)
        Heading [rad].
    jerk, yaw_rate : optional
        See :func:`flat_attitude`.

    Returns
    -------
    x : numpy.ndarray, shape (m, 15)
        :data:`PLANNER_STATE`: p, v, eta, Euler rates, and the velocity integrator = v.
    u : numpy.ndarray, shape (m, 7)
        :data:`PLANNER_INPUT`: thrust [m/s^2], attitude command = eta, acceleration.
    """
    a = _rows3(acceleration, "acceleration")
    m = a.shape[0]
    p = np.broadcast_to(_rows3(position, "position"), (m, 3))
    v = np.broadcast_to(_rows3(velocity, "velocity"), (m, 3))
    thrust, eta, eta_rate = flat_attitude(a, yaw, jerk, yaw_rate)
    x = np.zeros((m, PLANNER_STATE.size))
    x[:, PLANNER_STATE.sl("p")] = p
    x[:, PLANNER_STATE.sl("v")] = v
    x[:, PLANNER_STATE.sl("eta")] = eta
    x[:, PLANNER_STATE.sl("w")] = eta_rate
    x[:, PLANNER_STATE.sl("v_int")] = v
    u = np.zeros((m, PLANNER_INPUT.size))
    u[:, PLANNER_INPUT.sl("thrust")] = thrust[:, None]
    u[:, PLANNER_INPUT.sl("eta_cmd")] = eta
    u[:, PLANNER_INPUT.sl("a")] = a
    return x, u


# --------------------------------------------------------------------------- #
# Adapters
# --------------------------------------------------------------------------- #
class SampledReference:
    """A reference from sampled flat outputs ``(t, p, v, a, yaw)``.

    Between samples the position follows a cubic Hermite curve through the samples
    with their velocities (so position and velocity agree); velocity, acceleration
    and yaw are interpolated linearly, jerk and yaw rate come from differences of the
    samples. Outside the samples the reference is held. Reference time 0 is the first
    sample.

    Parameters
    ----------
    t : array-like, shape (m,)
        Strictly increasing times [s], m >= 2.
    position : array-like, shape (m, 3)
        ENU [m].
    velocity, acceleration : array-like, shape (m, 3), optional
        ENU [m/s], [m/s^2]; differentiated from the position (and velocity) if omitted.
    yaw : float or array-like, shape (m,)
        Heading [rad] (unwrapped here, so a heading across +-pi interpolates the short way).
    """

    def __init__(
        self,
        t: Any,
        position: Any,
        velocity: Any | None = None,
        acceleration: Any | None = None,
        yaw: Any = 0.0,
    ) -> None:
        t = np.asarray(t, dtype=float).ravel()
        if t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValueError("t must hold at least two finite, strictly increasing times")
        m = t.size
        p = _rows3(position, "position")
        if p.shape[0] != m:
            raise ValueError(f"position has {p.shape[0]} rows for {m} times")
        v = np.gradient(p, t, axis=0) if velocity is None else _rows3(velocity, "velocity")
        a = np.gradient(v, t, axis=0) if acceleration is None else _rows3(acceleration, "acceleration")
        psi = np.unwrap(np.broadcast_to(np.asarray(yaw, dtype=float), (m,)).copy())
        for name, arr in (("velocity", v), ("acceleration", a)):
            if arr.shape[0] != m:
                raise ValueError(f"{name} has {arr.shape[0]} rows for {m} times")
        if not all(np.all(np.isfinite(x)) for x in (p, v, a, psi)):
            raise ValueError("reference samples must be finite")
        self.t = t - t[0]
        self.p, self.v, self.a, self.yaw = p, v, a, psi
        self.jerk = np.gradient(a, self.t, axis=0)
        self.yaw_rate = np.gradient(psi, self.t)

    @property
    def duration(self) -> float:
        """Time of the last sample [s]."""
        return float(self.t[-1])

    def sample_many(self, t: Any) -> tuple[np.ndarray, np.ndarray]:
        """Planner states (m, 15) and inputs (m, 7) at times ``t`` (m,) [s] (clamped)."""
        tq = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        k = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, self.t.size - 2)
        h = self.t[k + 1] - self.t[k]
        s = (tq - self.t[k]) / h
        s1 = s[:, None]

        def lerp(arr: np.ndarray) -> np.ndarray:
            w = s1 if arr.ndim == 2 else s
            return (1 - w) * arr[k] + w * arr[k + 1]

        h1, s2, s3 = h[:, None], s1 * s1, s1 * s1 * s1
        p = (
            (2 * s3 - 3 * s2 + 1) * self.p[k]
            + (s3 - 2 * s2 + s1) * h1 * self.v[k]
            + (-2 * s3 + 3 * s2) * self.p[k + 1]
            + (s3 - s2) * h1 * self.v[k + 1]
        )
        return flat_reference(
            p, lerp(self.v), lerp(self.a), lerp(self.yaw), lerp(self.jerk), lerp(self.yaw_rate)
        )

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Planner state (15,) and input (7,) at time ``t`` [s]."""
        x, u = self.sample_many(np.array([t]))
        return x[0], u[0]


FlatOutputs = Callable[[float], Sequence[Any]]
"""``f(t) -> (p, v, a, yaw)`` or ``(p, v, a, yaw, jerk, yaw_rate)``: ENU [m], [m/s],
[m/s^2], heading [rad], [m/s^3], [rad/s]."""


class CallableReference:
    """A reference from a function of time ``fn(t) -> (p, v, a, yaw)``.

    Jerk and yaw rate come from central differences of ``fn`` (step ``h_s``) unless
    it returns them as fifth and sixth entries. ``duration`` may be ``math.inf``:
    the NMPC samples any reference block by block on its control grid
    (:meth:`~terrainflight.control.nmpc.NMPC.set_reference`), so an endless one
    costs a control step no more than a finite one.

    Parameters
    ----------
    fn : callable
        ``fn(t)`` for a scalar time [s]; see :data:`FlatOutputs`.
    duration : float
        Length [s]; after it the reference is held (``math.inf``: it never ends).
    h_s : float
        Step of the central differences [s].
    """

    def __init__(self, fn: FlatOutputs, duration: float = math.inf, h_s: float = 1e-3) -> None:
        if not duration > 0:
            raise ValueError("duration must be positive (math.inf for a reference that never ends)")
        self.fn = fn
        self._duration = float(duration)
        self.h_s = float(h_s)

    @property
    def duration(self) -> float:
        """Length of the reference [s] (may be infinite)."""
        return self._duration

    def _eval(self, t: float) -> tuple[np.ndarray, ...]:
        out = self.fn(float(t))
        if len(out) not in (4, 6):
            raise ValueError("a reference function returns (p, v, a, yaw) or (p, v, a, yaw, jerk, yaw_rate)")
        return tuple(np.asarray(o, dtype=float) for o in out)

    def sample_many(self, t: Any) -> tuple[np.ndarray, np.ndarray]:
        """Planner states (m, 15) and inputs (m, 7) at times ``t`` (m,) [s] (clamped)."""
        tq = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self._duration)
        m = tq.size
        p, v, a = np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3))
        yaw, jerk, rate = np.empty(m), np.empty((m, 3)), np.empty(m)
        h = self.h_s
        for i, ti in enumerate(tq):
            out = self._eval(ti)
            p[i], v[i], a[i], yaw[i] = out[0], out[1], out[2], out[3]
            if len(out) == 6:
                jerk[i], rate[i] = out[4], out[5]
                continue
            lo, hi = max(ti - h, 0.0), min(ti + h, self._duration)
            o_lo, o_hi = self._eval(lo), self._eval(hi)
            jerk[i] = (o_hi[2] - o_lo[2]) / (hi - lo)
            rate[i] = ((float(o_hi[3]) - float(o_lo[3]) + math.pi) % (2 * math.pi) - math.pi) / (hi - lo)
        return flat_reference(p, v, a, yaw, jerk, rate)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Planner state (15,) and input (7,) at time ``t`` [s]."""
        x, u = self.sample_many(np.array([t]))
        return x[0], u[0]


def load_reference_csv(path: str | Path) -> SampledReference:
    """A :class:`SampledReference` from a CSV file with a header row.

    Columns: ``t,x,y,z`` (required; [s], ENU [m]); optional ``vx,vy,vz`` [m/s] and
    ``ax,ay,az`` [m/s^2] (each group all or none; differentiated if absent) and ``yaw``
    [rad] (0 if absent). Other columns are ignored, so a plan's ``trajectory.csv``
    loads as it is.

    Raises
    ------
    InputError
        Missing file, missing column or a bad value, naming the file.
    """
    import csv

    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = [r for r in csv.reader(fh) if r]
    except FileNotFoundError:
        raise InputError(f"{path}: reference file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the reference file: {exc}") from None
    if len(rows) < 3:
        raise InputError(f"{path}: a reference CSV needs a header row and at least two samples")
    header = [h.strip() for h in rows[0]]
    col = {name: i for i, name in enumerate(header)}
    missing = [c for c in ("t", "x", "y", "z") if c not in col]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)} (need t,x,y,z)")
    try:
        data = np.array([[float(r[i]) for i in range(len(header))] for r in rows[1:]], dtype=float)
    except (ValueError, IndexError):
        raise InputError(f"{path}: every row needs a number in each of its {len(header)} columns") from None

    def group(names: tuple[str, str, str]) -> np.ndarray | None:
        have = [n in col for n in names]
        if not any(have):
            return None
        if not all(have):
            raise InputError(f"{path}: give all of the columns {','.join(names)} or none")
        return data[:, [col[n] for n in names]]

    try:
        return SampledReference(
            data[:, col["t"]],
            data[:, [col["x"], col["y"], col["z"]]],
            group(("vx", "vy", "vz")),
            group(("ax", "ay", "az")),
            data[:, col["yaw"]] if "yaw" in col else 0.0,
        )
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None


def as_reference(obj: Any) -> Any:
    """Anything a user has as a reference the NMPC can track.

    Parameters
    ----------
    obj
        A :class:`~terrainflight.control.nmpc.Reference` (a ``Plan``, one of this
        module's classes, a ``HoverReference``) is returned as it is; a path (``str``
        or ``Path``) is read by :func:`load_reference_csv`; a callable becomes an
        endless :class:`CallableReference`; a tuple ``(t, p[, v[, a[, yaw]]])`` a
        :class:`SampledReference`.

    Raises
    ------
    TypeError
        ``obj`` is none of these.
    """
    if hasattr(obj, "sample") and hasattr(obj, "duration"):
        return obj
    if isinstance(obj, (str, Path)):
        return load_reference_csv(obj)
    if callable(obj):
        return CallableReference(obj)
    if isinstance(obj, tuple) and 2 <= len(obj) <= 5:
        return SampledReference(*obj)
    raise TypeError(f"cannot make a reference of a {type(obj).__name__}")


# --------------------------------------------------------------------------- #
# The paper's test path
# --------------------------------------------------------------------------- #
class PolynomialReference:
    """Rest-to-rest polynomial legs through corner points (a path with sharp corners).

    Parameters
    ----------
    corners : array-like, shape (m, 3)
        Corner points, ENU [m]; the vehicle stops at each.
    speed_mps : float
        Peak speed on the longest leg [m/s]; every leg gets the duration
        that gives it this peak speed (at least ``min_leg_s``).
    yaw : float
        Constant heading [rad].
    min_leg_s : float
        Shortest leg duration [s].
    """

    def __init__(
        self,
        corners: Sequence[Sequence[float]] | np.ndarray,
        speed_mps: float = 2.0,
        yaw: float = 0.0,
        min_leg_s: float = 2.0,
    ) -> None:
        pts = np.asarray(corners, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
            raise ValueError("corners must have shape (m >= 2, 3)")
        if speed_mps <= 0:
            raise ValueError("speed_mps must be positive")
        self.corners = pts
        self.yaw = float(yaw)
        lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        peak = float(np.max(_blend(np.array([0.5]), 1)))  # peak of s' on [0, 1]
        self.leg_s = np.maximum(lengths * peak / speed_mps, min_leg_s)
        self.t_corner = np.concatenate([[0.0], np.cumsum(self.leg_s)])

    @property
    def duration(self) -> float:
        """Total time [s]."""
        return float(self.t_corner[-1])

    def derivatives(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """Position, velocity, acceleration and jerk at times ``t`` (m,), each (m, 3)."""
        tc = np.clip(np.atleast_1d(np.asarray(t, float)), 0.0, self.duration)
        k = np.clip(np.searchsorted(self.t_corner, tc, side="right") - 1, 0, self.leg_s.size - 1)
        T = self.leg_s[k]
        tau = (tc - self.t_corner[k]) / T
        d = self.corners[k + 1] - self.corners[k]
        out = []
        for order in range(4):
            out.append(self.corners[k] * (order == 0) + d * (_blend(tau, order) / T**order)[:, None])
        return tuple(out)

    def sample_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Planner states (m, 15) and inputs (m, 7) at times ``t`` (m,) [s].

        Thrust and attitude follow from flatness (:func:`flat_reference`; no drag, as
        in the planner model), the Euler rates from the polynomial's own jerk.
        """
        p, v, a, j = self.derivatives(t)
        return flat_reference(p, v, a, self.yaw, j)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Planner state (15,) and input (7,) at time ``t`` [s] (clamped)."""
        x, u = self.sample_many(np.array([t]))
        return x[0], u[0]

    @classmethod
    def paper_test(
        cls, height_m: float = 3.0, size_m: float = 8.0, speed_mps: float = 2.0
    ) -> PolynomialReference:
        """A closed path with sharp corners at ``height_m`` [m] (Sec. 5.3, Fig. 8 style).

        A square of side ``size_m`` with a diagonal and a climb on one leg, so
        the corners turn by 90 and 135 degrees and one leg changes height.
        """
        s, z = size_m, height_m
        corners = [
            (0.0, 0.0, z),
            (s, 0.0, z),
            (s, s, z + 1.0),
            (0.0, s, z + 1.0),
            (s / 2, s / 2, z),
            (0.0, 0.0, z),
        ]
        return cls(corners, speed_mps=speed_mps)
