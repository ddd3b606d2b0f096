"""What every part of the SITL vehicle shares: the simulator, PX4's parameters, home, the event log.

:class:`SitlContext` is the state the parts of :class:`~terrainflight.link.sitl.SitlVehicle`
read and the services they call (the simulated time, the ground under the estimate, the
count of refused inputs, the event log and status line). The parts take it, and the few
other parts each one works with, explicitly at construction: no part holds the whole
vehicle, and the modules import each other in one direction only
(context, then faults and offboard, modes, telemetry, commands, endpoint, the vehicle).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from terrainflight._util.geo import Georeference
from terrainflight.config import SimulationConfig
from terrainflight.link.params import Param
from terrainflight.sim.battery import Battery
from terrainflight.sim.simulator import Simulator
from terrainflight.terrain.model import Terrain
from terrainflight.vehicles.params import VehicleParams


@dataclass
class SitlContext:
    """The SITL's shared state and services (see the module docstring).

    Parameters
    ----------
    sim : Simulator
        The simulator flown one control step at a time.
    vehicle_params : VehicleParams
        The plant's vehicle (with the mission's mismatch applied).
    sim_config : SimulationConfig
        The simulation settings the simulator was made with (faults, sensor noise).
    params : dict of str to Param
        PX4's parameters by name (changed by ``PARAM_SET``).
    terrain : Terrain
        Ground, clearance surface and georeference.
    home : numpy.ndarray, shape (3,)
        Home = the local NED origin, in the local ENU frame [m].
    home_lonlat : (float, float)
        Home in WGS84 [deg].
    mav_type : int
        ``MAV_TYPE`` of the airframe.
    battery : Battery
    say : callable
        ``say(line)`` writes a status line.
    """

    sim: Simulator
    vehicle_params: VehicleParams
    sim_config: SimulationConfig
    params: dict[str, Param]
    terrain: Terrain
    home: np.ndarray
    home_lonlat: tuple[float, float]
    mav_type: int
    battery: Battery
    say: Callable[[str], None]
    refused: dict[str, int] = field(default_factory=dict)
    """Refused or failed inputs by kind (malformed, non-finite, out of range, handler errors)."""
    events: list[dict[str, Any]] = field(default_factory=list)
    """Events of the truth log (``t`` [s], ``kind`` ``mavlink``, ``detail``)."""

    @property
    def geo(self) -> Georeference:
        """The terrain's local frame (local ENU [m] to and from WGS84)."""
        return self.terrain.geo

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.sim.t

    @property
    def time_boot_ms(self) -> int:
        """``time_boot_ms`` of the current step."""
        return round(self.sim.t * 1000.0)

    def ground_z(self) -> float:
        """Height of the clearance surface under the estimated position [m]."""
        est = self.sim.estimate
        return float(self.terrain.clearance.height_at(float(est.p[0]), float(est.p[1])))

    def refuse(self, kind: str, detail: str) -> None:
        """Count a refused input of ``kind``; log the first five and every thousandth."""
        n = self.refused.get(kind, 0) + 1
        self.refused[kind] = n
        if n <= 5 or n % 1000 == 0:
            self.event(f"refused ({kind}, {n}x): {detail}")

    def event(self, detail: str) -> None:
        """An event of the truth log, also said on the status line."""
        self.events.append({"t": self.t, "kind": "mavlink", "detail": detail})
        self.say(f"t={self.t:7.2f} s  {detail}")
