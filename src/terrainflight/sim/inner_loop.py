"""The simulator's inner loop compiled: plant + autopilot inner loops over one control period.

Between two control steps the simulator integrates the 6-DOF plant at the plant
rate and runs the autopilot's attitude loop, rate loop and mixer before every
plant step. :class:`CompiledInnerLoop` does that for up to ``n_steps`` plant
steps in one call of a CasADi function: the plant is the same RK4 step of
:func:`~terrainflight.vehicles.dynamics.multirotor_model` the Python route
integrates (:class:`~terrainflight.sim.simulator.Plant`), the autopilot's
laws are those of :class:`~terrainflight.sim.autopilot.Autopilot` written with
CasADi operations in the same order, so that the two routes perform the same
floating-point operations (the Python route is the reference; ``tests/test_inner_loop.py``
compares them). The sub-steps are a ``mapaccum`` of one step, JIT-compiled by
the system C compiler (:func:`~terrainflight._util.jit.compiled`); without a
compiler the same function is evaluated by CasADi's interpreter.

What the call holds fixed over its steps: the attitude and thrust setpoints,
whether the rotors are armed, the attitude bias of the autopilot's attitude
measurement. What it takes per step: wind [m/s], extra force [N], gyroscope
noise [rad/s] and a factor on each rotor's speed command between the mixer and
the plant (1 unless a rotor fault is injected, :mod:`~terrainflight.sim.faults`). What stays in Python, at the simulator's step boundaries: the
state estimate, the position loop and mode logic, ground contact and the log.
:class:`CompiledAdvance` is the simulator's compiled route: it sizes each call and replays the
per-step checks and estimates of the Python route on the states the call returns. It is handed
what it works on (:class:`AdvanceSetup`: the plant's arrays, the wind table, the random stream,
the rates; per call the step, the fault schedule and the contact check) and returns a
:class:`Segment`, so that it needs no simulator.

The mixer is the equal-share branch of :class:`~terrainflight.sim.autopilot.Mixer`
(symmetric layouts); airframes with unequal thrust shares use the Python route.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np

from terrainflight._util.jit import compiled, jit_failure_reason
from terrainflight._util.rotations import as_floats
from terrainflight.sim.autopilot import Autopilot, MixerResult
from terrainflight.sim.faults import FaultSchedule
from terrainflight.sim.log import ExitStatus

JIT_FLAGS = ["-O2", "-ffp-contract=off"]
"""C compiler flags: no fused multiply-add, so the compiled route rounds as the interpreter does."""

N_STATE = 16
"""Autopilot inner-loop vector: rate integrator (3), previous rate (3), previous-rate valid (1),
filtered rate derivative (3), last roll/pitch and yaw scale of the mixer (2) -- the loop's memory --
then the last collective shift flag (1) and the last body-rate setpoint (3), outputs only."""
N_HOLD = 11
"""Held inputs: attitude setpoint quaternion (4), collective thrust [N] (1), armed (1), attitude bias
quaternion (4), plant step [s] (1) -- a symbol, not a constant, so that CasADi does not fold it into
the gains (``(ki e) dt`` would become ``(ki dt) e``, rounded differently from the Python route)."""
N_STEP_IN = 9
"""Per-step inputs: wind [m/s] (3), extra force [N] (3), gyroscope noise [rad/s] (3). The rotor
factors (one per rotor on its speed command as the plant receives it, 1: healthy) are a separate
per-step input."""
UNSTABLE_REASON = "state not finite or vehicle upside down"
"""Why a flight ends as unstable (both routes check it at the estimate rate)."""


class Buffered:
    """A CasADi function evaluated in place on NumPy arrays (no per-call conversion)."""

    def __init__(self, f: ca.Function) -> None:
        self._f = f
        self._buf, self._eval = f.buffer()
        self.args = [np.zeros(f.numel_in(i)) for i in range(f.n_in())]
        self.res = [np.zeros(f.numel_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self) -> np.ndarray:
        self._eval()
        return self.res[0]


def _clamp(v: ca.SX, lo: float | ca.SX, hi: float | ca.SX) -> ca.SX:
    return ca.fmin(ca.fmax(v, lo), hi)


def _qmul(a: list[ca.SX], b: list[ca.SX]) -> list[ca.SX]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]


def _body_z(q: list[ca.SX]) -> list[ca.SX]:
    w, x, y, z = q
    return [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)]


def _quat_between(a: list[ca.SX], b: list[ca.SX]) -> list[ca.SX]:
    cx = a[1] * b[2] - a[2] * b[1]
    cy = a[2] * b[0] - a[0] * b[2]
    cz = a[0] * b[1] - a[1] * b[0]
    d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    q = [1.0 + d, cx, cy, cz]
    n = ca.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    opposite = d < -0.999999
    return [ca.if_else(opposite, c, qi / n) for c, qi in zip((0.0, 1.0, 0.0, 0.0), q, strict=True)]


def _attitude_loop(ap: Autopilot, q: list[ca.SX], q_sp: list[ca.SX]) -> list[ca.SX]:
    """:meth:`Autopilot._attitude_loop`: body-rate setpoint [rad/s]."""
    q_red = _qmul(_quat_between(_body_z(q), _body_z(q_sp)), q)
    q_mix = _qmul([q_red[0], -q_red[1], -q_red[2], -q_red[3]], q_sp)
    flip = q_mix[0] < 0
    q_mix = [ca.if_else(flip, -c, c) for c in q_mix]
    w_mix = _clamp(q_mix[0], -1.0, 1.0)
    z_mix = _clamp(q_mix[3], -1.0, 1.0)
    yw = ap._yaw_weight
    q_sp_mod = _qmul(q_red, [ca.cos(yw * ca.acos(w_mix)), 0.0, 0.0, ca.sin(yw * ca.asin(z_mix))])
    qe = _qmul([q[0], -q[1], -q[2], -q[3]], q_sp_mod)
    s = ca.if_else(qe[0] >= 0, 2.0, -2.0)
    kp, rmax = ap._att_p, ap._rate_max
    out = [s * qe[1] * kp[0], s * qe[2] * kp[1], s * qe[3] * kp[2] / yw]
    return [_clamp(out[i], -rmax[i], rmax[i]) for i in range(3)]


def _rate_loop(
    ap: Autopilot, rate_sp: list[ca.SX], w: list[ca.SX], mem: ca.SX, dt: float, dt_sym: ca.SX
) -> tuple[list[ca.SX], list[ca.SX], list[ca.SX]]:
    """:meth:`Autopilot._rate_loop`: torque [N m], new integrator, new filtered derivative
    (``dt`` the step [s], ``dt_sym`` the same as a symbol)."""
    g = ap.gains
    a = dt / (dt + 1.0 / (2 * math.pi * g.rate_d_cutoff_hz))
    integ, prev, valid, dfilt = mem[0:3], mem[3:6], mem[6], mem[7:10]
    frozen = [mem[10] < 1.0, mem[10] < 1.0, mem[11] < 1.0]
    kp, ki, kd, lim = ap._rate_p, ap._rate_i, ap._rate_d, ap._rate_i_lim
    alpha, integ_new, dfilt_new = [], [], []
    for i in range(3):
        e = rate_sp[i] - w[i]
        dw = ca.if_else(valid > 0, (w[i] - prev[i]) / dt_sym, 0.0)
        df = dfilt[i] + a * (dw - dfilt[i])
        dfilt_new.append(df)
        alpha.append(kp[i] * e + integ[i] - kd[i] * df)
        grown = _clamp(integ[i] + ki[i] * e * dt_sym, -lim[i], lim[i])
        integ_new.append(ca.if_else(frozen[i], integ[i], grown))
    J0, J1, J2 = ap._J
    h0, h1, h2 = J0 * w[0], J1 * w[1], J2 * w[2]
    torque = [
        J0 * alpha[0] + w[1] * h2 - w[2] * h1,
        J1 * alpha[1] + w[2] * h0 - w[0] * h2,
        J2 * alpha[2] + w[0] * h1 - w[1] * h0,
    ]
    return torque, integ_new, dfilt_new


def _mixer(ap: Autopilot, thrust: ca.SX, torque: list[ca.SX]) -> tuple[list[ca.SX], ca.SX, ca.SX, ca.SX]:
    """:meth:`Mixer.allocate` for equal shares: rotor speeds, roll/pitch scale, yaw scale, shift flag."""
    mixer = ap.mixer
    f_min, f_max = mixer.f_min, mixer.f_max
    mx, my, mz = torque
    rp = [a * mx + b * my for a, b in mixer._p_rp_rows]
    lo, hi = rp[0], rp[0]
    for r in rp[1:]:
        lo, hi = ca.fmin(lo, r), ca.fmax(hi, r)
    span = f_max - f_min
    shrink = hi - lo > span
    rp_scale = ca.if_else(shrink, span / (hi - lo), 1.0)
    rp = [ca.if_else(shrink, r * rp_scale, r) for r in rp]
    lo, hi = ca.if_else(shrink, lo * rp_scale, lo), ca.if_else(shrink, hi * rp_scale, hi)
    c_des = thrust * mixer._p_thrust0
    c = ca.fmin(ca.fmax(c_des, f_min - lo), f_max - hi)
    f = [c + r for r in rp]
    shifted = ca.fabs(c - c_des) > 1e-9
    ys = [py * mz for py in mixer._p_yaw_list]
    yaw_scale: ca.SX = ca.SX(1.0)
    for fi, yi in zip(f, ys, strict=True):
        up = ca.fmin(yaw_scale, (f_max - fi) / yi)
        down = ca.fmin(yaw_scale, (f_min - fi) / yi)
        yaw_scale = ca.if_else(yi > 1e-12, up, ca.if_else(yi < -1e-12, down, yaw_scale))
    yaw_scale = ca.fmax(yaw_scale, 0.0)
    f = [_clamp(fi + yaw_scale * yi, f_min, f_max) for fi, yi in zip(f, ys, strict=True)]
    speeds = [ca.sqrt(fi / mixer.k_n) for fi in f]
    return speeds, rp_scale, yaw_scale, shifted


def step_function(ap: Autopilot, plant_step: ca.Function, dt: float) -> ca.Function:
    """One plant step with the autopilot's inner loops before it, as an SX function.

    ``step(x, mem, hold, inp, active, factor) -> (x_next, mem_next, u)``: ``x`` the plant
    state, ``mem`` the :data:`N_STATE` vector, ``hold`` the :data:`N_HOLD`
    inputs, ``inp`` the :data:`N_STEP_IN` inputs, ``factor`` the rotor command factors, ``active`` 0 to leave
    everything as it is (the unused tail of a shorter call), ``u`` the rotor
    speed commands [rad/s].
    """
    nx = plant_step.size1_in(0)
    n_rotors = plant_step.size1_in(1)
    x = ca.SX.sym("x", nx)
    mem = ca.SX.sym("mem", N_STATE)
    hold = ca.SX.sym("hold", N_HOLD)
    inp = ca.SX.sym("inp", N_STEP_IN)
    active = ca.SX.sym("active")
    factor = ca.SX.sym("factor", n_rotors)
    q_sp = [hold[i] for i in range(4)]
    thrust, armed = hold[4], hold[5]
    q_bias = [hold[6 + i] for i in range(4)]
    q_true = [x[6 + i] for i in range(4)]
    q_meas = _qmul(q_true, q_bias)
    w_meas = [x[10 + i] + inp[6 + i] for i in range(3)]
    rate_sp = _attitude_loop(ap, q_meas, q_sp)
    torque, integ, dfilt = _rate_loop(ap, rate_sp, w_meas, mem, dt, hold[10])
    speeds, rp_scale, yaw_scale, shifted = _mixer(ap, thrust, torque)
    on = armed > 0
    u = ca.vertcat(*[ca.if_else(on, s, 0.0) for s in speeds])
    mem_armed = ca.vertcat(*integ, *w_meas, 1.0, *dfilt, rp_scale, yaw_scale, shifted, *rate_sp)
    # disarmed: the rate loop keeps its memory, the mixer's last result is gone
    mem_idle = ca.vertcat(mem[0:10], 1.0, 1.0, 0.0, mem[13:16])
    mem_next = ca.if_else(on, mem_armed, mem_idle)
    x_next = plant_step(x, u * factor, inp[0:6])  # a failed rotor gives less than its command
    run = active > 0
    return ca.Function(
        "inner_step",
        [x, mem, hold, inp, active, factor],
        [
            ca.if_else(run, x_next, x),
            ca.if_else(run, mem_next, mem),
            ca.if_else(run, u, ca.DM.zeros(n_rotors)),
        ],
        ["x", "mem", "hold", "inp", "active", "factor"],
        ["x_next", "mem_next", "u"],
    )


def period_function(step: ca.Function, n_steps: int, jit: bool) -> ca.Function:
    """``n_steps`` of ``step`` in one function: ``(x0, mem0, hold, inp[9 x n], active[1 x n],
    factor[rotors x n]) -> (X, MEM, U)``,
    the state, memory and rotor commands after each step (one column per step)."""
    acc = step.mapaccum("inner_steps", n_steps, 2)
    x0 = ca.MX.sym("x0", step.size1_in(0))
    mem0 = ca.MX.sym("mem0", N_STATE)
    hold = ca.MX.sym("hold", N_HOLD)
    inp = ca.MX.sym("inp", N_STEP_IN, n_steps)
    active = ca.MX.sym("active", 1, n_steps)
    factor = ca.MX.sym("factor", step.size1_in(5), n_steps)
    X, MEM, U = acc(x0, mem0, ca.repmat(hold, 1, n_steps), inp, active, factor)
    args = (
        [x0, mem0, hold, inp, active, factor],
        [X, MEM, U],
        ["x0", "mem0", "hold", "inp", "active", "factor"],
        ["X", "MEM", "U"],
    )
    if not jit:
        return ca.Function("inner_loop", *args)
    return compiled(ca.Function("inner_loop", *args), JIT_FLAGS)


@dataclass
class _Built:
    function: ca.Function
    compiled: bool
    note: str
    build_time_s: float


_CACHE: dict[tuple[object, ...], _Built] = {}
_CACHE_SIZE = 8


def compiled_route_unavailable(ap: Autopilot) -> str:
    """Why the compiled route cannot fly this autopilot's airframe ('' when it can)."""
    if not ap.mixer._equal_shares:
        return "the mixer's unequal thrust shares are not compiled"
    return ""


