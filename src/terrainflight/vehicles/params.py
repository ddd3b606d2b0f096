"""Vehicle parameters: typed presets, airframe data and limits, vehicle files."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from terrainflight._util.jsonio import deep_update
from terrainflight.errors import InputError
from terrainflight.vehicles.airframes import LAYOUTS, allocation_matrix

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


class Rotor(BaseModel):
    """One rotor of a multirotor: where it sits and which way it spins."""

    model_config = _FROZEN
    x_m: float = Field(description="position along body x (forward) from the centre of mass [m]")
    y_m: float = Field(description="position along body y (left) from the centre of mass [m]")
    spin: Literal[1, -1] = Field(description="+1 counter-clockwise, -1 clockwise, seen from above")


AirframeLayout = Literal["quad_x", "quad_plus", "hexa_x", "hexa_plus", "octa_x", "octa_plus"]


class Airframe(BaseModel):
    """Physical parameters of a multirotor with any number of rotors (Eq. 1-2).

    The rotors are given either by a named ``layout`` and ``arm_length_m``
    (:data:`~terrainflight.vehicles.airframes.LAYOUTS`) or one by one in ``rotors``
    (then ``layout`` and ``arm_length_m`` are left out). Maximum thrust, hover thrust
    and hover rotor speed follow from these figures (see :class:`VehicleParams`).
    """

    model_config = _FROZEN
    mass_kg: float = Field(gt=0, description="total mass [kg]")
    layout: AirframeLayout | None = Field(
        "hexa_x", description="named rotor layout; null when 'rotors' lists them one by one"
    )
    arm_length_m: float | None = Field(
        None, gt=0, description="rotor distance from the centre of mass of a named layout [m]"
    )
    rotors: tuple[Rotor, ...] | None = Field(
        None, description="rotor positions and spins instead of a named layout (at least 4)"
    )
    thrust_constant: float = Field(gt=0, description="rotor thrust constant k_n [N s^2/rad^2]")
    moment_constant_m: float = Field(gt=0, description="yaw moment per newton of thrust [m]")
    inertia_kgm2: Vec3 = Field(description="principal moments of inertia Jxx, Jyy, Jzz [kg m^2]")
    drag_coefficient: float = Field(ge=0, description="lumped rotor drag c_d [s/m]")
    motor_time_constant_s: float = Field(gt=0, description="first-order rotor speed lag [s]")
    rotor_speed_max: float = Field(gt=0, description="maximum rotor speed [rad/s]")
    radius_m: float = Field(gt=0, description="horizontal radius of the vehicle incl. props [m]")

    @model_validator(mode="before")
    @classmethod
    def _rotors_replace_layout(cls, data: Any) -> Any:
        # rotors given one by one: the default layout does not apply
        if isinstance(data, Mapping) and data.get("rotors") is not None and "layout" not in data:
            data = {**data, "layout": None}
        return data

    @model_validator(mode="after")
    def _geometry_and_hover(self) -> Airframe:
        if self.rotors is not None:
            if self.layout is not None or self.arm_length_m is not None:
                raise ValueError(
                    "give either 'rotors' (one by one) or 'layout' with 'arm_length_m', not both; an override "
                    "of a base vehicle that gives one of them replaces the base's rotor geometry"
                )
            if len(self.rotors) < 4:
                raise ValueError(f"'rotors' lists {len(self.rotors)} rotors; a multirotor needs at least 4")
        elif self.layout is None or self.arm_length_m is None:
            raise ValueError("give 'layout' and 'arm_length_m', or 'rotors'")
        if np.linalg.matrix_rank(allocation_matrix(self)) < 4:
            raise ValueError("the rotors cannot produce thrust, roll, pitch and yaw independently")
        t_max = self.rotor_count * self.thrust_constant * self.rotor_speed_max**2
        if t_max <= self.mass_kg * GRAVITY:
            raise ValueError(
                f"maximum thrust {t_max:.1f} N does not exceed weight {self.mass_kg * GRAVITY:.1f} N"
            )
        return self

    @property
    def rotor_count(self) -> int:
        """Number of rotors."""
        if self.rotors is not None:
            return len(self.rotors)
        assert self.layout is not None
        return LAYOUTS[self.layout][0]

    @property
    def max_thrust_n(self) -> float:
        """Collective thrust with every rotor at maximum speed [N]."""
        return self.rotor_count * self.thrust_constant * self.rotor_speed_max**2


THRUST_USABLE_FRACTION = 0.85
"""Share of the maximum thrust the NMPC and the planner may ask for; the rest stays for
the attitude loop's torques [-]. Their ``thrust_max_mps2`` limits are capped by it."""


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

    @model_validator(mode="after")
    def _thrust_limits_within_the_airframe(self) -> VehicleParams:
        # the controller's thrust caps are tuning choices [m/s^2]; the airframe sets the
        # ceiling: a cap beyond what the rotors give (with room for torques) is lowered to it
        usable = THRUST_USABLE_FRACTION * self.max_thrust_mps2
        if usable <= GRAVITY * 1.05:
            raise ValueError(
                f"the airframe gives at most {self.max_thrust_mps2:.2f} m/s^2 of thrust; "
                f"{THRUST_USABLE_FRACTION:.0%} of it ({usable:.2f} m/s^2) leaves no margin above hover"
            )
        for name in ("planner_limits", "mpc_limits"):
            lim = getattr(self, name)
            if lim.thrust_max_mps2 <= usable:
                continue
            if "thrust_max_mps2" in lim.model_fields_set:
                raise ValueError(
                    f"{name}.thrust_max_mps2 {lim.thrust_max_mps2:g} m/s^2 exceeds what the airframe gives: "
                    f"{THRUST_USABLE_FRACTION:.0%} of its {self.max_thrust_mps2:.2f} m/s^2 = {usable:.2f} m/s^2"
                )
            # the default cap, lowered to the airframe's: still "not set" (a dump leaves it out,
            # so the vehicle re-derives it when its airframe changes)
            lowered = type(lim).model_construct(
                lim.model_fields_set, **{**dict(lim), "thrust_max_mps2": usable}
            )
            object.__setattr__(self, name, lowered)
        return self

    @property
    def hover_rotor_speed(self) -> float:
        """Rotor speed at which the rotors, sharing equally, carry the weight [rad/s]."""
        af = self.airframe
        return math.sqrt(af.mass_kg * GRAVITY / (af.rotor_count * af.thrust_constant))

    @property
    def hover_thrust_fraction(self) -> float:
        """Share of the maximum thrust that carries the weight, 0..1 [-].

        With the normalized thrust linear in thrust (0 at rest, 1 with all rotors at
        maximum speed) this is the normalized thrust that hovers (PX4 ``MPC_THR_HOVER``).
        """
        return GRAVITY / self.max_thrust_mps2

    @property
    def max_thrust_mps2(self) -> float:
        """Normalized thrust with all rotors at maximum speed [m/s^2]."""
        af = self.airframe
        return af.max_thrust_n / af.mass_kg


