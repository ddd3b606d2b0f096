"""Reference trajectories other than optimized plans.

:class:`PolynomialReference` is the test trajectory of the paper's Sec. 5.3: a
path of straight legs between corner points, each leg flown rest-to-rest with
a minimum-snap-like 7th-order polynomial in time, so the path has sharp
corners while position, velocity, acceleration and jerk stay continuous. It
gives the full planner state and input at any time through differential
flatness (thrust and attitude from the acceleration), the same interface as
:class:`~terrainflight.planning.plan.Plan` (``sample``, ``sample_many``,
``duration``), so the NMPC tracks it unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from terrainflight.vehicles.dynamics import PLANNER_INPUT, PLANNER_STATE
from terrainflight.vehicles.params import GRAVITY

# 7th-order rest-to-rest blend s(tau), tau in [0, 1]: s, s', s'', s''' vanish at both ends
_BLEND = np.array([0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0])


def _blend(tau: np.ndarray, order: int) -> np.ndarray:
    coeffs = np.polynomial.polynomial.polyder(_BLEND, order) if order else _BLEND
    return np.polynomial.polynomial.polyval(tau, coeffs)


class PolynomialReference:
    """Rest-to-rest polynomial legs through corner points (a path with sharp corners).

    Parameters
    ----------
    corners : array-like, shape (m, 3)
        Corner points, ENU [m]; the vehicle stops at each.
    speed_mps : float
        Peak speed on the longest leg [m/s]; every leg gets the duration
        that gives it this peak speed (at least ``min_leg_s``).
    yaw : float
        Constant heading [rad].
    min_leg_s : float
        Shortest leg duration [s].
    """

    def __init__(
        self,
        corners: Sequence[Sequence[float]] | np.ndarray,
        speed_mps: float = 2.0,
        yaw: float = 0.0,
        min_leg_s: float = 2.0,
    ) -> None:
        pts = np.asarray(corners, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
            raise ValueError("corners must have shape (m >= 2, 3)")
        if speed_mps <= 0:
            raise ValueError("speed_mps must be positive")
        self.corners = pts
        self.yaw = float(yaw)
        lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        peak = float(np.max(_blend(np.array([0.5]), 1)))  # peak of s' on [0, 1]
        self.leg_s = np.maximum(lengths * peak / speed_mps, min_leg_s)
        self.t_corner = np.concatenate([[0.0], np.cumsum(self.leg_s)])

    @property
    def duration(self) -> float:
        """Total time [s]."""
        return float(self.t_corner[-1])

    def derivatives(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """Position, velocity, acceleration and jerk at times ``t`` (m,), each (m, 3)."""
        tc = np.clip(np.atleast_1d(np.asarray(t, float)), 0.0, self.duration)
        k = np.clip(np.searchsorted(self.t_corner, tc, side="right") - 1, 0, self.leg_s.size - 1)
        T = self.leg_s[k]
        tau = (tc - self.t_corner[k]) / T
        d = self.corners[k + 1] - self.corners[k]
        out = []
        for order in range(4):
            out.append(self.corners[k] * (order == 0) + d * (_blend(tau, order) / T**order)[:, None])
        return tuple(out)

    def sample_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Planner states (m, 15) and inputs (m, 7) at times ``t`` (m,) [s].

        Thrust and attitude follow from flatness: the thrust vector is
        ``a + g e_z`` (no drag, as in the planner model), roll and pitch put
        the body z axis along it at heading ``yaw``; Euler rates come from the
        jerk by a central difference of the attitude.
        """
        t = np.atleast_1d(np.asarray(t, float))
        m = t.size
        h = 1e-3
        p, v, a, _ = self.derivatives(np.concatenate([t, t + h, t - h]))  # one evaluation for all
        att = self._attitude(a)
        eta = att[:m]
        w = (att[m : 2 * m] - att[2 * m :]) / (2 * h)
        p, v, a = p[:m], v[:m], a[:m]
        thrust = np.linalg.norm(a + np.array([0.0, 0.0, GRAVITY]), axis=1)
        x = np.zeros((m, PLANNER_STATE.size))
        x[:, PLANNER_STATE.sl("p")] = p
        x[:, PLANNER_STATE.sl("v")] = v
        x[:, PLANNER_STATE.sl("eta")] = eta
        x[:, PLANNER_STATE.sl("w")] = w
        x[:, PLANNER_STATE.sl("v_int")] = v
        u = np.zeros((m, PLANNER_INPUT.size))
        u[:, PLANNER_INPUT.sl("thrust")] = thrust[:, None]
        u[:, PLANNER_INPUT.sl("eta_cmd")] = eta
        u[:, PLANNER_INPUT.sl("a")] = a
        return x, u

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Planner state (15,) and input (7,) at time ``t`` [s] (clamped)."""
        x, u = self.sample_many(np.array([t]))
        return x[0], u[0]

    def _attitude(self, a: np.ndarray) -> np.ndarray:
        f = a + np.array([0.0, 0.0, GRAVITY])
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        # rotate into the heading frame, then Z-Y-X: pitch about y, roll about x
        fx = cy * f[:, 0] + sy * f[:, 1]
        fy = -sy * f[:, 0] + cy * f[:, 1]
        pitch = np.arctan2(fx, f[:, 2])
        roll = np.arctan2(-fy, np.hypot(fx, f[:, 2]))
        return np.column_stack([roll, pitch, np.full(a.shape[0], self.yaw)])

    @classmethod
    def paper_test(
        cls, height_m: float = 3.0, size_m: float = 8.0, speed_mps: float = 2.0
    ) -> PolynomialReference:
        """A closed path with sharp corners at ``height_m`` [m] (Sec. 5.3, Fig. 8 style).

        A square of side ``size_m`` with a diagonal and a climb on one leg, so
        the corners turn by 90 and 135 degrees and one leg changes height.
        """
        s, z = size_m, height_m
        corners = [
            (0.0, 0.0, z),
            (s, 0.0, z),
            (s, s, z + 1.0),
            (0.0, s, z + 1.0),
            (s / 2, s / 2, z),
            (0.0, 0.0, z),
        ]
        return cls(corners, speed_mps=speed_mps)
