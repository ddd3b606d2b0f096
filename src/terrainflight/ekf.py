"""External-force EKF (paper Sec. 4.1).

The filter runs :func:`terrainflight.vehicle.ekf_model` -- the translational
dynamics of the MPC (Eq. 2b with lumped drag) with the second-order attitude
inner loop of Eq. 4 -- and carries the external force ``F_ext`` [N] as a
random-walk state. It measures what the autopilot estimates: position,
velocity and attitude. The force estimate is what the NMPC feeds forward; it
absorbs wind and every modelling error the attitude and drag approximations
leave, which removes the steady-state tracking error.

Numerics:

* prediction by one RK4 step of the model over the elapsed time, its
  Jacobian taken by CasADi (one compiled function gives both);
* Joseph-form covariance update, symmetrized;
* innovation gating on the squared Mahalanobis distance; after too many
  rejections in a row the filter re-initializes from the measurement;
* non-finite entries of a measurement are dropped, a non-finite input or time
  step skips the prediction, and a non-finite result restores the last good
  estimate -- the state never becomes NaN;
* after every step the estimate is clamped to physical limits.

Typical use::

    ekf = DisturbanceEKF(params)
    ekf.reset(measurement)                   # p, v, eta of the autopilot estimate
    ekf.predict(cmd.ekf_input(), dt)
    ekf.update(measurement)
    mpc.step(t, ekf.x, ekf.f_ext)
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from terrainflight.config import EkfConfig
from terrainflight.layout import Layout
from terrainflight.vehicle import EKF_INPUT, EKF_STATE, VehicleParams, ekf_model, rk4_step

log = logging.getLogger(__name__)

EKF_MEASUREMENT = Layout("ekf_measurement", tuple(EKF_STATE.group(g) for g in ("p", "v", "eta")))
"""What the filter measures: the autopilot's position, velocity and attitude estimate (9)."""

