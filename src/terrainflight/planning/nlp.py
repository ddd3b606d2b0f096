"""Time-elastic-band trajectory optimizer (paper Sec. 3, Eq. 4-18).

Given a :class:`~terrainflight.terrain.model.Terrain`, horizontal waypoints in the
local frame and an altitude window, :class:`TrajectoryPlanner` computes an
optimal, dynamically feasible trajectory of the planner model
(:func:`terrainflight.vehicles.dynamics.planner_model`, Eq. 4-7) that passes every
waypoint within a tolerance and follows the terrain.

The NLP is one formulation of one node (:mod:`terrainflight.planning.formulation`: the
collocated dynamics, the height window, the speed and waypoint rows, the cost terms) laid out
over all nodes by a back-end (:mod:`terrainflight.planning.backends`): IPOPT's mapped build with
hand-assembled derivatives, or fatrop's per-node stagewise build; :func:`make_backend` picks it
from ``planner.solver``. The terrain below all nodes enters as one call node per surface
(:class:`~terrainflight.planning.terrain_eval.TerrainEvaluator`; the clearance surface and, with a
footprint, the ground below) that evaluates its B-spline at all nodes at once in NumPy, with its
exact gradient and Hessian. Long missions are planned in windows
(:mod:`terrainflight.planning.windows`).

The NLP is built once per problem shape (nodes per segment, solver, soft or
hard h+, the nodes without a ``height_max`` row) and re-solved with parameters (waypoints, yaw targets, desired
height, weights) and numeric bounds (window, initial state), optionally
warm-started from an earlier :class:`Plan`'s :class:`~terrainflight.planning.iterate.PlanIterate`.
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from terrainflight.config import AltitudeConfig, PlannerConfig
from terrainflight.errors import InputError
from terrainflight.planning.assessment import TrajectoryAssessment
from terrainflight.planning.backends import Nlp, make_backend
from terrainflight.planning.clearance import (
    DENSE_TOLERANCE_M,
    DenseClearanceWarning,
)
from terrainflight.planning.formulation import (
    CEILING_MARGIN_M,
    COST_TERMS,
    FOLLOW_BLEND_M,
    FOLLOW_MARGIN_M,
    NU,
    NX,
    X_VARS,
    Formulation,
    S,
    U,
    follow_height,
)
from terrainflight.planning.iterate import PlanIterate, ProblemShape
from terrainflight.planning.plan import Plan, PlanStatus, RelaxedHPlus, SolverSummary
from terrainflight.planning.terrain_eval import TerrainEvaluator
from terrainflight.planning.windows import solve_windowed
from terrainflight.terrain.model import Terrain
from terrainflight.vehicles.params import GRAVITY, VehicleParams

__all__ = ["FOLLOW_BLEND_M", "FOLLOW_MARGIN_M", "SoftMaxHeightWarning", "TrajectoryPlanner", "follow_height"]


class SoftMaxHeightWarning(UserWarning):
    """The maximum height h+ could not be held and was relaxed."""


class TrajectoryPlanner:
    """Time-elastic-band terrain-following trajectory optimizer.

    Parameters
    ----------
    terrain : Terrain
        Terrain in the local frame; h- is measured above ``terrain.clearance``, h+ and the
        desired height above ``terrain.surface`` (the ground below).
    vehicle : VehicleParams
        Vehicle; its planner model and :attr:`VehicleParams.planner_limits` are used.
    altitude : AltitudeConfig
        h- above the clearance surface, desired height and h+ above the ground below.
    config : PlannerConfig
        Nodes, tolerances, weights, solver.
    progress : callable, optional
        ``progress(iteration, objective, constraint_violation)`` called at every
        IPOPT iteration (adds a callback to the solver; leave None for speed).
    """

    def __init__(
        self,
        terrain: Terrain,
        vehicle: VehicleParams,
        altitude: AltitudeConfig,
        config: PlannerConfig,
        progress: Callable[[int, float, float], None] | None = None,
    ) -> None:
        self.terrain = terrain
        self.vehicle = vehicle
        self.altitude = altitude
        self.config = config
        self.progress = progress
        hc = TerrainEvaluator(terrain.clearance)
        # the ground below the vehicle (h+ and the terrain cost); without a footprint the clearance
        # surface is the ground itself, and the NLP has one height row and one terrain evaluation
        evaluators = (
            (hc,) if terrain.surface is terrain.clearance else (hc, TerrainEvaluator(terrain.surface))
        )
        self.formulation = Formulation(vehicle, altitude, config, evaluators)
        self.assessment = TrajectoryAssessment(
            terrain, altitude, config, self.formulation.n_surfaces, self.formulation.ceiling
        )
        self.backend = make_backend(self.formulation, progress)
        self._cache: dict[ProblemShape, Nlp] = {}

    # -- problem data ------------------------------------------------------- #
    def nodes_per_segment(self, waypoints: np.ndarray) -> tuple[int, ...]:
        """N_k per segment: the configured number, or 'auto' from the segment length.

        'auto' takes ``ceil(length * nodes_per_metre)`` with the length the
        larger of the horizontal distance and the climb the straight line needs
        scaled by ``vxy_max / vz_max``, clipped to ``[min_nodes, max_nodes]``.
        """
        cfg = self.config
        k = waypoints.shape[0] - 1
        lim = self.vehicle.planner_limits
        if cfg.nodes_per_segment != "auto":
            n = int(cfg.nodes_per_segment)
            self._check_fixed_nodes(waypoints, n)
            return (n,) * k
        out = []
        for a, b in itertools.pairwise(waypoints):
            d = float(np.linalg.norm(b - a))
            s = np.linspace(0.0, 1.0, max(3, int(d / 2.0) + 2))
            line = a[None, :] + s[:, None] * (b - a)[None, :]
            climb = float(np.sum(np.abs(np.diff(self.terrain.clearance_height(line[:, 0], line[:, 1])))))
            length = max(d, climb * lim.vxy_max_mps / lim.vz_max_mps)
            # enough nodes that the segment can be flown within the speed limit at max_step_s
            # (25 % spare for the curve the path takes), else the NLP is infeasible
            feasible = math.ceil(1.25 * length / (lim.vxy_max_mps * cfg.max_step_s))
            n = max(math.ceil(length * cfg.nodes_per_metre), feasible)
            out.append(int(np.clip(n, cfg.min_nodes, max(cfg.max_nodes, feasible))))
        return tuple(out)

    def _check_fixed_nodes(self, waypoints: np.ndarray, n: int) -> None:
        """Refuse a fixed N that cannot fly a segment within ``N * max_step_s`` at ``vxy_max``.

        The node at a waypoint lies within the tolerance of it (the start is
        fixed), so segment k is at least ``d_k - tol_(k-1) - tol_k`` long
        horizontally; if that exceeds ``N * max_step_s * vxy_max`` no plan exists.
        """
        cfg = self.config
        vmax = self.vehicle.planner_limits.vxy_max_mps
        reach = n * cfg.max_step_s * vmax
        tol = cfg.waypoint_tolerance_m
        for k, (a, b) in enumerate(itertools.pairwise(waypoints), start=1):
            shortest = float(np.linalg.norm(b - a)) - tol - (tol if k > 1 else 0.0)
            if shortest > reach:
                need = math.ceil(shortest / (cfg.max_step_s * vmax))
                raise InputError(
                    f"planner.nodes_per_segment: {n} nodes cannot fly segment {k} (waypoint {k - 1} -> {k}, "
                    f"at least {shortest:.1f} m) within {n} x max_step_s {cfg.max_step_s:g} s at "
                    f"{vmax:g} m/s ({reach:.1f} m); use at least {need} "
                    "nodes, a larger planner.max_step_s, or 'auto'"
                )

    @staticmethod
    def headings(waypoints: np.ndarray) -> np.ndarray:
        """Yaw target per segment (Eq. 15b), unwrapped, shape (K,) [rad]."""
        d = np.diff(waypoints, axis=0)
        return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))

    def initial_state(self, waypoints: np.ndarray) -> np.ndarray:
        """Hover at the first waypoint, facing segment 1, at :meth:`guess_height`."""
        x0, y0 = waypoints[0]
        z0 = float(self.guess_height(np.array([x0]), np.array([y0]))[0])
        return S.pack(p=[x0, y0, z0], eta=[0.0, 0.0, self.headings(waypoints)[0]])

    def guess_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The height the terrain cost pulls to (:func:`follow_height`; ``desired_m`` above the
        ground without a footprint): the start and the initial guess [m]."""
        alt = self.altitude
        if self.formulation.n_surfaces == 1:
            return self.terrain.clearance_height(x, y) + alt.desired_m
        return follow_height(
            self.terrain.height(x, y), self.terrain.clearance_height(x, y), alt.desired_m, alt.min_m
        )

    def _check_waypoints(self, waypoints: np.ndarray) -> None:
        grid = self.terrain.clearance.grid
        for i, (x, y) in enumerate(waypoints):
            if not grid.contains(float(x), float(y)):
                x0, y0, x1, y1 = grid.bounds
                raise InputError(
                    f"waypoint {i} ({x:.1f}, {y:.1f}) m lies outside the terrain "
                    f"[{x0:.1f}, {x1:.1f}] x [{y0:.1f}, {y1:.1f}] m"
                )

    # -- NLP construction --------------------------------------------------- #
    def shape(self, nodes: tuple[int, ...], soft: bool, no_max: tuple[int, ...] = ()) -> ProblemShape:
        """The problem shape of ``nodes`` per segment with a soft or hard h+ and no ``height_max`` row
        at the nodes ``no_max``, for this planner's solver."""
        return ProblemShape(
            nodes=tuple(int(n) for n in nodes), solver=self.config.solver, soft=soft, no_max=tuple(no_max)
        )

    def nlp_for(self, nodes: tuple[int, ...], soft: bool, no_max: tuple[int, ...] = ()) -> Nlp:
        """The NLP for this shape, built by the back-end on first use and cached."""
        shape = self.shape(nodes, soft, no_max)
        if shape not in self._cache:
            self._cache[shape] = self.backend.build(shape)
        return self._cache[shape]

    def cached_shapes(self) -> list[ProblemShape]:
        """The shapes whose NLPs are built and cached."""
        return list(self._cache)

    def release(self, shape: ProblemShape) -> None:
        """Drop the cached NLP of ``shape`` (its memory; it is rebuilt when needed again)."""
        self._cache.pop(shape, None)

    # -- initial guess ------------------------------------------------------ #
    def initial_guess(
        self, nlp: Nlp, waypoints: np.ndarray, x0: np.ndarray, psi: np.ndarray | None = None
    ) -> np.ndarray:
        """:meth:`guess_trajectory` packed into ``nlp``'s variables (within its bounds)."""
        X, Uu, dt = self.guess_trajectory(nlp.shape.nodes, waypoints, x0, psi)
        return np.clip(nlp.index.pack(nlp.n_w, X, Uu, dt), nlp.lbx, nlp.ubx)

    def guess_trajectory(
        self, nodes: tuple[int, ...], waypoints: np.ndarray, x0: np.ndarray, psi: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Straight segments at the desired height, timed by the speed limits; hover inputs.

        Along each segment the line at ``desired_m`` above the clearance surface
        is walked at the cruise speed horizontally and 80 % of ``vz_max``
        vertically (whichever takes longer), and the N_k nodes are spread
        evenly in that time, so nodes gather where the terrain climbs (a wall)
        and the guessed velocities respect the limits.

        Returns
        -------
        X : numpy.ndarray, shape (M+1, 15)
            Node states (``X[0] = x0``).
        Uu : numpy.ndarray, shape (M+1, 7)
            Node inputs (row 0 unused).
        dt : numpy.ndarray, shape (M,)
            Node steps, ``dt[i - 1]`` the step into node ``i`` [s].
        """
        lim = self.vehicle.planner_limits
        cruise = self.config.cruise_speed_mps or 0.8 * lim.vxy_max_mps
        climb = 0.8 * lim.vz_max_mps
        b = np.concatenate([[0], np.cumsum(nodes)]).astype(int)
        M = int(b[-1])
        K = len(nodes)
        psi = self.headings(waypoints) if psi is None else psi
        xy = np.zeros((M + 1, 2))
        z = np.zeros(M + 1)
        dt = np.zeros(M + 1)
        seg = np.zeros(M + 1, int)
        res = min(self.terrain.clearance.grid.resolution)
        for k in range(K):
            n = int(b[k + 1] - b[k])
            a, e = waypoints[k], waypoints[k + 1]
            d = float(np.linalg.norm(e - a))
            nf = int(min(max(20 * n, math.ceil(4 * d / res)), 50_000))
            s_f = np.linspace(0.0, 1.0, nf + 1)
            xy_f = a + s_f[:, None] * (e - a)
            z_f = self.guess_height(xy_f[:, 0], xy_f[:, 1])
            if k == 0:
                z_f[0] = x0[S.idx("z")]
            tau = np.maximum(np.diff(s_f) * d / cruise, np.abs(np.diff(z_f)) / climb)
            t_f = np.concatenate([[0.0], np.cumsum(tau)])
            total = float(t_f[-1])
            t_n = np.linspace(0.0, total, n + 1)
            sl = slice(int(b[k]), int(b[k + 1]) + 1)
            xy[sl, 0] = np.interp(t_n, t_f, xy_f[:, 0])
            xy[sl, 1] = np.interp(t_n, t_f, xy_f[:, 1])
            z[sl] = np.interp(t_n, t_f, z_f)
            dt[b[k] + 1 : b[k + 1] + 1] = np.clip(total / n, self.config.min_step_s, self.config.max_step_s)
            seg[b[k] + 1 : b[k + 1] + 1] = k
        p = np.column_stack([xy, z])
        v = np.zeros((M + 1, 3))
        v[1:] = np.diff(p, axis=0) / dt[1:, None]
        vmax = np.array([lim.vxy_max_mps, lim.vxy_max_mps, lim.vz_max_mps]) * 0.99
        v = np.clip(v, -vmax, vmax)
        v[-1] = 0.0
        acc = np.zeros((M + 1, 3))
        acc[1:] = np.clip(np.diff(v, axis=0) / dt[1:, None], -lim.accel_max_mps2, lim.accel_max_mps2)
        X = np.zeros((M + 1, NX))
        X[:, S.sl("p")] = p
        X[:, S.sl("v")] = v
        X[:, S.sl("v_int")] = v
        yaw = psi[seg]
        # attitude and thrust that produce the guessed acceleration (Eq. 5), rates by differences
        force = acc + np.array([0.0, 0.0, GRAVITY])
        thrust = np.linalg.norm(force, axis=1)
        d = force / thrust[:, None]
        cy, sy = np.cos(yaw), np.sin(yaw)
        fwd, left = cy * d[:, 0] + sy * d[:, 1], -sy * d[:, 0] + cy * d[:, 1]
        tilt = math.radians(lim.tilt_max_deg) * 0.95
        roll = np.clip(-np.arcsin(np.clip(left, -1.0, 1.0)), -tilt, tilt)
        pitch = np.clip(np.arctan2(fwd, d[:, 2]), -tilt, tilt)
        X[:, S.sl("eta")] = np.column_stack([roll, pitch, yaw])
        X[0] = x0
        X[1:, S.sl("w")] = np.diff(X[:, S.sl("eta")], axis=0) / dt[1:, None]
        Uu = np.zeros((M + 1, NU))
        Uu[:, U.idx("thrust")] = np.clip(thrust, lim.thrust_min_mps2, lim.thrust_max_mps2)
        Uu[:, U.sl("eta_cmd")] = X[:, S.sl("eta")] / np.asarray(self.vehicle.planner_attitude.K)
        Uu[:, U.sl("a")] = acc
        return X, Uu, dt[1:]

    @staticmethod
    def _warm_from(nlp: Nlp, plan: Plan) -> np.ndarray | None:
        """A primal start from a plan of another shape with the same nodes (None otherwise)."""
        if plan.x.shape[0] != nlp.index.last_node + 1:
            return None
        return np.clip(nlp.index.pack(nlp.n_w, plan.x, plan.u, np.diff(plan.t)), nlp.lbx, nlp.ubx)

    # -- solving ------------------------------------------------------------ #
    def _params(
        self, waypoints: np.ndarray, soft_penalty: float, psi: np.ndarray | None = None
    ) -> np.ndarray:
        wts = self.config.weights
        return np.concatenate(
            [
                waypoints[1:].ravel(),  # column-major (2, K): x1, y1, x2, y2, ...
                self.headings(waypoints) if psi is None else psi,
                [self.altitude.desired_m, wts.terrain, wts.time, wts.accel, wts.yaw, soft_penalty],
            ]
        )

    def solve(
        self,
        waypoints: np.ndarray,
        x0: np.ndarray | None = None,
        warm_start: Plan | None = None,
    ) -> Plan:
        """Plan through ``waypoints``.

        Parameters
        ----------
        waypoints : array-like, shape (K+1, 2)
            Local waypoints [m]; the first is the start.
        x0 : numpy.ndarray, shape (15,), optional
            Initial state; default :meth:`initial_state`.
        warm_start : Plan, optional
            Earlier plan of the same shape to start from.

        Returns
        -------
        Plan
            ``status`` 'failed' when the solver did not converge; the plan then
            holds the last iterate and ``diagnosis``.
        """
        wp = np.asarray(waypoints, float)
        if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 2:
            raise InputError(f"waypoints: expected shape (K+1, 2) with K >= 1, got {wp.shape}")
        self._check_waypoints(wp)
        x0 = self.initial_state(wp) if x0 is None else np.asarray(x0, float)
        nodes = self.nodes_per_segment(wp)
        if self.windowed(len(nodes)):
            plan = solve_windowed(self, wp, x0, nodes)
        else:
            plan = self.solve_fixed(wp, x0, nodes, warm_start)
        self._report(plan)
        return plan

    def windowed(self, segments: int) -> bool:
        """Whether a mission of ``segments`` segments is planned in windows (``planner.windows``)."""
        cfg = self.config
        if cfg.windows == "never" or segments <= cfg.window_segments:
            return False
        return cfg.windows == "always" or segments >= cfg.windows_from_segments

    def solve_fixed(
        self,
        wp: np.ndarray,
        x0: np.ndarray,
        nodes: tuple[int, ...],
        warm_start: Plan | None = None,
        psi: np.ndarray | None = None,
        free_end: bool = False,
        dense_check: bool = True,
        start_prefix: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> Plan:
        """One NLP over all of ``wp``, solved once, with h+ relaxed where ``soft_max_height`` says.

        ``'auto'`` (with a footprint) holds every node below the ceiling of
        :func:`~terrainflight.planning.formulation.ceiling_lift`: h+ where the window is open,
        raised where the two surfaces empty it -- a hard row, a function of the node's position,
        so the relaxation is exactly where the surfaces say and needs no slack; ``'always'``
        relaxes h+ with a penalized slack at every node, ``'never'`` holds it everywhere. There is
        no second solve: a solve that fails ends in the plan's diagnosis. ``psi`` overrides the
        yaw targets, ``free_end`` lifts Eq. 16's final bounds (a window that the next one
        continues), ``dense_check=False`` skips the dense raw-DEM check (a window of a windowed
        plan: the stitched plan is checked once). ``start_prefix = (X, Uu,
        dt)`` replaces the first nodes of the straight-line guess (states of nodes ``0..n``, inputs
        with row 0 unused, steps into nodes ``1..n``): the overlap with the previous window.
        """
        mode = self.config.soft_max_height
        X, Uu, dt = self.guess_trajectory(nodes, wp, x0, psi)
        if start_prefix is not None:
            Xp, Up, dtp = start_prefix
            n = dtp.size
            X[: n + 1], Uu[1 : n + 1], dt[:n] = Xp, Up[1:], dtp
        positions = X[:, :2]
        if warm_start is not None and warm_start.x.shape[0] == X.shape[0]:
            positions = warm_start.x[:, :2]
        relax = np.zeros(X.shape[0], bool)
        if self.formulation.has_max and mode == "always":
            relax[1:] = True
        no_max = tuple(int(i) for i in np.flatnonzero(self.assessment.unbinding_nodes(positions) & ~relax))
        attempts: list[dict[str, Any]] = []
        start = warm_start.iterate if warm_start is not None else None
        soft = bool(relax.any())
        run = (wp, x0, nodes, start, warm_start, attempts, psi, free_end, dense_check, (X, Uu, dt))
        plan = self._attempt(soft, relax, no_max, *run)
        if plan.ok and no_max:
            # the rows left out hold at the solution, which is then a KKT point of the NLP with every
            # row (their multipliers 0); should one not hold, the NLP with every row is solved
            # from this solution (recorded as a second attempt)
            i = np.asarray(no_max)
            above = plan.x[i, S.idx("z")] - self.terrain.height(plan.x[i, 0], plan.x[i, 1])
            if np.max(above - self.assessment.ceiling_lift(plan.x[i])) > self.altitude.max_m:  # type: ignore[operator]
                plan = self._attempt(soft, relax, (), wp, x0, nodes, None, plan, *run[5:])
        dropped = len(plan.iterate.shape.no_max) if plan.iterate is not None else 0
        plan.solver = plan.solver.updated(attempts=tuple(attempts), h_max_rows_dropped=dropped)
        d = plan.diagnosis
        if (
            d is not None
            and not relax[min(d.node, relax.size - 1)]  # h+ held at that node
            and self.formulation.has_max
            and d.constraint in ("height_max", "height_window")
        ):
            plan.diagnosis = replace(
                d,
                message=f"{d.message}; h+ = {self.altitude.max_m} m was held there"
                + (" (planner.soft_max_height: never)" if mode == "never" else "")
                + ": planner.soft_max_height: always relaxes it at every node, a wider window or more "
                "nodes per segment may hold it",
            )
        b = np.concatenate([[0], np.cumsum(nodes)]).astype(int)
        lift = self.assessment.ceiling_lift(plan.x)
        lift[0] = 0.0  # the fixed start has no height rows
        where = np.flatnonzero(relax | (lift > 0.0))
        plan.solver = plan.solver.updated(
            relaxed_h_plus=RelaxedHPlus(
                mode=mode,
                form="ceiling" if self.formulation.ceiling else ("slack" if relax.any() else "held"),
                nodes=tuple(int(i) for i in where),
                segments=tuple(sorted({int(k) for k in np.searchsorted(b, where)})),
                # the ceiling above h+ at those nodes (0 where a slack relaxes h+) [m]
                raised_m=tuple(float(lift[i]) for i in where),
            )
        )
        return plan

    def _report(self, plan: Plan) -> None:
        """The dense-check and soft-h+ warnings of a finished plan (in ``plan.warnings`` too)."""
        dense = plan.agl.dense_min_m
        if plan.ok and dense is not None and dense < self.altitude.min_m - DENSE_TOLERANCE_M:
            at = plan.agl.dense_min_at
            msg = (
                f"between nodes the path comes to {dense:.2f} m above the terrain (h- = {self.altitude.min_m} m) "
                f"at x {at[0]:.1f} m, y {at[1]:.1f} m, z {at[2]:.1f} m; more nodes per segment would help"
            )
            plan.warnings.append(msg)
            warnings.warn(msg, DenseClearanceWarning, stacklevel=3)
        if plan.soft_max_height and plan.soft_max_height.max_excess_m > 1e-3:
            s = plan.soft_max_height
            k = s.worst_segment
            seg = f" of segment {k} (waypoint {k - 1} -> {k})" if k else ""
            msg = (
                f"h+ = {self.altitude.max_m} m could not be held: relaxed at {s.nodes_exceeded} nodes, "
                f"by up to {s.max_excess_m:.2f} m at node {s.worst_node}{seg} "
                f"(x {s.worst_at[0]:.1f} m, y {s.worst_at[1]:.1f} m, t {s.worst_t_s:.1f} s)"
            )
            if (s.worst_window_gap_m or -1.0) > 0:
                msg += (
                    f"; the window is empty there: h- = {self.altitude.min_m} m above the footprint "
                    f"clearance surface lies {s.worst_window_gap_m:.2f} m above h+ above the ground below"
                )
            relaxed = plan.solver.relaxed_h_plus
            if relaxed is not None and relaxed.form == "ceiling" and relaxed.nodes:
                segs = ", ".join(str(k) for k in relaxed.segments)
                msg += (
                    f" (h+ relaxed at {len(relaxed.nodes)} nodes of segment(s) {segs}, by up to "
                    f"{max(relaxed.raised_m):.2f} m: the ceiling is raised to {CEILING_MARGIN_M:g} m above "
                    f"h- above the footprint clearance surface where the window is narrower than that, "
                    "known before solving; h+ held everywhere else)"
                )
            plan.warnings.append(msg)
            warnings.warn(msg, SoftMaxHeightWarning, stacklevel=3)

    def _attempt(
        self,
        soft: bool,
        relax: np.ndarray,
        no_max: tuple[int, ...],
        wp: np.ndarray,
        x0: np.ndarray,
        nodes: tuple[int, ...],
        start: PlanIterate | None,
        prior: Plan | None,
        attempts: list[dict[str, Any]],
        psi: np.ndarray | None,
        free_end: bool,
        dense_check: bool,
        guess: tuple[np.ndarray, np.ndarray, np.ndarray],
    ) -> Plan:
        """One solve (see :meth:`solve_fixed`): primal-dual from ``start`` when it fits the NLP,
        else primal from the trajectory of ``prior``, else from ``guess = (X, Uu, dt)``
        (:meth:`guess_trajectory`'s arrays). With a soft h+ the slack of every node where
        ``relax`` is False is fixed at 0 (h+ held there); the nodes ``no_max`` have no
        ``height_max`` row."""
        built_now = self.shape(nodes, soft, no_max) not in self._cache
        nlp = self.nlp_for(nodes, soft, no_max)
        idx = nlp.index
        w0 = None
        duals: dict[str, np.ndarray] = {}
        solver = nlp.solver
        if start is not None and start.fits(nlp.shape):
            w0 = np.clip(start.w, nlp.lbx, nlp.ubx)
            duals = {"lam_x0": start.lam_x, "lam_g0": start.lam_g}
            solver = self.backend.warm(nlp)
        elif prior is not None:
            w0 = self._warm_from(nlp, prior)
        if w0 is None:
            w0 = np.clip(idx.pack(nlp.n_w, *guess), nlp.lbx, nlp.ubx)
        p = self._params(wp, self.config.soft_penalty, psi)
        lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
        M = idx.last_node
        if free_end:  # the last node keeps the ordinary state bounds
            lbx[idx.ix[M]], ubx[idx.ix[M]] = nlp.lbx[idx.ix[M - 1]], nlp.ubx[idx.ix[M - 1]]
        if soft:  # h+ held where not relaxed: the slack fixed at 0
            held = np.flatnonzero(~relax[1:]) + 1
            ubx[idx.isl[held]] = 0.0
        w0 = np.clip(w0, lbx, ubx)
        lbg, ubg = nlp.lbg.copy(), nlp.ubg.copy()
        lbg[idx.g_initial] = x0[X_VARS]
        ubg[idx.g_initial] = x0[X_VARS]
        if nlp.callback is not None:
            nlp.callback.target = self.progress
            nlp.callback.lbg, nlp.callback.ubg = lbg, ubg
            nlp.callback.iteration = 0
        t0, c0 = time.perf_counter(), time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, **duals)
        solve_time = time.perf_counter() - t0
        solve_cpu = time.process_time() - c0
        stats = solver.stats()
        status, ret = self.backend.status(stats)
        wopt = np.asarray(sol["x"]).ravel()
        gopt = np.asarray(sol["g"]).ravel()
        attempts.append(
            {
                "soft": soft,
                "relaxed_nodes": int(np.count_nonzero(relax[1:])) if soft else 0,
                "h_max_rows_dropped": len(no_max),
                "return_status": ret,
                "iterations": int(stats.get("iter_count", -1)),
                "solve_time_s": solve_time,
                "solve_cpu_s": solve_cpu,
                "build_time_s": nlp.build_time_s if built_now else 0.0,
            }
        )
        bounds = (lbx, ubx, lbg, ubg)
        plan = self._make_plan(nlp, wopt, gopt, p, bounds, status, ret, stats, solve_time, wp, dense_check)
        plan.solver = plan.solver.updated(
            solve_cpu_s=solve_cpu,
            warm_start="primal-dual" if duals else ("primal" if prior is not None else "none"),
            warm_build_time_s=nlp.warm_build_time_s if duals else None,
        )
        plan.iterate = PlanIterate(
            shape=nlp.shape,
            w=wopt,
            lam_g=np.asarray(sol["lam_g"]).ravel(),
            lam_x=np.asarray(sol["lam_x"]).ravel(),
        )
        return plan

    # -- results ------------------------------------------------------------ #
    def _make_plan(
        self,
        nlp: Nlp,
        w: np.ndarray,
        g: np.ndarray,
        p: np.ndarray,
        bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        status: PlanStatus,
        ret: str,
        stats: dict[str, Any],
        solve_time: float,
        wp: np.ndarray,
        dense_check: bool,
    ) -> Plan:
        """The plan of the solution ``w`` (``g`` its constraints, ``bounds = (lbx, ubx, lbg, ubg)``
        those it was solved with): cost terms, solver summary and, when failed, the diagnosis."""
        t, X, Uu = nlp.index.unpack(w)
        terms = np.asarray(nlp.terms(w, p)).ravel()
        cost = {n: float(v) for n, v in zip(COST_TERMS, terms, strict=True)}
        cost["total"] = float(np.sum(terms))
        solver = SolverSummary(
            name=nlp.shape.solver,
            iterations=int(stats.get("iter_count", -1)),
            solve_time_s=solve_time,
            build_time_s=nlp.build_time_s,
            return_status=ret,
            soft_max_height=nlp.shape.soft,
            variables=nlp.n_w,
            constraints=nlp.n_g,
        )
        plan = self.assessment.plan_from_trajectory(
            t, X, Uu, wp, nlp.shape.nodes, cost, nlp.shape.soft, status, solver, dense_check
        )
        if status == "failed":
            plan.diagnosis = nlp.index.diagnose(nlp.shape.solver, ret, w, g, bounds, X, t)
        return plan
