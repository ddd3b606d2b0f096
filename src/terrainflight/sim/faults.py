"""Faults injected into the simulated flight, and the autopilot-side detectors that see them.

:class:`FaultSchedule` turns ``simulation.faults``
(:class:`~terrainflight.config.FaultsConfig`) into what the simulator applies
at each plant step ``k``: a per-rotor thrust factor between the mixer and the
plant (both inner-loop routes take it as a per-step input), a horizontal
offset of the position estimate (a GPS jump), an extra estimate latency (a
delay spike) and a horizontal gust added to the wind table.

The detectors run at the control rate on what a flight controller has:

- :class:`MotorFailureDetector`: the torque residual, the body torque the
  gyroscope's rate derivative shows minus the torque the mixer allocated
  (``J dw/dt + w x J w - A f_cmd``). A rotor that gives less than its command
  leaves a residual along its own column of the allocation matrix; the
  detector low-pass filters the residual, declares a failure once it stays
  above :data:`RESIDUAL_SHARE` of one rotor's hover torque for
  :data:`PERSIST_S`, and names the rotor whose column explains it best.
- :class:`PositionJumpDetector`: a position estimate that moves more than
  ``gps_jump_hold_m`` from where the previous one and its velocity put it.

:class:`FaultMonitor` runs both for the simulator, logs the faults' onsets and
makes the simulator's decisions (reallocation, hold); what follows (climb,
land) is the flight layer's (``docs/faults.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from terrainflight._util.rotations import as_floats
from terrainflight.config import FaultsConfig
from terrainflight.sim.autopilot import Autopilot, Mode, StateEstimate
from terrainflight.vehicles.airframes import allocation_matrix
from terrainflight.vehicles.params import GRAVITY

RESIDUAL_SHARE = 0.4
"""Torque residual, as a share of one rotor's hover-thrust torque about the roll/pitch axes, above
which a rotor is suspected [-]."""
PERSIST_S = 0.1
"""The filtered residual must stay above the threshold this long before a failure is declared [s]."""
RESIDUAL_TAU_S = 0.04
"""Time constant of the residual's low-pass filter [s]."""
LOSS_MIN = 0.3
"""Smallest thrust loss (share of the rotor's command) the named rotor must explain [-]."""


def _window(t_on: float | None, duration: float | None, origin: float, dt: float) -> tuple[int, int] | None:
    """Plant steps ``[k_on, k_off)`` of a fault at ``origin + t_on`` lasting ``duration`` (None: for ever)."""
    if t_on is None:
        return None
    k_on = math.ceil((origin + t_on) / dt - 1e-9)
    k_off = math.inf if duration is None else math.ceil((origin + t_on + duration) / dt - 1e-9)
    return k_on, k_off  # type: ignore[return-value]


