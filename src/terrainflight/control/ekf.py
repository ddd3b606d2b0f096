"""External-force EKF (paper Sec. 4.1).

The filter runs :func:`terrainflight.vehicles.dynamics.ekf_model` -- the translational
dynamics of the MPC (Eq. 2b with lumped drag) with the second-order attitude
inner loop of Eq. 4 -- and carries the external force ``F_ext`` [N] as a
random-walk state. It measures what the autopilot estimates: position,
velocity and attitude. The force estimate is what the NMPC feeds forward; it
absorbs wind and every modelling error the attitude and drag approximations
leave, which removes the steady-state tracking error.

Numerics:

* prediction by one RK4 step of the model over the elapsed time, its
  Jacobian taken by CasADi (one function gives both); the yaw command is
  taken within pi of the estimated yaw, so a heading across +-pi turns the
  short way;
* :meth:`DisturbanceEKF.step` does prediction and update in ONE CasADi
  function (JIT-compiled with the system C compiler if there is one, built
  once per vehicle and settings in a process), called through a fixed numpy
  buffer; anything unusual (NaN entries, a bad input, a rejected measurement)
  takes the separate :meth:`~DisturbanceEKF.predict` / :meth:`~DisturbanceEKF.update`
  path, so the result is always that of predict-then-update;
* Joseph-form covariance update, symmetrized;
* innovation gating on the squared Mahalanobis distance (NIS) of the whole
  measurement: an isolated outlier is rejected; when the innovations stay
  large for ``inflate_after`` measurements in a row -- a gust, a wrong drag or
  mass -- the model is what is wrong, not the sensor, and the predicted
  covariance is inflated (by the factor that makes the innovation consistent,
  at most ``inflate_max``) and the measurement taken. Only a measurement that
  even the inflated covariance cannot explain, ``max_rejections`` times in a
  row (a diverged filter, a jump of the autopilot's estimate), re-initializes
  the filter;
* adaptation of the force process noise from the innovations: a force the
  random walk lags behind -- a gust, a drag or mass the model gets wrong,
  turbulence -- leaves velocity innovations of one sign, white noise does
  not. The share of the normalized velocity innovations' mean square that is
  their squared mean (both averaged over ``adapt_time_s``), against the share
  white innovations give, scales the force random-walk variance, bounded to
  ``[1, force_noise_scale_max]``. So the force follows fast while the model is
  off and the estimate stays quiet when it is not (docs/ekf.md);
* non-finite entries of a measurement are dropped, a non-finite input or time
  step skips the prediction, and a non-finite result restores the last good
  estimate -- the state never becomes NaN;
* after every step the estimate is clamped to physical limits.

Typical use::

    ekf = DisturbanceEKF(params)
    ekf.reset(measurement)                   # p, v, eta of the autopilot estimate
    ekf.step(cmd.ekf_input(), dt, measurement)   # = predict(u, dt), then update(measurement)
    mpc.step(t, ekf.x, ekf.f_ext)
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from terrainflight._util.angles import wrap_angles
from terrainflight._util.jit import compiled, jit_failure_reason
from terrainflight.config import EkfConfig
from terrainflight.layout import Layout
from terrainflight.vehicles.dynamics import EKF_INPUT, EKF_STATE, ekf_model, rk4_step
from terrainflight.vehicles.params import VehicleParams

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
    inflated : bool
        The covariance was inflated to take this measurement.
    """

    accepted: bool
    n_used: int
    mahalanobis2: float
    reinitialized: bool = False
    inflated: bool = False


def _wrap_sx(a: ca.SX) -> ca.SX:
    """:func:`~terrainflight._util.angles.wrap_angles` in CasADi: ``a`` mapped to [-pi, pi)."""
    return a - 2 * math.pi * ca.floor((a + math.pi) / (2 * math.pi))