class CompiledInnerLoop:
    """Plant + autopilot inner loops over up to ``n_steps`` plant steps in one call.

    Parameters
    ----------
    autopilot : Autopilot
        Whose laws are compiled; its inner-loop memory is read before and
        written back after each call (:meth:`load`, :meth:`store`).
    plant_step : casadi.Function
        The plant's RK4 step ``(x, u, p) -> x_next``.
    dt_s : float
        Plant step [s].
    n_steps : int
        Longest call in plant steps (the control period).
    key : tuple
        What makes two builds the same function (vehicles, gains, step, length):
        built once per process for each key.
    jit : bool
        Compile with the C compiler; False (or a failing compiler) evaluates
        the function with CasADi's interpreter.
    """

    def __init__(
        self,
        autopilot: Autopilot,
        plant_step: ca.Function,
        dt_s: float,
        n_steps: int,
        key: tuple[object, ...],
        jit: bool = True,
    ) -> None:
        full_key = (*key, dt_s, n_steps, jit)
        built = _CACHE.get(full_key)
        if built is None:
            t0 = time.perf_counter()
            step = step_function(autopilot, plant_step, dt_s)
            note = ""
            try:
                f, compiled = period_function(step, n_steps, jit), jit
            except RuntimeError as exc:  # no usable C compiler: interpret
                f, compiled = period_function(step, n_steps, False), False
                note = jit_failure_reason(exc)
            built = _Built(f, compiled, note, time.perf_counter() - t0)
            if len(_CACHE) >= _CACHE_SIZE:
                _CACHE.pop(next(iter(_CACHE)))
            _CACHE[full_key] = built
            self.build_time_s = built.build_time_s
        else:
            self.build_time_s = 0.0
        self.compiled = built.compiled
        """Whether the function runs as compiled C (else CasADi's interpreter)."""
        self.note = built.note
        """Why the C build failed ('' when it did not)."""
        self.n_steps = n_steps
        self.dt_s = dt_s
        self.autopilot = autopilot
        """Whose laws are compiled and whose inner-loop memory :meth:`run` reads and :meth:`store` writes."""
        self._f = Buffered(built.function)
        nx = plant_step.size1_in(0)
        self._nu = plant_step.size1_in(1)
        self.x0, self.mem0, self.hold, inp, self._active, factor = self._f.args
        self._n_active = 0  # the steps self._active marks
        self.inp = inp.reshape(n_steps, N_STEP_IN)
        """Per-step inputs, one row per step: wind (0:3), extra force (3:6), gyro noise (6:9); zero
        until written."""
        self.rotor_factor = factor.reshape(n_steps, self._nu)
        """Per-step factors on the rotor speed commands, one row per step; one until written."""
        self.rotor_factor[:] = 1.0
        X, MEM, U = self._f.res
        self.X = X.reshape(n_steps, nx)
        """State after each step, one row per step."""
        self.MEM = MEM.reshape(n_steps, N_STATE)
        self.U = U.reshape(n_steps, self._nu)

    def run(self, x: np.ndarray, n: int, q_bias: np.ndarray) -> None:
        """Run ``n`` steps from state ``x`` with the autopilot's current setpoints and memory
        and the per-step inputs in :attr:`inp` (rows ``0..n-1``); results in :attr:`X`."""
        ap = self.autopilot
        self.x0[:] = x
        # one assignment per input vector (the loop's memory, the held inputs): this runs every segment
        w_prev, mix = ap._w_prev, ap.last_mix
        self.mem0[0:12] = (
            *ap._rate_int,
            *((0.0, 0.0, 0.0, 0.0) if w_prev is None else (*w_prev, 1.0)),
            *ap._dw_filt,
            *((1.0, 1.0) if mix is None else (mix.rp_scale, mix.yaw_scale)),
        )
        self.hold[:] = (*ap.q_sp, ap.thrust_sp, 1.0 if ap.armed else 0.0, *as_floats(q_bias), self.dt_s)
        if n != self._n_active:
            self._active[:n] = 1.0
            self._active[n:] = 0.0
            self._n_active = n
        self._f()

    def store(self, j: int) -> None:
        """Write the autopilot's inner-loop memory after step ``j`` (0-based) of the last run back.

        ``last_mix`` gets the step's rotor speeds, scales and shift flag; its ``thrusts`` are
        ``k_n w^2`` of those speeds (a diagnostic nothing in the loops reads).
        """
        ap = self.autopilot
        m = self.MEM[j].tolist()
        ap._rate_int = m[0:3]
        ap._w_prev = (m[3], m[4], m[5]) if m[6] > 0 else None
        ap._dw_filt = m[7:10]
        if not ap.armed:
            ap.last_mix = None
            return
        u = self.U[j].copy()
        ap.last_mix = MixerResult(u, ap.mixer.k_n * u**2, m[10], m[11], m[12] > 0)
        ap.last_rate_sp = (m[13], m[14], m[15])