class FaultSchedule:
    """The faults of ``simulation.faults`` by plant step.

    Parameters
    ----------
    cfg : FaultsConfig
    n_rotors : int
        The airframe's rotor count.
    dt_s : float
        Plant step [s].
    """

    def __init__(self, cfg: FaultsConfig, n_rotors: int, dt_s: float) -> None:
        if cfg.rotor_time_s is not None and cfg.rotor >= n_rotors:
            raise ValueError(
                f"simulation.faults.rotor {cfg.rotor} does not exist on a {n_rotors}-rotor airframe"
            )
        self.cfg = cfg
        self.n_rotors = n_rotors
        self.dt_s = dt_s
        self.origin_s: float | None = 0.0
        """Where the fault times count from [s]; None while they wait for a rebase."""
        self._scale = np.ones(n_rotors)
        self._scale[cfg.rotor] = math.sqrt(cfg.rotor_thrust_factor)
        jump = math.radians(cfg.gps_jump_heading_deg)
        self._offset = cfg.gps_jump_m * np.array([math.cos(jump), math.sin(jump), 0.0])
        gust = math.radians(cfg.gust_heading_deg)
        self.gust_vector = cfg.gust_mps * np.array([math.cos(gust), math.sin(gust), 0.0])
        """The gust's air velocity, ENU [m/s]."""
        self.spike_steps = round(cfg.delay_spike_s / dt_s) if cfg.delay_time_s is not None else 0
        """Extra estimate latency during the spike [plant steps] (0 without one)."""
        self.rebase(0.0)

    def rebase(self, origin_s: float | None) -> None:
        """Count the fault times from ``origin_s`` [s] (the start of the follow phase); None: no
        fault until the next rebase."""
        c, dt = self.cfg, self.dt_s
        self.origin_s = origin_s
        if origin_s is None:
            self.rotor_window = self.jump_window = self.delay_window = self.gust_window = None
            return
        self.rotor_window = _window(c.rotor_time_s, None, origin_s, dt)
        self.jump_window = _window(c.gps_jump_time_s, c.gps_jump_duration_s, origin_s, dt)
        self.delay_window = _window(c.delay_time_s, c.delay_duration_s, origin_s, dt)
        self.gust_window = _window(c.gust_time_s, c.gust_duration_s, origin_s, dt)

    @staticmethod
    def _in(window: tuple[int, int] | None, k: int) -> bool:
        return window is not None and window[0] <= k < window[1]

    def rotor_scale(self, k: int) -> np.ndarray | None:
        """Factors on the rotor speed commands at step ``k`` (square roots of the thrust factors), or None."""
        return self._scale if self._in(self.rotor_window, k) else None

    def rotor_scales(self, k0: int, n: int, out: np.ndarray) -> None:
        """Write the factors of steps ``k0 .. k0+n-1`` into ``out[:n]`` (shape (>= n, n_rotors))."""
        out[:n] = 1.0
        w = self.rotor_window
        if w is not None and k0 + n > w[0]:
            out[max(w[0] - k0, 0) : n] = self._scale

    def position_offset(self, k: int) -> np.ndarray | None:
        """Offset of the position estimate made at step ``k`` [m], or None."""
        return self._offset if self._in(self.jump_window, k) else None

    def delay_steps(self, k: int) -> int:
        """Extra estimate latency at step ``k`` [plant steps]."""
        return self.spike_steps if self._in(self.delay_window, k) else 0

    def apply_gust(self, table: np.ndarray) -> None:
        """Add the gust to a wind table (one row per plant step) in place."""
        w = self.gust_window
        if w is None or w[0] >= table.shape[0]:
            return
        table[w[0] : min(w[1], table.shape[0])] += self.gust_vector

    def onsets(self) -> list[tuple[float, str, str]]:
        """``(t, kind, detail)`` of each scheduled fault's start and end, in time order."""
        c, dt = self.cfg, self.dt_s
        out: list[tuple[float, str, str]] = []
        if self.rotor_window is not None:
            out.append(
                (
                    self.rotor_window[0] * dt,
                    "fault",
                    f"rotor {c.rotor} fails: thrust factor {c.rotor_thrust_factor:g}",
                )
            )
        if self.jump_window is not None:
            out.append(
                (
                    self.jump_window[0] * dt,
                    "fault",
                    f"position estimate jumps {c.gps_jump_m:g} m toward {c.gps_jump_heading_deg:g} deg "
                    f"for {c.gps_jump_duration_s:g} s",
                )
            )
            out.append((self.jump_window[1] * dt, "fault", "position estimate jump ends"))
        if self.delay_window is not None:
            out.append(
                (
                    self.delay_window[0] * dt,
                    "fault",
                    f"estimate delay spike: {c.delay_spike_s:g} s more for {c.delay_duration_s:g} s",
                )
            )
            out.append((self.delay_window[1] * dt, "fault", "estimate delay spike ends"))
        if self.gust_window is not None:
            out.append(
                (
                    self.gust_window[0] * dt,
                    "fault",
                    f"gust of {c.gust_mps:g} m/s toward {c.gust_heading_deg:g} deg for {c.gust_duration_s:g} s",
                )
            )
            out.append((self.gust_window[1] * dt, "fault", "gust ends"))
        return sorted(out, key=lambda e: e[0])


@dataclass(frozen=True)
class MotorFailure:
    """A detected rotor failure.

    Parameters
    ----------
    t : float
        Detection time [s].
    rotor : int
        The rotor whose allocation column explains the residual best.
    loss : float
        Estimated thrust loss, share of the rotor's command [-].
    residual_nm : float
        Filtered torque residual at detection [N m].
    """

    t: float
    rotor: int
    loss: float
    residual_nm: float


