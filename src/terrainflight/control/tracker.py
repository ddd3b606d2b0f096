"""The tracking controller: the external-force EKF feeding the NMPC, behind one call.

:class:`Tracker` is the one wiring of :class:`~terrainflight.control.ekf.DisturbanceEKF`
and :class:`~terrainflight.control.nmpc.NMPC`. The simulator's offboard phases
(:mod:`terrainflight.flight`) and the MAVLink bridge use it alike: each control
step hands it a :class:`Measurement` (position, velocity, attitude in ENU/FLU) and gets
a :class:`Setpoint` (collective thrust and attitude).

Per step, :meth:`Tracker.update`

1. advances the EKF to the step's time: prediction with the input applied since the
   previous step (by default the tracker's own last setpoint; :meth:`Tracker.applied`
   records another one, e.g. the autopilot's while it flies itself), then the update
   with the measurement;
2. runs one real-time iteration of the NMPC from the measured state (the EKF
   contributes the external force, fed forward when ``use_ekf``);
3. returns the setpoint: thrust in N, in m/s^2 and normalized 0..1 through the
   hover thrust (the airframe's weight over its maximum thrust, or
   ``controller.hover_thrust``), the attitude as Euler angles and as a quaternion,
   and how the command was obtained.

Frames: ENU local, FLU body, quaternions ``(w, x, y, z)`` body to local; the
conversions to PX4's NED/FRD are in :mod:`terrainflight.frames`
(:meth:`Measurement.from_ned_frd`, :meth:`Setpoint.quaternion_ned_frd`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from terrainflight._util.rotations import euler_to_quat, quat_to_euler
from terrainflight.config import ControllerConfig
from terrainflight.control.ekf import EKF_MEASUREMENT, DisturbanceEKF
from terrainflight.control.nmpc import NMPC, HoverReference, Reference, StepStatus
from terrainflight.control.references import as_reference
from terrainflight.frames import (
    euler_ned_frd_to_enu_flu,
    ned_to_enu,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
)
from terrainflight.vehicles.dynamics import EKF_INPUT, MPC_STATE, PLANNER_STATE
from terrainflight.vehicles.params import GRAVITY, VehicleParams, resolve_vehicle

# the control step packs its vectors by concatenation (Layout.pack costs tens of microseconds);
# these guards keep that in step with the layouts
if EKF_MEASUREMENT.labels != MPC_STATE.labels or [g.name for g in MPC_STATE.groups] != ["p", "v", "eta"]:
    raise ImportError("terrainflight.control.tracker assumes MPC_STATE = EKF_MEASUREMENT = (p, v, eta)")
if EKF_INPUT.labels != ("thrust", "roll_cmd", "pitch_cmd", "yaw_cmd"):  # pragma: no cover - layout guard
    raise ImportError(f"terrainflight.control.tracker assumes EKF_INPUT = {EKF_INPUT.labels}")


def _vec(a: Any, n: int, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float).ravel()
    if arr.size != n:
        raise ValueError(f"{name} must have {n} entries, got {arr.size}")
    return arr


@dataclass(frozen=True)
class Measurement:
    """What the tracker measures each step, in the local ENU and body FLU frames.

    Attributes
    ----------
    position : numpy.ndarray, shape (3,)
        ENU [m].
    velocity : numpy.ndarray, shape (3,)
        ENU [m/s].
    attitude : numpy.ndarray, shape (3,)
        Z-Y-X Euler angles roll, pitch, yaw [rad] of body FLU in ENU (yaw 0 faces east).
    """

    position: np.ndarray
    velocity: np.ndarray
    attitude: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec(self.position, 3, "position"))
        object.__setattr__(self, "velocity", _vec(self.velocity, 3, "velocity"))
        object.__setattr__(self, "attitude", _vec(self.attitude, 3, "attitude"))

    @classmethod
    def from_quaternion(cls, position: Any, velocity: Any, quaternion: Any) -> Measurement:
        """A measurement with the attitude as a quaternion ``(w, x, y, z)``, body FLU to ENU."""
        return cls(position, velocity, quat_to_euler(_vec(quaternion, 4, "quaternion")))

    @classmethod
    def from_ned_frd(cls, position_ned: Any, velocity_ned: Any, attitude_frd: Any) -> Measurement:
        """A measurement from PX4's frames: NED position [m], velocity [m/s], and the attitude
        body FRD to NED as a quaternion ``(w, x, y, z)`` (4 entries) or Z-Y-X Euler angles (3)."""
        att = np.asarray(attitude_frd, dtype=float).ravel()
        if att.size == 4:
            eta = quat_to_euler(quat_ned_frd_to_enu_flu(att))
        else:
            eta = euler_ned_frd_to_enu_flu(_vec(att, 3, "attitude"))
        return cls(
            ned_to_enu(_vec(position_ned, 3, "position")), ned_to_enu(_vec(velocity_ned, 3, "velocity")), eta
        )

    @property
    def quaternion(self) -> np.ndarray:
        """The attitude as a quaternion ``(w, x, y, z)``, body FLU to ENU."""
        return euler_to_quat(self.attitude)

    def vector(self) -> np.ndarray:
        """The EKF measurement and MPC state vector (p, v, eta), shape (9,)."""
        return np.concatenate((self.position, self.velocity, self.attitude))


@dataclass(frozen=True)
class Setpoint:
    """The tracker's output of one control step (ENU/FLU).

    Attributes
    ----------
    t : float
        Time of the step [s] (the caller's clock).
    thrust_n : float
        Collective thrust [N].
    thrust_mps2 : float
        The same per unit mass [m/s^2] (what the NMPC model uses).
    thrust_normalized : float
        The same as 0..1 through the hover thrust (PX4 ``SET_ATTITUDE_TARGET``).
    attitude : numpy.ndarray, shape (3,)
        Roll, pitch, yaw setpoint [rad], Z-Y-X Euler angles of body FLU in ENU.
    quaternion : numpy.ndarray, shape (4,)
        The same attitude as a quaternion ``(w, x, y, z)``, body FLU to ENU.
    status : StepStatus
        ``ok`` (QP solved), ``fallback`` (shifted previous solution) or ``hover``.
    reference_position : numpy.ndarray, shape (3,)
        The reference position at this step [m, ENU].
    force_estimate : numpy.ndarray, shape (3,)
        The EKF's external force [N, ENU] (fed forward when ``use_ekf``).
    solve_time_s : float
        Wall time of the step: EKF and NMPC [s].
    qp_iterations : int
        Iterations of the QP solver.
    """

    t: float
    thrust_n: float
    thrust_mps2: float
    thrust_normalized: float
    attitude: np.ndarray
    quaternion: np.ndarray
    status: StepStatus
    reference_position: np.ndarray
    force_estimate: np.ndarray
    solve_time_s: float
    qp_iterations: int

    @property
    def ok(self) -> bool:
        """Whether this step's QP was solved."""
        return self.status is StepStatus.OK

    @property
    def roll(self) -> float:
        """Roll setpoint [rad]."""
        return float(self.attitude[0])

    @property
    def pitch(self) -> float:
        """Pitch setpoint [rad]."""
        return float(self.attitude[1])

    @property
    def yaw(self) -> float:
        """Yaw setpoint [rad] (ENU: 0 faces east, counter-clockwise positive)."""
        return float(self.attitude[2])

    def quaternion_ned_frd(self) -> np.ndarray:
        """The attitude as PX4 wants it: quaternion ``(w, x, y, z)``, body FRD to local NED."""
        return quat_enu_flu_to_ned_frd(self.quaternion)


@dataclass(frozen=True)
class TrackerCounters:
    """What a :class:`Tracker` has done since it was built (one snapshot; counts, not rates).

    Attributes
    ----------
    steps : int
        NMPC steps (calls of :meth:`Tracker.update`).
    qp_failures : int
        Steps whose QP did not solve.
    fallbacks : int
        Of those, steps flown on the shifted previous solution.
    nmpc_reinits : int
        Times the NMPC re-initialized after ``max_consecutive_failures`` and commanded hover.
    ekf_rejections : int
        Measurements the EKF's gate rejected.
    ekf_inflations : int
        Times it inflated its covariance to take a measurement that stayed outside the gate.
    ekf_reinits : int
        Times it re-initialized (only for what even the inflated covariance cannot explain).
    riccati_steps : int
        Of the steps, those whose QP the Riccati recursion solved exactly (no input or soft
        state bound binding); HPIPM solved the others (``ControllerConfig.riccati_first``).
    jit_active : bool
        Whether both the EKF's step and the NMPC's linearization run compiled (a C compiler
        was found); False means interpreted: the same results, slower.
    """

    steps: int
    qp_failures: int
    fallbacks: int
    nmpc_reinits: int
    ekf_rejections: int
    ekf_inflations: int
    ekf_reinits: int
    riccati_steps: int
    jit_active: bool


class Tracker:
    """EKF + NMPC tracking controller of any multirotor.

    Parameters
    ----------
    vehicle : VehicleParams, str or mapping
        The vehicle (a preset name or a ``vehicle`` mapping as in a mission file):
        mass, airframe (maximum and hover thrust), the identified attitude models.
    config : ControllerConfig or mapping, optional
        Rate, horizon, weights, limits of the QP, EKF settings.
    reference : optional
        What to track (anything :func:`~terrainflight.control.references.as_reference`
        takes); default hover where the first measurement is.
    use_ekf : bool, optional
        Feed the EKF's force estimate forward (default ``config.use_ekf``).

    Examples
    --------
    >>> tracker = Tracker("friends-hexacopter")                     # doctest: +SKIP
    >>> tracker.track(plan)                                         # doctest: +SKIP
    >>> sp = tracker.update(t, Measurement(p, v, eta))              # doctest: +SKIP
    """

    def __init__(
        self,
        vehicle: VehicleParams | str | Mapping[str, Any],
        config: ControllerConfig | Mapping[str, Any] | None = None,
        reference: Any | None = None,
        *,
        use_ekf: bool | None = None,
    ) -> None:
        self.params = vehicle if isinstance(vehicle, VehicleParams) else resolve_vehicle(vehicle)
        if config is None:
            config = ControllerConfig()
        elif not isinstance(config, ControllerConfig):
            config = ControllerConfig.model_validate(dict(config))
        self.config = config
        self.use_ekf = config.use_ekf if use_ekf is None else bool(use_ekf)
        self.ekf = DisturbanceEKF(self.params, config.ekf, jit=config.jit)
        self.nmpc = NMPC(self.params, config)
        self.mass_kg = self.params.airframe.mass_kg
        self.t0 = 0.0
        self._t_ekf: float | None = None
        self._u = EKF_INPUT.pack(thrust=GRAVITY)
        if reference is not None:
            self.track(reference)

    @property
    def counters(self) -> TrackerCounters:
        """The tracker's counters now (:class:`TrackerCounters`)."""
        st, e = self.nmpc.stats, self.ekf
        return TrackerCounters(
            steps=st.steps,
            qp_failures=st.qp_failures,
            fallbacks=st.fallbacks,
            nmpc_reinits=st.reinits,
            ekf_rejections=e.n_rejected,
            ekf_inflations=e.n_inflated,
            ekf_reinits=e.n_reinit,
            riccati_steps=st.riccati_steps,
            jit_active=bool(e.jit_active and self.nmpc.jit_active),
        )

    # ------------------------------------------------------------- reference
    @property
    def hover_thrust(self) -> float:
        """Normalized thrust 0..1 that hovers (the mapping of ``thrust_normalized``)."""
        return self.nmpc.hover_thrust

    @property
    def reference(self) -> Reference | None:
        """What is tracked (None: hover at the first measurement)."""
        return self.nmpc.reference

    def track(self, reference: Any, t0: float = 0.0) -> Tracker:
        """Track ``reference`` from now on, its time 0 at the caller's time ``t0`` [s].

        ``reference`` is anything :func:`~terrainflight.control.references.as_reference`
        takes: a ``Plan``, a ``Reference``, sampled ``(t, p, v, a, yaw)`` arrays, a
        function of time, or a CSV path. The NMPC's warm start is kept.
        """
        self.t0 = float(t0)
        self.nmpc.set_reference(as_reference(reference))
        return self

    def hover(self, position: Any, yaw: float = 0.0) -> Tracker:
        """Hold ``position`` [m, ENU] at heading ``yaw`` [rad] (a reference that never ends)."""
        p = _vec(position, 3, "position")
        return self.track(HoverReference((float(p[0]), float(p[1]), float(p[2])), float(yaw)))

    # -------------------------------------------------------------- estimator
    @property
    def force_estimate(self) -> np.ndarray:
        """The EKF's external force [N, ENU], shape (3,)."""
        return self.ekf.f_ext

    def applied(self, thrust_mps2: float, attitude: Any) -> None:
        """Record the command the vehicle flies from now on (for the EKF's next prediction).

        :meth:`update` records its own setpoint; call this when something else
        commands the vehicle (the autopilot's own position loop, or a setpoint the
        vehicle clipped). ``thrust_mps2`` [m/s^2], ``attitude`` roll, pitch, yaw [rad].
        """
        eta = _vec(attitude, 3, "attitude")
        self._u = np.array((float(thrust_mps2), eta[0], eta[1], eta[2]))

    def observe(self, t: float, measurement: Measurement) -> None:
        """Bring the EKF to time ``t`` [s] with ``measurement`` (once per time; later calls at
        the same time do nothing). The first call after :meth:`reset_estimator` starts the
        filter at the measurement with zero force."""
        self._observe(t, measurement.vector())

    def _observe(self, t: float, z: np.ndarray) -> None:
        """:meth:`observe` with the measurement vector (p, v, eta) ``z`` already packed."""
        if self._t_ekf is not None and t <= self._t_ekf + 1e-12:
            return
        if self._t_ekf is None:
            self.ekf.reset(measurement=z)  # p, v, eta from z; rates and force zero
        else:
            self.ekf.step(self._u, t - self._t_ekf, z)
        self._t_ekf = t

    def reset_estimator(self) -> None:
        """Start the EKF afresh at the next measurement (e.g. after standing on the ground)."""
        self._t_ekf = None

    def reset(self) -> None:
        """Forget the EKF estimate and the NMPC's warm start and counters (the reference stays)."""
        self.reset_estimator()
        self.nmpc.reset()
        self._u = EKF_INPUT.pack(thrust=GRAVITY)

    # ------------------------------------------------------------------ step
    def update(self, t: float, measurement: Measurement) -> Setpoint:
        """One control step at time ``t`` [s]: EKF, then one NMPC iteration.

        Call it at the controller rate (``config.rate_hz``); the reference is
        evaluated at ``t - t0``.
        """
        c0 = time.perf_counter()
        z = measurement.vector()  # the EKF's measurement and the NMPC's initial state alike
        self._observe(t, z)
        f_est = self.ekf.f_ext
        cmd = self.nmpc.step(t - self.t0, z, f_est if self.use_ekf else None)
        eta = np.array((cmd.roll_cmd, cmd.pitch_cmd, cmd.yaw_cmd))
        self._u = np.array((cmd.thrust_mps2, cmd.roll_cmd, cmd.pitch_cmd, cmd.yaw_cmd))
        x_ref = self.nmpc.reference_now
        ref_p = x_ref[PLANNER_STATE.sl("p")].copy() if x_ref is not None else np.full(3, np.nan)
        return Setpoint(
            t=float(t),
            thrust_n=cmd.thrust_mps2 * self.mass_kg,
            thrust_mps2=cmd.thrust_mps2,
            thrust_normalized=cmd.thrust_normalized,
            attitude=eta,
            quaternion=euler_to_quat(eta),
            status=cmd.status,
            reference_position=ref_p,
            force_estimate=f_est,
            solve_time_s=time.perf_counter() - c0,
            qp_iterations=cmd.qp_iterations,
        )
