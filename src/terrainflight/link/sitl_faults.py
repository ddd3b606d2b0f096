"""The SITL's failure injection (``MAV_CMD_INJECT_FAILURE``) and the failure reports PX4 sends.

PX4 takes ``MAV_CMD_INJECT_FAILURE`` (param1 failure unit, param2 failure
type, param3 instance: 0 all, else 1-based) only with ``SYS_FAILURE_EN`` 1: its
MAVLink receiver answers ``MAV_RESULT_DENIED`` otherwise
(``src/modules/mavlink/mavlink_receiver.cpp``); the commander's
``FailureInjector`` (``src/modules/commander/failure_detector/FailureInjector.cpp``)
answers a motor ``OFF`` / ``WRONG`` / ``OK`` ``ACCEPTED`` and the GPS injector
(``SensorGpsFailureInjector``) its ``OFF`` / ``STUCK`` / ``WRONG`` / ``OK``.
:class:`FailureInjection` does the same for what the simulator models and
answers ``MAV_RESULT_UNSUPPORTED`` for the rest (the docs say so of failure types
a simulator does not implement):

* motor ``OFF`` of instance ``i`` (1..rotor count): rotor ``i - 1`` stops (the
  simulator's rotor fault with thrust factor 0, from now on);
* GPS ``WRONG``: the position estimate jumps (the simulator's GPS jump, of the
  mission's ``simulation.faults.gps_jump_m`` toward ``gps_jump_heading_deg``)
  until GPS ``OK``;
* GPS ``OK``: the jump ends.

The simulator detects and handles the fault as in an in-process flight
(:mod:`~terrainflight.sim.faults`): a hexarotor's mixer is reallocated without
the rotor, a jumped estimate makes the autopilot hold. The SITL reports it as
PX4 does: a stopped motor's ESC goes offline at once in ``ESC_INFO.info`` and its
``ESC_STATUS`` rpm, voltage and current read 0 (PX4's ``FailureInjector`` clears the
blocked ESC's telemetry the same way), ``SYS_STATUS`` clears the health bit of ``MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS``
once the rotor failure is detected and of ``MAV_SYS_STATUS_SENSOR_GPS`` while the
GPS is rejected, ``ESTIMATOR_STATUS`` sets ``ESTIMATOR_GPS_GLITCH`` (and drops
``ESTIMATOR_POS_HORIZ_ABS``) while the GPS is rejected, and each detection is a
``STATUSTEXT`` of severity ``CRITICAL``.
"""

from __future__ import annotations

from collections.abc import Callable

from terrainflight.link.px4 import finite, mavlink
from terrainflight.link.sitl_context import SitlContext

M = mavlink
ESTIMATOR_OK = (
    M.ESTIMATOR_ATTITUDE
    | M.ESTIMATOR_VELOCITY_HORIZ
    | M.ESTIMATOR_VELOCITY_VERT
    | M.ESTIMATOR_POS_HORIZ_REL
    | M.ESTIMATOR_POS_HORIZ_ABS
    | M.ESTIMATOR_POS_VERT_ABS
    | M.ESTIMATOR_PRED_POS_HORIZ_REL
    | M.ESTIMATOR_PRED_POS_HORIZ_ABS
)
"""``ESTIMATOR_STATUS.flags`` of a healthy estimate with GPS."""
GPS_OPEN_ENDED_S = 1.0e6
"""Duration of a GPS jump injected with ``WRONG``: it lasts until GPS ``OK`` [s]."""