class MotorFailureDetector:
    """Rotor failure from the torque residual (the torque the vehicle does not produce).

    Parameters
    ----------
    autopilot : Autopilot
        Whose rate loop (filtered rate derivative, last gyro rate) and mixer
        (last allocation) are read.
    dt_s : float
        Interval between :meth:`update` calls [s] (the control period).
    """

    def __init__(self, autopilot: Autopilot, dt_s: float) -> None:
        af = autopilot.params.airframe
        self._ap = autopilot
        self._A = allocation_matrix(af)[1:4]
        self._J = tuple(float(j) for j in af.inertia_kgm2)
        self._k_n = af.thrust_constant
        self._a = dt_s / (dt_s + RESIDUAL_TAU_S)
        arm = float(np.min(np.hypot(self._A[0], self._A[1])))
        self.threshold_nm = RESIDUAL_SHARE * arm * af.mass_kg * GRAVITY / af.rotor_count
        """Residual above which a rotor is suspected [N m]."""
        self._n_persist = max(1, math.ceil(PERSIST_S / dt_s - 1e-9))
        self._residual = [0.0, 0.0, 0.0]
        self._above = 0
        self.failure: MotorFailure | None = None
        """The detection, once made (the detector then stops)."""

    @property
    def residual(self) -> np.ndarray:
        """The filtered torque residual [N m], shape (3,)."""
        return np.array(self._residual)

    def update(self, t: float) -> MotorFailure | None:
        """Update the residual at time ``t`` [s]; returns the failure when it is first detected."""
        ap = self._ap
        mix = ap.last_mix
        w = ap._w_prev
        if self.failure is not None or mix is None or w is None:
            self._above = 0
            return None
        # plain floats (this runs every control step), the operations of the vector form in order;
        # the allocated torque stays NumPy's product, whose summation order plain floats do not repeat
        f_cmd = self._k_n * mix.rotor_speeds**2
        ax, ay, az = (self._A @ f_cmd).tolist()
        wx, wy, wz = w
        j0, j1, j2 = self._J
        jx, jy, jz = j0 * wx, j1 * wy, j2 * wz
        dx, dy, dz = ap._dw_filt
        # J dw/dt + w x Jw - A f_cmd (w x Jw spelled out)
        r = (
            j0 * dx + (wy * jz - wz * jy) - ax,
            j1 * dy + (wz * jx - wx * jz) - ay,
            j2 * dz + (wx * jy - wy * jx) - az,
        )
        a, res = self._a, self._residual
        for i in range(3):
            res[i] += a * (r[i] - res[i])
        if math.hypot(res[0], res[1], res[2]) <= self.threshold_nm:
            self._above = 0
            return None
        self._above += 1
        if self._above < self._n_persist:
            return None
        residual = self.residual
        cols = self._A * f_cmd  # each rotor's commanded torque, one column per rotor
        best, best_err, best_loss = -1, math.inf, 0.0
        for i in range(cols.shape[1]):
            c = cols[:, i]
            cc = float(c @ c)
            if cc <= 0.0:
                continue
            loss = -float(residual @ c) / cc
            err = float(np.linalg.norm(residual + loss * c))
            if loss >= LOSS_MIN and err < best_err:
                best, best_err, best_loss = i, err, loss
        if best < 0:
            return None
        self.failure = MotorFailure(t, best, min(best_loss, 1.0), float(np.linalg.norm(residual)))
        return self.failure


class PositionJumpDetector:
    """A position estimate that jumps: it lands farther than ``limit_m`` from the previous one moved on
    by its velocity.

    Parameters
    ----------
    limit_m : float
        Horizontal jump that counts [m].
    """

    def __init__(self, limit_m: float) -> None:
        self.limit_m = limit_m
        self._last: tuple[float, float, float, float, float] | None = None  # t, x, y, vx, vy

    def update(self, t: float, p: np.ndarray, v: np.ndarray) -> np.ndarray | None:
        """The horizontal jump [m], shape (3,), when the estimate ``p`` [m] at ``t`` [s] jumped, else None."""
        # plain floats: it runs every control step on two horizontal components
        px, py = as_floats(p)[:2]
        vx, vy = as_floats(v)[:2]
        last, self._last = self._last, (t, px, py, vx, vy)
        if last is None:
            return None
        t0, p0x, p0y, v0x, v0y = last
        dt = t - t0
        dx = px - p0x - 0.5 * (vx + v0x) * dt
        dy = py - p0y - 0.5 * (vy + v0y) * dt
        return np.array([dx, dy, 0.0]) if math.hypot(dx, dy) > self.limit_m else None


