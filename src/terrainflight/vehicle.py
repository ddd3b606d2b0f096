"""Vehicle parameters and dynamics, written once as CasADi functions.

Four models of one hexarotor live here, and every other module consumes them:

* :func:`planner_model` -- Eq. 4-7 of the paper: translational dynamics with a
  normalized thrust, second-order attitude inner loop and the velocity
  integrator used to bound acceleration (15 states, 7 inputs).
* :func:`mpc_model` -- Eq. 3, 19-20: translational dynamics with lumped rotor
  drag and an external force, first-order attitude loop (9 states, 3 inputs);
  yaw follows a yaw command given as a parameter (Sec. 4).
* :func:`ekf_model` -- the estimator's model (Sec. 4.1): translational
  dynamics with the second-order attitude loop of Eq. 4 and the external force
  as a random-walk state (15 states, 4 inputs).
* :func:`hexarotor_model` -- the full 6-DOF rigid body of Eq. 1-2 with six
  rotors, first-order motor lag, rotor drag against the relative air velocity,
  and an external force (19 states, 6 inputs).

Frames: the inertial frame is ENU (x east, y north, z up); the body frame is
FLU (x forward, y left, z up). Euler angles are Z-Y-X (yaw, pitch, roll), so
``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` maps body to inertial coordinates.

Physical parameters of the ``friends-hexacopter`` preset are those of the PX4
SITL Gazebo hexarotor model ``typhoon_h480`` (PX4-SITL_gazebo-classic,
``models/typhoon_h480``): base-link mass 2.02 kg, inertia
diag(0.011, 0.015, 0.021) kg m^2, rotor ``motorConstant`` 8.54858e-6 N s^2,
``momentConstant`` 0.06 m, ``maxRotVelocity`` 1500 rad/s,
``timeConstantUp`` 0.0125 s. The arm length (0.25 m) is the rotor radius of
that model rounded; the lumped drag coefficient is a typical value for a
vehicle of that size (Kamel et al. identify 0.01-0.05 s/m).

Inner-loop constants: the preset ``friends-hexacopter`` carries the first-
and second-order models *identified* (``terrainflight.sysid``) from attitude
step responses of our own simulated autopilot + 6-DOF plant (60 s of random
steps on all axes, seed 1; VAF 0.985-0.999), as the paper identified its
Gazebo/PX4 vehicle; the first-order time constants agree with the paper's
Table 2 within 4 %. The paper's Table 1 second-order values (omega about
6 rad/s on roll and pitch) cannot coexist with Table 2's tau = 0.14-0.17 s in
one vehicle, so the preset ``friends-paper`` keeps Tables 1 and 2 verbatim for
reproducing the paper. Limits are Table 1 (planner) and Table 2 (MPC) in both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from terrainflight.errors import InputError
from terrainflight.layout import Group, Layout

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


# --------------------------------------------------------------------------- #
# Layouts
# --------------------------------------------------------------------------- #
_XYZ = ("x", "y", "z")
_RPY = ("roll", "pitch", "yaw")

PLANNER_STATE = Layout(
    "planner_state",
    (
        Group("p", _XYZ, "m", "position, ENU"),
        Group("v", ("vx", "vy", "vz"), "m/s", "velocity, ENU"),
        Group("eta", _RPY, "rad", "Euler angles Z-Y-X"),
        Group("w", ("roll_rate", "pitch_rate", "yaw_rate"), "rad/s", "Euler angle rates"),
        Group("v_int", ("vx_int", "vy_int", "vz_int"), "m/s", "velocity integrator (Eq. 6)"),
    ),
)
PLANNER_INPUT = Layout(
    "planner_input",
    (
        Group("thrust", ("thrust",), "m/s^2", "normalized collective thrust"),
        Group("eta_cmd", ("roll_cmd", "pitch_cmd", "yaw_cmd"), "rad", "attitude commands"),
        Group("a", ("ax", "ay", "az"), "m/s^2", "acceleration (integrator input)"),
    ),
)
MPC_STATE = Layout(
    "mpc_state",
    (
        Group("p", _XYZ, "m", "position, ENU"),
        Group("v", ("vx", "vy", "vz"), "m/s", "velocity, ENU"),
        Group("eta", _RPY, "rad", "Euler angles Z-Y-X"),
    ),
)
MPC_INPUT = Layout(
    "mpc_input",
    (
        Group("thrust", ("thrust",), "m/s^2", "normalized collective thrust"),
        Group("att_cmd", ("roll_cmd", "pitch_cmd"), "rad", "roll and pitch commands"),
    ),
)
MPC_PARAM = Layout(
    "mpc_param",
    (
        Group("f_ext", ("fx", "fy", "fz"), "N", "external force, ENU"),
        Group("yaw_cmd", ("yaw_cmd",), "rad", "yaw command (outside the QP)"),
    ),
)
EKF_STATE = Layout(
    "ekf_state",
    (
        Group("p", _XYZ, "m", "position, ENU"),
        Group("v", ("vx", "vy", "vz"), "m/s", "velocity, ENU"),
        Group("eta", _RPY, "rad", "Euler angles Z-Y-X"),
        Group("w", ("roll_rate", "pitch_rate", "yaw_rate"), "rad/s", "Euler angle rates"),
        Group("f_ext", ("fx", "fy", "fz"), "N", "external force, ENU"),
    ),
)
EKF_INPUT = Layout(
    "ekf_input",
    (
        Group("thrust", ("thrust",), "m/s^2", "normalized collective thrust"),
        Group("eta_cmd", ("roll_cmd", "pitch_cmd", "yaw_cmd"), "rad", "attitude commands"),
    ),
)
HEXA_STATE = Layout(
    "hexarotor_state",
    (
        Group("p", _XYZ, "m", "position, ENU"),
        Group("v", ("vx", "vy", "vz"), "m/s", "velocity, ENU"),
        Group("q", ("qw", "qx", "qy", "qz"), "-", "unit quaternion, body FLU to ENU"),
        Group("w_b", ("p_rate", "q_rate", "r_rate"), "rad/s", "body angular rates"),
        Group("rotor", tuple(f"rotor{i}" for i in range(6)), "rad/s", "rotor speeds"),
    ),
)
HEXA_INPUT = Layout(
    "hexarotor_input",
    (Group("rotor_cmd", tuple(f"rotor{i}_cmd" for i in range(6)), "rad/s", "rotor speed commands"),),
)
HEXA_PARAM = Layout(
    "hexarotor_param",
    (
        Group("wind", ("wind_x", "wind_y", "wind_z"), "m/s", "air velocity, ENU"),
        Group("f_ext", ("fx", "fy", "fz"), "N", "additional external force, ENU"),
    ),
)


# --------------------------------------------------------------------------- #
# Kinematics
# --------------------------------------------------------------------------- #
def rotation_matrix(eta: Any) -> Any:
    """Body-to-inertial rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (CasADi or NumPy).

    Parameters
    ----------
    eta : array-like, shape (3,)
        Roll, pitch, yaw [rad].

    Returns
    -------
    casadi.SX/MX or numpy.ndarray, shape (3, 3)
    """
    lib = ca if isinstance(eta, (ca.SX, ca.MX, ca.DM)) else np
    r, p, y = eta[0], eta[1], eta[2]
    cr, sr, cp, sp, cy, sy = lib.cos(r), lib.sin(r), lib.cos(p), lib.sin(p), lib.cos(y), lib.sin(y)
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    if lib is ca:
        return ca.vertcat(*[ca.horzcat(*row) for row in rows])
    return np.array(rows, dtype=float)


def thrust_direction(eta: Any) -> Any:
    """Body z axis in the inertial frame, the third column of :func:`rotation_matrix`."""
    lib = ca if isinstance(eta, (ca.SX, ca.MX, ca.DM)) else np
    r, p, y = eta[0], eta[1], eta[2]
    cr, sr, cp, sp, cy, sy = lib.cos(r), lib.sin(r), lib.cos(p), lib.sin(p), lib.cos(y), lib.sin(y)
    col = [cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr]
    return ca.vertcat(*col) if lib is ca else np.array(col, dtype=float)


def quat_to_rotation(q: Any) -> Any:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (CasADi or NumPy)."""
    lib = ca if isinstance(q, (ca.SX, ca.MX, ca.DM)) else np
    w, x, y, z = q[0], q[1], q[2], q[3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    if lib is ca:
        return ca.vertcat(*[ca.horzcat(*row) for row in rows])
    return np.array(rows, dtype=float)


def euler_to_quat(eta: np.ndarray) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` of Z-Y-X Euler angles ``(roll, pitch, yaw)`` [rad]."""
    r, p, y = (0.5 * float(a) for a in eta)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles ``(roll, pitch, yaw)`` [rad] of a quaternion ``(w, x, y, z)``."""
    w, x, y, z = (float(c) for c in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


# --------------------------------------------------------------------------- #
# Hexarotor geometry
# --------------------------------------------------------------------------- #
ROTOR_ANGLES_DEG = (30.0, 90.0, 150.0, 210.0, 270.0, 330.0)
"""Arm directions of the X-hexarotor, measured from body x toward body y [deg]."""
ROTOR_SPIN = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)
"""Spin of each rotor seen from above: +1 counter-clockwise, -1 clockwise.

A counter-clockwise rotor pushes the body clockwise (negative yaw torque).
"""


def allocation_matrix(airframe: Airframe) -> np.ndarray:
    """Map rotor thrusts to the body wrench.

    Parameters
    ----------
    airframe : Airframe

    Returns
    -------
    numpy.ndarray, shape (4, 6)
        ``[T, Mx, My, Mz] = A @ f`` with rotor thrusts ``f = k_n w^2`` [N], the
        collective thrust ``T`` [N] along body z and torques [N m] about body
        x, y, z.
    """
    a = np.deg2rad(ROTOR_ANGLES_DEG)
    arm = airframe.arm_length_m
    spin = np.asarray(ROTOR_SPIN)
    return np.vstack(
        [
            np.ones(6),
            arm * np.sin(a),
            -arm * np.cos(a),
            -spin * airframe.moment_constant_m,
        ]
    )


def wrench_to_rotor_speeds(airframe: Airframe, wrench: np.ndarray) -> np.ndarray:
    """Rotor speeds [rad/s] that produce ``wrench = [T, Mx, My, Mz]`` (N, N m).

    The minimum-norm thrust distribution (pseudo-inverse of
    :func:`allocation_matrix`) is used; negative rotor thrusts, which a wrench
    beyond the vehicle's authority asks for, are clipped to zero, and speeds
    are not saturated (the autopilot's mixer handles saturation).
    """
    f = np.linalg.pinv(allocation_matrix(airframe)) @ np.asarray(wrench, dtype=float)
    return np.sqrt(np.clip(f, 0.0, None) / airframe.thrust_constant)


def rotor_speeds_to_wrench(airframe: Airframe, speeds: np.ndarray) -> np.ndarray:
    """Body wrench ``[T, Mx, My, Mz]`` (N, N m) of rotor speeds [rad/s]."""
    f = airframe.thrust_constant * np.asarray(speeds, dtype=float) ** 2
    return allocation_matrix(airframe) @ f


# --------------------------------------------------------------------------- #
# Models
# --------------------------------------------------------------------------- #
def _translational(eta: Any, v: Any, thrust: Any, drag: float, f_ext_accel: Any) -> Any:
    """Eq. 2b with normalized thrust: R [0,0,T] - T R A_d R^T v + F_ext/m - g e3."""
    acc = thrust_direction(eta) * thrust + f_ext_accel - ca.vertcat(0, 0, GRAVITY)
    if drag > 0:
        rot = rotation_matrix(eta)
        a_d = ca.diag(ca.vertcat(drag, drag, 0))
        acc = acc - thrust * (rot @ a_d @ rot.T @ v)
    return acc


def _second_order(att: SecondOrderAttitude, eta: Any, w: Any, eta_cmd: Any) -> Any:
    k, om, xi = (ca.DM(att.K), ca.DM(att.omega), ca.DM(att.xi))
    return -2 * xi * om * w + om**2 * (k * eta_cmd - eta)


def planner_model(params: VehicleParams) -> ca.Function:
    """Planner dynamics (Eq. 4-7): ``xdot = f(x, u)``.

    Returns
    -------
    casadi.Function
        ``planner_ode(x[15], u[7]) -> xdot[15]`` with layouts
        :data:`PLANNER_STATE` and :data:`PLANNER_INPUT`. No drag, no external
        force (Eq. 5).
    """
    x = ca.SX.sym("x", PLANNER_STATE.size)
    u = ca.SX.sym("u", PLANNER_INPUT.size)
    S, U = PLANNER_STATE, PLANNER_INPUT
    eta, w = x[S.sl("eta")], x[S.sl("w")]
    thrust = u[U.sl("thrust")][0]
    vdot = _translational(eta, x[S.sl("v")], thrust, 0.0, ca.DM.zeros(3))
    wdot = _second_order(params.planner_attitude, eta, w, u[U.sl("eta_cmd")])
    xdot = ca.vertcat(x[S.sl("v")], vdot, w, wdot, u[U.sl("a")])
    return ca.Function("planner_ode", [x, u], [xdot], ["x", "u"], ["xdot"])


def mpc_model(params: VehicleParams) -> ca.Function:
    """NMPC dynamics (Eq. 3, 19-20, drag, external force).

    Returns
    -------
    casadi.Function
        ``mpc_ode(x[9], u[3], p[4]) -> xdot[9]`` with layouts :data:`MPC_STATE`,
        :data:`MPC_INPUT`, :data:`MPC_PARAM` (external force [N] and yaw command
        [rad]).
    """
    x = ca.SX.sym("x", MPC_STATE.size)
    u = ca.SX.sym("u", MPC_INPUT.size)
    p = ca.SX.sym("p", MPC_PARAM.size)
    S, U, P = MPC_STATE, MPC_INPUT, MPC_PARAM
    att = params.mpc_attitude
    eta = x[S.sl("eta")]
    thrust = u[U.sl("thrust")][0]
    f_acc = p[P.sl("f_ext")] / params.airframe.mass_kg
    vdot = _translational(eta, x[S.sl("v")], thrust, params.airframe.drag_coefficient, f_acc)
    cmd = ca.vertcat(u[U.sl("att_cmd")], p[P.sl("yaw_cmd")])
    etadot = (ca.DM(att.K) * cmd - eta) / ca.DM(att.tau)
    xdot = ca.vertcat(x[S.sl("v")], vdot, etadot)
    return ca.Function("mpc_ode", [x, u, p], [xdot], ["x", "u", "p"], ["xdot"])


def ekf_model(params: VehicleParams) -> ca.Function:
    """EKF process model (Sec. 4.1): translational + second-order attitude + F_ext.

    Returns
    -------
    casadi.Function
        ``ekf_ode(x[15], u[4]) -> xdot[15]`` with layouts :data:`EKF_STATE` and
        :data:`EKF_INPUT`; the external force is a random walk (zero drift).
    """
    x = ca.SX.sym("x", EKF_STATE.size)
    u = ca.SX.sym("u", EKF_INPUT.size)
    S, U = EKF_STATE, EKF_INPUT
    eta, w = x[S.sl("eta")], x[S.sl("w")]
    thrust = u[U.sl("thrust")][0]
    f_acc = x[S.sl("f_ext")] / params.airframe.mass_kg
    vdot = _translational(eta, x[S.sl("v")], thrust, params.airframe.drag_coefficient, f_acc)
    wdot = _second_order(params.planner_attitude, eta, w, u[U.sl("eta_cmd")])
    xdot = ca.vertcat(x[S.sl("v")], vdot, w, wdot, ca.DM.zeros(3))
    return ca.Function("ekf_ode", [x, u], [xdot], ["x", "u"], ["xdot"])


def hexarotor_model(params: VehicleParams) -> ca.Function:
    """Full 6-DOF hexarotor (Eq. 1-2) with motor lag and rotor drag.

    Rotor thrust is ``k_n w_i^2`` along body z; torques come from the arms and
    the spin directions (:func:`allocation_matrix`); drag is
    ``-T_total A_d v_rel`` in the body frame with ``v_rel`` the velocity relative
    to the air (Eq. 1), so wind acts through drag. Rotor speed commands are
    saturated to ``[0, rotor_speed_max]`` and followed with the motor time
    constant.

    Returns
    -------
    casadi.Function
        ``hexarotor_ode(x[19], u[6], p[6]) -> xdot[19]`` with layouts
        :data:`HEXA_STATE`, :data:`HEXA_INPUT`, :data:`HEXA_PARAM`.
    """
    af = params.airframe
    x = ca.SX.sym("x", HEXA_STATE.size)
    u = ca.SX.sym("u", HEXA_INPUT.size)
    p = ca.SX.sym("p", HEXA_PARAM.size)
    S, P = HEXA_STATE, HEXA_PARAM
    q = x[S.sl("q")]
    w_b = x[S.sl("w_b")]
    rotor = x[S.sl("rotor")]
    rot = quat_to_rotation(q)
    f_rotor = af.thrust_constant * rotor**2
    wrench = ca.DM(allocation_matrix(af)) @ f_rotor
    t_total, torque = wrench[0], wrench[1:4]
    v_rel_b = rot.T @ (x[S.sl("v")] - p[P.sl("wind")])
    drag_b = -t_total * af.drag_coefficient * ca.vertcat(v_rel_b[0], v_rel_b[1], 0)
    force_b = ca.vertcat(0, 0, t_total) + drag_b
    vdot = (rot @ force_b + p[P.sl("f_ext")]) / af.mass_kg - ca.vertcat(0, 0, GRAVITY)
    inertia = ca.DM(af.inertia_kgm2)
    wdot = (torque - ca.cross(w_b, inertia * w_b)) / inertia
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    wx, wy, wz = w_b[0], w_b[1], w_b[2]
    qdot = 0.5 * ca.vertcat(
        -qx * wx - qy * wy - qz * wz,
        qw * wx + qy * wz - qz * wy,
        qw * wy - qx * wz + qz * wx,
        qw * wz + qx * wy - qy * wx,
    )
    # keep |q| = 1 under integration error (Baumgarte-style correction)
    qdot = qdot + 1.0 * (1 - ca.sumsqr(q)) * q
    cmd = ca.fmin(ca.fmax(u, 0), af.rotor_speed_max)
    rotordot = (cmd - rotor) / af.motor_time_constant_s
    xdot = ca.vertcat(x[S.sl("v")], vdot, qdot, wdot, rotordot)
    return ca.Function("hexarotor_ode", [x, u, p], [xdot], ["x", "u", "p"], ["xdot"])


def rk4_step(f: ca.Function, dt: float, n_sub: int = 1) -> ca.Function:
    """Explicit RK4 integrator of ``f(x, u[, p])`` over ``dt`` [s] in ``n_sub`` steps.

    Returns
    -------
    casadi.Function
        Same inputs as ``f``, output the state after ``dt``.
    """
    args = [ca.SX.sym(f.name_in(i), f.size1_in(i)) for i in range(f.n_in())]
    x, rest = args[0], args[1:]
    h = dt / n_sub
    xk = x
    for _ in range(n_sub):
        k1 = f(xk, *rest)
        k2 = f(xk + h / 2 * k1, *rest)
        k3 = f(xk + h / 2 * k2, *rest)
        k4 = f(xk + h * k3, *rest)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(f"{f.name()}_rk4", args, [xk], [f.name_in(i) for i in range(f.n_in())], ["x_next"])


def hover_state(
    layout: Layout, position: np.ndarray | None = None, yaw: float = 0.0, params: VehicleParams | None = None
) -> np.ndarray:
    """A hover state in ``layout`` at ``position`` [m] with heading ``yaw`` [rad].

    For :data:`HEXA_STATE` the quaternion and rotor speeds are filled in
    (``params`` required); for the other layouts yaw sets ``eta``.
    """
    pos = np.zeros(3) if position is None else np.asarray(position, dtype=float)
    if layout is HEXA_STATE:
        if params is None:
            raise ValueError("params are required for the hexarotor hover state")
        return layout.pack(p=pos, q=euler_to_quat(np.array([0.0, 0.0, yaw])), rotor=params.hover_rotor_speed)
    return layout.pack(p=pos, eta=[0.0, 0.0, yaw])