class FailureInjection:
    """``MAV_CMD_INJECT_FAILURE`` and the failure state the telemetry reports (module docstring).

    Parameters
    ----------
    ctx : SitlContext
        The vehicle's shared state; its simulator takes the faults.
    statustext : callable
        ``statustext(severity, text)`` sends a ``STATUSTEXT`` on every link (the telemetry's).
    """

    def __init__(self, ctx: SitlContext, statustext: Callable[[int, str], None]) -> None:
        self.ctx = ctx
        self._statustext = statustext
        self.faults = ctx.sim_config.faults
        """The simulator's faults: the mission's, then with each injection."""
        self.injected: list[dict[str, float]] = []
        """Accepted injections: time [s], unit, type, instance."""
        self.esc_offline = 0
        """ESCs that stopped reporting, one bit per motor (PX4's FailureInjector blocks a motor's ESC
        telemetry from the injection on)."""
        self._motor_reported = False
        self._gps_since: float | None = None
        """Since when the estimator rejects the GPS (an injected jump is on) [s]; None: it does not."""

    # ------------------------------------------------------------------ the command
    def inject(self, unit: float, kind: float, instance: float) -> int:
        """The ``MAV_RESULT`` of one ``MAV_CMD_INJECT_FAILURE`` (and its effect when accepted)."""
        ctx = self.ctx
        if int(ctx.params["SYS_FAILURE_EN"].value) != 1:
            ctx.event("INJECT_FAILURE denied: SYS_FAILURE_EN is 0")
            return M.MAV_RESULT_DENIED
        if not finite(unit, kind, instance):
            ctx.refuse("command", "INJECT_FAILURE with non-finite parameters")
            return M.MAV_RESULT_DENIED
        u, k, i = round(unit), round(kind), round(instance)
        n = ctx.vehicle_params.airframe.rotor_count
        t = ctx.t
        if u == M.FAILURE_UNIT_SYSTEM_MOTOR and k == M.FAILURE_TYPE_OFF and 1 <= i <= n:
            if self.faults.rotor_time_s is not None:
                return M.MAV_RESULT_UNSUPPORTED  # one rotor fault per flight in the simulator
            self._apply(rotor=i - 1, rotor_time_s=t, rotor_thrust_factor=0.0)
            self.esc_offline |= 1 << (i - 1)
            detail = f"motor {i} off (rotor {i - 1})"
        elif u == M.FAILURE_UNIT_SENSOR_GPS and k == M.FAILURE_TYPE_WRONG and i in (0, 1):
            if self._gps_active(t):
                return M.MAV_RESULT_ACCEPTED
            self._apply(gps_jump_time_s=t, gps_jump_duration_s=GPS_OPEN_ENDED_S)
            c = self.faults
            detail = f"GPS wrong: position {c.gps_jump_m:g} m toward {c.gps_jump_heading_deg:g} deg"
        elif u == M.FAILURE_UNIT_SENSOR_GPS and k == M.FAILURE_TYPE_OK and i in (0, 1):
            start = self.faults.gps_jump_time_s
            if self._gps_active(t):
                assert start is not None
                self._apply(gps_jump_duration_s=max(t - start, 1e-3))
            detail = "GPS ok"
        else:
            ctx.event(f"INJECT_FAILURE unit {u} type {k} instance {i}: unsupported")
            return M.MAV_RESULT_UNSUPPORTED
        self.injected.append({"t": t, "unit": u, "type": k, "instance": i})
        ctx.event(f"INJECT_FAILURE: {detail}")
        return M.MAV_RESULT_ACCEPTED

    def _apply(self, **update: float) -> None:
        self.faults = self.faults.model_copy(update=update)
        self.ctx.sim.inject_faults(self.faults)

    def _gps_active(self, t: float) -> bool:
        c = self.faults
        return (
            c.gps_jump_time_s is not None
            and c.gps_jump_time_s <= t < c.gps_jump_time_s + c.gps_jump_duration_s
        )

    # ------------------------------------------------------------------ each step
    def step(self) -> None:
        """After a simulator step: report new detections (``STATUSTEXT``) and the GPS rejection."""
        ctx = self.ctx
        sim = ctx.sim
        failure = sim.motor_failure
        if failure is not None and not self._motor_reported:
            self._motor_reported = True
            self._statustext(M.MAV_SEVERITY_CRITICAL, f"Motor failure detected: motor {failure.rotor + 1}")
        gps = self._gps_active(ctx.t)
        if gps and self._gps_since is None:
            self._gps_since = ctx.t
            self._statustext(M.MAV_SEVERITY_CRITICAL, "GPS glitch: position estimate rejected GPS")
        elif not gps and self._gps_since is not None:
            self._gps_since = None
            self._statustext(M.MAV_SEVERITY_INFO, "GPS glitch cleared")

    # ------------------------------------------------------------------ what telemetry reports
    @property
    def motor_failed(self) -> bool:
        """Whether the simulator's failure detector has declared a rotor failure."""
        return self.ctx.sim.motor_failure is not None

    @property
    def gps_rejected(self) -> bool:
        """Whether the estimator rejects the GPS (while an injected jump is on)."""
        return self._gps_since is not None

    def unhealthy(self) -> int:
        """``MAV_SYS_STATUS_SENSOR`` bits to clear from ``SYS_STATUS.onboard_control_sensors_health``."""
        bits = 0
        if self.motor_failed:
            bits |= M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        if self.gps_rejected:
            bits |= M.MAV_SYS_STATUS_SENSOR_GPS
        return bits

    def estimator_flags(self) -> int:
        """``ESTIMATOR_STATUS.flags``."""
        if self.gps_rejected:
            return (ESTIMATOR_OK & ~M.ESTIMATOR_POS_HORIZ_ABS) | M.ESTIMATOR_GPS_GLITCH
        return ESTIMATOR_OK

    def position_test_ratio(self) -> float:
        """``ESTIMATOR_STATUS.pos_horiz_ratio``: above 1 while the GPS is rejected [-]."""
        if not self.gps_rejected:
            return 0.1
        c = self.faults
        return max(1.5, c.gps_jump_m / max(c.gps_jump_hold_m, 1e-3))