@dataclass(frozen=True)
class ContactCheck:
    """The simulator's ground contact, as the compiled route asks for it after each plant step.

    Parameters
    ----------
    due : callable
        ``due(z, k) -> bool``: whether contact is checked at height ``z`` [m] after plant step
        ``k`` (the simulator knows the ground below and the check's rate).
    touch : callable
        ``touch(x) -> str | None``: the check on the step's state ``x``. None: the flight goes on
        as it is (clear of the ground); otherwise the segment stops at this step: ``''`` when the
        vehicle was put onto the ground (the plant state moved), else the crash's description.
    """

    due: Callable[[float, int], bool]
    touch: Callable[[np.ndarray], str | None]


@dataclass(frozen=True)
class AdvanceSetup:
    """What the compiled route reads and writes of the simulated vehicle, fixed for a flight.

    The arrays are the simulator's own, shared (not copied): the route writes the plant's
    state and parameters in place and reads the wind table as the faults leave it.

    Parameters
    ----------
    x : numpy.ndarray, shape (13 + n,)
        The plant state (``multirotor_state`` of the airframe), written in place.
    p : numpy.ndarray, shape (6,)
        The plant parameters: wind [m/s] and extra force [N], written in place.
    wind : numpy.ndarray, shape (m, 3)
        Air velocity at each plant step, ENU [m/s] (steps past its end take its last row).
    rng : numpy.random.Generator
        The simulator's random stream (gyroscope noise, estimate noise).
    q_bias : numpy.ndarray, shape (4,)
        Attitude bias of the autopilot's attitude measurement, quaternion ``(w, x, y, z)``.
    gyro_noise_rps : float
        Gyroscope noise standard deviation [rad/s].
    extra_force : callable or None
        ``f(t) -> (3,)`` additional external force, ENU [N].
    dt_s : float
        Plant step [s].
    estimate_div, control_div : int
        Plant steps per estimate and per control period.
    history : collections.deque or None
        The simulator's state history for delayed estimates (None when estimates are not delayed).
    estimate_source : callable
        ``source(k) -> x``: the state an estimate at step ``k`` is made from.
    estimate_noise : callable
        ``noise() -> e``: the noise of the next estimate, drawn from ``rng`` (the simulator's).
    contact : ContactCheck or None
        The ground contact; None without terrain.
    """

    x: np.ndarray
    p: np.ndarray
    wind: np.ndarray
    rng: np.random.Generator
    q_bias: np.ndarray
    gyro_noise_rps: float
    extra_force: Callable[[float], np.ndarray] | None
    dt_s: float
    estimate_div: int
    control_div: int
    history: deque[np.ndarray] | None
    estimate_source: Callable[[int], np.ndarray]
    estimate_noise: Callable[[], np.ndarray]
    contact: ContactCheck | None