class FaultMonitor:
    """The simulator's side of the faults at the control rate: onsets, detections, decisions.

    Logs the injected faults (:meth:`FaultSchedule.onsets`) as they start, runs
    :class:`MotorFailureDetector` and :class:`PositionJumpDetector`, and makes the
    autopilot-side decisions. A rotor failure on an airframe of six or more rotors
    reallocates the mixer without it (the inner loops must then run on the Python
    route, whose mixer has the reduced allocation); on fewer rotors it is reported only.
    A jump of the position estimate beyond ``gps_jump_hold_m`` switches an airborne
    vehicle to hold where the estimate now is, or, holding already, moves the hold
    point with the jump (the vehicle stays where it physically is). What follows is the
    flight layer's (:attr:`motor_failure`, :attr:`fault_hold`).

    Parameters
    ----------
    schedule : FaultSchedule or None
        The injected faults; None without any.
    autopilot : Autopilot
        Whose rotors and estimate are watched and whose mixer and mode are changed.
    dt_s : float
        Interval between :meth:`check` calls [s] (the control period).
    jump_limit_m : float
        Horizontal jump of the position estimate that counts [m].
    events : list of dict
        The flight's events, appended to (``t``, ``kind``, ``detail``).
    """

    def __init__(
        self,
        schedule: FaultSchedule | None,
        autopilot: Autopilot,
        dt_s: float,
        jump_limit_m: float,
        events: list[dict[str, Any]],
    ) -> None:
        self.schedule = schedule
        self._ap = autopilot
        self._events = events
        self._motor = MotorFailureDetector(autopilot, dt_s)
        self._jump = PositionJumpDetector(jump_limit_m)
        self._onsets = [] if schedule is None else schedule.onsets()
        self.motor_failure: MotorFailure | None = None
        """The detected rotor failure, None before one."""
        self.fault_hold: tuple[float, str] | None = None
        """``(t, reason)`` of the last switch to hold on a detected fault, None before one."""

    def rebase(self) -> None:
        """Take the onsets again from the schedule (after :meth:`FaultSchedule.rebase`)."""
        if self.schedule is not None:
            self._onsets = self.schedule.onsets()

    def replace_schedule(self, schedule: FaultSchedule, jump_limit_m: float, t: float) -> None:
        """Watch ``schedule`` from now on (faults injected at run time); onsets before ``t`` [s]
        are not logged again, and a jump counts beyond ``jump_limit_m`` [m]."""
        self.schedule = schedule
        self._jump.limit_m = jump_limit_m
        self._onsets = [o for o in schedule.onsets() if o[0] >= t - 1e-9]

    def check(
        self, t: float, est: StateEstimate, airborne: bool, note_mode_events: Callable[[], None]
    ) -> bool:
        """At the control step at ``t`` [s]: log the onsets due, run the detectors, act on them.

        ``airborne`` says whether the rotor detector may run (near the ground the contact's
        torques are no rotor's); ``note_mode_events`` copies the autopilot's mode changes into
        the events (called after a switch to hold, before its decision is logged). Returns
        whether the mixer was reallocated now (the compiled inner loop no longer applies).
        """
        events = self._events
        while self._onsets and self._onsets[0][0] <= t + 1e-9:
            t_on, kind, detail = self._onsets.pop(0)
            events.append({"t": t_on, "kind": kind, "detail": detail})
        ap = self._ap
        reallocated = False
        failure = self._motor.update(t) if airborne else None
        if failure is not None:
            self.motor_failure = failure
            events.append(
                {
                    "t": t,
                    "kind": "fault_detected",
                    "detail": f"rotor {failure.rotor}: {100 * failure.loss:.0f} % of its thrust missing "
                    f"(torque residual {failure.residual_nm:.3f} N m)",
                }
            )
            n = ap.params.airframe.rotor_count
            if n >= 6:
                ap.reallocate_without(failure.rotor)
                reallocated = True
                events.append(
                    {"t": t, "kind": "decision", "detail": f"mixer reallocated without rotor {failure.rotor}"}
                )
            else:
                events.append(
                    {
                        "t": t,
                        "kind": "decision",
                        "detail": f"no reallocation: a {n}-rotor airframe cannot hold attitude without a rotor",
                    }
                )
        jump = self._jump.update(t, est.p, est.v)
        if jump is not None and ap.mode in (Mode.OFFBOARD, Mode.HOLD):
            reason = f"position estimate jumped {math.hypot(jump[0], jump[1]):.1f} m"
            events.append({"t": t, "kind": "fault_detected", "detail": reason})
            if ap.mode is Mode.HOLD:  # move the hold point with the estimate: the vehicle stays put
                ap.hold(t, est, position=ap.p_sp + jump, reason=reason)
                detail = "hold point moved with the jump"
            else:
                ap.hold(t, est, reason=reason)
                detail = "hold where the estimate now is"
            note_mode_events()
            self.fault_hold = (t, reason)
            events.append({"t": t, "kind": "decision", "detail": detail})
        return reallocated
