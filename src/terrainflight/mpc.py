"""Nonlinear MPC with real-time iteration (paper Sec. 4.2, Eq. 19-23).

The optimal control problem is discretized by multiple shooting on a grid of
``dt_s`` (0.1 s) with ``horizon`` (20) intervals; each interval is integrated
with explicit RK4 of :func:`terrainflight.vehicle.mpc_model`. The nonlinear
program is not solved to convergence: in the real-time iteration (RTI)
Gauss-Newton scheme every control step solves ONE structured QP,

* preparation phase -- the previous solution is shifted by the elapsed time,
  and the dynamics of all stages are linearized around it at once (a single
  CasADi function produces the QP matrices);
* feedback phase -- the new state estimate is embedded as the bound on the
  first state and the QP is solved (HPIPM, or qpOASES as an alternative),
  HPIPM warm-started from the shifted solution.

The per-stage linearization is JIT-compiled with the system C compiler when
``ControllerConfig.jit`` is set and a compiler exists (else interpreted).

The QP is written in absolute variables ``w = [x0 u0 x1 u1 ... x_N]`` with the
stage input ``u = [thrust, roll_cmd, pitch_cmd, s_vxy, s_vz, s_tilt]``, where
the ``s_*`` are slacks of the soft state bounds (Eq. 23b), so the QP stays
feasible whatever the state. The cost is Eq. 22 (times 1/2): diagonal state
and input weights, a terminal weight from a discrete Riccati solution at hover
(rotated into the heading of the terminal reference, so it is yaw invariant),
and L1 + L2 penalties on the slacks. Yaw is not optimized: it follows the
reference's yaw command, which enters the model as a parameter (Sec. 4).

Typical use::

    mpc = NMPC(params, ControllerConfig())
    mpc.set_reference(plan)                  # anything with .sample(t) and .duration
    cmd = mpc.step(t, x_est, f_ext)          # Command: thrust [m/s^2], 0..1, roll, pitch, yaw
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np
import scipy.linalg

from terrainflight.config import ControllerConfig
from terrainflight.layout import Group, Layout
from terrainflight.vehicle import (
    EKF_INPUT,
    EKF_STATE,
    GRAVITY,
    MPC_INPUT,
    MPC_PARAM,
    MPC_STATE,
    PLANNER_INPUT,
    PLANNER_STATE,
    VehicleParams,
    euler_to_quat,
    mpc_model,
    rk4_step,
)

log = logging.getLogger(__name__)

QP_STAGE_INPUT = Layout(
    "mpc_qp_stage_input",
    (
        *MPC_INPUT.groups,
        Group("s_vxy", ("s_vxy",), "m/s", "slack of the horizontal speed bound"),
        Group("s_vz", ("s_vz",), "m/s", "slack of the vertical speed bound"),
        Group("s_tilt", ("s_tilt",), "rad", "slack of the roll and pitch bound"),
    ),
)
"""Decision variables of one QP stage besides the state: the inputs of Eq. 20 and three slacks."""

_SLACKS = ("s_vxy", "s_vz", "s_tilt")
_SOFT = (("vx", "s_vxy"), ("vy", "s_vxy"), ("vz", "s_vz"), ("roll", "s_tilt"), ("pitch", "s_tilt"))
"""(state entry, slack) pairs of the soft state bounds; each gives an upper and a lower row."""


# --------------------------------------------------------------------------- #
# References
# --------------------------------------------------------------------------- #
@runtime_checkable
class Reference(Protocol):
    """What the NMPC tracks: the planner's ``Plan`` satisfies this.

    ``sample(t)`` returns the reference state (:data:`PLANNER_STATE`, shape
    (15,)) and input (:data:`PLANNER_INPUT`, shape (7,)) at time ``t`` [s];
    ``duration`` [s] is the time after which the reference is held.
    """

    @property
    def duration(self) -> float:  # pragma: no cover - protocol
        """Length of the reference [s]."""
        ...

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - protocol
        """Reference state and input at ``t`` [s]."""
        ...


@dataclass(frozen=True)
class HoverReference:
    """A constant reference: hover (or go to) ``position`` [m, ENU] with heading ``yaw`` [rad]."""

    position: tuple[float, float, float]
    yaw: float = 0.0

    @property
    def duration(self) -> float:
        """A hover reference never ends [s]."""
        return math.inf

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Hover state and input, independent of ``t``."""
        x = PLANNER_STATE.pack(p=self.position, eta=[0.0, 0.0, self.yaw])
        u = PLANNER_INPUT.pack(thrust=GRAVITY, eta_cmd=[0.0, 0.0, self.yaw])
        return x, u

    def sample_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorized :meth:`sample`: shapes (m, 15) and (m, 7) for ``t`` (m,)."""
        x, u = self.sample(0.0)
        m = np.atleast_1d(t).size
        return np.tile(x, (m, 1)), np.tile(u, (m, 1))


# --------------------------------------------------------------------------- #
# Results
# --------------------------------------------------------------------------- #
class StepStatus(StrEnum):
    """How the command of one control step was obtained."""

    OK = "ok"
    """The QP of this step was solved."""
    FALLBACK = "fallback"
    """The QP failed or gave NaN: the shifted previous solution was used."""
    HOVER = "hover"
    """Too many consecutive failures: re-initialized, level hover commanded."""


@dataclass(frozen=True)
class Command:
    """The setpoint of one control step.

    Attributes
    ----------
    t : float
        Time of the step [s].
    thrust_mps2 : float
        Mass-normalized collective thrust [m/s^2].
    thrust_normalized : float
        The same through the hover-thrust mapping, 0..1 (PX4 ``SET_ATTITUDE_TARGET``).
    roll_cmd, pitch_cmd, yaw_cmd : float
        Attitude commands [rad], Z-Y-X Euler angles in the ENU/FLU convention.
    status : StepStatus
    prep_time_s, feedback_time_s : float
        Wall time of the preparation and the feedback phase [s].
    qp_iterations : int
        Iterations of the QP solver (0 if it did not run).
    """

    t: float
    thrust_mps2: float
    thrust_normalized: float
    roll_cmd: float
    pitch_cmd: float
    yaw_cmd: float
    status: StepStatus
    prep_time_s: float
    feedback_time_s: float
    qp_iterations: int

    @property
    def solve_time_s(self) -> float:
        """Wall time of the whole RTI step [s]."""
        return self.prep_time_s + self.feedback_time_s

    def mpc_input(self) -> np.ndarray:
        """The command as an :data:`MPC_INPUT` vector, shape (3,)."""
        return MPC_INPUT.pack(thrust=self.thrust_mps2, att_cmd=[self.roll_cmd, self.pitch_cmd])

    def ekf_input(self) -> np.ndarray:
        """The command as an :data:`EKF_INPUT` vector, shape (4,)."""
        return EKF_INPUT.pack(thrust=self.thrust_mps2, eta_cmd=[self.roll_cmd, self.pitch_cmd, self.yaw_cmd])

    def quaternion_ned_frd(self) -> np.ndarray:
        """The attitude command as PX4 wants it: quaternion (w, x, y, z), local NED to body FRD.

        With Z-Y-X angles, ENU/FLU -> NED/FRD keeps roll, negates pitch and maps yaw to
        pi/2 - yaw (heading from north, clockwise).
        """
        return euler_to_quat(
            np.array([self.roll_cmd, -self.pitch_cmd, wrap_angle(math.pi / 2 - self.yaw_cmd)])
        )


@dataclass
class MpcStats:
    """Running counters of an :class:`NMPC` (mutable; reset with :meth:`NMPC.reset`)."""

    steps: int = 0
    qp_failures: int = 0
    fallbacks: int = 0
    reinits: int = 0
    consecutive_failures: int = 0
    solve_times_s: list[float] = field(default_factory=list)

    def solve_time_ms(self) -> dict[str, float]:
        """``p50``, ``p99`` and ``max`` of the per-step RTI time [ms] (NaN before any step)."""
        if not self.solve_times_s:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan}
        ms = 1e3 * np.asarray(self.solve_times_s)
        return {
            "p50": float(np.percentile(ms, 50)),
            "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max()),
        }


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [-pi, pi) [rad]."""
    return (a + math.pi) % (2 * math.pi) - math.pi


