"""A PX4-like autopilot for the simulated multirotor (any airframe of :mod:`~terrainflight.vehicles.airframes`).

The cascade follows PX4's multicopter controllers:

* **position / velocity loop** (``mc_pos_control``): P on position to a
  limited velocity setpoint, PI on velocity to an acceleration, then a thrust
  vector with a hover feed-forward and a tilt limit, turned into an attitude
  quaternion and a collective thrust. Used by take-off, position hold and land.
* **attitude loop** (``mc_att_control``): P on the quaternion error with
  roll/pitch (the thrust direction) prioritised over yaw, to a limited body-rate
  setpoint.
* **rate loop** (``mc_rate_control``): PID on body rates (derivative on the
  measurement, low-passed), integrator with anti-windup driven by the mixer's
  saturation flags; torque ``J alpha + w x J w``.
* **mixer** (:class:`Mixer`): the allocation of :func:`vehicle.allocation_matrix`
  with sequential desaturation: roll/pitch first (shrunk only if they alone do
  not fit), then the collective thrust is shifted to make room for them, then
  yaw gets what is left.

Modes (:class:`Mode`): ``idle`` (disarmed on the ground), ``takeoff``
(vertical climb to a height, then ``hold``), ``offboard`` (collective thrust +
attitude setpoints from an external controller; setpoints older than
``offboard_timeout_s`` switch to ``hold``), ``hold``, ``land`` (descend,
detect touchdown, disarm to ``landed``).

The attitude loop gains make the closed loop roughly first-order with the
time constants of Table 2 of the paper (about 0.14-0.17 s roll/pitch, 0.3 s
yaw); :func:`terrainflight.sim.experiments.attitude_step_response` measures it.

Frames: ENU inertial, FLU body, quaternions ``(w, x, y, z)`` body to ENU.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from terrainflight._util.rotations import as_floats, euler_to_quat, quat_to_euler
from terrainflight.vehicles.airframes import allocation_matrix
from terrainflight.vehicles.params import GRAVITY, VehicleParams

Vec3 = tuple[float, float, float]


class Mode(StrEnum):
    """Flight mode of the autopilot."""

    IDLE = "idle"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    OFFBOARD = "offboard"
    LAND = "land"
    LANDED = "landed"


# --------------------------------------------------------------------------- #
# Data passed in and out
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class StateEstimate:
    """The vehicle state as the controllers see it (noisy, biased, delayed).

    Parameters
    ----------
    t : float
        Time the estimate was produced [s].
    p : numpy.ndarray, shape (3,)
        Position, ENU [m].
    v : numpy.ndarray, shape (3,)
        Velocity, ENU [m/s].
    q : numpy.ndarray, shape (4,)
        Attitude quaternion ``(w, x, y, z)``, body FLU to ENU.
    w_b : numpy.ndarray, shape (3,)
        Body angular rates [rad/s].
    """

    t: float
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    w_b: np.ndarray
    _eta: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def eta(self) -> np.ndarray:
        """Z-Y-X Euler angles ``(roll, pitch, yaw)`` [rad], shape (3,) (a fresh array each call)."""
        eta = self._eta
        if eta is None:  # made once: the log, the autopilot and the controller ask for the same angles
            eta = quat_to_euler(self.q)
            object.__setattr__(self, "_eta", eta)
        return eta.copy()


@dataclass(frozen=True)
class OffboardSetpoint:
    """One setpoint of an external (offboard) controller.

    Give the collective thrust either as ``thrust_mps2`` (thrust / mass, as the
    MPC model uses it) or as PX4's normalized ``thrust_normalized`` (0..1,
    mapped with :attr:`Autopilot.hover_thrust`). The attitude is Z-Y-X
    Euler angles.

    The remaining fields are optional diagnostics that the flight log records.

    Parameters
    ----------
    roll, pitch, yaw : float
        Attitude setpoint [rad].
    thrust_mps2 : float or None
        Collective thrust per unit mass [m/s^2].
    thrust_normalized : float or None
        Collective thrust 0..1 [-].
    reference : array-like, shape (3,), optional
        Position reference being tracked, ENU [m] (log columns ``x_ref..``).
    force_estimate : array-like, shape (3,), optional
        Estimated external force, ENU [N] (log columns ``fx_est..``).
    solve_time_s : float, optional
        Time the controller needed for this setpoint [s].
    ok : bool
        False when the controller failed and sent a fallback setpoint.
    extra : mapping of str to float
        Further values to log, one column each.
    """

    roll: float
    pitch: float
    yaw: float
    thrust_mps2: float | None = None
    thrust_normalized: float | None = None
    reference: np.ndarray | None = None
    force_estimate: np.ndarray | None = None
    solve_time_s: float | None = None
    ok: bool = True
    extra: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (self.thrust_mps2 is None) == (self.thrust_normalized is None):
            raise ValueError("give exactly one of thrust_mps2 or thrust_normalized")


# --------------------------------------------------------------------------- #
# Gains
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class AutopilotGains:
    """Gains and limits of the cascade (tuned for the ``friends-hexacopter`` preset).

    Angular gains are per axis (roll, pitch, yaw); rate gains are angular
    acceleration per rate error, so they scale with the inertia.
    """

    att_p: Vec3 = (7.0, 6.3, 3.4)
    """attitude P [1/s] (MC_ROLL_P, MC_PITCH_P, MC_YAW_P)."""
    yaw_weight: float = 0.4
    """priority of yaw against roll/pitch in the attitude error, 0..1 (MC_YAW_WEIGHT)."""
    rate_p: Vec3 = (30.0, 30.0, 10.0)
    """rate P [1/s]."""
    rate_i: Vec3 = (5.0, 5.0, 5.0)
    """rate I [1/s^2]."""
    rate_d: Vec3 = (0.4, 0.4, 0.0)
    """rate D [-] (on the measured rate)."""
    rate_i_limit: Vec3 = (10.0, 10.0, 5.0)
    """integrator limit [rad/s^2]."""
    rate_d_cutoff_hz: float = 30.0
    """low-pass cut-off of the derivative term [Hz]."""
    rate_max: Vec3 = (math.radians(220.0), math.radians(220.0), math.radians(200.0))
    """body-rate setpoint limit [rad/s]."""
    pos_p: Vec3 = (0.95, 0.95, 1.0)
    """position P [1/s] (MPC_XY_P, MPC_Z_P)."""
    vel_p: Vec3 = (2.4, 2.4, 4.0)
    """velocity P [1/s]."""
    vel_i: Vec3 = (0.8, 0.8, 2.0)
    """velocity I [1/s^2]."""
    vel_i_limit: float = 4.0
    """velocity integrator limit [m/s^2]."""
    vel_max_xy: float = 2.0
    """horizontal speed limit of the position loop [m/s]."""
    vel_max_up: float = 1.5
    """climb rate limit [m/s]."""
    vel_max_down: float = 1.0
    """descent rate limit [m/s]."""
    tilt_max_deg: float = 30.0
    """tilt limit of the position loop [deg]."""
    thrust_min_mps2: float = 2.0
    """smallest collective thrust in the air [m/s^2]."""
    thrust_max_frac: float = 0.9
    """largest collective thrust of the position loop as a fraction of the maximum [-]."""
    hover_thrust: float | None = None
    """normalized thrust (0..1) that hovers, for ``thrust_normalized`` setpoints [-]; default the
    airframe's (:attr:`~terrainflight.vehicles.params.VehicleParams.hover_thrust_fraction`)."""
    takeoff_speed: float = 1.0
    """climb speed of the take-off [m/s]."""
    takeoff_tolerance_m: float = 0.05
    """take-off is done within this height of the target [m]."""
    land_speed: float = 0.7
    """descent speed of the landing [m/s]."""
    land_slow_speed: float = 0.3
    """descent speed close to the ground [m/s]."""
    land_slow_height_m: float = 1.5
    """below this height above ground the landing slows down [m]."""
    land_approach_radius_m: float = 0.3
    """a landing at a given point descends once within this horizontal distance of it [m]."""
    touchdown_speed: float = 0.15
    """vertical speed below which the vehicle may have landed [m/s]."""
    touchdown_time_s: float = 0.5
    """time the touchdown conditions must hold [s]."""
    offboard_timeout_s: float = 0.5
    """offboard setpoints older than this switch to position hold [s]."""
    idle_speed_frac: float = 0.1
    """rotor speed when armed as a fraction of the maximum [-]."""