FRIENDS_HEXACOPTER = VehicleParams(
    name="friends-hexacopter",
    airframe=Airframe(
        mass_kg=2.02,
        layout="hexa_x",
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

X500_QUAD = VehicleParams(
    name="x500-quad",
    # PX4's Holybro X500 simulation model (PX4-gazebo-models, models/x500_base/model.sdf and
    # models/x500/model.sdf): base_link mass 2.0 kg and inertia (0.0216667, 0.0216667, 0.04)
    # kg m^2; rotors at (+-0.174, +-0.174) m, rotor_0 front right and rotor_1 back left
    # counter-clockwise, rotor_2 front left and rotor_3 back right clockwise; motorConstant
    # 8.54858e-06, momentConstant 0.016, maxRotVelocity 1000 rad/s, timeConstantUp 0.0125 s.
    # Lumped drag from rotorDragCoefficient 8.06428e-05 at the hover rotor speed (757 rad/s):
    # 8.06428e-05 / (8.54858e-06 * 757) = 0.0125 s/m. Radius: arm 0.246 m + 13-inch prop.
    airframe=Airframe(
        mass_kg=2.0,
        rotors=(
            Rotor(x_m=0.174, y_m=-0.174, spin=1),
            Rotor(x_m=-0.174, y_m=0.174, spin=1),
            Rotor(x_m=0.174, y_m=0.174, spin=-1),
            Rotor(x_m=-0.174, y_m=-0.174, spin=-1),
        ),
        thrust_constant=8.54858e-6,
        moment_constant_m=0.016,
        inertia_kgm2=(0.0216667, 0.0216667, 0.04),
        drag_coefficient=0.0125,
        motor_time_constant_s=0.0125,
        rotor_speed_max=1000.0,
        radius_m=0.42,
    ),
    # identified from the simulated autopilot + plant of this airframe as the hexacopter's
    # were (60 s of random steps, seed 1; VAF 0.971-0.994; tests/test_identified_preset.py
    # repeats it); yaw gains 1 for the same reason. Yaw is slower than the hexacopter's:
    # the smaller moment constant leaves less yaw torque.
    planner_attitude=SecondOrderAttitude(
        K=(0.987, 0.996, 1.0),
        omega=(11.85, 11.54, 4.72),
        xi=(0.790, 0.902, 0.766),
    ),
    mpc_attitude=FirstOrderAttitude(K=(1.025, 1.037, 1.0), tau=(0.147, 0.169, 0.388)),
)

QUAD_05KG = VehicleParams(
    name="quad-0.5kg",
    # A 0.5 kg quadrotor on 5-inch propellers (a small camera or survey quad): arms of 0.1 m
    # (adjacent rotors 0.141 m apart, so 5-inch props do not overlap), radius 0.1 m + 2.5 in.
    # Thrust constant from C_T rho n^2 D^4 with C_T 0.1, D 0.127 m: 7.9e-7 N s^2/rad^2, taken
    # as 8.0e-7; 2500 rad/s at full throttle on 4S gives 5 N per rotor (thrust/weight 4, hover
    # at 1238 rad/s and 25 % throttle). Moment constant 0.011 m (small props). Inertia from
    # four 30 g motors at 0.071 m from each axis plus the body. Lumped rotor drag 0.04 s/m:
    # the linear drag of about 0.4 1/s measured on small quads (Faessler et al., RA-L 2018)
    # divided by g. Motor lag 0.02 s.
    airframe=Airframe(
        mass_kg=0.5,
        layout="quad_x",
        arm_length_m=0.1,
        thrust_constant=8.0e-7,
        moment_constant_m=0.011,
        inertia_kgm2=(0.0010, 0.0010, 0.0018),
        drag_coefficient=0.04,
        motor_time_constant_s=0.02,
        rotor_speed_max=2500.0,
        radius_m=0.17,
    ),
    # identified from the simulated autopilot + plant of this airframe as the x500's were
    # (60 s of random steps, seed 1; VAF 0.983-0.999); yaw gains 1 for the same reason. The
    # autopilot's gains are angular accelerations per error (scaled with the inertia), so
    # the loop is close to the hexacopter's; the small quad's own figures are its motor lag
    # and torque authority.
    planner_attitude=SecondOrderAttitude(
        K=(0.991, 0.997, 1.0),
        omega=(11.97, 11.52, 5.93),
        xi=(0.800, 0.893, 0.801),
    ),
    mpc_attitude=FirstOrderAttitude(K=(1.029, 1.039, 1.0), tau=(0.148, 0.169, 0.309)),
    # 4S 1300 mAh (19 Wh), 80 % usable, at about 150 W/kg of hover power: 15 Wh / 75 W = 12 min
    endurance_s=720.0,
)

PRESETS: dict[str, VehicleParams] = {
    p.name: p for p in (FRIENDS_HEXACOPTER, FRIENDS_PAPER, X500_QUAD, QUAD_05KG)
}


def _geometry_replaced(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` without the rotor geometry that the override's airframe replaces.

    An airframe's rotors are given one way or the other: a named ``layout`` with
    ``arm_length_m``, or ``rotors`` one by one. An override that gives one way replaces
    the base's geometry whichever way the base gave it (a ``quad_x`` layout over the
    ``x500-quad`` preset, whose rotors are listed, needs no ``rotors: null``).
    """
    af_over = over.get("airframe")
    af_base = base.get("airframe")
    if not isinstance(af_over, Mapping) or not isinstance(af_base, dict):
        return base
    if "layout" in af_over or "arm_length_m" in af_over:
        drop = ("rotors",) if "rotors" not in af_over else ()
    elif af_over.get("rotors") is not None:
        drop = ("layout", "arm_length_m")
    else:
        return base
    return {**base, "airframe": {k: v for k, v in af_base.items() if k not in drop}}


def vehicle_overrides(params: VehicleParams) -> dict[str, Any]:
    """What a vehicle sets itself, as a mapping that :func:`resolve_vehicle` takes.

    Values derived from others (a thrust cap lowered to the airframe's) are left out, so
    that a vehicle built on this one derives them again from its own airframe.
    """
    return params.model_dump(exclude_unset=True)


def resolve_vehicle(
    spec: str | Mapping[str, Any], base_dir: str | Path | None = None, *, _seen: tuple[Path, ...] = ()
) -> VehicleParams:
    """Turn a mission-file ``vehicle`` entry into parameters.

    Parameters
    ----------
    spec : str or mapping
        A preset name; or a mapping ``{preset: NAME, <group>: {<field>: value}}`` whose
        entries override the preset's (``preset`` defaults to ``friends-hexacopter``);
        or ``{file: VEHICLE.yaml, <group>: {...}}``, the vehicle of a file (which may
        itself name a preset or another file) with overrides. Overrides merge field by
        field into groups; a list (e.g. ``rotors``, ``K``) replaces the base's whole.
    base_dir : path, optional
        Folder a relative ``file`` is taken from (default the working directory).

    Returns
    -------
    VehicleParams

    Raises
    ------
    ValueError
        Unknown preset or invalid override (pydantic's message names the field).
    InputError
        A vehicle file that is missing or invalid, naming the file.
    """
    if isinstance(spec, str):
        if spec not in PRESETS:
            raise ValueError(f"unknown vehicle preset {spec!r}; known: {', '.join(sorted(PRESETS))}")
        return PRESETS[spec]
    over = dict(spec)
    if "file" in over:
        if "preset" in over:
            raise ValueError("give either 'preset' or 'file' as the base of a vehicle, not both")
        file = over.pop("file")
        if not isinstance(file, (str, Path)):
            raise ValueError("'file' must be the path of a vehicle YAML file")
        path = Path(file).expanduser()
        if not path.is_absolute():
            path = Path(base_dir if base_dir is not None else Path.cwd()) / path
        base_params = load_vehicle_file(path, _seen=_seen)
        base_name = base_params.name
    else:
        preset = over.pop("preset", FRIENDS_HEXACOPTER.name)
        if preset not in PRESETS:
            raise ValueError(f"unknown vehicle preset {preset!r}; known: {', '.join(sorted(PRESETS))}")
        base_params = PRESETS[preset]
        base_name = preset
    merged = deep_update(_geometry_replaced(vehicle_overrides(base_params), over), over)
    if "name" not in over:
        merged["name"] = f"{base_name} (modified)" if over else base_name
    return VehicleParams.model_validate(merged)


def load_vehicle_file(path: str | Path, *, _seen: tuple[Path, ...] = ()) -> VehicleParams:
    """Load a vehicle parameter YAML file (as written by ``terrainflight identify``).

    The file holds a ``vehicle`` mapping as a mission file does (or that mapping under a
    top-level ``vehicle:`` key); a relative ``file`` inside it is taken from the file's folder.

    Raises
    ------
    InputError
        Missing file, invalid content or a file that includes itself, naming the file
        and the field.
    """
    import yaml

    path = Path(path)
    key = path.resolve()
    if key in _seen:
        raise InputError(f"{path}: vehicle files include each other in a loop")
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: vehicle file not found") from None
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, Mapping):
        raise InputError(f"{path}: expected a mapping of vehicle parameters")
    data = data.get("vehicle", data)
    if isinstance(data, str):
        data = {"preset": data}
    if not isinstance(data, Mapping):
        raise InputError(f"{path}: expected a mapping of vehicle parameters")
    try:
        return resolve_vehicle(dict(data), path.parent, _seen=(*_seen, key))
    except InputError:
        raise
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None
