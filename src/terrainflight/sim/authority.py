"""Can the vehicle hold its position in the mission's mean wind? Checked before flying.

The simulated vehicle feels the wind through rotor drag (``vehicles/dynamics.py``):
``F = T c_d (w - (w . b3) b3)`` with ``T`` the thrust, ``c_d`` the lumped drag
coefficient and ``b3`` the body z axis. Holding position in a steady horizontal
airspeed ``w`` needs a tilt ``theta`` into the wind with

    sin(theta) = c_d w cos^2(theta)        (horizontal balance)
    T = g / (cos(theta) (1 + c_d w sin(theta)))   (vertical balance)

so ``sin(theta) = (sqrt(1 + 4 k^2) - 1) / (2 k)`` with ``k = c_d w``. The NMPC
and the autopilot limit the tilt (``mpc_limits.tilt_max_deg``) and the thrust
(``mpc_limits.thrust_max_mps2``).

- The mean wind alone needs more tilt or thrust than the limits: the vehicle
  cannot hold its position, the mission is refused (:class:`InputError`, exit 2).
- The airspeed of flying into the mean wind at the planner's horizontal speed
  limit needs more than ``WARN_FRACTION`` of the tilt limit: too little is left
  for gusts and turbulence; a :class:`WindWarning` gives the figures.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

from terrainflight.errors import InputError
from terrainflight.vehicles.params import GRAVITY, VehicleParams

WARN_FRACTION = 0.6
"""Share of the tilt limit beyond which the margin for gusts is called too small [-]."""


class WindWarning(UserWarning):
    """The vehicle can hold the mean wind, with little tilt left for gusts."""


@dataclass(frozen=True)
class WindHold:
    """Tilt and thrust that hold position against a steady horizontal airspeed."""

    airspeed_mps: float
    tilt_deg: float
    thrust_mps2: float


def hold_in_wind(params: VehicleParams, airspeed_mps: float) -> WindHold:
    """Steady tilt [deg] and normalized thrust [m/s^2] that cancel the rotor drag of ``airspeed_mps``."""
    k = params.airframe.drag_coefficient * abs(airspeed_mps)
    s = (math.sqrt(1.0 + 4.0 * k * k) - 1.0) / (2.0 * k) if k > 0 else 0.0
    theta = math.asin(s)
    thrust = GRAVITY / (math.cos(theta) * (1.0 + k * s))
    return WindHold(abs(airspeed_mps), math.degrees(theta), thrust)


def check_wind(params: VehicleParams, mean_mps: tuple[float, float, float]) -> WindHold:
    """Refuse a mean wind the vehicle cannot hold; warn when little margin is left for gusts.

    Parameters
    ----------
    params : VehicleParams
        The vehicle (drag coefficient, MPC tilt and thrust limits, planner speed limit).
    mean_mps : (3,) float
        Mean wind, ENU [m/s]; its horizontal part is checked.

    Returns
    -------
    WindHold
        What holding position in the mean wind takes.

    Raises
    ------
    InputError
        The mean wind needs more tilt or thrust than the vehicle's limits.
    """
    w = math.hypot(mean_mps[0], mean_mps[1])
    lim = params.mpc_limits
    hold = hold_in_wind(params, w)
    if hold.tilt_deg > lim.tilt_max_deg or hold.thrust_mps2 > lim.thrust_max_mps2:
        raise InputError(
            f"wind.mean_mps: {w:.1f} m/s of mean wind needs {hold.tilt_deg:.1f} deg of tilt and "
            f"{hold.thrust_mps2:.1f} m/s^2 of thrust to hold position; the vehicle's limits are "
            f"{lim.tilt_max_deg:g} deg and {lim.thrust_max_mps2:g} m/s^2"
        )
    v = params.planner_limits.vxy_max_mps  # the plan flies at most this fast over the ground
    into = hold_in_wind(params, w + v)
    if w > 0 and into.tilt_deg > WARN_FRACTION * lim.tilt_max_deg:
        warnings.warn(
            f"wind.mean_mps: {w:.1f} m/s of mean wind needs {hold.tilt_deg:.1f} deg of tilt to hold position "
            f"and {into.tilt_deg:.1f} deg flying into it at {v:.1f} m/s, of a {lim.tilt_max_deg:g} deg limit: "
            "little margin for gusts and turbulence, the flight may not complete",
            WindWarning,
            stacklevel=2,
        )
    return hold
