"""Closed-loop simulation: 6-DOF multirotor plant, PX4-like autopilot, wind, state estimate.

The plant is :func:`vehicle.multirotor_model` integrated with one RK4 step per
plant period (400 Hz by default, :class:`~terrainflight.config.SimulationConfig`),
evaluated through CasADi's zero-copy function buffer (a few microseconds per
step). Every plant step the autopilot's inner loops (attitude, rate, mixer)
run; at the estimate rate a noisy, biased, delayed :class:`StateEstimate` is
made from the true state and the autopilot's mode logic and position loop run
on it; at the control rate (50 Hz) an offboard controller is asked for a
setpoint and one row is logged.

Two routes run the plant and the inner loops between control steps
(``SimulationConfig.inner_loop``): ``compiled`` (the default) advances them
over up to one control period in one JIT-compiled CasADi call
(:mod:`~terrainflight.sim.inner_loop`) and replays the per-step checks and the
estimates in between on the states it returns; ``python`` is the reference,
one plant step and one :meth:`Autopilot.rotor_commands` at a time. The two
fly the same flight (``tests/test_inner_loop.py``). Where an estimate inside
the period changes the inner loops' setpoints (the position loop of take-off,
hold and land) or gyroscope noise is drawn, a call spans one estimate period;
standing on the ground, one plant step.

A flight is a sequence of phases (:class:`Takeoff`, :class:`Offboard`,
:class:`Hold`, :class:`Land`) run by :meth:`Simulator.run_phase`; the
resulting :class:`FlightLog` carries the :class:`ExitStatus` and writes
``flight.json`` and ``flight.parquet`` (ARCHITECTURE.md).

Ground contact: the vehicle rests on the footprint clearance surface of the
terrain (:meth:`Terrain.clearance_height`), checked every plant step within
:data:`NEAR_GROUND_M` of it and at the estimate rate above. Touching it while idle, landed,
taking off or landing, slowly and nearly level, is contact; anything else
(height above the clearance surface below zero in flight) ends the run as
``crashed``.

What the controller sees: only :class:`StateEstimate` (never the true state or
the wind). The true external force -- what the wind adds to the plant's
acceleration through rotor drag relative to the air, plus any extra force,
measured against still air -- is logged as ``fx_true..`` for comparison with
an EKF's estimate; it is computed by evaluating the plant model twice, not by
a second copy of the dynamics.

Example
-------
>>> sim = Simulator(params, terrain, wind, config)                 # doctest: +SKIP
>>> sim.run_phase("takeoff", Takeoff(height_m=3.0))                 # doctest: +SKIP
>>> sim.run_phase("track", Offboard(mpc, until=lambda s: s.t > 60))  # doctest: +SKIP
>>> sim.run_phase("land", Land())                                   # doctest: +SKIP
>>> log = sim.finish(); log.write("out/")                           # doctest: +SKIP
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import casadi as ca
import numpy as np

from terrainflight._util.rotations import euler_to_quat, quat_multiply, quat_to_euler
from terrainflight.config import FaultsConfig, Mission, SimulationConfig
from terrainflight.sim.autopilot import (
    Autopilot,
    AutopilotGains,
    Mode,
    OffboardSetpoint,
    PositionController,
    StateEstimate,
)
from terrainflight.sim.faults import FaultMonitor, FaultSchedule, MotorFailure
from terrainflight.sim.inner_loop import (
    UNSTABLE_REASON,
    AdvanceSetup,
    Buffered,
    CompiledAdvance,
    CompiledInnerLoop,
    ContactCheck,
    compiled_route_unavailable,
)
from terrainflight.sim.log import ExitStatus, FlightLog, LogInfo, LogRecorder, PhaseRecord, timing_meta
from terrainflight.sim.wind import Wind
from terrainflight.terrain.model import Terrain
from terrainflight.vehicles.dynamics import (
    RIGID_BODY_STATE,
    hover_state,
    multirotor_model,
    multirotor_state,
    rk4_step,
)
from terrainflight.vehicles.params import VehicleParams

S = RIGID_BODY_STATE
_P, _V, _Q, _W = (S.sl(n) for n in ("p", "v", "q", "w_b"))
"""Slices of the rigid-body part of the plant state, the same for any rotor count."""
_PV = slice(_P.start, _V.stop)
"""Position and velocity, adjacent in the layout."""
_R = slice(S.size, None)
"""The rotor speeds: everything after the rigid body (their number is the airframe's)."""


NEAR_GROUND_M = 1.0
"""Within this height above the clearance surface contact is checked every plant step [m];
higher up it is checked at the estimate rate (at most one estimate period late, ~2 cm at 2 m/s)."""
_ESTIMATE_DRAWS = 12
"""Standard normal numbers one estimate draws: position, velocity, attitude, rates (3 each)."""
_NOISE_BLOCK = 256
"""Estimates whose noise is drawn in one call when the estimates are the stream's only draws."""
TAKEOFF_BAND = 0.25
"""A take-off that reached its height completes once the estimate stays within this share of
the take-off height of it for ``TAKEOFF_HOLD_S`` (turbulence may keep it from settling within
the autopilot's 5 cm); the hand-over then brings it to the plan's start."""
TAKEOFF_HOLD_S = 3.0
"""Seconds within ``TAKEOFF_BAND`` after the height setpoint reached the take-off height [s]."""


class OffboardController(Protocol):
    """What the simulator asks for offboard setpoints at the control rate.

    Called with the time [s] and the :class:`StateEstimate` (never the true
    state); returns an :class:`OffboardSetpoint`, or None to send nothing (the
    autopilot falls back to position hold once the last setpoint is older than
    its timeout).
    """

    def __call__(self, t: float, est: StateEstimate) -> OffboardSetpoint | None: ...


@dataclass(frozen=True)
class AttitudeCommand:
    """What the autopilot's inner loops currently track.

    Parameters
    ----------
    thrust_mps2 : float
        Collective thrust per unit mass [m/s^2].
    eta : numpy.ndarray, shape (3,)
        Roll, pitch, yaw setpoint [rad].
    mode : Mode
    """

    thrust_mps2: float
    eta: np.ndarray
    mode: Mode


Observer = Callable[[float, StateEstimate, AttitudeCommand], LogInfo | None]
"""Called at every control step in every phase with ``(t, estimate, command)``.

Order at a control step: new estimate -> offboard controller (if the phase has
one) -> observer -> log row. The observer's ``command`` is what the autopilot
tracks from ``t`` until the next control step (the controller's new setpoint
in offboard mode, the autopilot's own otherwise).
"""


# --------------------------------------------------------------------------- #
# Phases
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Takeoff:
    """Arm and climb vertically under the autopilot to ``height_m`` above the terrain."""

    height_m: float
    max_duration_s: float = 60.0


@dataclass(frozen=True)
class Offboard:
    """Fly on an offboard controller's setpoints.

    Ends when ``until(sim)`` returns True or after ``duration_s``; exceeding
    ``max_duration_s`` ends the flight as ``timeout``. The controller is
    queried for the whole phase even after an offboard loss (the autopilot
    then holds position).
    """

    controller: OffboardController
    until: Callable[[Simulator], bool] | None = None
    duration_s: float | None = None
    max_duration_s: float | None = None

    def __post_init__(self) -> None:
        if self.until is None and self.duration_s is None and self.max_duration_s is None:
            raise ValueError("Offboard phase needs until, duration_s or max_duration_s")


@dataclass(frozen=True)
class Hold:
    """Hold ``position`` for ``duration_s``; by default keep holding (after take-off) or hold here."""

    duration_s: float
    position: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Idle:
    """Let time pass without a command (e.g. standing disarmed on the ground before take-off)."""

    duration_s: float


@dataclass(frozen=True)
class Land:
    """Land at ``xy`` (default: here): fly there at the current height, descend until touchdown, disarm."""

    xy: tuple[float, float] | None = None
    max_duration_s: float = 120.0


Phase = Takeoff | Offboard | Hold | Land | Idle


# --------------------------------------------------------------------------- #
# Plant and estimate
# --------------------------------------------------------------------------- #
class Plant:
    """The 6-DOF multirotor (the airframe's rotor count) integrated with RK4 at a fixed step.

    Parameters
    ----------
    params : VehicleParams
    dt_s : float
        Integration step [s].
    """

    def __init__(self, params: VehicleParams, dt_s: float) -> None:
        self.params = params
        self.dt_s = dt_s
        self.layout = multirotor_state(params.airframe.rotor_count)
        """The state layout (:func:`~terrainflight.vehicles.dynamics.multirotor_state`)."""
        ode = multirotor_model(params)
        self.step_function = rk4_step(ode, dt_s)
        """The RK4 step ``(x, u, p) -> x_next`` (:func:`~terrainflight.vehicles.dynamics.rk4_step`)."""
        self._step = Buffered(self.step_function)
        self._force = Buffered(_external_force_function(ode, params.airframe.mass_kg))
        self.x = self._step.args[0]
        """The state (:attr:`layout`), updated in place; shape (13 + n,)."""
        self.u = self._step.args[1]
        """Rotor speed commands [rad/s]; shape (n,)."""
        self.p = self._step.args[2]
        """Parameters (MULTIROTOR_PARAM): wind [m/s], extra force [N]; shape (6,)."""

    def step(self) -> None:
        """Advance ``x`` by one step with the current ``u`` and ``p``."""
        self.x[:] = self._step()

    def external_force(self) -> np.ndarray:
        """Force [N] the wind and the extra force add at the current state, against still air; shape (3,)."""
        a = self._force.args
        a[0][:] = self.x
        a[1][:] = self.u
        a[2][:] = self.p
        return self._force().copy()


def _external_force_function(ode: ca.Function, mass_kg: float) -> ca.Function:
    """``(x, u, p) -> m (a(x, u, p) - a(x, u, 0))`` [N]: the plant model evaluated twice in one call,
    with the parameters and in still air (``a`` the acceleration part of ``ode``).

    Built in SX: the two evaluations share what does not depend on ``p`` and the still-air one
    folds its zeros, with the same floating-point result as two calls of ``ode``.
    """
    x = ca.SX.sym("x", ode.size1_in(0))
    u = ca.SX.sym("u", ode.size1_in(1))
    p = ca.SX.sym("p", ode.size1_in(2))
    with_wind = ode(x, u, p)[_V.start : _V.stop]
    still = ode(x, u, ca.DM.zeros(ode.size1_in(2)))[_V.start : _V.stop]
    return ca.Function("external_force", [x, u, p], [mass_kg * (with_wind - still)], ["x", "u", "p"], ["f"])


def _divider(plant_hz: float, rate_hz: float, name: str) -> int:
    """Plant steps per period of ``rate_hz``; a ValueError unless the rate divides the plant rate."""
    div = plant_hz / rate_hz
    if rate_hz <= 0 or abs(div - round(div)) > 1e-9 or round(div) < 1:
        raise ValueError(f"{name} ({rate_hz} Hz) must divide the plant rate ({plant_hz} Hz)")
    return round(div)


def _level(q: np.ndarray) -> np.ndarray:
    return euler_to_quat(np.array([0.0, 0.0, quat_to_euler(q)[2]]))


# --------------------------------------------------------------------------- #
# Simulator
# --------------------------------------------------------------------------- #
class Simulator:
    """Plant + autopilot + wind + estimate, scheduled at their own rates.

    Parameters
    ----------
    params : VehicleParams
    terrain : Terrain or None
        Ground and obstacles; None for open air (no contact, no collision).
    wind : Wind or None
        Air velocity over time; None for still air.
    config : SimulationConfig, optional
        Rates, estimate errors, time limit, seed.
    control_rate_hz : float
        Rate of offboard setpoints and log rows [Hz]; must divide the plant rate.
    start_xy : (float, float)
        Where the vehicle stands on the ground at t = 0 [m] (ignored with ``start_state``).
    start_yaw : float
        Initial heading [rad].
    start_state : numpy.ndarray, optional
        Airborne initial state (``multirotor_state`` of the airframe); the autopilot starts in ``hold`` there.
    gains : AutopilotGains, optional
    observer : Observer, optional
        Called at every control step of every phase (e.g. an EKF that must run
        before hand-over); its :class:`LogInfo` fills log columns.
    extra_force : callable, optional
        ``f(t) -> (3,)`` additional external force on the plant, ENU [N].
    progress : callable, optional
        ``progress(sim)`` called every ``progress_interval_s`` of simulated time
        (for a progress display; it must not change the simulation).
    progress_interval_s : float
        Simulated time between progress calls [s].
    plant_params : VehicleParams, optional
        The true vehicle, when it differs from ``params`` (what the autopilot
        is tuned for): plant/model mismatch. Default ``params``.
    """

    def __init__(
        self,
        params: VehicleParams,
        terrain: Terrain | None = None,
        wind: Wind | None = None,
        config: SimulationConfig | None = None,
        *,
        control_rate_hz: float = 50.0,
        start_xy: tuple[float, float] = (0.0, 0.0),
        start_yaw: float = 0.0,
        start_state: np.ndarray | None = None,
        gains: AutopilotGains | None = None,
        observer: Observer | None = None,
        extra_force: Callable[[float], np.ndarray] | None = None,
        progress: Callable[[Simulator], None] | None = None,
        progress_interval_s: float = 1.0,
        plant_params: VehicleParams | None = None,
    ) -> None:
        cfg = config or SimulationConfig()
        self.progress = progress
        self._progress_div = max(1, round(progress_interval_s * cfg.plant_rate_hz))
        self.config = cfg
        self.params = params
        self.terrain = terrain
        self.wind = wind or Wind.calm()
        self._clearance_xy, self._clearance_z = (math.nan, math.nan), math.nan
        self.dt = 1.0 / cfg.plant_rate_hz
        self._est_div = _divider(cfg.plant_rate_hz, cfg.estimate_rate_hz, "estimate_rate_hz")
        self._ctrl_div = _divider(cfg.plant_rate_hz, control_rate_hz, "control_rate_hz")
        self.control_rate_hz = control_rate_hz
        self.plant = Plant(plant_params or params, self.dt)
        self.autopilot = Autopilot(params, gains)
        self._compiled: CompiledAdvance | None = None
        inner: CompiledInnerLoop | None = None
        self.inner_loop = "python"
        """The route of the inner loop: ``python`` (the reference), ``compiled`` (C) or ``interpreted``
        (the compiled route's function without a C compiler) (:mod:`~terrainflight.sim.inner_loop`)."""
        self.inner_loop_note = ""
        """Why the route is not the one ``config.inner_loop`` asked for ('' when it is)."""
        self.inner_loop_build_s = 0.0
        """Time spent building (and JIT-compiling) the compiled route's function here [s]; 0 when cached."""
        if cfg.inner_loop == "compiled":
            self.inner_loop_note = compiled_route_unavailable(self.autopilot)
            if not self.inner_loop_note:
                inner = CompiledInnerLoop(
                    self.autopilot,
                    self.plant.step_function,
                    self.dt,
                    self._ctrl_div,
                    key=(plant_params or params, params, self.autopilot.gains),
                )
                self.inner_loop = "compiled" if inner.compiled else "interpreted"
                self.inner_loop_note = inner.note
                self.inner_loop_build_s = inner.build_time_s
        self.observer = observer
        self.extra_force = extra_force
        self._rng = np.random.default_rng(cfg.seed)
        self.max_duration_s = cfg.duration_limit_s()
        self._n_max = math.ceil(self.max_duration_s / self.dt) + 1
        self._wind_table = self.wind.table(self.dt, self._n_max + 1)
        self.faults = (
            FaultSchedule(cfg.faults, self.plant.layout.size - S.size, self.dt) if cfg.faults.any else None
        )
        """The injected faults (:mod:`~terrainflight.sim.faults`), None without any."""
        self._wind_base = self._wind_table.copy() if self.faults is not None else None
        if self.faults is not None:
            self.faults.apply_gust(self._wind_table)
        self._delay_steps = round(cfg.estimate_delay_s / self.dt)
        spike = 0 if self.faults is None else self.faults.spike_steps
        self._keep_history = self._delay_steps + spike > 0
        self._history: deque[np.ndarray] = deque(maxlen=self._delay_steps + spike + 1)
        self._att_bias = np.asarray(cfg.attitude_bias_rad, float)
        self._q_bias = euler_to_quat(self._att_bias)
        # the estimate's biases and noise scales in the order of its twelve numbers (p, v, eta, w)
        self._est_bias = np.r_[
            cfg.position_bias_m, cfg.velocity_bias_mps, self._att_bias, np.zeros(3)
        ].astype(float)
        self._est_sigma = np.repeat(
            [cfg.position_noise_m, cfg.velocity_noise_mps, cfg.attitude_noise_rad, cfg.gyro_noise_rps], 3
        )
        self._est_true = np.zeros(12)
        # estimate noise drawn in blocks of estimates where nothing else draws from the stream between
        # (no gyroscope noise): the same numbers in the same order, fewer calls
        self._noise_rows = _NOISE_BLOCK if cfg.gyro_noise_rps == 0 else 1
        self._noise = np.empty((0, _ESTIMATE_DRAWS))
        self._noise_i = 0
        if inner is not None:
            self._compiled = CompiledAdvance(
                inner,
                AdvanceSetup(
                    x=self.plant.x,
                    p=self.plant.p,
                    wind=self._wind_table,
                    rng=self._rng,
                    q_bias=self._q_bias,
                    gyro_noise_rps=cfg.gyro_noise_rps,
                    extra_force=extra_force,
                    dt_s=self.dt,
                    estimate_div=self._est_div,
                    control_div=self._ctrl_div,
                    history=self._history if self._keep_history else None,
                    estimate_source=self._delayed,
                    estimate_noise=self._estimate_noise,
                    contact=None if terrain is None else ContactCheck(self._contact_due, self._touch),
                ),
            )
        # initial state
        if start_state is not None:
            self.plant.x[:] = np.asarray(start_state, float)
            self.on_ground = False
        else:
            gz = self._clearance(*start_xy) if terrain is not None else 0.0
            x0 = hover_state(
                self.plant.layout, np.array([start_xy[0], start_xy[1], gz]), start_yaw, plant_params or params
            )
            x0[_R] = 0.0
            self.plant.x[:] = x0
            self.on_ground = True
        self.k = 0
        self._last_gz = -math.inf if terrain is None else self._clearance(self.plant.x[0], self.plant.x[1])
        self.estimate = self._make_estimate(0.0)
        if start_state is not None:
            self.autopilot.hold(0.0, self.estimate, reason="started airborne")
        # bookkeeping
        self._recorder = LogRecorder()
        self.phases: list[PhaseRecord] = []
        self.events: list[dict[str, Any]] = []
        self.fault_monitor = FaultMonitor(
            self.faults, self.autopilot, 1.0 / control_rate_hz, cfg.faults.gps_jump_hold_m, self.events
        )
        """Fault onsets, detectors and the simulator's decisions (:class:`~terrainflight.sim.faults.FaultMonitor`)."""
        self.status: ExitStatus | None = None
        self.reason = ""
        self.wall_time_s = 0.0
        self.cpu_time_s = 0.0
        self.controller_time_s = 0.0
        self._n_events_seen = 0
        self._current_phase = "init"
        self._last_sp: OffboardSetpoint | None = None
        self._last_sp_k = -1
        self._last_sp_rejected = False
        self._last_row_k = -1
        self._last_est_k = -1
        self._takeoff_z, self._near_since = math.nan, None  # take-off target [m], time near it [s]
        self._info: LogInfo | None = None
        self._info_k = -1

    @classmethod
    def from_mission(
        cls,
        mission: Mission,
        terrain: Terrain | None,
        *,
        start_xy: tuple[float, float] | None = None,
        **options: Any,
    ) -> Simulator:
        """The simulator a mission file describes.

        Vehicle, wind (Dryden scales at the desired height above terrain),
        simulation settings and control rate come from ``mission``; the vehicle
        stands at ``start_xy`` (default: the terrain's first waypoint, else the
        origin). ``options`` are the other keywords of :class:`Simulator`
        (``start_yaw``, ``observer``, ``gains``, ``progress``, ...).
        """
        cfg = mission.simulation
        if start_xy is None:
            wp = getattr(terrain, "waypoints_local", None)
            start_xy = (float(wp[0][0]), float(wp[0][1])) if wp is not None and len(wp) else (0.0, 0.0)
        wind = Wind.from_config(
            mission.wind, 1.0 / cfg.plant_rate_hz, cfg.duration_limit_s(), height_m=mission.altitude.desired_m
        )
        rate = mission.controller.rate_hz
        return cls(
            mission.vehicle_params(), terrain, wind, cfg, control_rate_hz=rate, start_xy=start_xy, **options
        )

    # -- views ------------------------------------------------------------------ #
    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.k * self.dt

    @property
    def state(self) -> np.ndarray:
        """Copy of the true plant state (``multirotor_state`` of the airframe) -- for tests and phase conditions, not for controllers."""
        return self.plant.x.copy()

    @property
    def finished(self) -> bool:
        """Whether the flight has ended (crash, timeout, abort)."""
        return self.status is not None

    @property
    def phase(self) -> str:
        """Name of the current (or last) phase."""
        return self._current_phase

    @property
    def phase_time(self) -> float:
        """Time since the current phase started [s]."""
        return self.t - self.phases[-1].start if self.phases else self.t

    def _clearance(self, x: float, y: float) -> float:
        """Clearance surface height at ``(x, y)`` [m]; the last point's value is kept (contact
        check, estimate and log row ask for the same point at one step)."""
        assert self.terrain is not None
        xy = (float(x), float(y))
        if xy != self._clearance_xy:
            self._clearance_xy = xy
            self._clearance_z = self.terrain.clearance.height_at(*xy)
        return self._clearance_z

    # -- estimate ----------------------------------------------------------------- #
    def rebase_faults(self, origin_s: float | None) -> None:
        """Count the fault times from ``origin_s`` [s] on (the mission's follow phase starts there);
        None holds every fault back until the next call."""
        if self.faults is None:
            return
        assert self._wind_base is not None
        self.faults.rebase(origin_s)
        self._wind_table[:] = self._wind_base
        self.faults.apply_gust(self._wind_table)
        self.fault_monitor.rebase()

    def inject_faults(self, faults: FaultsConfig) -> None:
        """Replace the scheduled faults by ``faults`` while the simulation runs (a fault injected over
        MAVLink), their times counting from the current origin (t = 0 unless rebased).

        Faults that started before now are not logged again. A delay spike is limited to the
        estimate history the simulator keeps (its construction-time ``estimate_delay_s`` and spike).
        """
        origin = 0.0 if self.faults is None else self.faults.origin_s
        self.faults = FaultSchedule(faults, self.plant.layout.size - S.size, self.dt)
        if self._wind_base is None:
            self._wind_base = self._wind_table.copy()
        self.rebase_faults(origin)
        self.fault_monitor.replace_schedule(self.faults, faults.gps_jump_hold_m, self.t)

    def _delayed(self, k: int) -> np.ndarray:
        """The state the estimate at step ``k`` is made from (the latency, and any spike, ago)."""
        h = self._history
        d = self._delay_steps + (0 if self.faults is None else self.faults.delay_steps(k))
        return h[max(0, len(h) - 1 - d)]

    def _make_estimate(self, t: float) -> StateEstimate:
        x = self._delayed(self.k) if self._keep_history and self._history else self.plant.x
        return self._estimate_from(t, x, self._estimate_noise())

    def _estimate_noise(self) -> np.ndarray:
        """The noise of the next estimate: its standard normal numbers (:data:`_ESTIMATE_DRAWS`) times
        the noise scales, shape (12,) (a row of the current block, valid until the block is used up).

        Without gyroscope noise the estimates are the only draws from the simulator's stream, so
        :data:`_NOISE_BLOCK` estimates are drawn at once: the same numbers as one draw each.
        """
        i = self._noise_i
        if i == self._noise.shape[0]:
            self._noise = self._est_sigma * self._rng.standard_normal((self._noise_rows, _ESTIMATE_DRAWS))
            i = 0
        self._noise_i = i + 1
        return self._noise[i]

    def _estimate_from(self, t: float, x: np.ndarray, noise: np.ndarray) -> StateEstimate:
        """The estimate at ``t`` [s] of true state ``x`` with ``noise`` (:meth:`_estimate_noise`:
        position, velocity, attitude, rates; 3 each)."""
        # the twelve numbers at once (two array operations, not twelve): p, v, eta, w
        true = self._est_true
        true[0:6] = x[_PV]
        true[6:9] = quat_to_euler(x[_Q])
        true[9:12] = x[_W]
        e = true + self._est_bias + noise
        p = e[0:3]
        if self.faults is not None:
            offset = self.faults.position_offset(round(t / self.dt))
            if offset is not None:
                p = p + offset
        return StateEstimate(t, p, e[3:6], euler_to_quat(e[6:9]), e[9:12])

    # -- phases --------------------------------------------------------------------- #
    def run(self, phases: Sequence[tuple[str, Phase]]) -> FlightLog:
        """Run ``phases`` in order (stopping at the first failure) and return the log."""
        for name, phase in phases:
            if self.finished:
                break
            self.run_phase(name, phase)
        return self.finish()

    def run_phase(self, name: str, phase: Phase) -> PhaseRecord:
        """Run one phase to its end; returns its record (``status`` done/timeout/crashed/...)."""
        rec = PhaseRecord(name, type(phase).__name__.lower(), self.t)
        self.phases.append(rec)
        self._current_phase = name
        if self.finished:
            rec.end, rec.status, rec.reason = self.t, "skipped", f"flight already {self.status}"
            return rec
        ap, est = self.autopilot, self.estimate
        t0 = self.t
        controller: OffboardController | None = None
        until: Callable[[Simulator], bool] | None = None
        duration: float | None = None
        limit: float | None = None
        if isinstance(phase, Takeoff):
            gz = self._clearance(est.p[0], est.p[1]) if self.terrain is not None else self.plant.x[2]
            ap.takeoff(self.t, est, gz + phase.height_m)
            self._takeoff_z, self._near_since = gz + phase.height_m, None
            limit = phase.max_duration_s
        elif isinstance(phase, Offboard):
            controller, until, duration, limit = (
                phase.controller,
                phase.until,
                phase.duration_s,
                phase.max_duration_s,
            )
            sp = self._ask(controller, self.t, est)
            if sp is None:
                return self._end_phase(
                    rec, "aborted", "controller gave no setpoint at hand-over", ExitStatus.ABORTED
                )
            if not ap.set_offboard_setpoint(self.t, sp):
                return self._end_phase(
                    rec, "aborted", "controller gave a non-finite setpoint at hand-over", ExitStatus.ABORTED
                )
            ap.start_offboard(self.t)
        elif isinstance(phase, Hold):
            if phase.position is not None:
                ap.hold(self.t, est, np.asarray(phase.position, float))
            elif ap.mode is not Mode.HOLD:
                ap.hold(self.t, est)
            duration = phase.duration_s
        elif isinstance(phase, Idle):
            duration = phase.duration_s
        elif isinstance(phase, Land):
            ap.land(self.t, est, None if phase.xy is None else np.asarray(phase.xy, float))
            limit = phase.max_duration_s
        else:  # pragma: no cover - typing guards this
            raise TypeError(f"unknown phase {phase!r}")
        wall0, cpu0 = time.perf_counter(), time.process_time()
        try:
            return self._loop(rec, phase, controller, until, duration, limit, t0)
        finally:
            self.wall_time_s += time.perf_counter() - wall0
            self.cpu_time_s += time.process_time() - cpu0

    def _near_takeoff_height(self, t: float, height_m: float) -> bool:
        """Whether the estimate has stayed near the take-off height for TAKEOFF_HOLD_S since the climb ended."""
        z = self._takeoff_z
        if self.autopilot.p_sp[2] < z - 1e-6 or abs(self.estimate.p[2] - z) >= TAKEOFF_BAND * height_m:
            self._near_since = None
            return False
        if self._near_since is None:
            self._near_since = t
        return t - self._near_since >= TAKEOFF_HOLD_S - 1e-9

    def _end_phase(
        self, rec: PhaseRecord, status: str, reason: str, flight: ExitStatus | None = None
    ) -> PhaseRecord:
        rec.end, rec.status, rec.reason = self.t, status, reason
        if flight is not None and self.status is None:
            self.status, self.reason = flight, f"{rec.name}: {reason}"
        return rec

    def _ask(self, controller: OffboardController, t: float, est: StateEstimate) -> OffboardSetpoint | None:
        c0 = time.perf_counter()
        sp = controller(t, est)
        self.controller_time_s += time.perf_counter() - c0
        if sp is not None:
            self._last_sp, self._last_sp_k = sp, self.k
            self._last_sp_rejected = False
        return sp

    def _loop(
        self,
        rec: PhaseRecord,
        phase: Phase,
        controller: OffboardController | None,
        until: Callable[[Simulator], bool] | None,
        duration: float | None,
        limit: float | None,
        t0: float,
    ) -> PhaseRecord:
        ap, plant, cfg = self.autopilot, self.plant, self.config
        x, u, pw = plant.x, plant.u, plant.p
        dt = self.dt
        est_div, ctrl_div = self._est_div, self._ctrl_div
        terrain = self.terrain
        history = self._history
        gyro_sigma = cfg.gyro_noise_rps
        q_bias = self._q_bias
        biased = bool(np.any(self._att_bias != 0))
        delayed = self._keep_history
        first = True
        while True:
            k = self.k
            t = k * dt
            if delayed:
                history.append(x.copy())
            if k % est_div == 0 and k != self._last_est_k:
                self._last_est_k = k
                self.estimate = self._make_estimate(t)
                gz = None if terrain is None else self._clearance(x[0], x[1])
                ap.update_estimate(t, self.estimate, gz)
                self._note_events()
            if k % ctrl_div == 0:
                self._check_faults(t)
                if controller is not None and not first:
                    sp = self._ask(controller, t, self.estimate)
                    if sp is not None and not ap.set_offboard_setpoint(t, sp):
                        self._last_sp_rejected = True
                        if ap.rejected_setpoints == 1:
                            self.events.append(
                                {
                                    "t": t,
                                    "kind": "setpoint",
                                    "detail": "non-finite offboard setpoint rejected",
                                }
                            )
                if self.observer is not None and k != self._last_row_k:
                    # after the controller: it sees the command applied from now to the next step
                    self._observe(t)
                if k != self._last_row_k:  # a phase boundary's row belongs to the phase that ended
                    self._log_row(t)
                    if self.progress is not None and k % self._progress_div == 0:
                        self.progress(self)
                first = False
                # end of phase?
                elapsed = t - t0
                if isinstance(phase, Takeoff) and ap.takeoff_done:
                    return self._end_phase(rec, "done", "reached take-off height")
                if isinstance(phase, Takeoff) and self._near_takeoff_height(t, phase.height_m):
                    return self._end_phase(
                        rec, "done", f"reached take-off height (within {TAKEOFF_BAND * phase.height_m:.2g} m "
                        f"for {TAKEOFF_HOLD_S:g} s, not settled within the autopilot's tolerance)"
                    )  # fmt: skip
                if isinstance(phase, Land) and ap.mode is Mode.LANDED:
                    return self._end_phase(rec, "done", "landed and disarmed")
                if until is not None and until(self):
                    return self._end_phase(rec, "done", "condition met")
                if duration is not None and elapsed >= duration - 1e-9:
                    return self._end_phase(rec, "done", "duration elapsed")
                if limit is not None and elapsed >= limit - 1e-9:
                    return self._end_phase(rec, "timeout", f"not done after {limit:g} s", ExitStatus.TIMEOUT)
                if k >= self._n_max - 1:
                    return self._end_phase(
                        rec, "timeout", f"flight exceeded {self.max_duration_s:g} s", ExitStatus.TIMEOUT
                    )
            # inner loops at the plant rate
            if self._compiled is not None:
                seg = self._compiled.advance(k, self.on_ground, self.faults)
                self.k = seg.k
                if seg.last_estimate_k is not None:
                    self._last_est_k = seg.last_estimate_k
                if seg.estimate is not None:
                    self.estimate = self._estimate_from(*seg.estimate)
                if seg.end is not None:
                    return self._stop(rec, *seg.end)
                continue
            if biased:
                q_meas = quat_multiply(x[_Q], q_bias)
            else:
                q_meas = x[_Q]
            w_meas = x[_W] + gyro_sigma * self._rng.standard_normal(3) if gyro_sigma > 0 else x[_W]
            u[:] = ap.rotor_commands(q_meas, w_meas, dt)
            if self.faults is not None:
                scale = self.faults.rotor_scale(k)
                if scale is not None:
                    u *= scale  # a failed rotor gives less than its command
            pw[0:3] = self._wind_table[k]
            if self.extra_force is not None:
                pw[3:6] = self.extra_force(t)
            plant.step()
            self.k = k + 1
            if k % est_div == 0 and (not np.isfinite(x).all() or 1 - 2 * (x[7] ** 2 + x[8] ** 2) < -0.5):
                return self._stop(rec, ExitStatus.UNSTABLE, UNSTABLE_REASON)
            if terrain is not None and self._contact_due(x[2], self.k):
                failure = self._contact()
                if failure:
                    return self._stop(rec, ExitStatus.CRASHED, failure)

    def _stop(self, rec: PhaseRecord, status: ExitStatus, reason: str) -> PhaseRecord:
        """End the phase and the flight as unstable or crashed (a crash is an event with its own log row)."""
        if status is ExitStatus.CRASHED:
            self.events.append({"t": self.t, "kind": "crash", "detail": reason})
            self._log_row(self.t)
        return self._end_phase(rec, status.value, reason, status)

    def _contact_due(self, z: float, k: int) -> bool:
        """Whether contact is checked at height ``z`` [m] after step ``k``: every step near the
        ground, at the estimate rate higher up."""
        return z - self._last_gz < NEAR_GROUND_M or k % self._est_div == 0

    def _touch(self, x: np.ndarray) -> str | None:
        """The compiled route's contact check (:class:`~terrainflight.sim.inner_loop.ContactCheck`) on
        the state ``x`` of a plant step: None when the flight goes on as it is, else the crash
        description or '' (the vehicle now rests on the ground, ``plant.x`` moved)."""
        if self._clear_of_ground(*x[_P].tolist()):  # without copying the state into the plant first
            return None
        self.plant.x[:] = x
        failure = self._contact()
        return failure if failure or self.on_ground else None

    def _clear_of_ground(self, px: float, py: float, pz: float) -> bool:
        """Whether a vehicle at ``(px, py, pz)`` [m] is at or above the clearance surface (then it is
        off the ground); the surface's height below it is kept for the next contact checks."""
        gz = self._clearance(px, py)
        self._last_gz = gz
        if pz >= gz:
            self.on_ground = False
            return True
        return False

    def _contact(self) -> str:
        """Ground contact after a plant step; returns a crash description or ''."""
        x = self.plant.x
        if self._clear_of_ground(x[0], x[1], x[2]):
            return ""
        gz = self._last_gz
        mode = self.autopilot.mode
        gentle_mode = mode in (Mode.IDLE, Mode.LANDED, Mode.LAND, Mode.TAKEOFF)
        vz, vxy = float(x[5]), math.hypot(x[3], x[4])
        bz = 1 - 2 * (x[7] ** 2 + x[8] ** 2)  # body z . up = cos(tilt)
        gentle = gentle_mode and vz > -1.5 and vxy < 1.0 and bz > math.cos(math.radians(30))
        if not gentle and self.config.collision:
            return (
                f"hit the terrain at ({x[0]:.2f}, {x[1]:.2f}, {x[2]:.2f}) m, {gz - x[2]:.2f} m below the "
                f"clearance surface, speed {math.sqrt(vxy**2 + vz**2):.2f} m/s, mode {mode.value}"
            )
        x[2] = gz
        x[_V] = 0.0
        x[_W] = 0.0
        x[_Q] = _level(x[_Q])
        self.on_ground = True
        return ""

    @property
    def command(self) -> AttitudeCommand:
        """What the autopilot's inner loops track now (thrust [m/s^2], attitude [rad], mode)."""
        thrust, eta = self._command_numbers()
        return AttitudeCommand(thrust, eta, self.autopilot.mode)

    def _command_numbers(self) -> tuple[float, np.ndarray]:
        """The thrust [m/s^2] and attitude [rad] of :attr:`command` (the log row takes them without
        making the command)."""
        ap = self.autopilot
        return ap.thrust_sp / ap.mass, np.asarray(ap.att_sp_euler, float)

    def _observe(self, t: float) -> None:
        assert self.observer is not None
        c0 = time.perf_counter()
        self._info = self.observer(t, self.estimate, self.command)
        self._info_k = self.k
        self.controller_time_s += time.perf_counter() - c0

    def _note_events(self) -> None:
        ev = self.autopilot.events
        while self._n_events_seen < len(ev):
            t, mode, reason = ev[self._n_events_seen]
            self.events.append({"t": t, "kind": "mode", "detail": f"{mode}: {reason}"})
            self._n_events_seen += 1

    def note_event(self, kind: str, detail: str) -> None:
        """Add an event ``kind`` (e.g. ``decision``) at the current time to the flight's events."""
        self.events.append({"t": self.t, "kind": kind, "detail": detail})

    @property
    def motor_failure(self) -> MotorFailure | None:
        """The detected rotor failure (:class:`~terrainflight.sim.faults.MotorFailure`), None before one."""
        return self.fault_monitor.motor_failure

    @property
    def fault_hold(self) -> tuple[float, str] | None:
        """``(t, reason)`` of the last switch to hold on a fault the simulator detected, None before one."""
        return self.fault_monitor.fault_hold

    def _check_faults(self, t: float) -> None:
        """At a control step: the fault monitor (:class:`~terrainflight.sim.faults.FaultMonitor`);
        after a reallocation of the mixer the inner loops run on the Python route."""
        # near the ground the contact's torques are no rotor's (the height is the distance sensor's)
        airborne = self.terrain is None or (
            not self.on_ground and self.plant.x[2] - self._last_gz > NEAR_GROUND_M
        )
        if self.fault_monitor.check(t, self.estimate, airborne, self._note_events):
            self._compiled = None
            self.inner_loop_note = "python after the mixer was reallocated"

    def _log_row(self, t: float) -> None:
        self._last_row_k = self.k
        x, p, ap = self.plant.x, self.plant.p, self.autopilot
        p[0:3] = self._wind_table[min(self.k, self._wind_table.shape[0] - 1)]
        f_true = self.plant.external_force()
        if self.terrain is not None:
            heights = (self.terrain.surface.height_at(float(x[0]), float(x[1])), self._clearance(x[0], x[1]))
        else:
            heights = (math.nan, math.nan)
        self._recorder.record(
            t,
            x,
            self.estimate,
            self._command_numbers(),
            self._last_sp if self._last_sp_k == self.k else None,
            self._last_sp_rejected,
            self._info if self._info_k == self.k else None,
            (f_true, p[0:3]),
            heights,
            not self.on_ground,
            self._current_phase,
            ap.mode.value,
        )

    # -- end -------------------------------------------------------------------------- #
    def abort(self, reason: str) -> None:
        """Stop the flight as ``aborted`` (e.g. the mission found the plan unusable)."""
        if self.status is None:
            self.status, self.reason = ExitStatus.ABORTED, reason

    def finish(self) -> FlightLog:
        """Close the flight and return its :class:`FlightLog`."""
        if self.status is None:
            self.status, self.reason = ExitStatus.COMPLETE, "all phases done"
        meta = {
            **timing_meta(self.t, self.wall_time_s, self.cpu_time_s, self.controller_time_s),
            "plant_rate_hz": self.config.plant_rate_hz,
            "estimate_rate_hz": self.config.estimate_rate_hz,
            "control_rate_hz": self.control_rate_hz,
            "integrator": "rk4",
            "inner_loop": self.inner_loop,
            "inner_loop_build_s": self.inner_loop_build_s,
            "rotor_speed_max": self.params.airframe.rotor_speed_max,
            "wind": self.wind.describe(),
            "vehicle": self.params.name,
        }
        return self._recorder.flight_log(self.phases, self.events, self.status, self.reason, meta)


# --------------------------------------------------------------------------- #
# A simple offboard controller (no MPC)
# --------------------------------------------------------------------------- #
Reference = Callable[[float], tuple[np.ndarray, np.ndarray, float]]
"""``ref(t) -> (position [m], velocity [m/s], yaw [rad])``, ENU."""


class PositionOffboard:
    """Offboard controller that tracks a reference with the autopilot's PID position loop.

    The baseline without MPC and EKF (and the test controller): it sends
    thrust + attitude setpoints like the MPC does, computed by
    :class:`~terrainflight.sim.autopilot.PositionController`.

    Parameters
    ----------
    params : VehicleParams
    reference : Reference or array-like
        ``ref(t)``, or a fixed position (3,) [m] to hold.
    gains : AutopilotGains, optional
    """

    def __init__(
        self,
        params: VehicleParams,
        reference: Reference | Sequence[float] | np.ndarray,
        gains: AutopilotGains | None = None,
    ) -> None:
        self.loop = PositionController(params, gains or AutopilotGains())
        if callable(reference):
            self.reference: Reference = reference
        else:
            fixed = np.asarray(reference, float).reshape(3)
            self.reference = lambda t: (fixed, np.zeros(3), 0.0)
        self._t_last: float | None = None

    def __call__(self, t: float, est: StateEstimate) -> OffboardSetpoint:
        c0 = time.perf_counter()
        p_ref, v_ref, yaw = self.reference(t)
        dt = 0.0 if self._t_last is None else t - self._t_last
        self._t_last = t
        q, thrust = self.loop.update(
            np.asarray(p_ref, float), np.asarray(v_ref, float), yaw, est.p, est.v, dt
        )
        eta = quat_to_euler(q)
        return OffboardSetpoint(
            roll=float(eta[0]),
            pitch=float(eta[1]),
            yaw=float(eta[2]),
            thrust_mps2=thrust,
            reference=np.asarray(p_ref, float),
            solve_time_s=time.perf_counter() - c0,
        )
