"""Nonlinear MPC with real-time iteration (paper Sec. 4.2, Eq. 19-23).

The optimal control problem is discretized by multiple shooting on a grid of
``dt_s`` (0.1 s) with ``horizon`` (20) intervals; each interval is integrated
with explicit RK4 of :func:`terrainflight.vehicles.dynamics.mpc_model`. The nonlinear
program is not solved to convergence: in the real-time iteration (RTI)
Gauss-Newton scheme every control step solves ONE structured QP,

* preparation phase -- the previous solution is shifted by the elapsed time,
  and the dynamics of all stages are linearized around it at once (a single
  CasADi function produces the QP matrices);
* feedback phase -- the new state estimate is embedded as the bound on the
  first state and the QP is solved (HPIPM, or qpOASES as an alternative),
  HPIPM warm-started from the shifted solution. The QP belongs to a back-end
  object of :mod:`terrainflight.control.qp`, picked by its ``qp_backend_for``.

The per-stage linearization is JIT-compiled with the system C compiler when
``ControllerConfig.jit`` is set and a compiler exists (else interpreted).

Built once per process and structure: the CasADi functions (the linearization and the
preparation, and what the QP back-end makes of them) depend only on the horizon, the grid
and the weights; the vehicle's numbers -- mass, drag, K and tau of
:func:`~terrainflight.vehicles.dynamics.mpc_model_parametric`, the soft bounds and the
terminal weight -- are an input of the preparation, the input bounds numbers of the QP.
A second :class:`NMPC` for another vehicle or another mismatch of the same structure
compiles nothing (:func:`core_builds` counts the builds; :func:`clear_compiled` forgets them).

The QP is written in absolute variables ``w = [x0 u0 x1 u1 ... x_N]`` with the
stage input ``u = [thrust, roll_cmd, pitch_cmd, s_lo_vx, ..., s_hi_pitch]``
(:data:`QP_STAGE_INPUT`), the ``s_*`` being slacks of the lower and upper soft
state bounds on vx, vy, vz, roll and pitch (Eq. 23b), so the QP stays feasible
whatever the state; HPIPM, called directly, keeps the same slacks as its own
soft bounds. The cost is Eq. 22 (times 1/2): diagonal state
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

import functools
import logging
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np
import scipy.linalg

from terrainflight._util.angles import wrap_angle
from terrainflight._util.jit import compiled, jit_failure_reason
from terrainflight._util.rotations import euler_to_quat
from terrainflight.config import ControllerConfig
from terrainflight.control.qp.base import QP_STAGE_INPUT, SOFT_ROWS, QpData, QpStructure
from terrainflight.control.qp.factory import qp_backend_for
from terrainflight.control.qp.riccati import UNCONSTRAINED
from terrainflight.vehicles.dynamics import (
    EKF_INPUT,
    EKF_STATE,
    MPC_INPUT,
    MPC_MODEL,
    MPC_PARAM,
    MPC_STATE,
    PLANNER_INPUT,
    PLANNER_STATE,
    mpc_model_numbers,
    mpc_model_parametric,
    rk4_step,
)
from terrainflight.vehicles.params import GRAVITY, VehicleParams

log = logging.getLogger(__name__)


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
        return np.array((self.thrust_mps2, self.roll_cmd, self.pitch_cmd))  # order checked below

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


if MPC_INPUT.labels != ("thrust", "roll_cmd", "pitch_cmd"):  # pragma: no cover - layout guard
    raise ImportError(f"terrainflight.mpc: Command.mpc_input assumes MPC_INPUT = {MPC_INPUT.labels}")


@dataclass
class MpcStats:
    """Running counters of an :class:`NMPC` (mutable; reset with :meth:`NMPC.reset`)."""

    steps: int = 0
    qp_failures: int = 0
    fallbacks: int = 0
    reinits: int = 0
    consecutive_failures: int = 0
    riccati_steps: int = 0
    """Steps whose QP the Riccati recursion solved, no bound binding (back-end ``hpipm-riccati``)."""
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


_MAX_TABLE_ROWS = 200_000
"""Longest reference the NMPC samples on its control grid at once (66 min at 50 Hz, 35 MB)."""

_BLOCK_ROWS = 1000
"""Rows sampled at a time of a longer or endless reference (20 s at 50 Hz)."""


@dataclass(frozen=True)
class _ReferenceTable:
    """A reference sampled on the control grid: rows ``row0 .. row0 + n_grid - 1``, then its end."""

    ref: object
    row0: int
    n_grid: int
    states: np.ndarray
    inputs: np.ndarray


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


@dataclass(frozen=True)
class _StepData:
    """Offsets of the per-step data vector and of the states and inputs inside ``w``.

    ``[shift, reinit, f_ext (3), x_last (9), yaw anchor, reference states (N+1) x 15,
    reference inputs (N+1) x 7]``, the reference exactly as ``sample_many`` returns it
    (row-major), so Python only copies it in.
    """

    shift: int
    reinit: int
    f: slice
    x: slice
    anchor: int
    xs: slice
    us: slice
    size: int
    x_idx: np.ndarray
    u_idx: np.ndarray

    @classmethod
    def of(cls, horizon: int) -> _StepData:
        """The layout for ``horizon`` intervals."""
        N, nx = horizon, MPC_STATE.size
        xs = slice(6 + nx, 6 + nx + (N + 1) * PLANNER_STATE.size)
        us = slice(xs.stop, xs.stop + (N + 1) * PLANNER_INPUT.size)
        stride = nx + QP_STAGE_INPUT.size
        return cls(
            shift=0,
            reinit=1,
            f=slice(2, 5),
            x=slice(5, 5 + nx),
            anchor=5 + nx,
            xs=xs,
            us=us,
            size=us.stop,
            x_idx=np.concatenate([k * stride + np.arange(nx) for k in range(N + 1)]),
            u_idx=np.concatenate([k * stride + nx + np.arange(MPC_INPUT.size) for k in range(N)]),
        )


_VEHICLE_MODEL = slice(0, MPC_MODEL.size)
"""The vehicle data vector of an NMPC: its :data:`MPC_MODEL` numbers (mass, drag, K, tau) ..."""
_VEHICLE_SOFT = slice(_VEHICLE_MODEL.stop, _VEHICLE_MODEL.stop + len(SOFT_ROWS))
"""... the soft state bounds of Eq. 23b in :data:`SOFT_ROWS` order [m/s, rad] ..."""
_VEHICLE_TERMINAL = slice(_VEHICLE_SOFT.stop, _VEHICLE_SOFT.stop + MPC_STATE.size**2)
"""... and the terminal weight at heading 0, column-major (9 x 9)."""


@dataclass(frozen=True, eq=False)
class _NmpcCore:
    """What every NMPC of one structure shares in a process: the CasADi functions, compiled once.

    The vehicle's numbers (mass, drag, K, tau, limits, terminal weight) are inputs of these
    functions, so NMPCs of different vehicles or mismatches use the same code.
    """

    stage: ca.Function
    """``(x, u, p, m) -> (A, B, c)``: one RK4 interval linearized, ``m`` in :data:`MPC_MODEL`
    (JIT-compiled if asked and possible; the back-ends' preparations are compiled whole from
    the symbolic stage, ``structure.jit``)."""
    hover_lin: ca.Function
    """``(x, u, m) -> (A, B)`` at zero external force and yaw command (the Riccati terminal weight)."""
    jit_active: bool
    structure: QpStructure
    layout: _StepData


_CORES: OrderedDict[tuple[object, ...], _NmpcCore] = OrderedDict()
_CORES_LOCK = threading.Lock()
_CORES_SIZE = 8
_core_builds = 0


def core_builds() -> int:
    """How many times this process built (and JIT-compiled) the NMPC's functions."""
    return _core_builds