# --------------------------------------------------------------------------- #
# Quaternion helpers (plain floats: these run at the plant rate)
# --------------------------------------------------------------------------- #
def _qmul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _qconj(a: tuple[float, ...]) -> tuple[float, float, float, float]:
    return (a[0], -a[1], -a[2], -a[3])


def _qnorm(a: tuple[float, ...]) -> tuple[float, float, float, float]:
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2] + a[3] * a[3])
    return (a[0] / n, a[1] / n, a[2] / n, a[3] / n)


def _body_z(q: tuple[float, ...]) -> tuple[float, float, float]:
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def _quat_between(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, ...]:
    """Shortest rotation taking unit vector ``a`` to unit vector ``b``."""
    cx = a[1] * b[2] - a[2] * b[1]
    cy = a[2] * b[0] - a[0] * b[2]
    cz = a[0] * b[1] - a[1] * b[0]
    d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    if d < -0.999999:  # opposite: any perpendicular axis
        return (0.0, 1.0, 0.0, 0.0)
    return _qnorm((1.0 + d, cx, cy, cz))


def _matrix_to_quat(
    r00: float, r01: float, r02: float, r10: float, r11: float, r12: float, r20: float, r21: float, r22: float
) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)``, ``w >= 0``, of the rotation matrix with these entries
    (Shepperd's method, in plain floats: the position loop calls it at the estimate rate)."""
    tr = r00 + r11 + r22
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[0] < 0:
        n = -n
    return np.array([q[0] / n, q[1] / n, q[2] / n, q[3] / n])


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix (Shepperd's method)."""
    return _matrix_to_quat(*np.asarray(R, float).ravel().tolist())


def body_z_to_quat(z_b: Sequence[float], yaw: float) -> np.ndarray:
    """Attitude with body z axis ``z_b`` (ENU, unit) and heading ``yaw`` [rad] (PX4 bodyzToAttitude)."""
    zx, zy, zz = as_floats(z_b)
    cy, sy = math.cos(yaw), math.sin(yaw)
    # x_b = y_c x z_b with y_c = (-sin yaw, cos yaw, 0)
    xx, xy, xz = cy * zz, sy * zz, -sy * zy - cy * zx
    n = math.sqrt(xx * xx + xy * xy + xz * xz)
    if n > 1e-9:
        xx, xy, xz = xx / n, xy / n, xz / n
    else:
        xx, xy, xz = cy, sy, 0.0
    # y_b = z_b x x_b; the matrix's columns are x_b, y_b, z_b
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    return _matrix_to_quat(xx, yx, zx, xy, yy, zy, xz, yz, zz)


# --------------------------------------------------------------------------- #
# Mixer
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class MixerResult:
    """Outcome of one allocation.

    Parameters
    ----------
    rotor_speeds : numpy.ndarray, shape (n,)
        Rotor speed commands [rad/s].
    thrusts : numpy.ndarray, shape (n,)
        Rotor thrusts [N].
    rp_scale : float
        Fraction of the roll/pitch torque delivered (1 unless they alone saturate).
    yaw_scale : float
        Fraction of the yaw torque delivered.
    thrust_shifted : bool
        The collective thrust was changed to keep roll/pitch authority.
    """

    rotor_speeds: np.ndarray
    thrusts: np.ndarray
    rp_scale: float
    yaw_scale: float
    thrust_shifted: bool


FAILED_SCALES = (1.0, 0.5, 0.25, 0.0)
"""Without a rotor, where the whole wrench does not fit: the shares of the roll/pitch torque tried in
turn with yaw left free [-]."""


class Mixer:
    """Allocation of a body wrench onto the airframe's rotors with attitude-first desaturation.

    The allocation is the pseudo-inverse of :func:`~terrainflight.vehicles.airframes.allocation_matrix`
    for any rotor count and layout: the collective thrust goes to each rotor by its share
    ``P[:, 0]`` (equal shares for a symmetric layout), roll/pitch torques by ``P[:, 1:3]``,
    yaw by ``P[:, 3]``.

    Without rotors (``failed``, PX4's ``CA_FAILURE_MODE``) the allocation is that of
    the remaining columns of the matrix: the pseudo-inverse's thrusts for the whole
    wrench, moved along the matrix's null space (thrust patterns that change no wrench)
    into the rotor range where that is possible; where it is not, yaw is left free
    (roll/pitch whole, or shrunk in steps, :data:`FAILED_SCALES`) and given as much of
    its demand as fits; the collective is kept and what is still out of range clipped.
    The failed rotors are commanded zero. (A hexarotor of alternating spins, the
    ``hexa_x`` layout, cannot hold yaw in one direction without a rotor: Du, Quan and
    Cai 2015; its yaw then drifts.)

    Parameters
    ----------
    params : VehicleParams
    idle_speed : float
        Lowest rotor speed while armed [rad/s].
    failed : tuple of int
        Rotors left out of the allocation (airframe order).
    """

    def __init__(self, params: VehicleParams, idle_speed: float = 0.0, failed: tuple[int, ...] = ()) -> None:
        af = params.airframe
        self.k_n = af.thrust_constant
        self.failed = tuple(sorted(set(failed)))
        """Rotors left out of the allocation."""
        self.n_rotors = af.rotor_count
        self._active = [i for i in range(af.rotor_count) if i not in self.failed]
        self.A = allocation_matrix(af)[:, self._active]
        self.P = np.linalg.pinv(self.A)
        self.f_max = af.thrust_constant * af.rotor_speed_max**2
        self.f_min = af.thrust_constant * idle_speed**2
        self.idle_speed = idle_speed
        if self.failed:
            self._null = np.linalg.svd(self.A)[2][4:].T  # the thrust patterns that change no wrench
            self._p3 = np.linalg.pinv(self.A[:3])  # thrust and roll/pitch, yaw left free
            self._equal_shares = False
            return
        shares = self.P[:, 0]
        if np.any(shares <= 0):
            raise ValueError("the mixer needs every rotor to carry a positive share of the collective thrust")
        self._equal_shares = bool(np.allclose(shares, shares[0]))
        self._p_thrust0 = float(shares[0])
        self._shares = shares.copy()
        self._p_rp_rows = [(float(a), float(b)) for a, b in self.P[:, 1:3]]
        self._p_yaw_list = [float(v) for v in self.P[:, 3]]

    def allocate(self, thrust: float, torque: Sequence[float]) -> MixerResult:
        """Rotor speeds for collective ``thrust`` [N] and body ``torque`` [N m], shape (3,).

        Roll/pitch are kept whole whenever they fit in the rotor range at all
        (shifting the collective thrust), yaw gets the remaining margin.
        """
        if self.failed:
            return self._allocate_failed(thrust, torque)
        f_min, f_max = self.f_min, self.f_max
        mx, my, mz = float(torque[0]), float(torque[1]), float(torque[2])
        rp = [a * mx + b * my for a, b in self._p_rp_rows]
        if self._equal_shares:
            lo, hi = min(rp), max(rp)
            rp_scale = 1.0
            span = f_max - f_min
            if hi - lo > span:
                rp_scale = span / (hi - lo)
                rp = [r * rp_scale for r in rp]
                lo, hi = lo * rp_scale, hi * rp_scale
            c_des = thrust * self._p_thrust0  # equal shares: one collective level
            c = min(max(c_des, f_min - lo), f_max - hi)
            f = [c + r for r in rp]
            shifted = abs(c - c_des) > 1e-9
        else:
            f, rp_scale, shifted = self._unequal(thrust, np.array(rp))
        yaw_scale = 1.0
        ys = [py * mz for py in self._p_yaw_list]
        for fi, yi in zip(f, ys, strict=True):
            if yi > 1e-12:
                yaw_scale = min(yaw_scale, (f_max - fi) / yi)
            elif yi < -1e-12:
                yaw_scale = min(yaw_scale, (f_min - fi) / yi)
        yaw_scale = max(yaw_scale, 0.0)
        f = [min(max(fi + yaw_scale * yi, f_min), f_max) for fi, yi in zip(f, ys, strict=True)]
        k = self.k_n
        if self.failed:
            speeds = np.zeros(self.n_rotors)
            thrusts = np.zeros(self.n_rotors)
            speeds[self._active] = [math.sqrt(fi / k) for fi in f]
            thrusts[self._active] = f
            return MixerResult(speeds, thrusts, rp_scale, yaw_scale, shifted)
        speeds = np.array([math.sqrt(fi / k) for fi in f])
        return MixerResult(speeds, np.array(f), rp_scale, yaw_scale, shifted)

    def _allocate_failed(self, thrust: float, torque: Sequence[float]) -> MixerResult:
        """The allocation without the failed rotors (see the class docstring)."""
        f_min, f_max = self.f_min, self.f_max
        tq = np.asarray(torque, float)
        f = self.P @ np.array([thrust, tq[0], tq[1], tq[2]])
        rp_scale = yaw_scale = 1.0
        if not self._into_range(f):
            # yaw free: roll/pitch whole where the range allows, the yaw torque as near its demand as fits
            for rp_scale in FAILED_SCALES:
                f = self._p3 @ np.array([thrust, rp_scale * tq[0], rp_scale * tq[1]])
                if np.all((f >= f_min - 1e-9) & (f <= f_max + 1e-9)):
                    break
            y = self.P[:, 3]  # a pure yaw torque of 1 N m
            a_lo, a_hi = self._interval(f, y)
            beta = tq[2] - float(self.A[3] @ f)
            beta = min(max(beta, a_lo), a_hi) if a_lo <= a_hi else 0.0
            f = f + beta * y
            yaw_scale = 0.0
        f = np.clip(f, f_min, f_max)
        speeds = np.zeros(self.n_rotors)
        thrusts = np.zeros(self.n_rotors)
        speeds[self._active] = np.sqrt(f / self.k_n)
        thrusts[self._active] = f
        return MixerResult(speeds, thrusts, rp_scale, yaw_scale, False)

    def _interval(self, f: np.ndarray, d: np.ndarray) -> tuple[float, float]:
        """The steps ``a`` for which ``f + a d`` stays in the rotor range (empty when lo > hi)."""
        lo, hi = -math.inf, math.inf
        for fi, di in zip(f, d, strict=True):
            if abs(di) < 1e-12:
                if fi < self.f_min - 1e-9 or fi > self.f_max + 1e-9:
                    return math.inf, -math.inf
                continue
            a, b = (self.f_min - fi) / di, (self.f_max - fi) / di
            lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
        return lo, hi

    def _into_range(self, f: np.ndarray) -> bool:
        """Move ``f`` in place along the null space into the rotor range; whether it fits."""
        if self._null.shape[1] != 1:
            return bool(np.all((f >= self.f_min) & (f <= self.f_max)))
        lo, hi = self._interval(f, self._null[:, 0])
        if lo > hi:
            return False
        f += min(max(0.0, lo), hi) * self._null[:, 0]
        return True

    def _unequal(self, thrust: float, rp: np.ndarray) -> tuple[list[float], float, bool]:
        """Roll/pitch first, then the collective, for rotors with unequal thrust shares ``s``.

        Rotor ``i`` gets ``T s_i + rp_i``; the collective ``T`` is moved into the
        interval where every rotor stays in range, and ``rp`` is shrunk by the largest
        factor in [0, 1] for which that interval is not empty.
        """
        s, f_min, f_max = self._shares, self.f_min, self.f_max
        # feasible T: max_i (f_min - k rp_i) / s_i <= min_j (f_max - k rp_j) / s_j; each pair (i, j)
        # bounds k by  k (rp_j / s_j - rp_i / s_i) <= f_max / s_j - f_min / s_i
        a = rp / s
        gap = a[None, :] - a[:, None]  # [i, j]: rp_j/s_j - rp_i/s_i
        room = f_max / s[None, :] - f_min / s[:, None]
        scale = 1.0
        pos = gap > 1e-15
        if np.any(pos):
            scale = float(min(1.0, np.min(room[pos] / gap[pos])))
        scale = max(scale, 0.0)
        rp = rp * scale
        t_lo = float(np.max((f_min - rp) / s))
        t_hi = float(np.min((f_max - rp) / s))
        t = min(max(thrust, t_lo), t_hi)
        return [float(v) for v in t * s + rp], scale, abs(t - thrust) > 1e-9


# --------------------------------------------------------------------------- #
# Position / velocity loop
# --------------------------------------------------------------------------- #
class PositionController:
    """PX4-like position and velocity loop: position P, velocity PI, tilt-limited thrust vector.

    Parameters
    ----------
    params : VehicleParams
    gains : AutopilotGains
    """

    def __init__(self, params: VehicleParams, gains: AutopilotGains) -> None:
        self.gains = gains
        self.thrust_max_mps2 = gains.thrust_max_frac * params.max_thrust_mps2
        self._kp = np.asarray(gains.pos_p, float)
        self._kv = np.asarray(gains.vel_p, float)
        self._ki = np.asarray(gains.vel_i, float)
        self._gains_f = (self._kp.tolist(), self._kv.tolist(), self._ki.tolist())
        self._tan_tilt = math.tan(math.radians(gains.tilt_max_deg))
        self.integral = np.zeros(3)
        """velocity integrator [m/s^2]."""

    def reset(self) -> None:
        """Clear the velocity integrator."""
        self.integral[:] = 0.0

    def update(
        self,
        p_sp: np.ndarray,
        v_ff: np.ndarray,
        yaw_sp: float,
        p: np.ndarray,
        v: np.ndarray,
        dt: float,
        vz_override: float | None = None,
        a_ff: np.ndarray | None = None,
        integrate_z: bool = True,
    ) -> tuple[np.ndarray, float]:
        """One step of the loop.

        Parameters
        ----------
        p_sp, v_ff : numpy.ndarray, shape (3,)
            Position setpoint [m] and velocity feed-forward [m/s], ENU.
        yaw_sp : float
            Heading setpoint [rad].
        p, v : numpy.ndarray, shape (3,)
            Estimated position [m] and velocity [m/s].
        dt : float
            Time since the last call [s] (0 skips integration).
        vz_override : float, optional
            Vertical velocity setpoint replacing the height loop [m/s].
        a_ff : numpy.ndarray, shape (3,), optional
            Acceleration feed-forward [m/s^2].
        integrate_z : bool
            False freezes the vertical integrator (take-off: the hover
            feed-forward suffices and the climb would wind it up).

        Returns
        -------
        q_sp : numpy.ndarray, shape (4,)
            Attitude setpoint quaternion.
        thrust : float
            Collective thrust per unit mass [m/s^2].
        """
        # plain floats: the loop runs at the estimate rate on 3-vectors, where numpy's per-call
        # cost is most of the work; the operations are those of the vector form, in order
        g = self.gains
        kp, kv, ki = self._gains_f
        px, py, pz = as_floats(p_sp)
        ex, ey, ez = as_floats(p)
        fx, fy, fz = as_floats(v_ff)
        vx, vy, vz = as_floats(v)
        sx, sy, sz = kp[0] * (px - ex) + fx, kp[1] * (py - ey) + fy, kp[2] * (pz - ez) + fz
        if vz_override is not None:
            sz = float(vz_override)
        nxy = math.hypot(sx, sy)
        if nxy > g.vel_max_xy:
            f = g.vel_max_xy / nxy
            sx, sy = sx * f, sy * f
        sz = min(max(sz, -g.vel_max_down), g.vel_max_up)
        evx, evy, evz = sx - vx, sy - vy, sz - vz
        ix, iy, iz = self.integral.tolist()
        tx, ty, tz = kv[0] * evx + ix, kv[1] * evy + iy, kv[2] * evz + iz
        if a_ff is not None:
            ax, ay, az = as_floats(a_ff)
            tx, ty, tz = tx + ax, ty + ay, tz + az
        tz += GRAVITY
        # tilt limit: keep the vertical part, shrink the horizontal part
        tz = max(tz, g.thrust_min_mps2)
        h = math.hypot(tx, ty)
        tilted = h > tz * self._tan_tilt
        if tilted:
            f = tz * self._tan_tilt / h
            tx, ty = tx * f, ty * f
        mag = math.sqrt(tx**2 + ty**2 + tz**2)
        saturated = mag > self.thrust_max_mps2 or mag < g.thrust_min_mps2
        if dt > 0:
            # anti-windup: integrate only while the output is not limited
            gx, gy, gz = ki[0] * evx * dt, ki[1] * evy * dt, ki[2] * evz * dt
            if saturated or not integrate_z:
                gz = 0.0
            if saturated or tilted:
                gx = gy = 0.0
            ix, iy, iz = ix + gx, iy + gy, iz + gz
            n = math.sqrt(ix * ix + iy * iy + iz * iz)
            if n > g.vel_i_limit:
                f = g.vel_i_limit / n
                ix, iy, iz = ix * f, iy * f, iz * f
            self.integral[:] = (ix, iy, iz)
        z_b = (tx / mag, ty / mag, tz / mag)
        mag = min(max(mag, g.thrust_min_mps2), self.thrust_max_mps2)
        return body_z_to_quat(z_b, yaw_sp), mag


# --------------------------------------------------------------------------- #
# Autopilot
# --------------------------------------------------------------------------- #
class Autopilot:
    """PX4-like flight controller of the simulated hexarotor.

    Call :meth:`update_estimate` at the estimator rate (runs the mode logic and
    the position loop) and :meth:`rotor_commands` at the plant rate (attitude,
    rate loop, mixer). Mode changes: :meth:`takeoff`, :meth:`hold`,
    :meth:`start_offboard`, :meth:`land`; offboard setpoints arrive through
    :meth:`set_offboard_setpoint`.

    Parameters
    ----------
    params : VehicleParams
    gains : AutopilotGains, optional
    """

    def __init__(self, params: VehicleParams, gains: AutopilotGains | None = None) -> None:
        self.params = params
        self.gains = gains or AutopilotGains()
        g = self.gains
        af = params.airframe
        self.mass = af.mass_kg
        self.inertia = np.asarray(af.inertia_kgm2, float)
        self.mixer = Mixer(params, idle_speed=g.idle_speed_frac * af.rotor_speed_max)
        self.thrust_max_mps2 = params.max_thrust_mps2
        self.hover_thrust = g.hover_thrust if g.hover_thrust is not None else params.hover_thrust_fraction
        """Normalized thrust 0..1 that hovers (the mapping of ``thrust_normalized`` setpoints) [-]."""
        self._att_p = g.att_p
        self._yaw_weight = g.yaw_weight
        self._rate_p = tuple(g.rate_p)
        self._rate_i = tuple(g.rate_i)
        self._rate_d = tuple(g.rate_d)
        self._rate_i_lim = tuple(g.rate_i_limit)
        self._J = tuple(float(j) for j in af.inertia_kgm2)
        self._rate_max = g.rate_max
        self.mode = Mode.IDLE
        self.mode_reason = "initial"
        self.events: list[tuple[float, str, str]] = []
        """Mode changes ``(t, mode, reason)``."""
        # setpoints of the inner loops
        self.q_sp = (1.0, 0.0, 0.0, 0.0)
        self.thrust_sp = 0.0  # collective thrust [N]
        self.att_sp_euler = np.zeros(3)
        # position loop state
        self.p_sp = np.zeros(3)
        self.v_ff = np.zeros(3)
        self.yaw_sp = 0.0
        self.position = PositionController(params, self.gains)
        self._last_est_t: float | None = None
        self._z_target = 0.0
        self._land_t0 = 0.0
        self._land_approach = False
        self._touchdown_since: float | None = None
        self.takeoff_done = False
        # offboard
        self.offboard_sp: OffboardSetpoint | None = None
        self.offboard_t = -math.inf
        self._applied_sp: OffboardSetpoint | None = None  # the setpoint _applied was worked out for
        self._applied: tuple[float, np.ndarray, tuple[float, ...]] = (0.0, np.zeros(3), (1.0, 0.0, 0.0, 0.0))
        self.rejected_setpoints = 0
        """Offboard setpoints refused for non-finite values."""
        # rate loop state
        self._rate_int = [0.0, 0.0, 0.0]
        self._w_prev: tuple[float, float, float] | None = None
        self._dw_filt = [0.0, 0.0, 0.0]
        self.last_mix: MixerResult | None = None
        self.last_rate_sp: tuple[float, float, float] = (0.0, 0.0, 0.0)

    # -- mode commands -------------------------------------------------------- #
    def _set_mode(self, t: float, mode: Mode, reason: str) -> None:
        if mode is not self.mode:
            self.events.append((t, mode.value, reason))
        self.mode = mode
        self.mode_reason = reason

    @property
    def armed(self) -> bool:
        """Whether the rotors spin."""
        return self.mode not in (Mode.IDLE, Mode.LANDED)

    def takeoff(self, t: float, est: StateEstimate, target_z: float) -> None:
        """Arm and climb vertically to the absolute height ``target_z`` [m], then hold."""
        self._reset_loops()
        self.p_sp = est.p.copy()
        self._z_target = float(target_z)
        self.yaw_sp = float(est.eta[2])
        self.takeoff_done = False
        self._set_mode(t, Mode.TAKEOFF, "commanded")

    def hold(
        self, t: float, est: StateEstimate, position: np.ndarray | None = None, reason: str = "commanded"
    ) -> None:
        """Hold ``position`` [m] (default: where the estimate is) at the current heading."""
        self.p_sp = est.p.copy() if position is None else np.asarray(position, float).copy()
        self.v_ff = np.zeros(3)
        self.yaw_sp = float(est.eta[2])
        if self.mode is Mode.OFFBOARD:
            self._seed_from_offboard()
        self._set_mode(t, Mode.HOLD, reason)

    def start_offboard(self, t: float) -> None:
        """Switch to offboard; needs a setpoint younger than the timeout (as PX4 does).

        Raises
        ------
        RuntimeError
            No recent offboard setpoint.
        """
        if self.offboard_sp is None or t - self.offboard_t > self.gains.offboard_timeout_s:
            raise RuntimeError("cannot enter offboard mode without a recent setpoint")
        self._set_mode(t, Mode.OFFBOARD, "commanded")
        self._apply_offboard()

    def land(self, t: float, est: StateEstimate, xy: np.ndarray | None = None) -> None:
        """Land at ``xy`` [m] (default: here): fly there at the current height, descend, detect touchdown, disarm."""
        self.p_sp = est.p.copy()
        if xy is not None:
            self.p_sp[:2] = np.asarray(xy, float)[:2]
        self._land_approach = xy is not None
        self.v_ff = np.zeros(3)
        self.yaw_sp = float(est.eta[2])
        self._land_t0 = t
        self._touchdown_since = None
        if self.mode is Mode.OFFBOARD:
            self._seed_from_offboard()
        self._set_mode(t, Mode.LAND, "commanded")

    def _seed_from_offboard(self) -> None:
        """Bumpless transfer: start the velocity integrator at the last offboard thrust vector.

        Under a steady disturbance the offboard controller was tilting against
        it; the position loop takes over with that tilt instead of from zero.
        """
        q = self.q_sp
        acc = self.thrust_sp / self.mass
        bz = _body_z(q)
        seed = np.array([acc * bz[0], acc * bz[1], acc * bz[2] - GRAVITY])
        n = float(np.linalg.norm(seed))
        if not math.isfinite(n):
            self.position.reset()
            return
        lim = self.gains.vel_i_limit
        self.position.integral[:] = seed if n <= lim else seed * (lim / n)

    def set_offboard_setpoint(self, t: float, sp: OffboardSetpoint) -> bool:
        """Receive an offboard setpoint at time ``t`` [s]; applied at once in offboard mode.

        A setpoint with a non-finite attitude or thrust is rejected (as if it
        never arrived: the timeout then switches to hold).

        Returns
        -------
        bool
            Whether the setpoint was accepted.
        """
        thrust = sp.thrust_mps2 if sp.thrust_mps2 is not None else sp.thrust_normalized
        isfinite = math.isfinite
        if not (
            isfinite(float(sp.roll))
            and isfinite(float(sp.pitch))
            and isfinite(float(sp.yaw))
            and isfinite(float(thrust))  # type: ignore[arg-type]
        ):
            self.rejected_setpoints += 1
            return False
        self.offboard_sp = sp
        self.offboard_t = t
        if self.mode is Mode.OFFBOARD:
            self._apply_offboard()
        return True

    def _apply_offboard(self) -> None:
        """Track the offboard setpoint; its thrust and attitude are worked out once per setpoint
        (the estimate rate applies the same one again until the next arrives)."""
        sp = self.offboard_sp
        assert sp is not None
        if sp is not self._applied_sp:
            if sp.thrust_mps2 is not None:
                acc = sp.thrust_mps2
            else:
                acc = float(sp.thrust_normalized) / self.hover_thrust * GRAVITY  # type: ignore[arg-type]
            acc = min(max(acc, 0.0), self.thrust_max_mps2)
            eta = np.array([sp.roll, sp.pitch, sp.yaw])
            self._applied = (self.mass * acc, eta, tuple(euler_to_quat(eta).tolist()))
            self._applied_sp = sp
        self.thrust_sp, self.att_sp_euler, self.q_sp = self._applied

    def _reset_loops(self) -> None:
        self.position.reset()
        self._rate_int = [0.0, 0.0, 0.0]
        self._w_prev = None
        self._dw_filt = [0.0, 0.0, 0.0]

    def reallocate_without(self, rotor: int) -> None:
        """Leave ``rotor`` out of the mixer from now on (PX4's ``CA_FAILURE_MODE``).

        The reduced mixer has no idle floor: the hover thrust that gives no yaw torque leaves
        the rotor opposite the failed one of a ``hexa_x`` at (almost) zero thrust.

        Raises
        ------
        ValueError
            The remaining rotors cannot share the collective thrust (e.g. a quadrotor).
        """
        self.mixer = Mixer(self.params, 0.0, failed=(*self.mixer.failed, rotor))
        self.last_mix = None

    # -- outer loop ------------------------------------------------------------ #
    def ignores_estimate(self, t: float) -> bool:
        """Whether an estimate at ``t`` [s] would leave the inner loops' setpoints as they are.

        True disarmed, and in offboard with a setpoint no older than the timeout at ``t``
        (the setpoint is applied already); then :meth:`skip_estimate` does what
        :meth:`update_estimate` would, without the estimate.
        """
        if self.mode in (Mode.IDLE, Mode.LANDED):
            return True
        return self.mode is Mode.OFFBOARD and t - self.offboard_t <= self.gains.offboard_timeout_s

    def skip_estimate(self, t: float) -> None:
        """:meth:`update_estimate` at ``t`` [s] where :meth:`ignores_estimate` holds: only the estimate clock moves."""
        self._last_est_t = t
        if self.mode is not Mode.OFFBOARD:
            self.thrust_sp = 0.0

    def update_estimate(self, t: float, est: StateEstimate, ground_z: float | None = None) -> None:
        """Run mode logic and the position loop on a new estimate.

        Parameters
        ----------
        t : float
            Time [s].
        est : StateEstimate
        ground_z : float, optional
            Terrain height under the vehicle (a distance sensor) [m]; used to
            slow the landing down and to confirm touchdown.
        """
        g = self.gains
        dt = 0.0 if self._last_est_t is None else max(t - self._last_est_t, 0.0)
        self._last_est_t = t
        mode = self.mode
        if mode is Mode.OFFBOARD:
            if t - self.offboard_t > g.offboard_timeout_s:
                self.hold(t, est, reason="offboard setpoint timeout")
            else:
                self._apply_offboard()
                return
        if mode in (Mode.IDLE, Mode.LANDED):
            self.thrust_sp = 0.0
            return
        if mode is Mode.TAKEOFF:
            # ramp the height setpoint up at the take-off speed, easing in over the last metre
            rate = min(g.takeoff_speed, g.takeoff_speed * max(self._z_target - self.p_sp[2], 0.0) + 0.05)
            self.p_sp[2] = min(self.p_sp[2] + rate * dt, self._z_target)
            self.v_ff = np.array([0.0, 0.0, rate if self.p_sp[2] < self._z_target else 0.0])
            if abs(est.p[2] - self._z_target) < g.takeoff_tolerance_m and abs(est.v[2]) < 0.1:
                self.takeoff_done = True
                self.v_ff = np.zeros(3)
                self.p_sp[2] = self._z_target
                self._set_mode(t, Mode.HOLD, "take-off complete")
        vz_override = None
        if self.mode is Mode.LAND:
            height = None if ground_z is None else est.p[2] - ground_z
            if self._land_approach and math.hypot(*(self.p_sp[:2] - est.p[:2])) < g.land_approach_radius_m:
                self._land_approach = False
                self._land_t0 = t
            if not self._land_approach:  # descend (while approaching, hold the height)
                speed = g.land_speed
                if height is not None and height < g.land_slow_height_m:
                    speed = g.land_slow_speed
                vz_override = -speed
                self.p_sp[2] = est.p[2]
                self._detect_touchdown(t, est, height)
            if self.mode is Mode.LANDED:
                self.thrust_sp = 0.0
                return
        q, acc = self.position.update(
            self.p_sp,
            self.v_ff,
            self.yaw_sp,
            est.p,
            est.v,
            dt,
            vz_override,
            # the climb would wind the vertical integrator up; at the target height it must
            # run, or a vehicle heavier than its parameters say never settles (mass mismatch)
            integrate_z=self.mode is not Mode.TAKEOFF or self.p_sp[2] >= self._z_target,
        )
        self.q_sp = tuple(q.tolist())
        self.att_sp_euler = quat_to_euler(q)
        self.thrust_sp = self.mass * acc

    def _detect_touchdown(self, t: float, est: StateEstimate, height: float | None) -> None:
        g = self.gains
        low_thrust = self.thrust_sp < 0.95 * self.mass * GRAVITY
        near = height is None or height < 0.5
        quiet = abs(est.v[2]) < g.touchdown_speed
        if t - self._land_t0 > 1.0 and low_thrust and near and quiet:
            if self._touchdown_since is None:
                self._touchdown_since = t
            elif t - self._touchdown_since >= g.touchdown_time_s:
                self._set_mode(t, Mode.LANDED, "touchdown detected, disarmed")
                self._reset_loops()
        else:
            self._touchdown_since = None

    # -- inner loops ------------------------------------------------------------ #
    def rotor_commands(self, q: np.ndarray, w_b: np.ndarray, dt: float) -> np.ndarray:
        """Attitude loop, rate loop and mixer: rotor speed commands [rad/s], shape (n rotors,).

        Parameters
        ----------
        q : numpy.ndarray, shape (4,)
            Attitude quaternion (the autopilot's high-rate attitude estimate).
        w_b : numpy.ndarray, shape (3,)
            Body rates (gyroscope) [rad/s].
        dt : float
            Time step [s].
        """
        if not self.armed:
            self.last_mix = None
            return np.zeros(self.params.airframe.rotor_count)
        rate_sp = self._attitude_loop(tuple(np.asarray(q, float).tolist()))
        self.last_rate_sp = rate_sp
        torque = self._rate_loop(rate_sp, w_b, dt)
        mix = self.mixer.allocate(self.thrust_sp, torque)
        self.last_mix = mix
        return mix.rotor_speeds

    def _attitude_loop(self, q: tuple[float, ...]) -> tuple[float, float, float]:
        q_sp = self.q_sp
        # reduced attitude: the tilt that aligns the thrust axes, yaw added with a lower weight
        e_z = _body_z(q)
        e_z_d = _body_z(q_sp)
        q_red = _qmul(_quat_between(e_z, e_z_d), q)
        q_mix = _qmul(_qconj(q_red), q_sp)
        if q_mix[0] < 0:
            q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
        w_mix = min(max(q_mix[0], -1.0), 1.0)
        z_mix = min(max(q_mix[3], -1.0), 1.0)
        yw = self._yaw_weight
        q_sp_mod = _qmul(q_red, (math.cos(yw * math.acos(w_mix)), 0.0, 0.0, math.sin(yw * math.asin(z_mix))))
        qe = _qmul(_qconj(q), q_sp_mod)
        s = 2.0 if qe[0] >= 0 else -2.0
        kp = self._att_p
        rmax = self._rate_max
        # the yaw weight scales the yaw error down; undo it in the gain (as PX4 does)
        out = (s * qe[1] * kp[0], s * qe[2] * kp[1], s * qe[3] * kp[2] / self._yaw_weight)
        return (
            min(max(out[0], -rmax[0]), rmax[0]),
            min(max(out[1], -rmax[1]), rmax[1]),
            min(max(out[2], -rmax[2]), rmax[2]),
        )

    def _rate_loop(
        self, rate_sp: Sequence[float], w_b: Sequence[float], dt: float
    ) -> tuple[float, float, float]:
        g = self.gains
        w = tuple(np.asarray(w_b, float).tolist())
        prev = self._w_prev
        self._w_prev = w
        a = dt / (dt + 1.0 / (2 * math.pi * g.rate_d_cutoff_hz)) if dt > 0 else 0.0
        mix = self.last_mix
        frozen = (False, False, False)
        if mix is not None:
            frozen = (mix.rp_scale < 1.0, mix.rp_scale < 1.0, mix.yaw_scale < 1.0)
        kp, ki, kd, lim = self._rate_p, self._rate_i, self._rate_d, self._rate_i_lim
        integ, dfilt = self._rate_int, self._dw_filt
        alpha = [0.0, 0.0, 0.0]
        for i in range(3):
            e = rate_sp[i] - w[i]
            dw = 0.0 if prev is None or dt <= 0 else (w[i] - prev[i]) / dt
            dfilt[i] += a * (dw - dfilt[i])
            alpha[i] = kp[i] * e + integ[i] - kd[i] * dfilt[i]
            # anti-windup: freeze integration on axes the mixer could not deliver last step
            if dt > 0 and not frozen[i]:
                integ[i] = min(max(integ[i] + ki[i] * e * dt, -lim[i]), lim[i])
        J0, J1, J2 = self._J
        h0, h1, h2 = J0 * w[0], J1 * w[1], J2 * w[2]
        # J alpha + w x (J w)
        return (
            J0 * alpha[0] + w[1] * h2 - w[2] * h1,
            J1 * alpha[1] + w[2] * h0 - w[0] * h2,
            J2 * alpha[2] + w[0] * h1 - w[1] * h0,
        )
