"""The project's simulator as a MAVLink vehicle that follows PX4's conventions.

:class:`SitlVehicle` runs :class:`~terrainflight.sim.simulator.Simulator`
(6-DOF plant, PX4-like autopilot, wind, terrain, battery) one control step
(20 ms) at a time and speaks MAVLink between the steps, as PX4 does:

* identity system 1 / component 1, ``HEARTBEAT`` (vehicle type of the airframe,
  autopilot PX4, custom-mode flag, PX4's packed ``custom_mode``) at 1 Hz;
* telemetry of the autopilot's **estimate** (what PX4 would report, not the
  truth) at PX4's default rates per link mode (:mod:`~terrainflight.link.streams`),
  changed by ``MAV_CMD_SET_MESSAGE_INTERVAL``; battery from
  :class:`~terrainflight.sim.battery.Battery`;
* commands, each answered by ``COMMAND_ACK``: arm/disarm, take-off, land,
  set mode (POSCTL, AUTO.LOITER/TAKEOFF/LAND/MISSION/RTL, OFFBOARD), RTL,
  mission start, reposition (goto), request message, message interval,
  failure injection (``SYS_FAILURE_EN``, :mod:`~terrainflight.link.sitl_faults`);
  anything else ``UNSUPPORTED``; a parameter that is not finite or out of range
  ``DENIED`` (never an exception);
* parameters: PX4's names for what is modelled (:mod:`~terrainflight.link.params`);
* missions: the mission microservice (:mod:`~terrainflight.link.mission_protocol`)
  and AUTO.MISSION / AUTO.RTL / goto flown by
  :class:`~terrainflight.sim.mission_mode.AutoNav`;
* offboard as PX4's commander does it: ``OFFBOARD`` is accepted (armed on the
  ground or in the air) once the last setpoint is younger than ``COM_OF_LOSS_T``;
  ``SET_ATTITUDE_TARGET`` (quaternion NED->FRD, normalized thrust),
  ``SET_POSITION_TARGET_LOCAL_NED`` and ``_GLOBAL_INT`` (position, velocity,
  acceleration, yaw, yaw rate by their type masks); setpoints older than
  ``COM_OF_LOSS_T`` make the autopilot hold (``COM_OBL_RC_ACT`` 4 lands instead).

The vehicle is put together from parts with one concern each:
:class:`~terrainflight.link.sitl_endpoint.Endpoint` (links, guarded dispatch),
:class:`~terrainflight.link.sitl_commands.CommandHandler` (COMMAND_LONG/INT),
:class:`~terrainflight.link.sitl_faults.FailureInjection` (injected failures and their reports),
:class:`~terrainflight.link.sitl_offboard.OffboardIntake` (offboard setpoints),
:class:`~terrainflight.link.sitl_telemetry.Telemetry` (streams),
:class:`~terrainflight.link.mission_protocol.MissionServer` and
:class:`~terrainflight.link.params.ParamServer` (microservices), and
:class:`~terrainflight.link.sitl_modes.FlightModes` (the mode state machine
driving the simulator). The state they share (the simulator, parameters, home,
battery, the event log) is a :class:`~terrainflight.link.sitl_context.SitlContext`;
each part takes it and the few other parts it works with. :class:`SitlVehicle` puts
them together, relays the notifications between them, and runs the step loop.

Every received message is handled inside a guard: a malformed or nonsensical
one is refused with PX4's code and a log line, never a crash; and the flight
log is written whatever ends the run. The vehicle stays up after landing
until it is stopped (``exit_on_land`` ends the run 1 s after a landing).

Where it differs from PX4 (on purpose, documented in ``docs/link.md``): arming
does not spin the rotors (the plant stays at rest until take-off; PX4 idles
them); a lift-off in OFFBOARD climbs under the autopilot's take-off to 0.3 m
before the setpoints fly it; the autopilot disarms 10 s after an arming
without take-off (``COM_DISARM_PRFLT``).

Local frame: PX4's local NED origin is the vehicle's start on the ground,
which is also home. Heights: ``GLOBAL_POSITION_INT.alt`` is the height in the
DEM's vertical datum (taken as AMSL).

Time: ``time_boot_ms`` is simulated time. Real time by default (``speed`` 1),
faster (``speed`` > 1) or as fast as possible (``speed`` 0); ``lockstep``
additionally waits, while a setpoint stream runs, for the setpoint answering
each step's telemetry (stamped with its ``time_boot_ms``), so a bridge that
steps on vehicle time flies the same closed loop at any speed. The mission
protocol's timeouts run on the wall clock, as PX4's do.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from terrainflight._util.signals import interrupts_end_the_run
from terrainflight.config import Mission
from terrainflight.flight import mismatched_params
from terrainflight.io.export import mav_vehicle_type
from terrainflight.link.mission_protocol import MissionServer
from terrainflight.link.params import Param, ParamServer, px4_params
from terrainflight.link.sitl_commands import CommandHandler
from terrainflight.link.sitl_context import SitlContext
from terrainflight.link.sitl_endpoint import Endpoint, open_links
from terrainflight.link.sitl_faults import FailureInjection
from terrainflight.link.sitl_modes import DISARM_PREFLIGHT_S, FlightModes
from terrainflight.link.sitl_offboard import OffboardIntake
from terrainflight.link.sitl_telemetry import Telemetry
from terrainflight.planning.mission import flight_terrain
from terrainflight.sim.autopilot import AutopilotGains, Mode
from terrainflight.sim.battery import Battery
from terrainflight.sim.log import ExitStatus, FlightLog, PhaseRecord
from terrainflight.sim.simulator import Idle, Simulator
from terrainflight.sim.wind import Wind
from terrainflight.terrain.model import Terrain
from terrainflight.vehicles.params import GRAVITY

CONTROL_RATE_HZ = 50.0
"""Steps of the SITL: one simulator control step each [Hz]."""
LINGER_S = 1.0
"""With ``exit_on_land``: after landing and disarming, keep sending telemetry this long [s]."""


@dataclass
class SitlConfig:
    """How the SITL runs.

    Parameters
    ----------
    urls : list of str
        MAVLink links, like PX4's instances (default: send to the companion on 14540).
    speed : float
        Simulated seconds per wall-clock second; 0 runs as fast as possible.
    lockstep : bool
        While setpoints stream, wait for the answer to each step's telemetry.
    lockstep_wait_s : float
        Longest wall-clock wait for that answer before the stream counts as stopped [s].
    timeout_s : float
        End after this much simulated time [s].
    start_xy : (float, float), optional
        Where the vehicle stands [m, local]; default the mission's first waypoint.
    exit_on_land : bool
        End the run 1 s after a flight has landed and disarmed (for scripts); by default
        the vehicle stays up until it is stopped.
    link_mode : str
        PX4's link mode of every link (``onboard`` or ``normal``): the default rates.
    """

    urls: list[str] = field(default_factory=lambda: ["udpout:127.0.0.1:14540"])
    speed: float = 1.0
    lockstep: bool = False
    lockstep_wait_s: float = 0.5
    timeout_s: float = 600.0
    start_xy: tuple[float, float] | None = None
    exit_on_land: bool = False
    link_mode: str = "onboard"


class SitlVehicle:
    """The simulator behind a MAVLink vehicle interface (see the module docstring).

    Parameters
    ----------
    mission : Mission
        Vehicle, wind and simulation settings.
    terrain : Terrain
        Ground, georeference and the mission's waypoints.
    config : SitlConfig
    log : callable, optional
        ``log(line)`` for status lines (default: stderr).
    """

    def __init__(
        self,
        mission: Mission,
        terrain: Terrain,
        config: SitlConfig,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.config = config
        self.say = log or (lambda line: print(f"sitl: {line}", file=sys.stderr, flush=True))

        params = mismatched_params(mission)[0]  # the plant: with simulation.mismatch applied
        wp = terrain.waypoints_local
        if config.start_xy is not None:
            start = (float(config.start_xy[0]), float(config.start_xy[1]))
        elif wp is not None and len(wp):
            start = (float(wp[0][0]), float(wp[0][1]))
        else:
            start = (0.0, 0.0)
        yaw0 = 0.0
        if wp is not None and len(wp) >= 2:
            yaw0 = math.atan2(wp[1][1] - wp[0][1], wp[1][0] - wp[0][0])
        px4: dict[str, Param] = px4_params(GRAVITY / params.max_thrust_mps2, DISARM_PREFLIGHT_S)
        gains = _px4_gains(AutopilotGains(), px4)
        sim_cfg = mission.simulation.model_copy(update={"max_duration_s": config.timeout_s + 60.0})
        wind = Wind.from_config(
            mission.wind, 1.0 / sim_cfg.plant_rate_hz, sim_cfg.max_duration_s, mission.altitude.desired_m
        )
        sim = Simulator(
            params,
            terrain,
            wind,
            sim_cfg,
            control_rate_hz=CONTROL_RATE_HZ,
            start_xy=start,
            start_yaw=yaw0,
            gains=gains,
        )
        self.sim = sim
        home = np.array([start[0], start[1], float(sim.state[2])])  # local NED origin, in ENU [m]
        self.ctx = SitlContext(
            sim=sim,
            vehicle_params=params,
            sim_config=sim_cfg,
            params=px4,
            terrain=terrain,
            home=home,
            home_lonlat=terrain.geo.to_wgs84(start[0], start[1]),
            mav_type=mav_vehicle_type(params.airframe.rotor_count),
            battery=Battery(params, cells=int(px4["BAT1_N_CELLS"].value)),
            say=self.say,
        )
        self._landed_at: float | None = None
        # the parts, each with one concern and the few others it works with
        ctx = self.ctx
        links = open_links(config.urls)
        self.missions = MissionServer(self._mission_changed, self._mission_set_current, ctx.event)
        self.failures = FailureInjection(ctx, self._statustext)
        self.setpoints = OffboardIntake(ctx, 1.0 / CONTROL_RATE_HZ)
        self.modes = FlightModes(ctx, self.setpoints, self.missions, self._item_reached)
        self.telemetry = Telemetry(ctx, links, config.link_mode, self.modes, self.failures, self.missions)
        self.commands = CommandHandler(ctx, self.modes, self.telemetry, self.missions, self.failures)
        self.param_server = ParamServer(px4, self._apply_params, ctx.refuse)
        self.endpoint = Endpoint(ctx, links, self.missions, self.param_server, self.commands, self.setpoints)

    # ------------------------------------------------------------------ wiring between the parts
    def _mission_changed(self, mission_type: int) -> None:
        self.modes.mission_changed(mission_type)
        self.telemetry.mission_changed(mission_type)

    def _mission_set_current(self, seq: int) -> None:
        self.modes.mission_set_current(seq)

    def _item_reached(self, seq: int) -> None:
        self.telemetry.item_reached(seq)

    def _statustext(self, severity: int, text: str) -> None:
        self.telemetry.statustext(severity, text)

    def _apply_params(self) -> None:
        ap = self.sim.autopilot
        ap.gains = _px4_gains(ap.gains, self.ctx.params)
        ap.hover_thrust = ap.gains.hover_thrust

    # ------------------------------------------------------------------ the step loop
    def _lockstep_wait(self, deadline_wall: float) -> None:
        """Block until the setpoint answering this step's telemetry has arrived (bounded)."""
        if not self.config.lockstep or self.setpoints.lock_stalled or self.ctx.t - self.setpoints.t > 0.5:
            return
        want = self.ctx.time_boot_ms
        while self.setpoints.stamp_ms < want and time.monotonic() < deadline_wall:
            if not self.endpoint.poll():
                time.sleep(0.0002)
        if self.setpoints.stamp_ms < want:
            # no answer: stop waiting until the next setpoint arrives
            self.setpoints.lock_stalled = True

    def run(self) -> FlightLog:
        """Fly until stopped (or landed, with ``exit_on_land``), a crash, or the timeout; return the truth log.

        Whatever ends the run (Ctrl-C, SIGTERM, an error inside the SITL), the
        log of what has flown is returned.
        """
        cfg = self.config
        sim = self.sim
        dt = 1.0 / CONTROL_RATE_HZ
        wall0 = time.monotonic()
        self.say(
            "vehicle ready on "
            + ", ".join(cfg.urls)
            + f" (speed {'max' if cfg.speed <= 0 else f'{cfg.speed:g}x'}{', lockstep' if cfg.lockstep else ''})"
        )
        end_reason = f"timeout after {cfg.timeout_s:g} s"
        with interrupts_end_the_run():
            try:
                while sim.t < cfg.timeout_s - 1e-9:
                    self.endpoint.poll()
                    self.telemetry.send_due()
                    self._lockstep_wait(time.monotonic() + cfg.lockstep_wait_s)
                    self.modes.drive()
                    sim.run_phase(self.modes.phase, Idle(dt))
                    self.ctx.battery.step(dt, self.sim.autopilot.thrust_sp, self.modes.is_armed)
                    self.modes.follow_autopilot()
                    self.failures.step()
                    if sim.finished:
                        end_reason = sim.reason
                        break
                    if self.modes.flew and sim.autopilot.mode is Mode.LANDED:
                        if self._landed_at is None:
                            self._landed_at = sim.t
                            self.ctx.event("landed and disarmed")
                        elif cfg.exit_on_land and sim.t - self._landed_at >= LINGER_S:
                            end_reason = "landed and disarmed"
                            break
                    elif self._landed_at is not None and self.modes.in_air:
                        self._landed_at = None
                    if cfg.speed > 0:
                        lag = wall0 + sim.t / cfg.speed - time.monotonic()
                        if lag > 0:
                            time.sleep(lag)
            except KeyboardInterrupt:
                end_reason = "interrupted"
            except Exception as exc:
                end_reason = f"error: {type(exc).__name__}: {exc}"
                self.say(traceback.format_exc().rstrip())
            finally:
                try:
                    self.telemetry.heartbeat()
                except Exception:
                    pass
        return self._finish(end_reason)

    def _finish(self, reason: str) -> FlightLog:
        sim = self.sim
        if not sim.finished:
            landed = self._landed_at is not None and sim.autopilot.mode is Mode.LANDED
            if reason == "landed and disarmed" or (reason == "interrupted" and landed):
                sim.status = ExitStatus.COMPLETE
                sim.reason = "landed and disarmed" if reason != "interrupted" else "stopped after landing"
            elif reason == "interrupted" or reason.startswith("error"):
                sim.abort(reason)
            else:
                sim.status, sim.reason = ExitStatus.TIMEOUT, reason
        log = sim.finish()
        log.phases = _coalesce(log.phases)
        log.events = sorted([*log.events, *self.ctx.events], key=lambda e: e["t"])
        log.meta["sitl"] = {
            "speed": self.config.speed,
            "lockstep": self.config.lockstep,
            "setpoints_received": self.setpoints.count,
            "offboard_rejections": self.modes.offboard_rejections,
            "offboard_losses": self.modes.offboard_losses,
            "failures_injected": self.failures.injected,
            "refused": dict(self.ctx.refused),
            "mission_items_reached": self.modes.reached_log,
            "battery": dataclasses.asdict(self.ctx.battery.state),
            "home_local_m": self.ctx.home.tolist(),
            "home_lonlat": list(self.ctx.home_lonlat),
        }
        return log

    def close(self) -> None:
        """Close the links."""
        self.endpoint.close()