def clear_compiled() -> None:
    """Forget the NMPC functions built in this process (the next :class:`NMPC` builds afresh)."""
    with _CORES_LOCK:
        _CORES.clear()


def _structure_key(cfg: ControllerConfig) -> tuple[object, ...]:
    """What changes the NMPC's code or its QP's sparsity: horizon, grid, weights, JIT."""
    wt = cfg.weights
    return (
        cfg.horizon,
        cfg.dt_s,
        cfg.jit,
        tuple(wt.position),
        tuple(wt.velocity),
        tuple(wt.attitude),
        wt.thrust,
        tuple(wt.attitude_cmd),
        wt.slack_l1,
        wt.slack_l2,
    )


def _core(cfg: ControllerConfig) -> _NmpcCore:
    """The NMPC functions for ``cfg``'s structure: built on first use in a process, then shared."""
    global _core_builds
    key = _structure_key(cfg)
    with _CORES_LOCK:
        core = _CORES.get(key)
        if core is None:
            core = _CORES[key] = _build_core(cfg)
            _core_builds += 1
            while len(_CORES) > _CORES_SIZE:
                _CORES.popitem(last=False)
        else:
            _CORES.move_to_end(key)
        return core


def _stage_weights(cfg: ControllerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal stage weights of Eq. 22 on the state (9,) and on the inputs (3,)."""
    wt = cfg.weights
    return np.r_[wt.position, wt.velocity, wt.attitude, 1e-6], np.r_[wt.thrust, wt.attitude_cmd]


@functools.lru_cache(maxsize=64)
def _terminal_weight(core: _NmpcCore, model: tuple[float, ...], terminal: str, scale: float) -> np.ndarray:
    """Terminal weight at hover, heading 0: Riccati solution or scaled Q, shape (9, 9) (read-only).

    Computed once per structure and vehicle model numbers (:data:`MPC_MODEL`) in a process.
    """
    s = core.structure
    q, r = np.diag(s.q_diag), np.diag(s.r_diag)
    p = scale * q
    if terminal == "riccati":
        x_h = MPC_STATE.pack()
        u_h = MPC_INPUT.pack(thrust=GRAVITY)
        a, b = (np.asarray(m, dtype=float) for m in core.hover_lin(x_h, u_h, np.array(model)))
        try:
            p_are = scipy.linalg.solve_discrete_are(a, b, q, r)
            p = scale * 0.5 * (p_are + p_are.T)
        except (np.linalg.LinAlgError, ValueError) as exc:  # pragma: no cover - defensive
            log.warning("Riccati terminal weight failed (%s); using scaled Q", exc)
    p.setflags(write=False)
    return p


def _build_core(cfg: ControllerConfig) -> _NmpcCore:
    """Build the symbolic preparation and compile the stage linearization for ``cfg``'s structure."""
    N, dt = cfg.horizon, cfg.dt_s
    nx, nu, ctrl = MPC_STATE.size, QP_STAGE_INPUT.size, MPC_INPUT.size
    nw = N * (nx + nu) + nx
    lay = _StepData.of(N)
    F = rk4_step(mpc_model_parametric(), dt)
    npar, nm = MPC_PARAM.size, MPC_MODEL.size

    # --- one shooting interval, linearized: x+ ~ A x + B u - c  (one CasADi function, mapped)
    xs_, us_, ps_, ms_ = ca.SX.sym("x", nx), ca.SX.sym("u", ctrl), ca.SX.sym("p", npar), ca.SX.sym("m", nm)
    xn = F(xs_, us_, ps_, ms_)
    a_k, b_k = ca.jacobian(xn, xs_), ca.jacobian(xn, us_)
    c_k = ca.mtimes(a_k, xs_) + ca.mtimes(b_k, us_) - xn
    stage_outs = [ca.densify(a_k), ca.densify(b_k), c_k]
    stage_in = [xs_, us_, ps_, ms_]
    stage_sx = ca.Function("mpc_stage_lin", stage_in, stage_outs, {"cse": True})
    stage, jit_active = stage_sx, False
    if cfg.jit:
        try:
            stage, jit_active = compiled(stage_sx, ["-O2"]), True
        except RuntimeError as exc:  # no C compiler: stay with CasADi's virtual machine
            log.warning(
                "NMPC: JIT compilation unavailable (%s); using the interpreted stage function",
                jit_failure_reason(exc),
            )
    # the preparation maps the symbolic stage: a back-end compiles it whole (QpStructure.jit)
    stage_map = stage_sx.map(N)
    xn_h = F(xs_, us_, ca.DM(MPC_PARAM.pack()), ms_)
    hover_lin = ca.Function(
        "mpc_hover_lin", [xs_, us_, ms_], [ca.jacobian(xn_h, xs_), ca.jacobian(xn_h, us_)]
    )

    # --- the terminal weight (vehicle data) rotated into the heading of the terminal reference
    yaw_n, p0 = ca.SX.sym("yaw_terminal"), ca.SX.sym("p_terminal", nx, nx)
    cy, sy = ca.cos(yaw_n), ca.sin(yaw_n)
    rz_t = ca.vertcat(ca.horzcat(cy, sy, 0), ca.horzcat(-sy, cy, 0), ca.horzcat(0, 0, 1))
    to_heading = ca.diagcat(rz_t, rz_t, ca.SX.eye(3))
    terminal = ca.Function("mpc_terminal", [yaw_n, p0], [to_heading.T @ p0 @ to_heading])

    # --- hat-function weights that shift a node sequence by `shift` intervals
    s_sym = ca.SX.sym("shift")
    hat = ca.SX(N + 2, N + 1)
    for k in range(N + 1):
        s_k = ca.fmin(k + s_sym, N + 1)
        for j in range(N + 2):
            hat[j, k] = ca.fmax(0, 1 - ca.fabs(s_k - j))
    hat_fn = ca.Function("mpc_shift_weights", [s_sym], [hat])

    # --- the preparation (MX): shift the last solution, linearize all stages around it
    w_prev = ca.MX.sym("w_prev", nw)
    d = ca.MX.sym("step_data", lay.size)
    veh = ca.MX.sym("vehicle", _VEHICLE_TERMINAL.stop)
    m_veh = veh[_VEHICLE_MODEL]
    shift, reinit = d[lay.shift], d[lay.reinit]
    f_ext, x_last = d[lay.f], d[lay.x]
    # the reference as sampled: rows of PLANNER_STATE / PLANNER_INPUT, one column per node
    xs_ref = ca.reshape(d[lay.xs], PLANNER_STATE.size, N + 1)
    us_ref = ca.reshape(d[lay.us], PLANNER_INPUT.size, N + 1)
    # yaw commands unwrapped continuously, the first within pi of the current yaw (anchor)
    raw = us_ref[PLANNER_INPUT.idx("yaw_cmd"), :]
    steps = ca.horzcat(raw[0] - d[lay.anchor], raw[1:] - raw[:-1])
    yaw_cmd = ca.transpose(d[lay.anchor] + ca.cumsum(ca.atan2(ca.sin(steps), ca.cos(steps))))
    ps = PLANNER_STATE
    x_ref = ca.vertcat(
        xs_ref[ps.sl("p"), :], xs_ref[ps.sl("v"), :], xs_ref[ps.idx("roll") : ps.idx("pitch") + 1, :]
    )
    x_ref = ca.vertcat(x_ref, ca.transpose(yaw_cmd))  # (nx, N+1)
    planner_u = [PLANNER_INPUT.idx("thrust"), PLANNER_INPUT.idx("roll_cmd"), PLANNER_INPUT.idx("pitch_cmd")]
    u_ref = us_ref[planner_u, :N]  # (3, N)
    stage_par = ca.vertcat(ca.repmat(f_ext, 1, N), ca.transpose(yaw_cmd[:N]))
    z = ca.reshape(ca.vertcat(w_prev, ca.MX.zeros(nu)), nx + nu, N + 1)
    x_prev, u_prev = z[:nx, :], z[nx:, :N]
    x_after = F(x_prev[:, N], u_prev[:ctrl, N - 1], stage_par[:, N - 1], m_veh)
    x_ext = ca.horzcat(x_prev, x_after)
    u_ext = ca.horzcat(u_prev, u_prev[:, N - 1], u_prev[:, N - 1])
    hw = hat_fn(shift)
    z_s = ca.vertcat(ca.mtimes(x_ext, hw), ca.horzcat(ca.mtimes(u_ext, hw[:, :N]), ca.MX.zeros(nu, 1)))
    shifted = ca.reshape(z_s, -1, 1)[:nw]
    u_ref_w = ca.vertcat(u_ref, ca.MX.zeros(nu - ctrl, N))
    w_ref = ca.reshape(ca.vertcat(x_ref, ca.horzcat(u_ref_w, ca.MX.zeros(nu, 1))), -1, 1)[:nw]
    w_bar = ca.if_else(reinit > 0.5, ca.vertcat(x_last, w_ref[nx:]), shifted)
    z_b = ca.reshape(ca.vertcat(w_bar, ca.MX.zeros(nu)), nx + nu, N + 1)
    a_all, b_all, c_all = stage_map(z_b[:nx, :N], z_b[nx : nx + ctrl, :N], stage_par, m_veh)
    p_n = terminal(yaw_cmd[N], ca.reshape(veh[_VEHICLE_TERMINAL], nx, nx))

    wt = cfg.weights
    q, r = _stage_weights(cfg)
    structure = QpStructure(
        horizon=N,
        q_diag=q,
        r_diag=r,
        slack_l1=wt.slack_l1,
        slack_l2=wt.slack_l2,
        soft_max=veh[_VEHICLE_SOFT],
        w_prev=w_prev,
        step_data=d,
        vehicle=veh,
        w_ref=w_ref,
        w_bar=w_bar,
        z_bar=z_b,
        a_all=a_all,
        b_all=b_all,
        c_all=c_all,
        p_n=p_n,
        x_ref=x_ref,
        u_ref=u_ref,
        x_idx=lay.x_idx,
        u_idx=lay.u_idx,
        jit=jit_active,
    )
    return _NmpcCore(stage, hover_lin, jit_active, structure, lay)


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
    qp_backend : str, optional
        A key of :data:`~terrainflight.control.qp.QP_BACKENDS` to use exactly that QP
        back-end; default: the one ``config.qp_solver`` asks for, with its fallback
        (:func:`~terrainflight.control.qp.qp_backend_for`).

    Notes
    -----
    Everything symbolic is built once per structure in a process (see the module's
    notes) and shared; this object binds its vehicle's numbers to it. A control step
    only evaluates the preparation function and calls the QP solver with new numbers. Both are
    called through fixed numpy buffers (``casadi.Function.buffer`` and
    HPIPM's pointers into the same arrays), so nothing is converted per step.
    The QP itself belongs to a back-end object (:mod:`terrainflight.control.qp`).
    """

    def __init__(
        self,
        params: VehicleParams,
        config: ControllerConfig | None = None,
        reference: Reference | None = None,
        qp_backend: str | None = None,
    ) -> None:
        self.params = params
        self.config = config if config is not None else ControllerConfig()
        self.N = self.config.horizon
        self.dt = self.config.dt_s
        self.nx = MPC_STATE.size
        self.nu = QP_STAGE_INPUT.size
        self.stats = MpcStats()
        self.hover_thrust = (
            self.config.hover_thrust if self.config.hover_thrust is not None else params.hover_thrust_fraction
        )
        """Normalized thrust 0..1 that hovers: ``controller.hover_thrust`` if set, else the airframe's."""
        self._x_ref_now: np.ndarray | None = None
        self._reference: Reference | None = reference
        t0 = time.perf_counter()
        self.nw = self.N * (self.nx + self.nu) + self.nx
        core = self._core = _core(self.config)
        self._layout_data(core.layout)
        self._data = np.zeros(self._nd)  # per-step data, input of the preparation function
        self._w_in = np.zeros(self.nw)  # previous solution, the other input
        self._build(qp_backend)
        self.build_time_s = time.perf_counter() - t0
        self._w: np.ndarray | None = None  # last solution (absolute variables)
        self._t_w = math.nan  # time of its first node [s]
        self._prepared: dict[str, object] | None = None
        self._reference_table: _ReferenceTable | None = None
        self._last_x = np.zeros(self.nx)
        self._yaw_i = MPC_STATE.idx("yaw")
        self._yaw_w_idx = self._ref_x_idx[self._yaw_i :: self.nx]  # yaw of every node inside w
        self._u0_idx = np.arange(self._uo(0), self._uo(0) + MPC_INPUT.size)
        self._node_times = np.arange(self.N + 1) * self.dt
        if reference is not None:
            self.set_reference(reference)

    # ----------------------------------------------------------------- build
    def _xo(self, k: int) -> int:
        return k * (self.nx + self.nu)

    def _uo(self, k: int) -> int:
        return k * (self.nx + self.nu) + self.nx

    def _build(self, qp_backend: str | None) -> None:
        """This vehicle's numbers into the shared functions, and the QP back-end bound to them."""
        core = self._core
        self.jit_active = core.jit_active
        self._u_lo, self._u_hi = self._input_bounds()
        soft_max = self._soft_bounds()
        self._model = mpc_model_numbers(self.params)
        wt = self.config.weights
        self._terminal0 = _terminal_weight(core, tuple(self._model), wt.terminal, wt.terminal_scale)
        self._vehicle = np.zeros(_VEHICLE_TERMINAL.stop)  # the vehicle's numbers, an input of the preparation
        self._vehicle[_VEHICLE_MODEL] = self._model
        self._vehicle[_VEHICLE_SOFT] = soft_max
        self._vehicle[_VEHICLE_TERMINAL] = self._terminal0.ravel(order="F")
        data = QpData(
            w_in=self._w_in,
            data=self._data,
            vehicle=self._vehicle,
            u_lo=self._u_lo,
            u_hi=self._u_hi,
            soft_max=soft_max,
        )
        self._qp = qp_backend_for(self.config, core.structure, data, qp_backend)
        self.qp_backend: str = self._qp.name
        """Name of the QP back-end in use (a key of :data:`~terrainflight.control.qp.QP_BACKENDS`)."""
        self._prep_eval = self._qp.prepare  # writes the QP data into the buffers the solver reads
        self._w_bar = self._qp.w_bar  # the linearization point the preparation wrote

    @property
    def stage_function(self) -> ca.Function:
        """The compiled linearization of one interval ``(x, u, p, m) -> (A, B, c)``, ``m`` in
        :data:`~terrainflight.vehicles.dynamics.MPC_MODEL` (shared by every NMPC of this structure)."""
        return self._core.stage

    def _soft_bounds(self) -> np.ndarray:
        """The soft state bounds of Eq. 23b in :data:`SOFT_ROWS` order, shape (5,) (symmetric)."""
        lim = self.params.mpc_limits
        tilt = math.radians(lim.tilt_max_deg)
        soft_max = {
            "vx": lim.vxy_max_mps,
            "vy": lim.vxy_max_mps,
            "vz": lim.vz_max_mps,
            "roll": tilt,
            "pitch": tilt,
        }
        return np.array([soft_max[s] for s, _, _ in SOFT_ROWS])

    def _input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Hard bounds of the inputs (Eq. 23a), shapes (3,)."""
        lim = self.params.mpc_limits
        tilt = math.radians(lim.tilt_max_deg)
        return np.r_[lim.thrust_min_mps2, -tilt, -tilt], np.r_[lim.thrust_max_mps2, tilt, tilt]

    def _layout_data(self, lay: _StepData) -> None:
        """Offsets of the per-step data vector (:class:`_StepData`) as attributes of the step."""
        self._d_shift, self._d_reinit = lay.shift, lay.reinit
        self._d_f, self._d_x, self._d_anchor = lay.f, lay.x, lay.anchor
        self._d_xs, self._d_us = lay.xs, lay.us
        self._nd = lay.size
        self._ref_x_idx, self._ref_u_idx = lay.x_idx, lay.u_idx
        self._planner_yaw_cmd_i = PLANNER_INPUT.idx("yaw_cmd")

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
        """Track ``reference`` from the next step on (the warm start is kept).

        A reference with ``sample_many`` is sampled on the control grid ``j / rate_hz``
        here, once: whole if it is finite and at most :data:`_MAX_TABLE_ROWS` rows
        long, else its first block of :data:`_BLOCK_ROWS` rows, the next blocks as
        the control steps reach them. A control step at a grid time then only looks
        its nodes up -- also for a reference of infinite duration.
        """
        self._reference = reference
        if getattr(reference, "sample_many", None) is not None:
            self._reference_table = self._tabulate(reference, reference.duration, 0)

    def _sample_reference(
        self, ref: Reference, times: np.ndarray, t_end: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reference states (N+1, 15) and inputs (N+1, 7) at the node ``times`` [s].

        Node times on the control grid (every step of a loop at ``rate_hz`` from
        t = 0) are looked up in the table :meth:`set_reference` made (extended block by
        block); times at or after the end take the end row. Other times, and
        references without ``sample_many``, are sampled directly.
        """
        many = getattr(ref, "sample_many", None)
        if many is None:
            pairs = [ref.sample(float(tk)) for tk in times]
            return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
        grid = times * self.config.rate_hz
        rows = np.rint(grid)
        # node times increase (held at the end): those before the end are a leading run
        n_in = int(np.searchsorted(times, t_end, side="left"))
        if n_in and (float(np.abs(grid[:n_in] - rows[:n_in]).max()) > 1e-6 or rows[0] < 0):
            return many(times)
        lo, hi = (int(rows[0]), int(rows[n_in - 1])) if n_in else (0, 0)
        table = self._reference_table
        if table is None or table.ref is not ref or not (table.row0 <= lo and hi < table.row0 + table.n_grid):
            table = self._reference_table = self._tabulate(ref, t_end, lo)
        idx = rows.astype(np.intp) - table.row0
        idx[n_in:] = table.states.shape[0] - 1  # the end row (held after the end)
        return table.states[idx], table.inputs[idx]

    def _tabulate(self, ref: Reference, t_end: float, row0: int) -> _ReferenceTable:
        """The reference on the control grid from row ``row0`` on, plus its end row if finite."""
        rate = self.config.rate_hz
        finite = math.isfinite(t_end)
        n_total = math.floor(t_end * rate) + 1 if finite else math.inf
        if row0 == 0 and n_total <= _MAX_TABLE_ROWS:
            n = int(n_total)  # the whole reference
        else:
            n = int(min(_BLOCK_ROWS + 2 * self.N * self.dt * rate, n_total - row0))
        times = (row0 + np.arange(max(n, 0))) / rate
        if finite:
            times = np.r_[times, t_end]
        xs, us = ref.sample_many(times)  # type: ignore[attr-defined]
        return _ReferenceTable(ref, row0, max(n, 0), np.asarray(xs, dtype=float), np.asarray(us, dtype=float))

    def reset(self) -> None:
        """Forget the warm start and the counters."""
        self._w = None
        self._t_w = math.nan
        self._prepared = None
        self._qp.clear_warm_start()
        self.stats = MpcStats()

    def _solution(self) -> np.ndarray | None:
        return self._w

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

    def reference_nodes(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The reference over the horizon from ``t`` [s], as the preparation uses it.

        Returns
        -------
        states : numpy.ndarray, shape (N+1, 15)
            :data:`PLANNER_STATE` at ``t + k dt`` (held after the reference's end).
        inputs : numpy.ndarray, shape (N+1, 7)
            :data:`PLANNER_INPUT` at the same times.
        """
        ref = self._reference
        if ref is None:
            raise RuntimeError("NMPC.reference_nodes: no reference yet (set_reference or a first step)")
        t_end = ref.duration
        return self._sample_reference(ref, np.minimum(t + self._node_times, t_end), t_end)

    def prepared_qp(self) -> dict[str, np.ndarray] | None:
        """The QP the last :meth:`prepare` made, for inspection (direct HPIPM only, else None).

        Stage-wise, before the feedback embeds the state: ``x_{k+1} = A[k] x_k + B[k] u_k + b[k]``
        (x0 the state estimate), gradients ``q`` (N+1, 9) and ``r`` (N, 3), terminal weight
        ``P`` (9, 9), input bounds ``u_lo``/``u_hi`` (3,). Copies.
        """
        return self._qp.prepared_qp()

    @property
    def reference_now(self) -> np.ndarray | None:
        """Reference state (:data:`PLANNER_STATE`, shape (15,)) at the last prepared time, or None."""
        return self._x_ref_now

    def prepare(self, t: float, f_ext: np.ndarray | None = None, yaw_now: float | None = None) -> None:
        """Preparation phase: shift the last solution to ``t`` and linearize all stages.

        Nothing here depends on the state estimate the feedback will get.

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
        xs, us = self.reference_nodes(t)
        yaw0 = float(us[0][self._planner_yaw_cmd_i])
        self._x_ref_now = xs[0]
        d = self._data
        shift = (t - self._t_w) / self.dt if self._w is not None else math.nan
        reinit = not (0.0 <= shift <= N / 2)
        if reinit:
            self._qp.clear_warm_start()
        d[self._d_shift] = 0.0 if reinit else shift
        d[self._d_reinit] = 1.0 if reinit else 0.0
        if f_ext is None:
            d[self._d_f] = 0.0
        else:
            d[self._d_f] = np.ravel(f_ext)[:3]
        d[self._d_x] = self._last_x
        anchor = yaw_now if yaw_now is not None and math.isfinite(yaw_now) else yaw0
        d[self._d_anchor] = anchor
        d[self._d_xs] = np.ravel(xs)
        d[self._d_us] = np.ravel(us)
        finite = math.isfinite(float(d.sum()))  # NaN and inf propagate into the sum
        if finite:
            if self._w is not None and not reinit:
                self._w_in[:] = self._w
                # the measured yaw is wrapped to [-pi, pi), the warm start's yaw is not: move the
                # warm start by whole turns next to the anchor, or every stage is linearized 2 pi
                # away from the yaw the feedback embeds (thrust direction wrong to first order)
                turns = round((float(self._w_in[self._yaw_w_idx[0]]) - anchor) / (2 * math.pi))
                if turns:
                    self._w_in[self._yaw_w_idx] -= 2 * math.pi * turns
            else:
                self._w_in.fill(0.0)
            self._prep_eval()  # writes the QP data into the buffers the solver reads
        self._prepared = {
            "t": t,
            "ok": finite,
            "yaw_cmd": wrap_angle(yaw0),
            "anchor": anchor,
            "time": time.perf_counter() - tic,
        }

    def feedback(self, x_est: np.ndarray) -> Command:
        """Feedback phase: embed ``x_est`` (shape (9,) or (15,)) and solve the prepared QP."""
        if self._prepared is None:
            raise RuntimeError("NMPC.feedback called before prepare")
        tic = time.perf_counter()
        prep = self._prepared
        self._prepared = None
        x = mpc_state_of(x_est).copy()
        # the yaw on the branch the preparation used (within pi of its anchor)
        anchor = float(prep["anchor"])  # type: ignore[arg-type]
        if math.isfinite(anchor):
            x[self._yaw_i] = anchor + wrap_angle(float(x[self._yaw_i]) - anchor)
        x_ok = math.isfinite(float(x.sum()))
        if x_ok:
            self._last_x = x.copy()
        self.stats.steps += 1
        iters = 0
        sol_w = None
        if not x_ok:
            reason = "non-finite state estimate"
        elif not prep["ok"]:
            reason = "non-finite QP data (external force or reference)"
        else:
            sol = self._qp.solve(x)
            sol_w, iters, reason = sol.primal, sol.iterations, sol.message
            if sol.status == UNCONSTRAINED:
                self.stats.riccati_steps += 1
        t = float(prep["t"])  # type: ignore[arg-type]
        if sol_w is not None:
            status = StepStatus.OK
            self.stats.consecutive_failures = 0
            self._w, self._t_w = sol_w, t
            u = sol_w[self._u0_idx]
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
                self._w, self._t_w = self._hover_guess(self._last_x), t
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
                if prep["ok"] and math.isfinite(float(self._w_bar.sum())):
                    self._w, self._t_w = self._w_bar.copy(), t
                    u = self._w[self._u0_idx]
                else:  # nothing usable this step: hold the previous solution, shifted next time
                    prev = self._w
                    shift = (t - self._t_w) / self.dt if prev is not None else math.nan
                    if prev is not None and 0.0 <= shift < self.N - 1:
                        k = min(round(shift), self.N - 1)
                        u = prev[self._uo(k) : self._uo(k) + MPC_INPUT.size]
                    else:
                        u = MPC_INPUT.pack(thrust=GRAVITY)
        u = np.minimum(np.maximum(u, self._u_lo), self._u_hi)  # np.clip's dispatch costs more than the work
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
        """Map thrust [m/s^2] to 0..1, linear through zero and hover (:attr:`hover_thrust`)."""
        return min(max(self.hover_thrust * thrust_mps2 / GRAVITY, 0.0), 1.0)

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
