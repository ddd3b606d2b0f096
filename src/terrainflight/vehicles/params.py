"""Vehicle parameters: typed presets, airframe data and limits, vehicle files."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from terrainflight.errors import InputError

GRAVITY = 9.81
"""Gravitational acceleration [m/s^2]."""

Vec3 = tuple[float, float, float]

_FROZEN = ConfigDict(frozen=True, extra="forbid")


# --------------------------------------------------------------------------- #
# Parameters
# --------------------------------------------------------------------------- #
class FirstOrderAttitude(BaseModel):
    """First-order inner-loop model per axis (Eq. 3): eta_dot = (K eta_cmd - eta)/tau."""

    model_config = _FROZEN
    K: Vec3 = Field(description="static gain per axis (roll, pitch, yaw) [-]")
    tau: Vec3 = Field(description="time constant per axis (roll, pitch, yaw) [s]")

    @model_validator(mode="after")
    def _positive(self) -> FirstOrderAttitude:
        if min(self.K) <= 0 or min(self.tau) <= 0:
            raise ValueError("K and tau must be positive")
        return self


class SecondOrderAttitude(BaseModel):
    """Second-order inner-loop model per axis (Eq. 4)."""

    model_config = _FROZEN
    K: Vec3 = Field(description="static gain per axis (roll, pitch, yaw) [-]")
    omega: Vec3 = Field(description="natural frequency per axis [rad/s]")
    xi: Vec3 = Field(description="damping ratio per axis [-]")

    @model_validator(mode="after")
    def _positive(self) -> SecondOrderAttitude:
        if min(self.K) <= 0 or min(self.omega) <= 0 or min(self.xi) <= 0:
            raise ValueError("K, omega and xi must be positive")
        return self


class PlannerLimits(BaseModel):
    """State and input limits of the trajectory optimizer (Table 1, Eq. 17-18)."""

    model_config = _FROZEN
    vxy_max_mps: float = Field(1.0, gt=0, description="horizontal speed limit [m/s]")
    vz_max_mps: float = Field(1.0, gt=0, description="vertical speed limit [m/s]")
    roll_rate_max_dps: float = Field(180.0, gt=0, description="roll rate limit [deg/s]")
    pitch_rate_max_dps: float = Field(180.0, gt=0, description="pitch rate limit [deg/s]")
    yaw_rate_max_dps: float = Field(25.0, gt=0, description="yaw rate limit [deg/s]")
    thrust_min_mps2: float = Field(7.0, ge=0, description="normalized thrust lower bound [m/s^2]")
    thrust_max_mps2: float = Field(15.0, gt=0, description="normalized thrust upper bound [m/s^2]")
    tilt_max_deg: float = Field(25.0, gt=0, lt=90, description="roll and pitch limit [deg]")
    accel_max_mps2: float = Field(1.0, gt=0, description="per-axis acceleration limit [m/s^2]")

    @model_validator(mode="after")
    def _thrust(self) -> PlannerLimits:
        if not self.thrust_min_mps2 < GRAVITY < self.thrust_max_mps2:
            raise ValueError("thrust bounds must bracket hover thrust (9.81 m/s^2)")
        return self


class MpcLimits(BaseModel):
    """State and input limits of the NMPC (Table 2, Eq. 23)."""

    model_config = _FROZEN
    vxy_max_mps: float = Field(2.0, gt=0, description="horizontal speed limit [m/s]")
    vz_max_mps: float = Field(3.0, gt=0, description="vertical speed limit [m/s]")
    thrust_min_mps2: float = Field(4.0, ge=0, description="normalized thrust lower bound [m/s^2]")
    thrust_max_mps2: float = Field(15.0, gt=0, description="normalized thrust upper bound [m/s^2]")
    tilt_max_deg: float = Field(30.0, gt=0, lt=90, description="roll and pitch limit [deg]")

    @model_validator(mode="after")
    def _thrust(self) -> MpcLimits:
        if not self.thrust_min_mps2 < GRAVITY < self.thrust_max_mps2:
            raise ValueError("thrust bounds must bracket hover thrust (9.81 m/s^2)")
        return self


class Airframe(BaseModel):
    """Physical parameters of an X-hexarotor (Eq. 1-2)."""

    model_config = _FROZEN
    mass_kg: float = Field(gt=0, description="total mass [kg]")
    arm_length_m: float = Field(gt=0, description="rotor distance from the centre of mass [m]")
    thrust_constant: float = Field(gt=0, description="rotor thrust constant k_n [N s^2/rad^2]")
    moment_constant_m: float = Field(gt=0, description="yaw moment per newton of thrust [m]")
    inertia_kgm2: Vec3 = Field(description="principal moments of inertia Jxx, Jyy, Jzz [kg m^2]")
    drag_coefficient: float = Field(ge=0, description="lumped rotor drag c_d [s/m]")
    motor_time_constant_s: float = Field(gt=0, description="first-order rotor speed lag [s]")
    rotor_speed_max: float = Field(gt=0, description="maximum rotor speed [rad/s]")
    radius_m: float = Field(gt=0, description="horizontal radius of the vehicle incl. props [m]")

    @model_validator(mode="after")
    def _can_hover(self) -> Airframe:
        t_max = 6 * self.thrust_constant * self.rotor_speed_max**2
        if t_max <= self.mass_kg * GRAVITY:
            raise ValueError(
                f"maximum thrust {t_max:.1f} N does not exceed weight {self.mass_kg * GRAVITY:.1f} N"
            )
        return self


class VehicleParams(BaseModel):
    """All parameters of one vehicle: airframe, identified inner loops, limits."""

    model_config = _FROZEN
    name: str = Field(description="preset or vehicle name")
    airframe: Airframe
    planner_attitude: SecondOrderAttitude = Field(
        description="second-order inner loop for the planner and EKF (Table 1)"
    )
    mpc_attitude: FirstOrderAttitude = Field(description="first-order inner loop for the MPC (Table 2)")
    planner_limits: PlannerLimits = PlannerLimits()
    mpc_limits: MpcLimits = MpcLimits()
    endurance_s: float = Field(
        900.0,
        gt=0,
        description=(
            "flight time on one battery [s]; default: an estimate for the 2.02 kg hexacopter on a 4S "
            "5000 mAh (74 Wh) LiPo, 80 % usable, at a hover power of about 120 W/kg: 59 Wh / 240 W = 15 min"
        ),
    )

    @property
    def hover_rotor_speed(self) -> float:
        """Rotor speed at which six rotors carry the weight [rad/s]."""
        af = self.airframe
        return math.sqrt(af.mass_kg * GRAVITY / (6 * af.thrust_constant))

    @property
    def max_thrust_mps2(self) -> float:
        """Normalized thrust with all rotors at maximum speed [m/s^2]."""
        af = self.airframe
        return 6 * af.thrust_constant * af.rotor_speed_max**2 / af.mass_kg


FRIENDS_HEXACOPTER = VehicleParams(
    name="friends-hexacopter",
    airframe=Airframe(
        mass_kg=2.02,
        arm_length_m=0.25,
        thrust_constant=8.54858e-6,
        moment_constant_m=0.06,
        inertia_kgm2=(0.011, 0.015, 0.021),
        drag_coefficient=0.03,
        motor_time_constant_s=0.0125,
        rotor_speed_max=1500.0,
        radius_m=0.45,
    ),
    # identified from the simulated autopilot + plant (see the module docstring and
    # tests/test_identified_preset.py, which repeats the identification)
    # Yaw gains are 1: the loop has integral action (zero steady-state error), and a
    # gain other than 1 on the unbounded yaw angle would pull a constant heading away
    # in the MPC's prediction (the first-order fit gives 1.07 only to mimic the
    # second-order shape).
    planner_attitude=SecondOrderAttitude(
        K=(0.992, 0.997, 1.0),
        omega=(11.97, 11.54, 5.92),
        xi=(0.808, 0.903, 0.807),
    ),
    mpc_attitude=FirstOrderAttitude(K=(1.029, 1.038, 1.0), tau=(0.149, 0.170, 0.310)),
    planner_limits=PlannerLimits(),
    mpc_limits=MpcLimits(),
)

FRIENDS_PAPER = FRIENDS_HEXACOPTER.model_copy(
    update={
        "name": "friends-paper",
        # Table 1 of the paper (second order, planner and EKF)
        "planner_attitude": SecondOrderAttitude(
            K=(0.9757, 0.9862, 0.9762),
            omega=(6.2179, 6.0429, 3.8762),
            xi=(0.9353, 0.9216, 0.8653),
        ),
        # Table 2 of the paper (first order, MPC)
        "mpc_attitude": FirstOrderAttitude(K=(0.9951, 0.9634, 0.9900), tau=(0.1430, 0.1650, 0.3020)),
    }
)

PRESETS: dict[str, VehicleParams] = {p.name: p for p in (FRIENDS_HEXACOPTER, FRIENDS_PAPER)}


def _deep_update(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, val in over.items():
        if isinstance(val, Mapping) and isinstance(out.get(key), dict):
            out[key] = _deep_update(out[key], val)
        else:
            out[key] = val
    return out


def resolve_vehicle(spec: str | Mapping[str, Any]) -> VehicleParams:
    """Turn a mission-file ``vehicle`` entry into parameters.

    Parameters
    ----------
    spec : str or mapping
        A preset name, or a mapping ``{preset: NAME, <group>: {<field>: value}}``
        whose entries override the preset's (``preset`` defaults to
        ``friends-hexacopter``).

    Returns
    -------
    VehicleParams

    Raises
    ------
    ValueError
        Unknown preset or invalid override (pydantic's message names the field).
    """
    if isinstance(spec, str):
        if spec not in PRESETS:
            raise ValueError(f"unknown vehicle preset {spec!r}; known: {', '.join(sorted(PRESETS))}")
        return PRESETS[spec]
    over = dict(spec)
    preset = over.pop("preset", FRIENDS_HEXACOPTER.name)
    if preset not in PRESETS:
        raise ValueError(f"unknown vehicle preset {preset!r}; known: {', '.join(sorted(PRESETS))}")
    base = PRESETS[preset].model_dump()
    merged = _deep_update(base, over)
    if "name" not in over:
        merged["name"] = f"{preset} (modified)" if over else preset
    return VehicleParams.model_validate(merged)


def load_vehicle_file(path: str | Path) -> VehicleParams:
    """Load a vehicle parameter YAML file (as written by ``terrainflight identify``).

    Raises
    ------
    InputError
        Missing file or invalid content, naming the file and the field.
    """
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: vehicle file not found") from None
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, Mapping):
        raise InputError(f"{path}: expected a mapping of vehicle parameters")
    data = dict(data.get("vehicle", data))
    try:
        return resolve_vehicle(data)
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None