_EKF_TO_MPC = np.array([EKF_STATE.idx(label) for label in MPC_STATE.labels])
"""Indices of the :data:`MPC_STATE` entries (p, v, eta) inside :data:`EKF_STATE`."""


def mpc_state_of(x: np.ndarray) -> np.ndarray:
    """An :data:`MPC_STATE` vector from an MPC or EKF state vector, shape (9,)."""
    x = np.asarray(x, dtype=float).ravel()
    if x.size == MPC_STATE.size:
        return x
    if x.size == EKF_STATE.size:
        return x[_EKF_TO_MPC]
    raise ValueError(f"state of size {x.size}: expected {MPC_STATE.size} (mpc_state) or {EKF_STATE.size}")


# --------------------------------------------------------------------------- #
# The controller
# --------------------------------------------------------------------------- #
class NMPC:
    """Real-time-iteration NMPC of the translational dynamics.

    Parameters
    ----------
    params : VehicleParams
        Vehicle; ``mpc_attitude`` and ``mpc_limits`` are used.
    config : ControllerConfig
        Rate, grid, horizon, weights, QP solver.
    reference : Reference, optional
        What to track; default hover at the first state given to :meth:`step`.

    Notes
    -----
    Everything symbolic is built once here; a control step only evaluates the
    preparation function and calls the QP solver with new numbers.
    """

    def __init__(
        self,
        params: VehicleParams,
        config: ControllerConfig | None = None,
        reference: Reference | None = None,
    ) -> None:
        self.params = params
        self.config = config if config is not None else ControllerConfig()
        self.N = self.config.horizon
        self.dt = self.config.dt_s
        self.nx = MPC_STATE.size
        self.nu = QP_STAGE_INPUT.size
        self.stats = MpcStats()
        self._x_ref_now: np.ndarray | None = None
        self._reference: Reference | None = reference
        t0 = time.perf_counter()
        self.nw = self.N * (self.nx + self.nu) + self.nx
        self._layout_data()
        self._build()
        self.build_time_s = time.perf_counter() - t0
        self._w: ca.DM | None = None  # last solution (absolute variables), kept as DM
        self._w_np: np.ndarray | None = None
        self._t_w = math.nan  # time of its first node [s]
        self._prepared: dict[str, object] | None = None
        self._last_x = np.zeros(self.nx)
        self._data = np.zeros(self._nd)
        self._zero_w = ca.DM.zeros(self.nw)
        self._yaw_i = MPC_STATE.idx("yaw")
        self._u0_idx = np.arange(self._uo(0), self._uo(0) + MPC_INPUT.size)
        self._node_times = np.arange(self.N + 1) * self.dt

    # ----------------------------------------------------------------- build
    def _xo(self, k: int) -> int:
        return k * (self.nx + self.nu)

    def _uo(self, k: int) -> int:
        return k * (self.nx + self.nu) + self.nx

    def _build(self) -> None:
        cfg, lim, N, nx, nu = self.config, self.params.mpc_limits, self.N, self.nx, self.nu
        ctrl = MPC_INPUT.size
        F = self._F = rk4_step(mpc_model(self.params), self.dt)
        npar = MPC_PARAM.size

        # --- one shooting interval, linearized: x+ ~ A x + B u - c  (one CasADi function, mapped)
        xs_, us_, ps_ = ca.SX.sym("x", nx), ca.SX.sym("u", ctrl), ca.SX.sym("p", npar)
        xn = F(xs_, us_, ps_)
        a_k, b_k = ca.jacobian(xn, xs_), ca.jacobian(xn, us_)
        c_k = ca.mtimes(a_k, xs_) + ca.mtimes(b_k, us_) - xn
        stage_outs = [ca.densify(a_k), ca.densify(b_k), c_k]
        stage = ca.Function("mpc_stage_lin", [xs_, us_, ps_], stage_outs, {"cse": True})
        self.jit_active = False
        if cfg.jit:
            try:
                jit_opts = {"flags": ["-O2"], "verbose": False}
                stage_jit = ca.Function(
                    "mpc_stage_lin",
                    [xs_, us_, ps_],
                    stage_outs,
                    {"cse": True, "jit": True, "compiler": "shell", "jit_options": jit_opts},
                )
                stage_jit(MPC_STATE.pack(), MPC_INPUT.pack(thrust=GRAVITY), MPC_PARAM.pack())
                stage, self.jit_active = stage_jit, True
            except RuntimeError as exc:  # no C compiler: stay with CasADi's virtual machine
                log.warning(
                    "NMPC: JIT compilation unavailable (%s); using the interpreted stage function", exc
                )
        stage_map = stage.map(N)

        # --- the QP's constraint matrix from the stage blocks: [A_k B_k -I] gaps, soft-bound rows
        soft_max = {
            "vx": lim.vxy_max_mps,
            "vy": lim.vxy_max_mps,
            "vz": lim.vz_max_mps,
            "roll": math.radians(lim.tilt_max_deg),
            "pitch": math.radians(lim.tilt_max_deg),
        }
        n_soft = len(_SOFT)
        w = ca.SX.sym("w", self.nw)
        a_blk = ca.SX.sym("a_blk", nx, nx * N)
        b_blk = ca.SX.sym("b_blk", nx, ctrl * N)
        rows: list[ca.SX] = []
        for k in range(N):
            xk, uk = w[self._xo(k) : self._xo(k) + nx], w[self._uo(k) : self._uo(k) + nu]
            xk1 = w[self._xo(k + 1) : self._xo(k + 1) + nx]
            rows.append(
                ca.mtimes(a_blk[:, k * nx : (k + 1) * nx], xk)
                + ca.mtimes(b_blk[:, k * ctrl : (k + 1) * ctrl], uk[:ctrl])
                - xk1
            )
            if k >= 1:  # soft state bounds on nodes 1..N-1: x - s <= max and x + s >= -max
                rows.append(ca.vertcat(*[xk[MPC_STATE.idx(s)] - uk[QP_STAGE_INPUT.idx(c)] for s, c in _SOFT]))
                rows.append(ca.vertcat(*[xk[MPC_STATE.idx(s)] + uk[QP_STAGE_INPUT.idx(c)] for s, c in _SOFT]))
        jac = ca.jacobian(ca.vertcat(*rows), w)
        assemble = ca.Function("mpc_assemble", [a_blk, b_blk], [jac])

        # --- cost weights: 1/2 (w - w_ref)' H (w - w_ref) + l1 * slacks  (Eq. 22)
        wt = cfg.weights
        q = np.r_[wt.position, wt.velocity, wt.attitude, 1e-6]
        r = np.r_[wt.thrust, wt.attitude_cmd]
        self._terminal0 = self._terminal_weight(np.diag(q), np.diag(r))
        stage_diag = np.r_[q, r, [wt.slack_l2] * len(_SLACKS)]
        lin_cost = np.zeros(self.nw)
        for k in range(N):
            for s in _SLACKS:
                lin_cost[self._uo(k) + QP_STAGE_INPUT.idx(s)] = wt.slack_l1
        yaw_n = ca.SX.sym("yaw_terminal")
        w_ref_s = ca.SX.sym("w_ref", self.nw)
        cy, sy = ca.cos(yaw_n), ca.sin(yaw_n)
        rz_t = ca.vertcat(ca.horzcat(cy, sy, 0), ca.horzcat(-sy, cy, 0), ca.horzcat(0, 0, 1))
        to_heading = ca.diagcat(rz_t, rz_t, ca.SX.eye(3))
        p_n = to_heading.T @ ca.DM(self._terminal0) @ to_heading
        hess = ca.diagcat(*([ca.SX(ca.diag(ca.DM(stage_diag)))] * N), p_n)
        cost = ca.Function("mpc_cost", [yaw_n, w_ref_s], [hess, -ca.mtimes(hess, w_ref_s) + ca.DM(lin_cost)])

        # --- hat-function weights that shift a node sequence by `shift` intervals
        s_sym = ca.SX.sym("shift")
        hat = ca.SX(N + 2, N + 1)
        for k in range(N + 1):
            s_k = ca.fmin(k + s_sym, N + 1)
            for j in range(N + 2):
                hat[j, k] = ca.fmax(0, 1 - ca.fabs(s_k - j))
        hat_fn = ca.Function("mpc_shift_weights", [s_sym], [hat])

        # --- the preparation function (MX): shift, linearize all stages, assemble the QP
        w_prev = ca.MX.sym("w_prev", self.nw)
        d = ca.MX.sym("step_data", self._nd)
        shift, reinit = d[self._d_shift], d[self._d_reinit]
        f_ext, x_last = d[self._d_f], d[self._d_x]
        # the reference as sampled: rows of PLANNER_STATE / PLANNER_INPUT, one column per node
        xs_ref = ca.reshape(d[self._d_xs], PLANNER_STATE.size, N + 1)
        us_ref = ca.reshape(d[self._d_us], PLANNER_INPUT.size, N + 1)
        # yaw commands unwrapped continuously, the first within pi of the current yaw (anchor)
        raw = us_ref[PLANNER_INPUT.idx("yaw_cmd"), :]
        steps = ca.horzcat(raw[0] - d[self._d_anchor], raw[1:] - raw[:-1])
        yaw_cmd = ca.transpose(d[self._d_anchor] + ca.cumsum(ca.atan2(ca.sin(steps), ca.cos(steps))))
        ps = PLANNER_STATE
        x_ref = ca.vertcat(
            xs_ref[ps.sl("p"), :], xs_ref[ps.sl("v"), :], xs_ref[ps.idx("roll") : ps.idx("pitch") + 1, :]
        )
        x_ref = ca.vertcat(x_ref, ca.transpose(yaw_cmd))
        u_ref = ca.vertcat(us_ref[self._planner_u_idx.tolist(), :N], ca.MX.zeros(nu - ctrl, N))
        w_ref = ca.reshape(ca.vertcat(x_ref, ca.horzcat(u_ref, ca.MX.zeros(nu, 1))), -1, 1)[: self.nw]
        stage_par = ca.vertcat(ca.repmat(f_ext, 1, N), ca.transpose(yaw_cmd[:N]))
        z = ca.reshape(ca.vertcat(w_prev, ca.MX.zeros(nu)), nx + nu, N + 1)
        x_prev, u_prev = z[:nx, :], z[nx:, :N]
        x_after = F(x_prev[:, N], u_prev[:ctrl, N - 1], stage_par[:, N - 1])
        x_ext = ca.horzcat(x_prev, x_after)
        u_ext = ca.horzcat(u_prev, u_prev[:, N - 1], u_prev[:, N - 1])
        hw = hat_fn(shift)
        z_s = ca.vertcat(ca.mtimes(x_ext, hw), ca.horzcat(ca.mtimes(u_ext, hw[:, :N]), ca.MX.zeros(nu, 1)))
        shifted = ca.reshape(z_s, -1, 1)[: self.nw]
        w_bar = ca.if_else(reinit > 0.5, ca.vertcat(x_last, w_ref[nx:]), shifted)
        z_b = ca.reshape(ca.vertcat(w_bar, ca.MX.zeros(nu)), nx + nu, N + 1)
        a_all, b_all, c_all = stage_map(z_b[:nx, :N], z_b[nx : nx + ctrl, :N], stage_par)
        a_qp = assemble(a_all, b_all)
        soft_lo = ca.DM([-math.inf] * n_soft + [-soft_max[s] for s, _ in _SOFT])
        soft_hi = ca.DM([soft_max[s] for s, _ in _SOFT] + [math.inf] * n_soft)
        lba_parts: list[ca.MX] = []
        uba_parts: list[ca.MX] = []
        for k in range(N):
            lba_parts.append(c_all[:, k])
            uba_parts.append(c_all[:, k])
            if k >= 1:
                lba_parts.append(soft_lo)
                uba_parts.append(soft_hi)
        h_qp, g_qp = cost(yaw_cmd[N], w_ref)
        self._prep = ca.Function(
            "mpc_prep",
            [w_prev, d],
            [a_qp, h_qp, g_qp, ca.vertcat(*lba_parts), ca.vertcat(*uba_parts), w_bar],
            ["w_prev", "step_data"],
            ["a", "h", "g", "lba", "uba", "w_bar"],
        )

        # --- the QP solver, built once for this sparsity
        ng = [0] + [2 * n_soft] * (N - 1) + [0]
        if cfg.qp_solver == "hpipm":
            opts: dict[str, object] = {
                "N": N,
                "nx": [nx] * (N + 1),
                "nu": [nu] * N + [0],
                "ng": ng,
                # finite stand-in for the one-sided bounds: 1e8 (the default) keeps the
                # complementarity residual from converging; every real bound here is < 1e2
                "inf": 1e4,
                "hpipm": {
                    "mode": cfg.hpipm_mode,
                    "iter_max": cfg.qp_max_iter,
                    # start the interior point from the shifted previous solution (x0 below):
                    # 3-5 iterations instead of 11-13 in closed loop
                    "warm_start": int(cfg.qp_warm_start),
                    **{f"res_{r}_max": cfg.qp_tol for r in "gbdm"},
                },
            }
        else:
            opts = {"printLevel": "none", "nWSR": 10 * cfg.qp_max_iter, "sparse": True}
        opts["error_on_fail"] = False
        self._qp = ca.conic("mpc_qp", cfg.qp_solver, {"h": hess.sparsity(), "a": jac.sparsity()}, opts)

        # --- variable bounds: inputs hard (Eq. 23a), slacks >= 0, x0 embedded per step
        lbx = np.full(self.nw, -math.inf)
        ubx = np.full(self.nw, math.inf)
        tilt = math.radians(lim.tilt_max_deg)
        u_lo = np.r_[lim.thrust_min_mps2, -tilt, -tilt, 0.0, 0.0, 0.0]
        u_hi = np.r_[lim.thrust_max_mps2, tilt, tilt, math.inf, math.inf, math.inf]
        for k in range(N):
            lbx[self._uo(k) : self._uo(k) + nu] = u_lo
            ubx[self._uo(k) : self._uo(k) + nu] = u_hi
        for s in _SLACKS:  # node 0 has no state bound, hence no slack
            lbx[self._uo(0) + QP_STAGE_INPUT.idx(s)] = ubx[self._uo(0) + QP_STAGE_INPUT.idx(s)] = 0.0
        x0 = ca.SX.sym("x0", nx)
        self._embed = ca.Function(
            "mpc_embed",
            [x0],
            [ca.vertcat(x0, ca.DM(lbx[nx:])), ca.vertcat(x0, ca.DM(ubx[nx:]))],
            ["x0"],
            ["lbx", "ubx"],
        )
        self._u_lo, self._u_hi = u_lo[:ctrl], u_hi[:ctrl]

    def _layout_data(self) -> None:
        """Offsets of the per-step data vector.

        ``[shift, reinit, f_ext (3), x_last (9), yaw anchor, reference states (N+1) x 15,
        reference inputs (N+1) x 7]``, the reference exactly as ``sample_many`` returns it
        (row-major), so Python only copies it in.
        """
        N, nx = self.N, self.nx
        self._d_shift, self._d_reinit = 0, 1
        self._d_f = slice(2, 5)
        self._d_x = slice(5, 5 + nx)
        self._d_anchor = 5 + nx
        o = 6 + nx
        self._d_xs = slice(o, o + (N + 1) * PLANNER_STATE.size)
        o = self._d_xs.stop
        self._d_us = slice(o, o + (N + 1) * PLANNER_INPUT.size)
        self._nd = self._d_us.stop
        # where states and inputs sit inside w = [x0 u0 x1 u1 ... xN]
        stride = nx + self.nu
        self._ref_x_idx = np.concatenate([k * stride + np.arange(nx) for k in range(N + 1)])
        self._ref_u_idx = np.concatenate([k * stride + nx + np.arange(MPC_INPUT.size) for k in range(N)])
        self._planner_u_idx = np.array(
            [PLANNER_INPUT.idx("thrust"), PLANNER_INPUT.idx("roll_cmd"), PLANNER_INPUT.idx("pitch_cmd")]
        )
        self._planner_yaw_cmd_i = PLANNER_INPUT.idx("yaw_cmd")

    def _terminal_weight(self, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Terminal weight at hover, heading 0: Riccati solution or scaled Q, shape (9, 9)."""
        wt = self.config.weights
        if wt.terminal == "riccati":
            x_h = MPC_STATE.pack()
            u_h = MPC_INPUT.pack(thrust=GRAVITY)
            p_h = MPC_PARAM.pack()
            xs, us = ca.SX.sym("x", self.nx), ca.SX.sym("u", MPC_INPUT.size)
            xn = self._F(xs, us, ca.DM(p_h))
            lin = ca.Function("mpc_hover_lin", [xs, us], [ca.jacobian(xn, xs), ca.jacobian(xn, us)])
            a, b = (np.asarray(m, dtype=float) for m in lin(x_h, u_h))
            try:
                p = scipy.linalg.solve_discrete_are(a, b, q, r)
                return wt.terminal_scale * 0.5 * (p + p.T)
            except (np.linalg.LinAlgError, ValueError) as exc:  # pragma: no cover - defensive
                log.warning("Riccati terminal weight failed (%s); using scaled Q", exc)
        return wt.terminal_scale * q

    # ------------------------------------------------------------ interface
    @property
    def terminal_weight(self) -> np.ndarray:
        """Terminal weight of Eq. 22 at heading 0, shape (9, 9) (rotated with the terminal yaw)."""
        return self._terminal0.copy()

    @property
    def reference(self) -> Reference | None:
        """The reference being tracked."""
        return self._reference

    def set_reference(self, reference: Reference) -> None:
        """Track ``reference`` from the next step on (the warm start is kept)."""
        self._reference = reference

    def reset(self) -> None:
        """Forget the warm start and the counters."""
        self._w = None
        self._w_np = None
        self._t_w = math.nan
        self._prepared = None
        self.stats = MpcStats()

    def _solution(self) -> np.ndarray | None:
        if self._w is None:
            return None
        if self._w_np is None:
            self._w_np = np.asarray(self._w, dtype=float).ravel()
        return self._w_np

    def predicted_states(self) -> np.ndarray:
        """States of the last solution, shape (N+1, 9) in :data:`MPC_STATE` (NaN before any step)."""
        w = self._solution()
        if w is None:
            return np.full((self.N + 1, self.nx), math.nan)
        return w[self._ref_x_idx].reshape(self.N + 1, self.nx)

    def predicted_inputs(self) -> np.ndarray:
        """Inputs of the last solution, shape (N, 3) in :data:`MPC_INPUT` (NaN before any step)."""
        w = self._solution()
        if w is None:
            return np.full((self.N, MPC_INPUT.size), math.nan)
        return w[self._ref_u_idx].reshape(self.N, MPC_INPUT.size)

    def step(self, t: float, x_est: np.ndarray, f_ext: np.ndarray | None = None) -> Command:
        """One control step: preparation, then feedback.

        Parameters
        ----------
        t : float
            Current time [s] (reference time).
        x_est : numpy.ndarray, shape (9,) or (15,)
            State estimate in :data:`MPC_STATE` or :data:`EKF_STATE`.
        f_ext : numpy.ndarray, shape (3,), optional
            External force estimate [N, ENU]; zero if None.

        Returns
        -------
        Command
        """
        x = mpc_state_of(x_est)
        if math.isfinite(float(x.sum())):
            self._last_x = x.copy()
        if self._prepared is None or self._prepared["t"] != t:
            self.prepare(t, f_ext, yaw_now=float(x[self._yaw_i]))
        return self.feedback(x)

    @property
    def reference_now(self) -> np.ndarray | None:
        """Reference state (:data:`PLANNER_STATE`, shape (15,)) at the last prepared time, or None."""
        return self._x_ref_now

    def prepare(self, t: float, f_ext: np.ndarray | None = None, yaw_now: float | None = None) -> None:
        """Preparation phase: shift the last solution to ``t`` and linearize all stages.

        Parameters
        ----------
        t : float
            Time the next feedback refers to [s].
        f_ext : numpy.ndarray, shape (3,), optional
            External force [N] held over the horizon.
        yaw_now : float, optional
            Current yaw [rad]; the yaw commands are unwrapped to lie within pi of it.
        """
        tic = time.perf_counter()
        N = self.N
        if self._reference is None:
            lx = self._last_x
            self._reference = HoverReference(tuple(lx[MPC_STATE.sl("p")]), float(lx[self._yaw_i]))
        ref = self._reference
        t_end = ref.duration
        times = np.minimum(t + self._node_times, t_end)
        many = getattr(ref, "sample_many", None)
        if many is not None:  # vectorized sampling (the planner's Plan has it)
            xs, us = many(times)
        else:
            pairs = [ref.sample(float(tk)) for tk in times]
            xs, us = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
        yaw0 = float(us[0][self._planner_yaw_cmd_i])
        self._x_ref_now = xs[0]
        d = self._data
        shift = (t - self._t_w) / self.dt if self._w is not None else math.nan
        reinit = not (0.0 <= shift <= N / 2)
        d[self._d_shift] = 0.0 if reinit else shift
        d[self._d_reinit] = 1.0 if reinit else 0.0
        d[self._d_f] = np.zeros(3) if f_ext is None else np.asarray(f_ext, dtype=float).ravel()[:3]
        d[self._d_x] = self._last_x
        d[self._d_anchor] = yaw_now if yaw_now is not None and math.isfinite(yaw_now) else yaw0
        d[self._d_xs] = np.ravel(xs)
        d[self._d_us] = np.ravel(us)
        finite = math.isfinite(float(d.sum()))  # NaN and inf propagate into the sum
        w_prev = self._w if (self._w is not None and not reinit) else self._zero_w
        out = self._prep(w_prev, d.reshape(-1, 1)) if finite else None
        self._prepared = {
            "t": t,
            "qp": out,
            "yaw_cmd": wrap_angle(yaw0),
            "time": time.perf_counter() - tic,
        }

    def feedback(self, x_est: np.ndarray) -> Command:
        """Feedback phase: embed ``x_est`` (shape (9,) or (15,)) and solve the prepared QP."""
        if self._prepared is None:
            raise RuntimeError("NMPC.feedback called before prepare")
        tic = time.perf_counter()
        prep = self._prepared
        self._prepared = None
        x = mpc_state_of(x_est)
        x_ok = math.isfinite(float(x.sum()))
        if x_ok:
            self._last_x = x.copy()
        qp_in = prep["qp"]
        self.stats.steps += 1
        iters = 0
        reason = ""
        sol_w = None
        if not x_ok:
            reason = "non-finite state estimate"
        elif qp_in is None:
            reason = "non-finite QP data (external force or reference)"
        else:
            a, h, g, lba, uba, w_bar = qp_in  # type: ignore[misc]
            lbx, ubx = self._embed(x.reshape(-1, 1))
            sol = self._qp(h=h, g=g, a=a, lba=lba, uba=uba, lbx=lbx, ubx=ubx, x0=w_bar)
            qst = self._qp.stats()
            iters = int(qst.get("iter_count", 0) or 0)
            cand = sol["x"]
            cand_np = np.asarray(cand, dtype=float).ravel()
            if not qst.get("success", False):
                reason = f"QP solver failed (status {qst.get('return_status', 'unknown')})"
            elif not math.isfinite(float(cand_np.sum())):
                reason = "QP solution is not finite"
            else:
                sol_w = cand
        t = float(prep["t"])  # type: ignore[arg-type]
        if sol_w is not None:
            status = StepStatus.OK
            self.stats.consecutive_failures = 0
            self._w, self._w_np, self._t_w = sol_w, cand_np, t
            u = cand_np[self._u0_idx]
        else:
            self.stats.qp_failures += 1
            self.stats.consecutive_failures += 1
            if self.stats.consecutive_failures >= self.config.max_consecutive_failures:
                status = StepStatus.HOVER
                self.stats.reinits += 1
                self.stats.consecutive_failures = 0
                log.warning(
                    "NMPC t=%.3f s: %s; %d failures in a row -> re-initialized, hover commanded (re-init #%d)",
                    t,
                    reason,
                    self.config.max_consecutive_failures,
                    self.stats.reinits,
                )
                hover = self._hover_guess(self._last_x)
                self._w, self._w_np, self._t_w = ca.DM(hover), hover, t
                u = MPC_INPUT.pack(thrust=GRAVITY)
            else:
                status = StepStatus.FALLBACK
                self.stats.fallbacks += 1
                log.warning(
                    "NMPC t=%.3f s: %s; using the shifted previous solution (fallback #%d, %d in a row)",
                    t,
                    reason,
                    self.stats.fallbacks,
                    self.stats.consecutive_failures,
                )
                w_bar_np = None if qp_in is None else np.asarray(qp_in[5], dtype=float).ravel()  # type: ignore[index]
                if w_bar_np is not None and np.all(np.isfinite(w_bar_np)):
                    self._w, self._w_np, self._t_w = qp_in[5], w_bar_np, t  # type: ignore[index]
                    u = w_bar_np[self._u0_idx]
                else:  # nothing usable this step: hold the previous solution, shifted next time
                    prev = self._solution()
                    shift = (t - self._t_w) / self.dt if prev is not None else math.nan
                    if prev is not None and 0.0 <= shift < self.N - 1:
                        k = min(round(shift), self.N - 1)
                        u = prev[self._uo(k) : self._uo(k) + MPC_INPUT.size]
                    else:
                        u = MPC_INPUT.pack(thrust=GRAVITY)
        u = np.clip(u, self._u_lo, self._u_hi)
        fb_time = time.perf_counter() - tic
        prep_time = float(prep["time"])  # type: ignore[arg-type]
        self.stats.solve_times_s.append(prep_time + fb_time)
        thrust = float(u[0])
        return Command(
            t=t,
            thrust_mps2=thrust,
            thrust_normalized=self.normalized_thrust(thrust),
            roll_cmd=float(u[1]),
            pitch_cmd=float(u[2]),
            yaw_cmd=float(prep["yaw_cmd"]),  # type: ignore[arg-type]
            status=status,
            prep_time_s=prep_time,
            feedback_time_s=fb_time,
            qp_iterations=iters,
        )

    def normalized_thrust(self, thrust_mps2: float) -> float:
        """Map thrust [m/s^2] to 0..1 with the hover-thrust estimate (linear through hover)."""
        return min(max(self.config.hover_thrust * thrust_mps2 / GRAVITY, 0.0), 1.0)

    def _hover_guess(self, x: np.ndarray) -> np.ndarray:
        """Hover at the position of ``x`` as a full trajectory guess."""
        x_h = MPC_STATE.pack(p=x[MPC_STATE.sl("p")], eta=[0.0, 0.0, x[MPC_STATE.idx("yaw")]])
        u_h = QP_STAGE_INPUT.pack(thrust=GRAVITY)
        w = np.empty(self.nw)
        for k in range(self.N + 1):
            w[self._xo(k) : self._xo(k) + self.nx] = x_h
            if k < self.N:
                w[self._uo(k) : self._uo(k) + self.nu] = u_h
        return w