_H_IDX = np.r_[
    np.arange(EKF_STATE.sl("p").start, EKF_STATE.sl("p").stop),
    np.arange(EKF_STATE.sl("v").start, EKF_STATE.sl("v").stop),
    np.arange(EKF_STATE.sl("eta").start, EKF_STATE.sl("eta").stop),
]
"""Indices of the :data:`EKF_MEASUREMENT` entries inside :data:`EKF_STATE`."""

_V_MEAS = EKF_MEASUREMENT.sl("v")
"""The velocity entries of :data:`EKF_MEASUREMENT` (the innovations the force drives)."""

_INFLATE_MARGIN = 2.0
"""An inflation scales the covariance by this times ``d2 / gate`` (then the inflated
distance is below the gate unless the measurement noise dominates) [-]."""


def _noise(config: EkfConfig, mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """Process noise density (15,) [per s] and measurement variance (9,) of ``config``."""
    c, ones = config, np.ones(3)
    force_noise = c.force_figures_n(mass_kg)[0]
    q = np.r_[
        c.position_noise**2 * ones,
        c.accel_noise**2 * ones,
        c.attitude_noise**2 * ones,
        c.rate_noise**2 * ones,
        force_noise**2 * ones,
    ]
    r = np.r_[c.meas_position_std**2 * ones, c.meas_velocity_std**2 * ones, c.meas_attitude_std**2 * ones]
    return q, r


def _limits(config: EkfConfig, mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper clamp of the state (15,) (infinite where there is none)."""
    n = EKF_STATE.size
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    force_max = config.force_figures_n(mass_kg)[2]
    for grp, lim in (("v", config.speed_max_mps), ("w", config.rate_max_rps), ("f_ext", force_max)):
        lo[EKF_STATE.sl(grp)], hi[EKF_STATE.sl(grp)] = -lim, lim
    for ang in ("roll", "pitch"):
        lo[EKF_STATE.idx(ang)], hi[EKF_STATE.idx(ang)] = -_TILT_LIMIT, _TILT_LIMIT
    return lo, hi


@dataclass(frozen=True)
class _FilterFunctions:
    """The CasADi functions of a filter (see :func:`_filter_functions`)."""

    predict: ca.Function
    """``[x; u; dt] -> [x_next; vec(F)]``: one RK4 step and its Jacobian."""
    step: ca.Function
    """``([x; vec(P); u; dt; z], [q; r; lo; hi]) -> [x_pred; vec(P_pred); x_upd; vec(P_upd); d2; nu_v]``."""
    jit: bool
    """``step`` is compiled C code."""


def _settings(config: EkfConfig, mass_kg: float) -> np.ndarray:
    """The second input of the fused step: noise densities, measurement variances, clamp."""
    return np.concatenate([*_noise(config, mass_kg), *_limits(config, mass_kg)])


class _ModelKey:
    """A vehicle as the filter's model sees it: equal when mass, drag and ``planner_attitude`` are.

    :func:`~terrainflight.vehicles.dynamics.ekf_model` uses nothing else, so vehicles that
    differ elsewhere (the NMPC's attitude model of a tau-mismatch run, limits, rotors)
    share one compilation.
    """

    __slots__ = ("key", "params")

    def __init__(self, params: VehicleParams):
        self.params = params
        af = params.airframe
        self.key = (af.mass_kg, af.drag_coefficient, params.planner_attitude)

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _ModelKey) and self.key == other.key


def _filter_functions(params: VehicleParams, jit: bool) -> _FilterFunctions:
    """The prediction and the fused step of ``params`` (built once per model, see :class:`_ModelKey`)."""
    return _build_filter_functions(_ModelKey(params), jit)


@functools.lru_cache(maxsize=8)
def _build_filter_functions(model: _ModelKey, jit: bool) -> _FilterFunctions:
    """Build (once per filter model in a process) the prediction and the fused step.

    The fused step is the same arithmetic as :meth:`DisturbanceEKF.predict`
    followed by :meth:`DisturbanceEKF.update` with every measurement entry
    finite and the measurement accepted: RK4 prediction, ``F P F' + Q dt``,
    clamp and symmetrize, innovation with wrapped angles, one linear solve for
    gain and Mahalanobis distance, Joseph-form covariance, clamp and symmetrize;
    and the normalized velocity innovations of the adaptation. The filter settings are
    an input (:func:`_settings`, the adaptive force noise included), so one compilation
    serves every configuration.
    """
    n, m = EKF_STATE.size, EKF_MEASUREMENT.size
    # one RK4 step over a variable dt: integrate dt * f over unit time
    xs = ca.SX.sym("x", n)
    us = ca.SX.sym("u", EKF_INPUT.size)
    dt = ca.SX.sym("dt")
    f = ekf_model(model.params)
    scaled = ca.Function("ekf_ode_scaled", [xs, us, dt], [dt * f(xs, us)], ["x", "u", "dt"], ["xdot"])
    # the yaw command taken within pi of the yaw (the attitude loop turns the short way;
    # both angles are wrapped, so across the cut they can be nearly 2 pi apart)
    yaw_i, cmd_i = EKF_STATE.idx("yaw"), EKF_INPUT.idx("yaw_cmd")
    u_near = ca.vertcat(us[:cmd_i], xs[yaw_i] + _wrap_sx(us[cmd_i] - xs[yaw_i]), us[cmd_i + 1 :])
    x_next = rk4_step(scaled, 1.0)(xs, u_near, dt)
    jac = ca.jacobian(x_next, xs)
    # one packed input and one packed output, called through a buffer
    predict = ca.Function(
        "ekf_predict",
        [ca.vertcat(xs, us, dt)],
        [ca.vertcat(x_next, ca.vec(ca.densify(jac)))],
        ["x_u_dt"],
        ["x_next_F"],
    )

    settings = ca.SX.sym("settings", 2 * n + m + n)
    q_density, r_diag = settings[:n], settings[n : n + m]
    lo, hi = settings[n + m : 2 * n + m], settings[2 * n + m :]

    def clamp(x: ca.SX) -> ca.SX:
        c = ca.fmin(ca.fmax(x, lo), hi)
        return ca.vertcat(c[:yaw_i], _wrap_sx(c[yaw_i]), c[yaw_i + 1 :])

    p_s = ca.SX.sym("P", n, n)
    z_s = ca.SX.sym("z", m)
    idx = _H_IDX.tolist()
    sel = ca.DM.zeros(m, n)  # H
    for row, col in enumerate(idx):
        sel[row, col] = 1.0
    r_mat = ca.diag(r_diag)
    p_pred = ca.mtimes([jac, p_s, jac.T]) + ca.diag(q_density) * dt
    p_pred = 0.5 * (p_pred + p_pred.T)
    x_pred = clamp(x_next)
    y = z_s - x_pred[idx]
    eta = EKF_MEASUREMENT.sl("eta")
    y = ca.vertcat(y[: eta.start], _wrap_sx(y[eta]), y[eta.stop :])
    pht = p_pred[:, idx]
    sol = ca.solve(pht[idx, :] + r_mat, ca.horzcat(pht.T, y))  # S^-1 [H P, y]
    gain = sol[:, :-1].T
    d2 = ca.dot(y, sol[:, -1])
    v_sl = EKF_MEASUREMENT.sl("v")
    nu = y[v_sl] / ca.sqrt(ca.diag(pht[idx, :] + r_mat)[v_sl])  # normalized velocity innovations
    i_kh = ca.DM.eye(n) - ca.mtimes(gain, sel)
    p_upd = ca.mtimes([i_kh, p_pred, i_kh.T]) + ca.mtimes([gain, r_mat, gain.T])  # Joseph form
    p_upd = 0.5 * (p_upd + p_upd.T)
    x_upd = clamp(x_pred + ca.mtimes(gain, y))
    args = [ca.vertcat(xs, ca.vec(p_s), us, dt, z_s), settings]
    outs = [ca.vertcat(x_pred, ca.vec(p_pred), x_upd, ca.vec(p_upd), d2, nu)]
    names = (["x_P_u_dt_z", "settings"], ["pred_upd_d2"])
    step = ca.Function("ekf_step", args, outs, *names, {"cse": True})
    if jit:
        try:
            # -O1: the step's generated code is long, -O2 compiles it for twice as long and runs
            # it no faster; the compiled library is cached on disk (_util.jit), built once per machine
            return _FilterFunctions(predict, compiled(step, ["-O1"]), True)
        except RuntimeError as exc:  # no C compiler: stay with CasADi's virtual machine
            reason = jit_failure_reason(exc)
            log.warning("EKF: JIT compilation unavailable (%s); using the interpreted step function", reason)
    return _FilterFunctions(predict, step, False)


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
    jit : bool, optional
        JIT-compile the fused :meth:`step` with the system C compiler (default True; without
        a compiler, or with False, it is interpreted: same results, slower). ``jit_active``
        tells which one runs.

    Attributes
    ----------
    jit_active : bool
        The fused :meth:`step` runs as compiled C code (False: CasADi's interpreter).
    n_rejected : int
        Measurements rejected by the gate (isolated outliers, and those the inflated
        covariance could not explain either).
    n_inflated : int
        Measurements taken after inflating the covariance (innovations that stayed large:
        a gust, a model error).
    n_reinit : int
        Re-initializations from the measurement after ``max_rejections`` rejections in a row
        (a diverged filter or a jump of the measurement; a gust does not cause one).
    n_restored : int
        Non-finite results replaced by the last good estimate.
    n_predict_skipped : int
        Predictions skipped for a non-finite input or time step.
    """

    def __init__(
        self,
        params: VehicleParams,
        config: EkfConfig | None = None,
        x0: np.ndarray | None = None,
        jit: bool = True,
    ):
        self.params = params
        self.config = config if config is not None else EkfConfig()
        n, m = EKF_STATE.size, EKF_MEASUREMENT.size
        self.n = n
        fns = _filter_functions(params, jit)
        self.jit_active = fns.jit
        c = self.config
        ones = np.ones(3)
        mass = params.airframe.mass_kg
        self._q_density, self._r_diag = _noise(c, mass)
        self._q_force_base = self._q_density[EKF_STATE.sl("f_ext")].copy()
        self._p0_diag = np.r_[
            c.meas_position_std**2 * ones,
            c.meas_velocity_std**2 * ones,
            c.meas_attitude_std**2 * ones,
            1.0 * ones,
            c.force_figures_n(mass)[1] ** 2 * ones,
        ]
        self._h_idx = _H_IDX
        self._q_diag = np.diag(self._q_density)
        self._R = np.diag(self._r_diag)
        self._eye = np.eye(n)
        self._angle_mask = np.zeros(m, dtype=bool)
        self._angle_mask[EKF_MEASUREMENT.sl("eta")] = True
        self._lo, self._hi = _limits(c, mass)
        self._yaw_i = EKF_STATE.idx("yaw")
        # the CasADi functions are called through fixed numpy buffers (no conversions)
        self._xud = np.zeros(n + EKF_INPUT.size + 1)
        self._pred_out = np.zeros(n + n * n)
        self._pred_buf, self._pred_eval = fns.predict.buffer()
        self._pred_buf.set_arg(0, memoryview(self._xud))
        self._pred_buf.set_res(0, memoryview(self._pred_out))
        self._step_in = np.zeros(n + n * n + EKF_INPUT.size + 1 + m)
        self._step_out = np.zeros(2 * (n + n * n) + 4)
        self._step_buf, self._step_eval = fns.step.buffer()
        self._step_settings = _settings(c, mass)
        self._step_buf.set_arg(0, memoryview(self._step_in))
        self._step_buf.set_arg(1, memoryview(self._step_settings))
        self._step_buf.set_res(0, memoryview(self._step_out))
        si, so = self._step_in, self._step_out
        self._in_x, self._in_P = si[:n], si[n : n + n * n].reshape(n, n, order="F")
        self._in_u, self._in_z = si[n + n * n : n + n * n + EKF_INPUT.size], si[-m:]
        self._in_dt = n + n * n + EKF_INPUT.size
        o = 2 * n + n * n
        self._out_x, self._out_P = so[n + n * n : o], so[o : o + n * n].reshape(n, n, order="F")
        self.n_predict_skipped = 0
        self.n_rejected = 0
        self.n_inflated = 0
        self.n_reinit = 0
        self.n_restored = 0
        self._consecutive_rejections = 0
        self._innov_mean = [0.0, 0.0, 0.0]  # normalized velocity innovations, averaged over adapt_time_s
        self._innov_square = [0.0, 0.0, 0.0]  # their squares, averaged alike
        self._force_scale = 1.0  # the factor the force noise carries now
        self._dt_since_update = 0.0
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

    @property
    def force_noise_scale(self) -> float:
        """Current adaptive factor on the force random-walk variance, in ``[1, force_noise_scale_max]``."""
        return float(self._q_diag[EKF_STATE.idx("fx"), EKF_STATE.idx("fx")] / self._q_force_base[0])

    def reset(self, measurement: np.ndarray | None = None, x: np.ndarray | None = None) -> None:
        """Re-initialize the estimate and the covariance (the adaptive force noise keeps its scale).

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
        x[self._yaw_i] = wrap_angles(x[self._yaw_i])
        return x

    def _adapt(self, nu: np.ndarray) -> None:
        """Fold normalized velocity innovations ``nu`` (3,) into the statistics; rescale the force noise.

        ``nu`` is ``y_v / sqrt(diag S_vv)``. For white innovations the squared running mean is
        the share ``w / (2 - w)`` of the running mean square (``w`` the averaging weight per
        update); a lagging force makes it up to 1. Their ratio, bounded to
        ``[1, force_noise_scale_max]``, scales the force random-walk variance of the next
        prediction.
        """
        c = self.config
        dt, self._dt_since_update = self._dt_since_update, 0.0
        if not (c.adapt_force_noise and dt > 0):
            return
        n = nu.tolist()  # three floats: plain arithmetic is cheaper than NumPy's at this size
        if not math.isfinite(n[0] + n[1] + n[2]):
            return
        w = -math.expm1(-dt / c.adapt_time_s)
        mean, square = self._innov_mean, self._innov_square
        for i in range(3):
            mean[i] += w * (n[i] - mean[i])
            square[i] += w * (n[i] * n[i] - square[i])
        total = square[0] + square[1] + square[2]
        bias_share = (mean[0] ** 2 + mean[1] ** 2 + mean[2] ** 2) / total if total > 0 else 0.0
        scale = min(max(bias_share * (2.0 - w) / w, 1.0), c.force_noise_scale_max)
        if scale == self._force_scale:
            return  # the noise is what it was (most steps: the scale rests at 1)
        self._force_scale = scale
        q = self._q_force_base * scale
        f_sl = EKF_STATE.sl("f_ext")
        self._q_density[f_sl] = q
        self._q_diag[f_sl, f_sl] = np.diag(q)
        self._step_settings[f_sl] = q  # the first block of the settings is the noise density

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
        buf[:n] = x
        buf[n:-1] = u
        buf[-1] = dt
        self._pred_eval()
        out = self._pred_out.copy()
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
        self._dt_since_update += dt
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
        y[ang] = wrap_angles(y[ang])
        v_rows = (np.cumsum(ok) - 1)[_V_MEAS][ok[_V_MEAS]]  # the velocity entries among those used
        P = self._P
        PHt = P[:, idx]
        S = PHt[idx, :] + R
        try:  # one factorization for the gain and the gate: S^-1 [H P, y]
            sol = np.linalg.solve(S, np.column_stack([PHt.T, y]))
        except np.linalg.LinAlgError:
            return UpdateResult(False, m, math.nan)
        d2 = float(y @ sol[:, -1])
        nu = y[v_rows] / np.sqrt(np.diag(S)[v_rows]) if v_rows.size == 3 else np.full(3, np.nan)
        threshold = self.config.gate_chi2 * m / EKF_MEASUREMENT.size
        inflated = False
        if not math.isfinite(d2):
            return self._reject(z, m, d2)
        if d2 > threshold:
            if self._consecutive_rejections + 1 < self.config.inflate_after:
                return self._reject(z, m, d2)
            # the innovations stay large: the model, not the sensor, is off -- inflate
            alpha = min(_INFLATE_MARGIN * d2 / threshold, self.config.inflate_max)
            P = alpha * P
            PHt = alpha * PHt
            S = PHt[idx, :] + R
            try:
                sol = np.linalg.solve(S, np.column_stack([PHt.T, y]))
            except np.linalg.LinAlgError:
                return self._reject(z, m, d2)
            d2_inflated = float(y @ sol[:, -1])
            if not (math.isfinite(d2_inflated) and d2_inflated <= threshold):
                return self._reject(z, m, d2)
            inflated = True
        self._consecutive_rejections = 0
        K = sol[:, :-1].T  # S symmetric: K = P H' S^-1
        x = self._x + K @ y
        I_KH = self._eye.copy()
        I_KH[:, idx] -= K
        P_new = I_KH @ P @ I_KH.T + K @ R @ K.T  # Joseph form
        accepted = self._accept(x, P_new)
        if accepted:
            self.n_inflated += int(inflated)
            self._adapt(nu)
        return UpdateResult(accepted, m, d2, inflated=inflated and accepted)

    def _reject(self, z: np.ndarray, m: int, d2: float) -> UpdateResult:
        """Count a gated measurement; re-initialize from it after ``max_rejections`` in a row."""
        self.n_rejected += 1
        self._consecutive_rejections += 1
        if self._consecutive_rejections >= self.config.max_rejections:
            self.n_reinit += 1
            log.warning(
                "EKF: %d measurements in a row rejected, not explained by a %g times inflated "
                "covariance either (d2=%.1f) -> re-initialized from the measurement",
                self._consecutive_rejections,
                self.config.inflate_max,
                d2,
            )
            self.reset(measurement=z, x=self._x)
            return UpdateResult(False, m, d2, reinitialized=True)
        return UpdateResult(False, m, d2)

    def step(self, u: np.ndarray, dt: float, measurement: np.ndarray) -> UpdateResult:
        """:meth:`predict` over ``dt`` [s] with ``u``, then :meth:`update` with ``measurement``.

        The usual case -- valid input and ``dt``, every measurement entry finite,
        the measurement accepted -- is one call of a compiled CasADi function;
        otherwise (or if its result is not finite) the two methods run one after
        the other. Either way the result is the same.

        Parameters
        ----------
        u : numpy.ndarray, shape (4,)
            :data:`EKF_INPUT` applied since the last step.
        dt : float
            Time since the last step [s].
        measurement : numpy.ndarray, shape (9,)
            :data:`EKF_MEASUREMENT`.

        Returns
        -------
        UpdateResult
            That of the update.
        """
        u = np.asarray(u, dtype=float).ravel()
        z = np.asarray(measurement, dtype=float).ravel()
        if u.size == EKF_INPUT.size and z.size == EKF_MEASUREMENT.size and dt > 0:
            self._in_x[:] = self._x
            self._in_P[:] = self._P
            self._in_u[:] = u
            self._step_in[self._in_dt] = dt
            self._in_z[:] = z
            if math.isfinite(float(self._step_in.sum())):  # NaN and inf propagate into the sum
                self._step_eval()
                d2, nu = float(self._step_out[-4]), self._step_out[-3:]
                if math.isfinite(float(self._step_out.sum())) and d2 <= self.config.gate_chi2:
                    self._x = self._out_x.copy()
                    self._P = self._out_P.copy()
                    self._good = (self._x, self._P)
                    self._consecutive_rejections = 0
                    self._dt_since_update += dt
                    self._adapt(nu)
                    return UpdateResult(True, EKF_MEASUREMENT.size, d2)
        self.predict(u, dt)
        return self.update(z)