_TILT_LIMIT = math.pi / 2 - 0.05
"""Roll and pitch are kept inside (-pi/2, pi/2), where the Z-Y-X angles are regular [rad]."""


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of one measurement update.

    Attributes
    ----------
    accepted : bool
        The measurement passed the gate and was used.
    n_used : int
        Number of finite measurement entries.
    mahalanobis2 : float
        Squared Mahalanobis distance of the innovation (NaN if not computed).
    reinitialized : bool
        The filter was reset to this measurement (after repeated rejections).
    """

    accepted: bool
    n_used: int
    mahalanobis2: float
    reinitialized: bool = False


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


class DisturbanceEKF:
    """Extended Kalman filter of the translational state and the external force.

    Parameters
    ----------
    params : VehicleParams
        Vehicle; the airframe mass and drag and ``planner_attitude`` (Eq. 4) are used.
    config : EkfConfig, optional
        Noise densities, gate and limits.
    x0 : numpy.ndarray, shape (15,), optional
        Initial state in :data:`EKF_STATE`; default hover at the origin.
    """

    def __init__(self, params: VehicleParams, config: EkfConfig | None = None, x0: np.ndarray | None = None):
        self.params = params
        self.config = config if config is not None else EkfConfig()
        n = EKF_STATE.size
        self.n = n
        # one RK4 step over a variable dt: integrate dt * f over unit time
        xs = ca.SX.sym("x", n)
        us = ca.SX.sym("u", EKF_INPUT.size)
        dt = ca.SX.sym("dt")
        f = ekf_model(params)
        scaled = ca.Function("ekf_ode_scaled", [xs, us, dt], [dt * f(xs, us)], ["x", "u", "dt"], ["xdot"])
        x_next = rk4_step(scaled, 1.0)(xs, us, dt)
        # one packed input and one packed output: each numpy <-> CasADi conversion costs ~15 us
        self._predict_fn = ca.Function(
            "ekf_predict",
            [ca.vertcat(xs, us, dt)],
            [ca.vertcat(x_next, ca.vec(ca.densify(ca.jacobian(x_next, xs))))],
            ["x_u_dt"],
            ["x_next_F"],
        )
        c = self.config
        ones = np.ones(3)
        self._q_density = np.r_[
            c.position_noise**2 * ones,
            c.accel_noise**2 * ones,
            c.attitude_noise**2 * ones,
            c.rate_noise**2 * ones,
            c.force_noise**2 * ones,
        ]
        self._r_diag = np.r_[
            c.meas_position_std**2 * ones, c.meas_velocity_std**2 * ones, c.meas_attitude_std**2 * ones
        ]
        self._p0_diag = np.r_[
            c.meas_position_std**2 * ones,
            c.meas_velocity_std**2 * ones,
            c.meas_attitude_std**2 * ones,
            1.0 * ones,
            c.init_force_std**2 * ones,
        ]
        self._h_idx = np.r_[
            np.arange(EKF_STATE.sl("p").start, EKF_STATE.sl("p").stop),
            np.arange(EKF_STATE.sl("v").start, EKF_STATE.sl("v").stop),
            np.arange(EKF_STATE.sl("eta").start, EKF_STATE.sl("eta").stop),
        ]
        self._q_diag = np.diag(self._q_density)
        self._R = np.diag(self._r_diag)
        self._eye = np.eye(n)
        self._xud = np.zeros((n + EKF_INPUT.size + 1, 1))
        self._angle_mask = np.zeros(EKF_MEASUREMENT.size, dtype=bool)
        self._angle_mask[EKF_MEASUREMENT.sl("eta")] = True
        lo = np.full(n, -np.inf)
        hi = np.full(n, np.inf)
        for grp, lim in (("v", c.speed_max_mps), ("w", c.rate_max_rps), ("f_ext", c.force_max_n)):
            lo[EKF_STATE.sl(grp)], hi[EKF_STATE.sl(grp)] = -lim, lim
        for ang in ("roll", "pitch"):
            lo[EKF_STATE.idx(ang)], hi[EKF_STATE.idx(ang)] = -_TILT_LIMIT, _TILT_LIMIT
        self._lo, self._hi = lo, hi
        self._yaw_i = EKF_STATE.idx("yaw")
        self.n_predict_skipped = 0
        self.n_rejected = 0
        self.n_reinit = 0
        self.n_restored = 0
        self._consecutive_rejections = 0
        self.reset(x=x0)

    # ------------------------------------------------------------------ state
    @property
    def x(self) -> np.ndarray:
        """State estimate in :data:`EKF_STATE`, shape (15,) (a copy)."""
        return self._x.copy()

    @property
    def P(self) -> np.ndarray:
        """State covariance, shape (15, 15) (a copy)."""
        return self._P.copy()

    @property
    def f_ext(self) -> np.ndarray:
        """External force estimate [N, ENU], shape (3,)."""
        return self._x[EKF_STATE.sl("f_ext")].copy()

    @property
    def f_ext_std(self) -> np.ndarray:
        """Standard deviation of the force estimate [N], shape (3,)."""
        sl = EKF_STATE.sl("f_ext")
        return np.sqrt(np.diag(self._P)[sl])

    def reset(self, measurement: np.ndarray | None = None, x: np.ndarray | None = None) -> None:
        """Re-initialize the estimate and the covariance.

        Parameters
        ----------
        measurement : numpy.ndarray, shape (9,), optional
            :data:`EKF_MEASUREMENT`; its finite entries set p, v, eta (rates
            and force start at zero).
        x : numpy.ndarray, shape (15,), optional
            A full :data:`EKF_STATE` instead (its non-finite entries become zero).
        """
        state = np.zeros(self.n)
        if x is not None:
            state = np.where(np.isfinite(x), np.asarray(x, dtype=float), 0.0)
        if measurement is not None:
            z = np.asarray(measurement, dtype=float).ravel()
            ok = np.isfinite(z)
            state[self._h_idx[ok]] = z[ok]
        self._x = self._clamp(state)
        self._P = np.diag(self._p0_diag)
        self._consecutive_rejections = 0
        self._good = (self._x.copy(), self._P.copy())

    def _clamp(self, x: np.ndarray) -> np.ndarray:
        x = np.clip(x, self._lo, self._hi)
        x[self._yaw_i] = _wrap(x[self._yaw_i])
        return x

    def _accept(self, x: np.ndarray, P: np.ndarray) -> bool:
        """Take ``(x, P)`` if finite; otherwise restore the last good estimate."""
        if math.isfinite(float(x.sum()) + float(P.sum())):  # NaN and inf propagate into the sums
            self._x = self._clamp(x)
            self._P = 0.5 * (P + P.T)
            self._good = (self._x, self._P)  # never modified in place, so no copies needed
            return True
        self.n_restored += 1
        log.warning("EKF: non-finite estimate, last good estimate restored (#%d)", self.n_restored)
        self._x, self._P = self._good[0].copy(), self._good[1].copy()
        return False

    # ------------------------------------------------------------ filtering
    def transition(self, x: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One RK4 step of the process model and its Jacobian (from CasADi).

        Parameters
        ----------
        x : numpy.ndarray, shape (15,)
            :data:`EKF_STATE`.
        u : numpy.ndarray, shape (4,)
            :data:`EKF_INPUT`.
        dt : float
            Step [s].

        Returns
        -------
        x_next : numpy.ndarray, shape (15,)
        F : numpy.ndarray, shape (15, 15)
            ``d x_next / d x``.
        """
        n = self.n
        buf = self._xud
        buf[:n, 0] = x
        buf[n:-1, 0] = u
        buf[-1, 0] = dt
        out = np.asarray(self._predict_fn(buf), dtype=float).ravel()
        return out[:n], out[n:].reshape(n, n, order="F")

    def predict(self, u: np.ndarray, dt: float) -> bool:
        """Propagate the estimate over ``dt`` [s] with input ``u`` (:data:`EKF_INPUT`, shape (4,)).

        Returns
        -------
        bool
            False if the prediction was skipped (non-finite or non-positive
            ``dt``, non-finite input) or its result was not finite.
        """
        u = np.asarray(u, dtype=float).ravel()
        if not (math.isfinite(dt) and dt > 0) or u.size != EKF_INPUT.size or not np.all(np.isfinite(u)):
            self.n_predict_skipped += 1
            return False
        x_next, F = self.transition(self._x, u, dt)
        P = F @ self._P @ F.T + self._q_diag * dt
        return self._accept(x_next, P)

    def update(self, measurement: np.ndarray) -> UpdateResult:
        """Fuse an autopilot estimate (:data:`EKF_MEASUREMENT`, shape (9,); NaN entries are ignored)."""
        z = np.asarray(measurement, dtype=float).ravel()
        if z.size != EKF_MEASUREMENT.size:
            raise ValueError(f"measurement of size {z.size}, expected {EKF_MEASUREMENT.size}")
        ok = np.isfinite(z)
        if ok.all():  # the usual case: precomputed selections
            m, idx, ang, R = EKF_MEASUREMENT.size, self._h_idx, self._angle_mask, self._R
            y = z - self._x[idx]
        else:
            m = int(ok.sum())
            if m == 0:
                return UpdateResult(False, 0, math.nan)
            idx, ang, R = self._h_idx[ok], self._angle_mask[ok], np.diag(self._r_diag[ok])
            y = z[ok] - self._x[idx]
        y[ang] = _wrap(y[ang])
        P = self._P
        PHt = P[:, idx]
        S = PHt[idx, :] + R
        try:  # one factorization for the gain and the gate: S^-1 [H P, y]
            sol = np.linalg.solve(S, np.column_stack([PHt.T, y]))
        except np.linalg.LinAlgError:
            return UpdateResult(False, m, math.nan)
        d2 = float(y @ sol[:, -1])
        threshold = self.config.gate_chi2 * m / EKF_MEASUREMENT.size
        if not math.isfinite(d2) or d2 > threshold:
            self.n_rejected += 1
            self._consecutive_rejections += 1
            if self._consecutive_rejections >= self.config.max_rejections:
                self.n_reinit += 1
                log.warning(
                    "EKF: %d measurements in a row rejected (d2=%.1f) -> re-initialized from the measurement",
                    self._consecutive_rejections,
                    d2,
                )
                self.reset(measurement=z, x=self._x)
                return UpdateResult(False, m, d2, reinitialized=True)
            return UpdateResult(False, m, d2)
        self._consecutive_rejections = 0
        K = sol[:, :-1].T  # S symmetric: K = P H' S^-1
        x = self._x + K @ y
        I_KH = self._eye.copy()
        I_KH[:, idx] -= K
        P_new = I_KH @ P @ I_KH.T + K @ R @ K.T  # Joseph form
        accepted = self._accept(x, P_new)
        return UpdateResult(accepted, m, d2)