class Segment(NamedTuple):
    """How a compiled segment ended (a tuple: one is made per segment).

    Parameters
    ----------
    k : int
        The plant step the vehicle is at.
    end : (ExitStatus, str) or None
        How the flight ends (unstable or crashed, with the reason); None when it goes on.
    last_estimate_k : int or None
        The last estimate step inside the segment (skipped by the autopilot), None without one.
    estimate : (float, numpy.ndarray, numpy.ndarray) or None
        When the segment ended after a skipped estimate and what follows reads it (the flight
        ends here, or a control step falls between estimate steps): the skipped estimate's
        time [s], source state and noise (valid until the next segment), for the simulator to
        make it; None otherwise (at an estimate step the simulator makes a fresh one).
    """

    k: int
    end: tuple[ExitStatus, str] | None = None
    last_estimate_k: int | None = None
    estimate: tuple[float, np.ndarray, np.ndarray] | None = None


class CompiledAdvance:
    """The simulator's compiled route: the plant and the inner loops from one check to the next.

    Runs :class:`CompiledInnerLoop` over a segment (:meth:`segment_steps`) and does
    what the Python route does between the same steps, in the same order: after the
    call the per-step checks (stability at the estimate rate, ground contact) and the
    estimates inside the segment are replayed on the states of each step. An estimate
    inside the segment is one the autopilot ignores (:meth:`Autopilot.ignores_estimate`)
    and nothing reads before the next one: its noise is drawn (the random stream stays
    the Python route's) and it is made only if the segment ends early. A contact that
    moves the vehicle ends the segment at that step; the flight goes on from there.

    Parameters
    ----------
    inner : CompiledInnerLoop
        Built for the simulator's plant and autopilot over one control period.
    setup : AdvanceSetup
        The simulator's arrays, random stream, rates and estimate source.
    """

    def __init__(self, inner: CompiledInnerLoop, setup: AdvanceSetup) -> None:
        self.inner = inner
        self.setup = setup

    def segment_steps(self, k0: int, on_ground: bool) -> int:
        """Plant steps the compiled route may run from ``k0`` in one call.

        Up to the next control step; up to the next estimate step unless that
        estimate leaves the inner loops' setpoints as they are (disarmed, or in
        offboard with a setpoint younger than the timeout) and no gyroscope
        noise is drawn between (its draws would change places with the
        estimate's); one step standing on the ground (contact every step).
        """
        if on_ground:
            return 1
        s = self.setup
        ctrl_div, est_div = s.control_div, s.estimate_div
        n = ctrl_div - k0 % ctrl_div
        to_est = est_div - k0 % est_div
        if to_est >= n:
            return n
        if s.gyro_noise_rps > 0:
            return to_est
        k_last = k0 + n - 1 - (k0 + n - 1) % est_div  # the last estimate step before the end
        return n if self.inner.autopilot.ignores_estimate(k_last * s.dt_s) else to_est

    def advance(self, k0: int, on_ground: bool, faults: FaultSchedule | None) -> Segment:
        """Advance the vehicle from plant step ``k0`` to the end of a segment.

        Parameters
        ----------
        k0 : int
            The plant step the vehicle is at.
        on_ground : bool
            Whether it stands on the ground (contact is checked every step).
        faults : FaultSchedule or None
            The injected faults (the rotor factors are read).

        Returns
        -------
        Segment
            Where the vehicle is and how the segment ended: unstable (at the first
            estimate step with a non-finite or upside-down state) or crashed (with the
            contact's description) end the flight at that step.
        """
        inner, s = self.inner, self.setup
        ap, dt, x, p = inner.autopilot, s.dt_s, s.x, s.p
        n = self.segment_steps(k0, on_ground)
        est_div, history, contact = s.estimate_div, s.history, s.contact
        rng = s.rng
        inp = inner.inp  # extra force and gyro noise stay zero unless given
        wind = s.wind
        if k0 + n <= wind.shape[0]:
            inp[:n, 0:3] = wind[k0 : k0 + n]
        else:
            inp[:n, 0:3] = wind[np.minimum(np.arange(k0, k0 + n), wind.shape[0] - 1)]
        if s.extra_force is not None:
            for j in range(n):
                inp[j, 3:6] = s.extra_force((k0 + j) * dt)
        if faults is not None:
            faults.rotor_scales(k0, n, inner.rotor_factor)
        sigma = s.gyro_noise_rps
        rng_state = None
        if sigma > 0:
            rng_state = rng.bit_generator.state
            for j in range(n):
                inp[j, 6:9] = sigma * rng.standard_normal(3)
        inner.run(x, n, s.q_bias)
        rows = inner.X[:n]
        j_bad = self._first_unstable(rows, (-k0) % est_div, est_div)
        z = rows[:, 2].tolist() if contact is not None else None
        # the last skipped estimate: its time, step in the segment, delayed source and noise
        pending_t, pending_j, pending_src, pending_noise = -1.0, -1, None, None
        last_est_k: int | None = None

        def segment(k_end: int, end: tuple[ExitStatus, str] | None) -> Segment:
            # the skipped estimate goes back when what follows reads it: the log row of a flight
            # that ends here, or a control step between estimate steps (a control rate that is no
            # multiple of the estimate rate); at an estimate step the simulator makes a fresh one
            estimate = None
            if pending_noise is not None and (end is not None or k_end % est_div != 0):
                src = rows[pending_j] if pending_src is None else pending_src
                estimate = (pending_t, src.copy(), pending_noise)
            return Segment(k_end, end, last_est_k, estimate)

        for j in range(n):
            k1 = k0 + j + 1
            stop, end = j == j_bad, None
            if stop:
                x[:] = rows[j]
                end = (ExitStatus.UNSTABLE, UNSTABLE_REASON)
            elif contact is not None and contact.due(z[j], k1):  # type: ignore[index]
                failure = contact.touch(rows[j])
                if failure is not None:  # the state moved (or the flight ends): stop here
                    stop = True
                    end = (ExitStatus.CRASHED, failure) if failure else None
                    if rng_state is not None and j < n - 1:  # draw only the gyro noise of the steps taken
                        rng.bit_generator.state = rng_state
                        rng.standard_normal(3 * (j + 1))
            if stop:
                p[:] = inp[j, 0:6]
                inner.store(j)
                return segment(k1, end)
            if j == n - 1:
                break
            if history is not None:
                history.append(rows[j].copy())
            if k1 % est_div == 0:
                pending_t, pending_j, last_est_k = k1 * dt, j, k1
                pending_src = s.estimate_source(k1) if history is not None else None
                pending_noise = s.estimate_noise()
                ap.skip_estimate(pending_t)
        x[:] = rows[n - 1]
        p[:] = inp[n - 1, 0:6]  # as the Python route leaves them (the log's true force)
        inner.store(n - 1)
        return segment(k0 + n, None)

    @staticmethod
    def _first_unstable(rows: np.ndarray, j0: int, est_div: int) -> int:
        """The first of the steps ``j0, j0 + est_div, ..`` (those that start at an estimate step) whose
        state ``rows[j]`` is not finite or upside down; ``len(rows)`` when there is none."""
        n = len(rows)
        # plain floats first (a finite sum means finite entries); the step is looked for only if needed
        for r in rows[j0:n:est_div].tolist():
            if not math.isfinite(sum(r)) or 1 - 2 * (r[7] * r[7] + r[8] * r[8]) < -0.5:
                break
        else:
            return n
        for j in range(j0, n, est_div):
            r = rows[j]
            if not np.isfinite(r).all() or 1 - 2 * (r[7] ** 2 + r[8] ** 2) < -0.5:
                return j
        return n  # a sum that overflowed: finite entries after all