def _px4_gains(gains: AutopilotGains, px4: dict[str, Param]) -> AutopilotGains:
    """``gains`` with what PX4's parameters set: the offboard loss timeout (``COM_OF_LOSS_T``) and
    the hover thrust (``MPC_THR_HOVER``)."""
    return dataclasses.replace(
        gains,
        offboard_timeout_s=float(px4["COM_OF_LOSS_T"].value),
        hover_thrust=float(px4["MPC_THR_HOVER"].value),
    )


def _coalesce(phases: list[PhaseRecord]) -> list[PhaseRecord]:
    """Merge the per-step records of one phase name into one span each."""
    out: list[PhaseRecord] = []
    for p in phases:
        if out and out[-1].name == p.name:
            out[-1].end, out[-1].status, out[-1].reason = p.end, p.status, p.reason
        else:
            out.append(PhaseRecord(p.name, "mavlink", p.start, p.end, p.status, p.reason))
    return out


def run_sitl(mission: Mission, out_dir: str | Path, config: SitlConfig) -> tuple[FlightLog, list[Path]]:
    """Run ``terrainflight sitl``: the vehicle until it ends, then its truth log into ``out_dir``.

    Returns
    -------
    (FlightLog, list of Path)
        The ground-truth log and the files written (``flight.json``, ``flight.parquet``).
    """
    terrain = flight_terrain(mission)
    vehicle = SitlVehicle(mission, terrain, config)
    try:
        log = vehicle.run()
    finally:
        vehicle.close()
    summary = {"sitl": log.meta.pop("sitl")}
    files = list(
        log.write(
            out_dir,
            summary=summary,
            desired_agl_m=mission.altitude.desired_m,
            agl_phases=["offboard", "mission"],
        )
    )
    return log, files
