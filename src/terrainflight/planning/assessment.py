"""What a trajectory is worth and where its bounds can bind: costs, heights and the plan's figures.

:class:`TrajectoryAssessment` holds what the planner's problem says about a trajectory
outside any NLP: the cost terms in NumPy (the same rule as the NLP, for stitched windowed
plans), the height the terrain cost pulls to, the ceiling h+ is raised to where the window is empty,
the nodes where the row of h+ can be left out, and the :class:`~terrainflight.planning.plan.Plan` with its
figures (waypoint errors, heights above the ground, the clearance surface and the raw DEM,
the dense raw-DEM check, the soft-h+ report). The full problem and the windowed one both use it.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from terrainflight.config import AltitudeConfig, PlannerConfig
from terrainflight.planning.clearance import dense_clearance, dense_path, empty_window_near
from terrainflight.planning.formulation import (
    CEILING_PENALTY,
    FOLLOW_BLEND_M,
    FOLLOW_MARGIN_M,
    S,
    U,
    ceiling_lift,
    corridor_rate,
    follow_height,
)
from terrainflight.planning.plan import (
    Plan,
    PlanAglSummary,
    PlanCost,
    PlanStatus,
    SoftMaxHeightSummary,
    SolverSummary,
)
from terrainflight.terrain.model import Terrain

H_MAX_FREE_MARGIN_M = 0.25
"""How far below h+ the height the terrain cost pulls to must lie within a node's reach for its
``height_max`` row to be left out (:meth:`TrajectoryAssessment.unbinding_nodes`) [m]."""
RELAX_REACH_STEPS = 3.0
"""How far a node may move from where it starts while the NLP is solved, in its longer step to a
neighbour: the reach within which h+ may bind at it (:meth:`TrajectoryAssessment.unbinding_nodes`)."""
EXCESS_TOL_M = 1e-3
"""Height above h+ above the ground below beyond which a node counts as exceeding h+ [m]."""


class TrajectoryAssessment:
    """Costs, height bounds and plan figures of trajectories over one terrain.

    Parameters
    ----------
    terrain : Terrain
        Terrain in the local frame (ground below and footprint clearance surface).
    altitude : AltitudeConfig
        The height window: h- above the clearance surface, desired height and h+ above the ground.
    config : PlannerConfig
        The planner's weights, waypoint tolerance and soft-h+ penalty.
    n_surfaces : int
        Terrain surfaces the problem evaluates: 1 (no footprint: the clearance surface is the
        ground) or 2.
    ceiling : bool
        h+ is held below the ceiling of :func:`~terrainflight.planning.formulation.ceiling_lift`
        (:attr:`Formulation.ceiling`).
    """

    def __init__(
        self,
        terrain: Terrain,
        altitude: AltitudeConfig,
        config: PlannerConfig,
        n_surfaces: int,
        ceiling: bool = False,
    ) -> None:
        self.terrain = terrain
        self.altitude = altitude
        self.config = config
        self.n_surfaces = n_surfaces
        self.ceiling = ceiling

    def ceiling_lift(self, X: np.ndarray) -> np.ndarray:
        """How far the ceiling lies above h+ above the ground below at states ``X`` (n, 15) [m]:
        :func:`~terrainflight.planning.formulation.ceiling_lift` in NumPy, 0 without the ceiling."""
        if not self.ceiling or self.altitude.max_m is None:
            return np.zeros(X.shape[0])
        x, y = X[:, S.idx("x")], X[:, S.idx("y")]
        return ceiling_lift(
            self.terrain.height(x, y),
            self.terrain.clearance_height(x, y),
            self.altitude.min_m,
            self.altitude.max_m,
        )

    def reach(self, positions: np.ndarray) -> np.ndarray:
        """How far each node may move from ``positions`` (M+1, 2) while the NLP is solved [m]:
        :data:`RELAX_REACH_STEPS` times its longer step to a neighbour, at least the waypoint
        tolerance and the footprint (radius and margin)."""
        step = np.linalg.norm(np.diff(positions, axis=0), axis=1)
        longer = np.maximum(np.concatenate([step, [0.0]]), np.concatenate([[0.0], step]))
        floor = max(
            self.config.waypoint_tolerance_m,
            self.terrain.footprint_radius_m + self.terrain.footprint_margin_m,
        )
        return np.maximum(RELAX_REACH_STEPS * longer, floor)

    def unbinding_nodes(self, positions: np.ndarray) -> np.ndarray:
        """The nodes whose ``height_max`` row is left out: h+ above the ground below cannot bind there.

        With a footprint each node has two height rows; the terrain cost pulls the node to
        :func:`follow_height`, at most ``max(desired_m, h- + FOLLOW_MARGIN_M + (clearance - ground))
        + FOLLOW_BLEND_M / 6`` above the ground below. Where that lies at least
        :data:`H_MAX_FREE_MARGIN_M` below h+ everywhere within the node's reach (the test of
        :func:`empty_window_near` with h- raised by the margins), the row is left out: a row with
        its multiplier and slack fewer per node. :meth:`solve_fixed` checks at the solution that
        h+ holds at those nodes (then the solution is one of the NLP with every row).

        Parameters
        ----------
        positions : numpy.ndarray, shape (M+1, 2)
            Horizontal node positions [m].

        Returns
        -------
        numpy.ndarray of bool, shape (M+1,)
            Whether the node's ``height_max`` row is left out (never at node 0, which has none).
        """
        alt = self.altitude
        margin = H_MAX_FREE_MARGIN_M
        if alt.max_m is None or self.n_surfaces == 1 or positions.shape[0] < 2:
            return np.zeros(positions.shape[0], bool)  # no such row: without h+ none, no footprint one
        if alt.desired_m + FOLLOW_BLEND_M / 6 + margin > alt.max_m:
            return np.zeros(positions.shape[0], bool)
        lift = min(FOLLOW_MARGIN_M, alt.desired_m - alt.min_m) + FOLLOW_BLEND_M / 6 + margin
        binds = self._window_may_be_empty(positions, alt.min_m + lift)
        binds[0] = True  # node 0 has no height_max row to leave out
        return ~binds

    def _window_may_be_empty(self, positions: np.ndarray, h_min_m: float) -> np.ndarray:
        """Per node, whether ``h_min_m`` above the clearance surface may lie above h+ above the
        ground below somewhere within the node's reach (:func:`empty_window_near`); never at node 0
        (the fixed start), and nowhere without h+ or without a footprint (then h- and h+ are over
        the same surface and the window is never empty)."""
        alt = self.altitude
        out = np.zeros(positions.shape[0], bool)
        if alt.max_m is None or self.n_surfaces == 1 or positions.shape[0] < 2:
            return out
        reach = self.reach(positions)
        out[1:], _ = empty_window_near(self.terrain, positions[1:], reach[1:], h_min_m, alt.max_m)
        return out

    def cost_terms(
        self,
        t: np.ndarray,
        X: np.ndarray,
        Uu: np.ndarray,
        nodes: tuple[int, ...] | list[int],
        psi: np.ndarray,
        soft: bool,
        waypoints: np.ndarray | None = None,
    ) -> dict[str, float]:
        """The cost terms (Eq. 11, 14, 15, the h+ penalty and the leg corridor) of a trajectory, in NumPy.

        The same right-end rectangle rule as the NLP: node ``i`` of segment ``k`` weighs
        its step ``t_i - t_(i-1)``; the soft-h+ slack is taken as the excess over h+ (its
        value at a solution of the exact penalty); with the ceiling the penalty is on its lift above
        h+ at the node's position. The leg corridor's term needs the ``waypoints`` (K+1, 2) (0
        without them). Used for stitched windowed plans, whose cost no single NLP holds; checked
        against the NLP's own terms in the tests.
        """
        wts = self.config.weights
        b = np.concatenate([[0], np.cumsum(nodes)]).astype(int)
        seg = np.repeat(np.arange(len(nodes)), np.asarray(nodes, int))
        dt = np.diff(t)
        x1, u1 = X[1:], Uu[1:]
        hgt = x1[:, S.idx("z")] - self.terrain.height(x1[:, 0], x1[:, 1])  # above the ground below
        a = u1[:, U.sl("a")]
        terms = {
            "terrain": float(np.sum(dt * wts.terrain * self.follow_error(x1) ** 2)),
            "time": float(np.sum(dt * wts.time)),
            "accel": float(np.sum(dt * wts.accel * np.sum(a * a, axis=1))),
            "yaw": float(np.sum(dt * wts.yaw * (x1[:, S.idx("yaw")] - np.asarray(psi)[seg]) ** 2)),
            "soft_max_height": 0.0,
            "leg_corridor": 0.0,
        }
        cfg = self.config
        if (
            waypoints is not None
            and cfg.leg_corridor_m is not None
            and (wts.leg_corridor > 0 or wts.leg_offset > 0)
        ):
            end = np.asarray(waypoints, float)[1:][seg]
            rate = corridor_rate(
                x1[:, S.idx("x")],
                x1[:, S.idx("y")],
                end[:, 0],
                end[:, 1],
                np.asarray(psi)[seg],
                cfg.waypoint_tolerance_m,
                cfg.leg_corridor_m,
                wts.leg_offset,
                wts.leg_corridor,
            )
            terms["leg_corridor"] = float(np.sum(dt * rate))
        if self.ceiling:  # the penalty on the ceiling's lift above h+, as the NLP's
            terms["soft_max_height"] = float(CEILING_PENALTY * np.sum(dt * self.ceiling_lift(x1)))
        elif soft and self.altitude.max_m is not None:
            terms["soft_max_height"] = float(
                self.config.soft_penalty * np.sum(dt * np.maximum(hgt - self.altitude.max_m, 0.0))
            )
        assert b[-1] == dt.size
        terms["total"] = float(sum(terms.values()))
        return terms

    def follow_error(self, X: np.ndarray) -> np.ndarray:
        """Height minus the height the terrain cost (Eq. 11) pulls to, at states ``X`` (n, 15) [m].

        ``desired_m`` above the ground below, raised by :func:`follow_height` where the footprint
        needs ``min_m`` above the clearance surface; the NLP's own error, in NumPy.
        """
        x, y, z = X[:, S.idx("x")], X[:, S.idx("y")], X[:, S.idx("z")]
        clear = self.terrain.clearance_height(x, y)
        if self.n_surfaces == 1:
            return z - clear - self.altitude.desired_m
        target = follow_height(self.terrain.height(x, y), clear, self.altitude.desired_m, self.altitude.min_m)
        return z - target

    def plan_from_trajectory(
        self,
        t: np.ndarray,
        X: np.ndarray,
        Uu: np.ndarray,
        wp: np.ndarray,
        nodes: tuple[int, ...] | list[int],
        cost: Mapping[str, float],
        soft: bool,
        status: PlanStatus,
        solver: SolverSummary,
        dense_check: bool = True,
    ) -> Plan:
        """A :class:`Plan` from node times, states and inputs: waypoint errors, heights above the
        terrain and the clearance surface, the dense raw-DEM check (unless ``dense_check`` is
        False: its figures are then NaN), the soft-h+ report (with ``soft``, or with the ceiling
        where a node lies more than :data:`EXCESS_TOL_M` above h+).

        Shared by the full problem and the windowed one (:mod:`terrainflight.planning.windows`),
        so both report the same quantities the same way.
        """
        b = np.concatenate([[0], np.cumsum(nodes)]).astype(int)
        seg_dur = np.array([t[b[k + 1]] - t[b[k]] for k in range(len(b) - 1)])
        wp_err = np.linalg.norm(X[b[1:], :2] - wp[1:], axis=1)
        terrain_z = self.terrain.height(X[:, 0], X[:, 1])
        clear_z = self.terrain.clearance_height(X[:, 0], X[:, 1])
        agl_c = X[:, S.idx("z")] - clear_z
        agl_g = X[:, S.idx("z")] - terrain_z
        agl_r = X[:, S.idx("z")] - self.terrain.raw_height(X[:, 0], X[:, 1])  # above the raw DEM
        under = X[:, :2]
        if dense_check:
            path = dense_path(t, X[:, S.sl("p")], X[:, S.sl("v")])
            dense_min, dense_at = dense_clearance(self.terrain, path)
            under = np.vstack([under, path[:, :2]])
        else:  # a window of a windowed plan: the stitched plan is checked once
            dense_min, dense_at = float("nan"), (float("nan"),) * 3
        departure = self.terrain.height(under[:, 0], under[:, 1]) - self.terrain.raw_height(
            under[:, 0], under[:, 1]
        )
        agl = PlanAglSummary(
            surface="clearance" if self.terrain.footprint_radius_m > 0 else "terrain",
            min_m=float(np.min(agl_c[1:])),
            max_m=float(np.max(agl_c[1:])),
            rms_error_m=float(np.sqrt(np.mean((agl_c[1:] - self.altitude.desired_m) ** 2))),
            # above the ground below (the B-spline of the DEM under the vehicle): what h+ and the
            # terrain cost refer to; the fields above are above the clearance surface (h-)
            ground_min_m=float(np.min(agl_g[1:])),
            ground_max_m=float(np.max(agl_g[1:])),
            ground_rms_error_m=float(np.sqrt(np.mean((agl_g[1:] - self.altitude.desired_m) ** 2))),
            min_above_terrain_m=float(np.min(X[1:, S.idx("z")] - terrain_z[1:])),
            dense_min_m=dense_min,
            dense_min_at=tuple(float(v) for v in dense_at),
            footprint_radius_m=float(self.terrain.footprint_radius_m),
            # above the raw DEM (bilinear, no spline): how far the window holds there
            raw_min_m=float(np.min(agl_r[1:])),
            raw_max_m=float(np.max(agl_r[1:])),
            raw_rms_error_m=float(np.sqrt(np.mean((agl_r[1:] - self.altitude.desired_m) ** 2))),
            raw_departure_max_m=float(np.max(np.abs(departure))),
        )
        soft_info: SoftMaxHeightSummary | None = None
        h_hi = self.altitude.max_m if self.altitude.max_m is not None else np.inf
        excess = np.maximum(agl_g[1:] - h_hi, 0.0)  # h+ holds above the ground below
        if soft or (self.ceiling and float(np.max(excess, initial=0.0)) > EXCESS_TOL_M):
            worst = int(np.argmax(excess)) + 1
            over = np.flatnonzero(excess > EXCESS_TOL_M) + 1
            # where h- above the clearance surface lies above h+ above the ground below, no height
            # holds both: the window is empty there (beside a wall, on a steep ridge)
            gap = clear_z + self.altitude.min_m - (terrain_z + h_hi)
            soft_info = SoftMaxHeightSummary(
                used=True,
                max_excess_m=float(np.max(excess)),
                nodes_exceeded=int(over.size),
                worst_node=worst,
                worst_segment=int(np.searchsorted(b, worst)),
                worst_at=tuple(float(v) for v in X[worst, :3]),
                worst_t_s=float(t[worst]),
                worst_window_gap_m=float(gap[worst]),
                exceeded_nodes=tuple(int(i) for i in over),
                exceeded_segments=tuple(sorted({int(k) for k in np.searchsorted(b, over)})),
                empty_window_nodes=int(np.sum(gap[1:] > 0)),
            )
        plan = Plan(
            status=status,
            t=t,
            x=X,
            u=Uu,
            waypoints=wp.copy(),
            nodes_per_segment=[int(n) for n in nodes],
            segment_durations_s=seg_dur,
            waypoint_errors_m=wp_err,
            cost=PlanCost(**cost),
            solver=solver,
            agl=agl,
            altitude={
                "desired_m": self.altitude.desired_m,
                "min_m": self.altitude.min_m,
                "max_m": self.altitude.max_m,
            },
            terrain_z=terrain_z,
            clearance_z=clear_z,
            waypoint_tolerance_m=self.config.waypoint_tolerance_m,
            soft_max_height=soft_info,
            crs=self.terrain.crs,
            origin={
                "x": float(self.terrain.origin[0]),
                "y": float(self.terrain.origin[1]),
                "lon": None if self.terrain.origin_lonlat is None else float(self.terrain.origin_lonlat[0]),
                "lat": None if self.terrain.origin_lonlat is None else float(self.terrain.origin_lonlat[1]),
            },
            terrain=self.terrain,
        )
        return plan
