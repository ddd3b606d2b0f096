"""Time-elastic-band trajectory optimizer (paper Sec. 3, Eq. 4-18).

Given a :class:`~terrainflight.terrain.model.Terrain`, horizontal waypoints in the
local frame and an altitude window, :class:`TrajectoryPlanner` computes an
optimal, dynamically feasible trajectory of the planner model
(:func:`terrainflight.vehicles.dynamics.planner_model`, Eq. 4-7) that passes every
waypoint within a tolerance and follows the terrain.

Formulation
-----------
Nodes ``i = 0..M`` with ``M = sum(N_k)``; waypoint ``k`` sits at node
``b_k = N_1 + ... + N_k`` (Eq. 10). Every segment ``k`` has its own node step
``dt_k = Delta T_k / N_k`` as a decision variable (Eq. 13). The dynamics are
collocated with backward Euler (Eq. 9)::

    X_i - X_{i-1} - dt_k f(X_i, U_i) = 0

and every integral cost is the matching right-end rectangle rule, so each
cost term depends on one node only: terrain following (Eq. 11) and the
acceleration and yaw costs (Eq. 15) with the yaw target the heading of the
segment (unwrapped), and the time cost (Eq. 14) ``k_time sum_i dt_i``. The
height window (Eq. 12) holds at every node: ``z - h_c(x, y) >= h-`` above the
footprint clearance surface ``h_c`` and ``z - h_g(x, y) <= h+`` above the ground
below ``h_g`` (the DEM's B-spline under the vehicle); the terrain cost pulls to
``desired_m`` above the ground below, or just above h- where the footprint needs
more (:func:`follow_height`). Without a footprint ``h_c = h_g`` and the window is
the one row ``h- <= z - h_g <= h+``. Eq. 16 fixes the initial state (hover at the
first waypoint at that height) and bounds the final one (at rest); Eq. 17 limits the horizontal speed; Eq. 18
are the box bounds of :class:`~terrainflight.vehicles.params.PlannerLimits`. The
velocity integrator of Eq. 6 is tied to the velocity by ``v_int = v`` at every
node, so the acceleration input is the true acceleration. That tie is
substituted rather than imposed: ``v_int`` is not a variable (its entries of
the state read ``v``'s), and the integrator's rows of Eq. 9 become the path
constraint ``a_i = dv/dt(X_i, U_i)`` -- the same NLP with three variables and
three equality constraints fewer per node (a smaller system to factorize in
every iteration).

Stage structure
---------------
Backward Euler read from the last node to the first is an explicit recursion
``X_{i-1} = X_i - dt_k f(X_i, U_i)``, so the NLP is written as an optimal
control problem in *reversed* time: stage ``j`` holds node ``i = M - j``, its
state is ``(X_i, dt)``, its control ``U_i`` (plus the slack of a soft h+, and,
at the first node after a waypoint, the node step of the previous segment),
and the gap-closing constraint maps it onto stage ``j + 1``. For fatrop the
node steps are thus states that stay constant along a segment. IPOPT, which
needs no stage structure, gets one step variable per segment instead (Eq. 13
as written) and no equality chain between the node steps; the variables and
constraints are ordered stage by stage for both.

The terrain below all nodes enters as one call node per surface (:class:`TerrainEvaluator`;
the clearance surface and, with a footprint, the ground below) that evaluates its B-spline
at all nodes at once in NumPy,
with its exact gradient and Hessian; the rest of the NLP is pure SX. IPOPT gets
the derivatives of the NLP assembled by hand around that one evaluation;
fatrop, which differentiates the NLP itself, goes through the same cached
evaluation by the call node's own forward and reverse derivatives.

IPOPT's NLP is built from one SX function of one node (:meth:`TrajectoryPlanner._node_functions`:
its constraint rows, cost terms and, with the terrain chain rule, its Jacobian, gradient and
Lagrangian Hessian) mapped over all nodes; the variable and constraint layout and the global
sparsity patterns are index arrays assembled in NumPy, so the build does no symbolic work per
node and grows linearly with the mission (:meth:`TrajectoryPlanner._build_mapped`). Up to
:data:`EXPAND_MAX_NODES` nodes the mapped functions are expanded to SX. fatrop keeps the
per-node SX build (:meth:`TrajectoryPlanner._build_sx`), which is also the reference the tests
compare the mapped build with. Long missions are planned in windows
(:mod:`terrainflight.planning.windows`).

The NLP is built once per problem shape (nodes per segment, solver, soft or
hard h+) and re-solved with parameters (waypoints, yaw targets, desired
height, weights) and numeric bounds (window, initial state), optionally
warm-started from an earlier :class:`Plan`.
"""

from __future__ import annotations

import copy
import itertools
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from terrainflight.config import AltitudeConfig, PlannerConfig
from terrainflight.errors import InputError
from terrainflight.planning.clearance import (
    DENSE_TOLERANCE_M,
    DenseClearanceWarning,
    dense_clearance,
    dense_path,
)
from terrainflight.planning.linsolve import _mumps_ordering, _single_threaded_mumps_blas
from terrainflight.planning.plan import Plan, PlanStatus
from terrainflight.planning.terrain_eval import TerrainEvaluator
from terrainflight.terrain.model import Terrain
from terrainflight.vehicles.dynamics import PLANNER_INPUT, PLANNER_STATE, planner_model
from terrainflight.vehicles.params import GRAVITY, VehicleParams

S = PLANNER_STATE
U = PLANNER_INPUT
NX = S.size
NU = U.size
X_VARS = np.array([j for j in range(NX) if j not in range(*S.sl("v_int").indices(NX))])
"""Entries of :data:`PLANNER_STATE` that are NLP variables: all but ``v_int``, which equals ``v``."""
_X_SRC = np.arange(NX)
_X_SRC[S.sl("v_int")] = _X_SRC[S.sl("v")]
_X_POS = np.searchsorted(X_VARS, _X_SRC)
"""For each state entry, its position among the state variables (``v_int`` entries read ``v``'s)."""
NXV = X_VARS.size

COST_TERMS = ("terrain", "time", "accel", "yaw", "soft_max_height")
"""Names of the cost terms, in the order of the NLP's ``terms`` function."""

_IPOPT_OK = {"Solve_Succeeded": "optimal", "Solved_To_Acceptable_Level": "acceptable"}


class SoftMaxHeightWarning(UserWarning):
    """The maximum height h+ could not be held and was relaxed."""


FOLLOW_BLEND_M = 0.1
"""Width of the smooth maximum in the terrain-following target (:func:`follow_height`) [m]."""
FOLLOW_MARGIN_M = 0.1
"""Where the footprint binds, the terrain cost pulls this far above h- (at most ``desired_m - min_m``),
so that the tracking error (a few cm, docs/tracker.md) does not take the flight below h- [m]."""


def follow_height(ground: Any, clearance: Any, h_des: Any, h_min: float, sx: bool = False) -> Any:
    """The height Eq. 11 pulls the vehicle to [m]: ``desired_m`` above the ground below, or just
    above h- above the footprint clearance surface where the footprint needs more.

    ``max(ground + h_des, clearance + h_min + m)`` with ``m = min(FOLLOW_MARGIN_M, h_des - h_min)``,
    smoothed within :data:`FOLLOW_BLEND_M` of a tie (twice differentiable; at most
    ``FOLLOW_BLEND_M / 6`` above the maximum at a tie, exact beyond). Beside a wall or on a steep
    slope the desired height above the ground below lies below h- above the clearance surface;
    a cost measured from the ground alone would pull every node there into the h- bound (and the
    flight, with its tracking error, below it) and reward crossing such places in few, long
    steps, whose path cuts the footprint's rim between the nodes.

    Parameters
    ----------
    ground, clearance : array_like or casadi.SX
        Heights of the ground below and of the clearance surface [m].
    h_des : float or casadi.SX
        Desired height above the ground below [m].
    h_min : float
        h- above the clearance surface [m].
    sx : bool
        CasADi expressions (``ca.fabs``, ``ca.fmin``) instead of NumPy.
    """
    fabs = ca.fabs if sx else np.abs
    fmax = ca.fmax if sx else np.maximum
    fmin = ca.fmin if sx else np.minimum
    a, b = ground + h_des, clearance + h_min + fmin(FOLLOW_MARGIN_M, h_des - h_min)
    d = fabs(a - b)
    eps = FOLLOW_BLEND_M
    # max(a, b) as (a + b + |a - b|) / 2: derivative 1/2 each at an exact tie (ca.fmax takes one side)
    return 0.5 * (a + b + d) + fmax(eps - d, 0.0) ** 3 / (6.0 * eps**2)


# --------------------------------------------------------------------------- #
# Problem shape and the built NLP
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class _Shape:
    """Everything that changes the NLP's structure (one build per shape)."""

    nodes: tuple[int, ...]
    solver: str
    soft: bool


@dataclass
class _Nlp:
    """A built NLP with index maps into its variable and constraint vectors."""

    shape: _Shape
    solver: ca.Function
    n_w: int
    n_g: int
    ix: np.ndarray  # (M+1, NX) indices of X_i in w
    iu: np.ndarray  # (M+1, NU) indices of U_i (row 0 unused, -1)
    idt: np.ndarray  # (M+1,) index of the step of node i (-1 at node 0; IPOPT: shared per segment)
    idtn: dict[int, int]  # node -> index of the "next segment" step control
    isl: np.ndarray  # (M+1,) slack index (-1 when hard)
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    g_kind: np.ndarray  # (n_g,) constraint names
    g_node: np.ndarray  # (n_g,) node of each constraint row
    g_height: np.ndarray  # first height row of each node (height_window, or height_min with a footprint)
    g_initial: np.ndarray  # rows fixing X_0 (its entries X_VARS)
    build_time_s: float
    bounds_nodes: np.ndarray  # waypoint nodes b_0..b_K
    terms: ca.Function  # (w, p) -> costs by term
    n_p: int = 0
    callback: Any = None
    problem: dict[str, Any] = field(default_factory=dict, repr=False)
    heights: tuple = field(default=(), repr=False)  # (J, g in symbolic heights, heights, node xy, evaluators)
    options: dict[str, Any] = field(default_factory=dict, repr=False)
    warm_solver: ca.Function | None = None
    warm_build_time_s: float = 0.0

    @cached_property
    def reference(self) -> dict[str, Any]:
        """The same NLP with the heights from casadi's own spline (the reference for tests)."""
        if len(self.heights) == 1:  # the mapped build: its own SX reference
            return self.heights[0]()
        J_h, g_h, h_sym, pxy, evaluators = self.heights
        J, g = ca.substitute([J_h, g_h], h_sym, [ev(pxy[0, :], pxy[1, :]) for ev in evaluators])
        return {"x": self.problem["x"], "p": self.problem["p"], "f": J, "g": g}

    def warm(self) -> ca.Function:
        """The solver for warm starts (built on first use).

        IPOPT: a second solver of the same NLP with ``warm_start_init_point``
        and the previous multipliers, small ``mu_init`` and bound pushes.
        fatrop: the cold solver itself, started from the previous plan: a
        small ``mu_init`` and ``bound_push`` took more iterations and time
        (scenario 1, re-plans with waypoints moved by up to 0.2 m: 10
        iterations, 0.122 s median against 8 and 0.075 s).
        """
        if self.warm_solver is None and self.shape.solver == "fatrop":
            self.warm_solver = self.solver
        if self.warm_solver is None:
            t0 = time.perf_counter()
            # the progress callback (a casadi Callback) cannot be deep-copied: copy the rest
            opts = copy.deepcopy({k: v for k, v in self.options.items() if k != "iteration_callback"})
            opts["ipopt"].update(
                {
                    "warm_start_init_point": "yes",
                    "mu_init": 1e-5,
                    "mu_strategy": "monotone",
                    "warm_start_bound_push": 1e-8,
                    "warm_start_bound_frac": 1e-8,
                    "warm_start_slack_bound_push": 1e-8,
                    "warm_start_slack_bound_frac": 1e-8,
                    "warm_start_mult_bound_push": 1e-8,
                }
            )
            self.warm_solver = ca.nlpsol("planner_warm", self.shape.solver, self.problem, opts)
            self.warm_build_time_s = time.perf_counter() - t0
        return self.warm_solver


class _Progress(ca.Callback):
    """IPOPT iteration callback forwarding (iteration, objective, infeasibility)."""

    def __init__(self, name: str, n_w: int, n_g: int, n_p: int) -> None:
        ca.Callback.__init__(self)
        self._n = (n_w, n_g, n_p)
        self.target: Callable[[int, float, float], None] | None = None
        self.lbg: np.ndarray | None = None
        self.ubg: np.ndarray | None = None
        self.iteration = 0
        self.construct(name, {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        n_w, n_g, n_p = self._n
        name = ca.nlpsol_out(i)
        size = {"x": n_w, "lam_x": n_w, "g": n_g, "lam_g": n_g, "p": n_p, "lam_p": n_p, "f": 1}[name]
        return ca.Sparsity.dense(size, 1)

    def eval(self, arg: list[ca.DM]) -> list[ca.DM]:
        if self.target is not None:
            g = np.asarray(arg[ca.nlpsol_out().index("g")]).ravel()
            viol = 0.0
            if self.lbg is not None and self.ubg is not None and g.size:
                viol = float(np.max(np.maximum(np.maximum(self.lbg - g, g - self.ubg), 0.0)))
            self.target(self.iteration, float(arg[ca.nlpsol_out().index("f")]), viol)
        self.iteration += 1
        return [ca.DM(0)]


EXPAND_MAX_NODES = 2000
"""IPOPT: NLPs up to this many nodes have their mapped functions expanded to SX (a window of a
survey has about 1 200); larger ones keep the graph of mapped calls, whose expansion time and
memory grow with the nodes."""
STEP_CHUNK_NODES = 25
"""IPOPT: nodes per step variable in a segment longer than :data:`STEP_CHUNK_MIN_NODES`; the
step variables of one segment are tied by equalities (``segment_step`` rows). One step shared by
hundreds of nodes is a dense row of the KKT system, whose MUMPS analysis dominated the solve of a
long survey line (see docs/planner.md)."""
STEP_CHUNK_MIN_NODES = 200
"""IPOPT: segments up to this many nodes keep one step variable (the paper's scenarios: 80, 200)."""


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
        self._f = planner_model(vehicle)
        self._hc_sx = TerrainEvaluator(terrain.clearance)
        # the ground below the vehicle (h+ and the terrain cost); without a footprint the clearance
        # surface is the ground itself, and the NLP has one height row and one terrain evaluation
        self._n_surfaces = 1 if terrain.surface is terrain.clearance else 2
        self._hg_sx = self._hc_sx if self._n_surfaces == 1 else TerrainEvaluator(terrain.surface)
        self._cache: dict[_Shape, _Nlp] = {}
        self._fcache: dict[Any, Any] = {}
        self._dense_check = True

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
        if self._n_surfaces == 1:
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
    def _height_rows(
        self, z: ca.SX, hc: ca.SX, hg: ca.SX, s: ca.SX | float, h_des: ca.SX
    ) -> tuple[ca.SX, ca.SX]:
        """The height rows of one node and its terrain-following error (Eq. 11, 12).

        With a footprint (two surfaces): ``z - h_c >= h-`` above the clearance surface and
        ``z - h_g - s <= h+`` above the ground below (``s`` the soft-h+ slack, 0 when hard); the
        error is taken from :func:`follow_height`. Without one (``h_c = h_g``): the single row
        ``h- <= z - h - s <= h+`` and the error ``z - h - h_des``. Bounds and names:
        :meth:`_height_bounds`.

        Returns
        -------
        rows : casadi.SX, shape (1,) or (2,)
        error : casadi.SX
            Height minus the height Eq. 11 pulls to [m].
        """
        if self._n_surfaces == 1:
            return z - hc - s, z - hc - h_des
        err = z - follow_height(hg, hc, h_des, self.altitude.min_m, sx=True)
        return ca.vertcat(z - hc, z - hg - s), err

    def _height_bounds(self) -> tuple[list[float], list[float], list[str]]:
        """Lower and upper bounds and names of :meth:`_height_rows`' rows [m]."""
        h_lo, h_hi = self.altitude.min_m, (np.inf if self.altitude.max_m is None else self.altitude.max_m)
        if self._n_surfaces == 1:
            return [h_lo], [h_hi], ["height_window"]
        return [h_lo, -np.inf], [np.inf, h_hi], ["height_min", "height_max"]

    def _box_bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Box bounds of Eq. 18 and the final state of Eq. 16, as ``PLANNER_STATE``/``PLANNER_INPUT`` rows.

        Returns
        -------
        x_lo, x_hi, u_lo, u_hi, xf_lo, xf_hi : numpy.ndarray
            State and input bounds at every node, and the state bounds at the last node
            (at rest within ``final_speed_tol_mps`` and ``final_rate_tol_rps``); SI units.
        """
        lim = self.vehicle.planner_limits
        cfg = self.config
        big = np.inf
        x_lo = S.pack(
            p=-big,
            v=[-lim.vxy_max_mps, -lim.vxy_max_mps, -lim.vz_max_mps],
            eta=[-math.radians(lim.tilt_max_deg), -math.radians(lim.tilt_max_deg), -big],
            w=[-math.radians(lim.roll_rate_max_dps), -math.radians(lim.pitch_rate_max_dps),
               -math.radians(lim.yaw_rate_max_dps)],
            v_int=[-lim.vxy_max_mps, -lim.vxy_max_mps, -lim.vz_max_mps],
        )  # fmt: skip
        x_hi = -x_lo
        x_hi[S.sl("p")] = big
        x_hi[S.idx("yaw")] = big
        tilt = math.radians(lim.tilt_max_deg)
        u_lo = U.pack(thrust=lim.thrust_min_mps2, eta_cmd=[-tilt, -tilt, -big], a=-lim.accel_max_mps2)
        u_hi = U.pack(thrust=lim.thrust_max_mps2, eta_cmd=[tilt, tilt, big], a=lim.accel_max_mps2)
        xf_lo, xf_hi = x_lo.copy(), x_hi.copy()
        tol_v = cfg.final_speed_tol_mps
        for grp in ("v", "v_int"):
            xf_lo[S.sl(grp)], xf_hi[S.sl(grp)] = -tol_v, tol_v
        xf_lo[S.sl("w")], xf_hi[S.sl("w")] = -cfg.final_rate_tol_rps, cfg.final_rate_tol_rps
        return x_lo, x_hi, u_lo, u_hi, xf_lo, xf_hi

    def _build_sx(self, shape: _Shape) -> _Nlp:
        t_start = time.perf_counter()
        lim = self.vehicle.planner_limits
        cfg = self.config
        nodes = shape.nodes
        K = len(nodes)
        b = np.concatenate([[0], np.cumsum(nodes)]).astype(int)
        M = int(b[-1])
        seg_of = np.zeros(M + 1, int)  # segment of the step (i-1, i)
        for k in range(K):
            seg_of[b[k] + 1 : b[k + 1] + 1] = k
        is_wp = np.zeros(M + 1, bool)
        is_wp[b[1:]] = True
        first_after = {int(b[k]) + 1 for k in range(1, K)}  # nodes that start a segment > 0

        # parameters
        p_wp = ca.SX.sym("wp", 2, K)
        p_psi = ca.SX.sym("psi_des", K)
        p_hdes = ca.SX.sym("h_des")
        k_tf, k_time, k_a, k_psi, rho = (ca.SX.sym(n) for n in ("k_tf", "k_time", "k_a", "k_psi", "rho"))
        P = ca.vertcat(ca.vec(p_wp), p_psi, p_hdes, k_tf, k_time, k_a, k_psi, rho)

        # variables, node by node from the last (stage 0) to the first; the state
        # variables leave out v_int (= v), XF[i] is the full PLANNER_STATE of node i
        X = [ca.SX.sym(f"x_{i}", NXV) for i in range(M + 1)]
        XF = [x[_X_POS.tolist()] for x in X]
        Uv: list[ca.SX | None] = [None] + [ca.SX.sym(f"u_{i}", NU) for i in range(1, M + 1)]
        # node steps: fatrop carries them as stage states (constant along a segment,
        # free at a segment's first node); IPOPT has one variable per segment (Eq. 13)
        stagewise = shape.solver == "fatrop"
        if stagewise:
            DT: list[ca.SX | None] = [None] + [ca.SX.sym(f"dt_{i}") for i in range(1, M + 1)]
            DTN: dict[int, ca.SX] = {i: ca.SX.sym(f"dtn_{i}") for i in first_after}
        else:
            seg_dt = [ca.SX.sym(f"dt_seg_{k}") for k in range(K)]
            DT = [None] + [seg_dt[seg_of[i]] for i in range(1, M + 1)]
            DTN = {}
        SL: list[ca.SX | None] = [None] * (M + 1)
        if shape.soft:
            SL = [None] + [ca.SX.sym(f"s_{i}") for i in range(1, M + 1)]

        w_parts: list[ca.SX] = []
        lbx: list[np.ndarray] = []
        ubx: list[np.ndarray] = []
        ix = np.zeros((M + 1, NX), int)
        iu = -np.ones((M + 1, NU), int)
        idt = -np.ones(M + 1, int)
        isl = -np.ones(M + 1, int)
        idtn: dict[int, int] = {}
        off = 0

        big = np.inf
        x_lo, x_hi, u_lo, u_hi, xf_lo, xf_hi = self._box_bounds()

        def add(var: ca.SX, lo: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray:
            nonlocal off
            n = var.numel()
            w_parts.append(var)
            lbx.append(np.broadcast_to(np.asarray(lo, float), (n,)).copy())
            ubx.append(np.broadcast_to(np.asarray(hi, float), (n,)).copy())
            idx = np.arange(off, off + n)
            off += n
            return idx

        nx_st: list[int] = []
        nu_st: list[int] = []
        ng_st: list[int] = []
        dt_index: dict[int, int] = {}  # segment -> index of its step (IPOPT)
        for i in range(M, -1, -1):
            if i == M:
                ix[i] = add(X[i], xf_lo[X_VARS], xf_hi[X_VARS])[_X_POS]
            elif i == 0:
                ix[i] = add(X[i], -big, big)[_X_POS]
            else:
                ix[i] = add(X[i], x_lo[X_VARS], x_hi[X_VARS])[_X_POS]
            nx_i = NXV
            nu_i = 0
            if i >= 1:
                if stagewise:
                    idt[i] = add(DT[i], cfg.min_step_s, cfg.max_step_s)[0]
                    nx_i += 1
                else:
                    k = int(seg_of[i])
                    if k not in dt_index:
                        dt_index[k] = int(add(DT[i], cfg.min_step_s, cfg.max_step_s)[0])
                    idt[i] = dt_index[k]
                iu[i] = add(Uv[i], u_lo, u_hi)
                nu_i += NU
                if shape.soft:
                    isl[i] = add(SL[i], 0.0, big)[0]
                    nu_i += 1
                if i in DTN:
                    idtn[i] = int(add(DTN[i], cfg.min_step_s, cfg.max_step_s)[0])
                    nu_i += 1
            nx_st.append(nx_i)
            nu_st.append(nu_i)

        # constraints and cost, stage by stage
        hc, hg = self._hc_sx, self._hg_sx
        g_parts: list[ca.SX] = []
        lbg: list[float] = []
        ubg: list[float] = []
        kinds: list[str] = []
        gnode: list[int] = []
        height_rows: list[int] = []
        init_rows: list[int] = []
        J_terms = {"terrain": 0, "time": 0, "accel": 0, "yaw": 0, "soft_max_height": 0}
        row = 0
        h_lo_q, h_hi_q, h_names = self._height_bounds()
        vxy2 = lim.vxy_max_mps**2
        sig2 = cfg.waypoint_tolerance_m**2

        def con(
            expr: ca.SX, lo: float | np.ndarray, hi: float | np.ndarray, kind: str | list[str], node: int
        ) -> int:
            nonlocal row
            n = expr.numel()
            g_parts.append(expr)
            lbg.extend(np.broadcast_to(np.asarray(lo, float), (n,)).tolist())
            ubg.extend(np.broadcast_to(np.asarray(hi, float), (n,)).tolist())
            kinds.extend(kind if isinstance(kind, list) else [kind] * n)
            gnode.extend([node] * n)
            start = row
            row += n
            return start

        # the terrain below nodes 1..M: symbols first (pure SX), replaced by one
        # mapped call node at the end
        pxy = ca.horzcat(*[ca.vertcat(X[i][S.idx("x")], X[i][S.idx("y")]) for i in range(1, M + 1)])
        h_all = ca.SX.sym("h_clearance", 1, M)
        hg_all = ca.SX.sym("h_ground", 1, M) if self._n_surfaces == 2 else h_all
        for i in range(M, -1, -1):
            ng_i = 0
            if i >= 1:
                xi, ui, dti = XF[i], Uv[i], DT[i]
                # gap-closing constraint to node i-1 (explicit in reversed time)
                fi = self._f(xi, ui)
                gap = X[i - 1] - (X[i] - dti * fi[X_VARS.tolist()])
                con(gap, 0.0, 0.0, [f"dynamics[{S.labels[j]}]" for j in X_VARS], i)
                if stagewise and i - 1 >= 1:
                    nxt = DTN[i] if i in DTN else dti
                    con(DT[i - 1] - nxt, 0.0, 0.0, "segment_step", i)
                # path constraints of node i: with v_int = v, the integrator's input is
                # the model's acceleration (Eq. 6)
                v = xi[S.sl("v")]
                con(
                    ui[U.sl("a")] - fi[S.sl("v")],
                    0.0,
                    0.0,
                    [f"a=dv/dt[{lab}]" for lab in U.labels[U.sl("a")]],
                    i,
                )
                ng_i += 3
                rows_i, err_i = self._height_rows(
                    xi[S.idx("z")], h_all[i - 1], hg_all[i - 1], SL[i] if shape.soft else 0, p_hdes
                )
                height_rows.append(con(rows_i, h_lo_q, h_hi_q, h_names, i))
                ng_i += len(h_names)
                con(v[0] ** 2 + v[1] ** 2, -np.inf, vxy2, "speed_xy", i)
                ng_i += 1
                if is_wp[i]:
                    k = int(np.searchsorted(b, i))
                    d = xi[S.sl("p")][:2] - p_wp[:, k - 1]
                    con(ca.dot(d, d), -np.inf, sig2, f"waypoint[{k}]", i)
                    ng_i += 1
                # cost of node i
                k = seg_of[i]
                a = ui[U.sl("a")]
                J_terms["terrain"] += dti * k_tf * err_i**2
                J_terms["time"] += dti * k_time
                J_terms["accel"] += dti * k_a * ca.dot(a, a)
                J_terms["yaw"] += dti * k_psi * (xi[S.idx("yaw")] - p_psi[k]) ** 2
                if shape.soft:
                    J_terms["soft_max_height"] += dti * rho * SL[i]
            else:
                init_rows.append(con(X[0], 0.0, 0.0, [f"initial_state[{S.labels[j]}]" for j in X_VARS], 0))
                ng_i += NXV
            ng_st.append(ng_i)

        w = ca.vertcat(*w_parts)
        g_h = ca.vertcat(*g_parts)
        J_h = sum(J_terms.values())
        # the solver differentiates the NLP itself (fatrop; IPOPT here, whose production build is
        # the mapped one): through the NumPy heights whose derivatives are the cached gradient
        # and Hessian
        h_sym, h_solve = [h_all], [hc.differentiable(pxy[0, :], pxy[1, :])]
        if self._n_surfaces == 2:
            h_sym.append(hg_all)
            h_solve.append(hg.differentiable(pxy[0, :], pxy[1, :]))
        J, g, terms_h = ca.substitute([J_h, g_h, ca.vertcat(*J_terms.values())], h_sym, h_solve)
        nlp = {"x": w, "p": P, "f": J, "g": g}
        opts: dict[str, Any] = {}
        callback = None
        if shape.solver == "ipopt":
            opts = self._ipopt_options(shape, int(w.numel()), np.asarray(lbg), np.asarray(ubg))
            if self.progress is not None:
                callback = _Progress("planner_progress", int(w.numel()), int(g.numel()), int(P.numel()))
                opts["iteration_callback"] = callback
            solver = ca.nlpsol("planner", "ipopt", nlp, opts)
            _single_threaded_mumps_blas()  # the plugin has loaded MUMPS' OpenBLAS now
        elif shape.solver == "fatrop":
            opts = self._fatrop_options(shape, M, nx_st, nu_st, ng_st)
            solver = ca.nlpsol("planner", "fatrop", nlp, opts)
        else:  # pragma: no cover - validated by config
            raise InputError(f"planner.solver: unknown solver {shape.solver!r}")

        terms = ca.Function("planner_cost_terms", [w, P], [terms_h], ["w", "p"], ["terms"])
        return _Nlp(
            shape=shape,
            solver=solver,
            n_w=int(w.numel()),
            n_g=int(g.numel()),
            ix=ix,
            iu=iu,
            idt=idt,
            idtn=idtn,
            isl=isl,
            lbx=np.concatenate(lbx),
            ubx=np.concatenate(ubx),
            lbg=np.asarray(lbg),
            ubg=np.asarray(ubg),
            g_kind=np.asarray(kinds),
            g_node=np.asarray(gnode),
            g_height=np.asarray(height_rows, int),
            g_initial=np.arange(init_rows[0], init_rows[0] + NXV),
            build_time_s=time.perf_counter() - t_start,
            bounds_nodes=b,
            terms=terms,
            n_p=int(P.numel()),
            callback=callback,
            problem=nlp,
            options=opts,
            heights=(J_h, g_h, h_sym, pxy, [hc, hg][: self._n_surfaces]),
        )

    def _node_functions(self, soft: bool) -> dict[str, Any]:
        """The per-node SX functions (built once per planner and soft flag, a few ms).

        Inputs of node ``i`` (stage ``M - i``): ``z = (X_i, U_i, dt_i[, s_i])``, ``xp = X_{i-1}``,
        ``hd`` the terrain rows ``h, h_x, h_y, h_xx, h_xy, h_yy`` below it (those of the clearance
        surface, then, with a footprint, those of the ground below: :attr:`TERRAIN_ROWS` in all),
        ``pn = (w_x, w_y, psi)`` of its segment and ``pg = (h_des, k_tf, k_time, k_a, k_psi, rho)``.
        Rows of ``g``: dynamics (NXV), a = dv/dt (3), the height rows (:meth:`_height_rows`),
        speed, waypoint (kept at waypoint nodes only). The derivative functions carry the terrain
        chain rule, all local.
        """
        key = ("node", soft)
        if key in self._fcache:
            return self._fcache[key]
        ns = self._n_surfaces
        nz = NXV + NU + 1 + (1 if soft else 0)
        z = ca.SX.sym("z", nz)
        xp = ca.SX.sym("xp", NXV)
        hd = ca.SX.sym("hd", 6 * ns)  # rows 0-5 the clearance surface, rows 6-11 the ground below
        pn = ca.SX.sym("pn", 3)
        pg = ca.SX.sym("pg", 6)
        x, u, dt = z[:NXV], z[NXV : NXV + NU], z[NXV + NU]
        s = z[NXV + NU + 1] if soft else 0
        hdes, k_tf, k_time, k_a, k_psi, rho = (pg[j] for j in range(6))
        xf = x[_X_POS.tolist()]
        heights = ca.vertcat(*[hd[6 * j] for j in range(ns)])  # (clearance[, ground below])
        fi = self._f(xf, u)
        gap = xp - (x - dt * fi[X_VARS.tolist()])
        v = xf[S.sl("v")]
        rows, err = self._height_rows(xf[S.idx("z")], heights[0], heights[ns - 1], s, hdes)
        d = xf[S.sl("p")][:2] - pn[:2]
        a = u[U.sl("a")]
        g = ca.vertcat(gap, a - fi[S.sl("v")], rows, v[0] ** 2 + v[1] ** 2, ca.dot(d, d))
        terms = ca.vertcat(
            dt * k_tf * err**2,
            dt * k_time,
            dt * k_a * ca.dot(a, a),
            dt * k_psi * (xf[S.idx("yaw")] - pn[2]) ** 2,
            dt * rho * s if soft else ca.SX(0),
        )
        J = ca.sum1(terms)
        f_node = ca.Function(
            "tf_node", [z, xp, hd, pn, pg], [g, terms], ["z", "xp", "hd", "pn", "pg"], ["g", "terms"]
        )
        out: dict[str, Any] = {"nz": nz, "f": f_node, "ng": int(g.numel())}
        # one function per output as well: a map call evaluates all of its outputs, and IPOPT asks
        # for the cost, the constraints and each derivative separately
        out["g"] = ca.Function("tf_node_g", [z, xp, hd, pn, pg], [g])
        out["t"] = ca.Function("tf_node_terms", [z, xp, hd, pn, pg], [terms])
        if self.config.solver == "ipopt":
            # chain rule of the heights h_j(x, y): Jh = dh/dz (ns, nz), T = sum_j L_h,j d2H_j
            jx, jy = int(_X_POS[S.idx("x")]), int(_X_POS[S.idx("y")])
            Jhz = ca.SX(ns, nz)
            for j in range(ns):
                Jhz[j, jx], Jhz[j, jy] = hd[6 * j + 1], hd[6 * j + 2]
            y = ca.vertcat(xp, z)
            Jhy = ca.horzcat(ca.SX(ns, NXV), Jhz)
            hs = ca.SX.sym("h", ns)  # the heights as variables to differentiate by, then hd[0], hd[6]
            g_h, J_h = ca.substitute([g, J], [heights], [hs])
            jac = ca.jacobian(g_h, y) + ca.jacobian(g_h, hs) @ Jhy
            grad = ca.gradient(J_h, z) + Jhz.T @ ca.gradient(J_h, hs)
            lam = ca.SX.sym("lam", g.numel())
            lam_f = ca.SX.sym("lam_f")
            lag = lam_f * J_h + ca.dot(lam, g_h)
            L_zz, L_z = ca.hessian(lag, z)
            L_h = ca.gradient(lag, hs)
            L_hh = ca.jacobian(L_h, hs)
            L_zh = ca.jacobian(L_z, hs)
            T = ca.SX(nz, nz)
            txx = sum(L_h[j] * hd[6 * j + 3] for j in range(ns))
            txy = sum(L_h[j] * hd[6 * j + 4] for j in range(ns))
            tyy = sum(L_h[j] * hd[6 * j + 5] for j in range(ns))
            T[jx, jx], T[jx, jy], T[jy, jx], T[jy, jy] = txx, txy, txy, tyy
            cross = L_zh @ Jhz
            H = L_zz + Jhz.T @ (L_hh @ Jhz) + cross + cross.T + T
            jac, grad, H = ca.substitute([jac, grad, H], [hs], [heights])
            out["jac"] = ca.Function("tf_node_jac", [z, xp, hd, pn, pg], [jac.nz[:]])
            out["grad"] = ca.Function("tf_node_grad", [z, xp, hd, pn, pg], [grad.nz[:]])
            out["hess"] = ca.Function("tf_node_hess", [z, hd, pn, pg, lam, lam_f], [H.nz[:]])
            out["jac_sp"] = [np.asarray(t) for t in jac.sparsity().get_triplet()]  # (rows, cols in y)
            out["grad_sp"] = np.asarray(grad.sparsity().get_triplet()[0])  # rows in z
            out["hess_sp"] = [np.asarray(t) for t in H.sparsity().get_triplet()]  # (rows, cols in z)
        self._fcache[key] = out
        return out

    def _build_mapped(self, shape: _Shape) -> _Nlp:
        """The NLP from one node function mapped over all nodes (no per-node symbolic work).

        Same variables, constraints, bounds and order as :meth:`_build_sx`. IPOPT: the NLP
        and its derivatives are MX graphs of a handful of nodes -- the terrain call, the
        mapped node functions and a constant scatter of their nonzeros into the global
        sparsity patterns (assembled in NumPy); fatrop: the mapped function called on SX
        symbols (expanded in C++), which fatrop differentiates itself.
        """
        t_start = time.perf_counter()
        lim = self.vehicle.planner_limits
        cfg = self.config
        nodes = shape.nodes
        K = len(nodes)
        b = np.concatenate([[0], np.cumsum(nodes)]).astype(int)
        M = int(b[-1])
        seg_of = np.zeros(M + 1, int)
        for k in range(K):
            seg_of[b[k] + 1 : b[k + 1] + 1] = k
        is_wp = np.zeros(M + 1, bool)
        is_wp[b[1:]] = True
        first_after = {int(b[k]) + 1 for k in range(1, K)}
        stagewise = shape.solver == "fatrop"
        soft = shape.soft
        nf = self._node_functions(soft)
        NG = nf["ng"]

        # ---- variable layout (the order of _build_sx), numbers only
        big = np.inf
        x_lo, x_hi, u_lo, u_hi, xf_lo, xf_hi = self._box_bounds()

        xoff = np.zeros(M + 1, int)
        iu = -np.ones((M + 1, NU), int)
        idt = -np.ones(M + 1, int)
        isl = -np.ones(M + 1, int)
        idtn: dict[int, int] = {}
        lbx_parts: list[np.ndarray] = []
        ubx_parts: list[np.ndarray] = []
        nx_st: list[int] = []
        nu_st: list[int] = []
        dt_index: dict[tuple[int, int], int] = {}
        # IPOPT: one step variable per segment, or per run of ``chunk`` nodes of a long segment
        # tied by "segment_step" equalities (a step shared by hundreds of nodes is a dense KKT
        # column; MUMPS' analysis of such columns grew 8x, see the notes)
        chunk = [STEP_CHUNK_NODES if not stagewise and n > STEP_CHUNK_MIN_NODES else n for n in nodes]
        off = 0

        def add(n: int, lo: np.ndarray, hi: np.ndarray) -> int:  # lo, hi: arrays of n
            nonlocal off
            lbx_parts.append(lo)
            ubx_parts.append(hi)
            off += n
            return off - n

        dt_lo, dt_hi = np.array([cfg.min_step_s]), np.array([cfg.max_step_s])
        s_lo, s_hi = np.zeros(1), np.full(1, big)
        x0_lo, x0_hi = np.full(NXV, -big), np.full(NXV, big)

        xv_lo, xv_hi = x_lo[X_VARS], x_hi[X_VARS]
        for i in range(M, -1, -1):
            if i == M:
                xoff[i] = add(NXV, xf_lo[X_VARS], xf_hi[X_VARS])
            elif i == 0:
                xoff[i] = add(NXV, x0_lo, x0_hi)
            else:
                xoff[i] = add(NXV, xv_lo, xv_hi)
            nx_i, nu_i = NXV, 0
            if i >= 1:
                if stagewise:
                    idt[i] = add(1, dt_lo, dt_hi)
                    nx_i += 1
                else:
                    k = int(seg_of[i])
                    ck = (k, (int(b[k + 1]) - i) // chunk[k])
                    if ck not in dt_index:
                        dt_index[ck] = add(1, dt_lo, dt_hi)
                    idt[i] = dt_index[ck]
                iu[i] = add(NU, u_lo, u_hi) + np.arange(NU)
                nu_i += NU
                if soft:
                    isl[i] = add(1, s_lo, s_hi)
                    nu_i += 1
                if stagewise and i in first_after:
                    idtn[i] = add(1, dt_lo, dt_hi)
                    nu_i += 1
            nx_st.append(nx_i)
            nu_st.append(nu_i)
        n_w = off
        xvar = xoff[:, None] + np.arange(NXV)[None, :]  # (M+1, NXV) indices of X_i's variables
        ix = xvar[:, _X_POS]

        # ---- constraint layout: node rows (NODE_ROWS, waypoint row at waypoint nodes only),
        # fatrop's segment_step rows after the dynamics, the initial state last
        h_lo_q, h_hi_q, h_names = self._height_bounds()
        vxy2 = lim.vxy_max_mps**2
        sig2 = cfg.waypoint_tolerance_m**2
        node_i = np.arange(M, 0, -1)  # column j of the mapped functions holds node M - j
        if stagewise:
            has_ss = node_i - 1 >= 1
        else:  # a new step variable inside a segment
            has_ss = (
                (node_i - 1 >= 1)
                & (idt[node_i] != idt[np.maximum(node_i - 1, 0)])
                & (seg_of[node_i] == seg_of[np.maximum(node_i - 1, 0)])
            )
        n_rows = NG - 1 + is_wp[node_i].astype(int) + has_ss.astype(int)
        rstart = np.concatenate([[0], np.cumsum(n_rows)])[:-1]
        n_g = int(n_rows.sum()) + NXV
        init_row = n_g - NXV
        q = np.arange(NG)
        # global row of local row q at column j (-1 where dropped)
        grow = rstart[:, None] + q[None, :] + np.where(q[None, :] >= NXV, has_ss[:, None].astype(int), 0)
        grow[~is_wp[node_i], NG - 1] = -1
        lo_q = np.array([0.0] * NXV + [0.0] * 3 + h_lo_q + [-np.inf, -np.inf])
        hi_q = np.array([0.0] * NXV + [0.0] * 3 + h_hi_q + [vxy2, sig2])
        lbg = np.zeros(n_g)
        ubg = np.zeros(n_g)
        kinds = np.empty(n_g, dtype=object)
        gnode = np.zeros(n_g, int)
        keep = grow >= 0
        lbg[grow[keep]] = np.broadcast_to(lo_q, grow.shape)[keep]
        ubg[grow[keep]] = np.broadcast_to(hi_q, grow.shape)[keep]
        gnode[grow[keep]] = np.broadcast_to(node_i[:, None], grow.shape)[keep]
        names_q = (
            [f"dynamics[{S.labels[j]}]" for j in X_VARS]
            + [f"a=dv/dt[{lab}]" for lab in U.labels[U.sl("a")]]
            + h_names
            + ["speed_xy", ""]
        )
        kinds[grow[keep]] = np.broadcast_to(np.array(names_q, dtype=object), grow.shape)[keep]
        wp_cols = np.flatnonzero(is_wp[node_i])
        kinds[grow[wp_cols, NG - 1]] = [f"waypoint[{int(np.searchsorted(b, node_i[j]))}]" for j in wp_cols]
        ss_cols = np.flatnonzero(has_ss)
        ss_rows = rstart[ss_cols] + NXV
        kinds[ss_rows] = "segment_step"
        gnode[ss_rows] = node_i[ss_cols]
        kinds[init_row:] = [f"initial_state[{S.labels[j]}]" for j in X_VARS]
        gnode[init_row:] = 0
        height_rows = grow[:, NXV + 3]

        # ---- gathers of the node inputs from w and p (column j = node M - j)
        zidx = np.column_stack([xvar[node_i], iu[node_i], idt[node_i]] + ([isl[node_i]] if soft else []))
        xpidx = xvar[node_i - 1]
        pxy_idx = np.column_stack([ix[node_i, S.idx("x")], ix[node_i, S.idx("y")]])
        k_seg = seg_of[node_i]
        k_wp = np.where(is_wp[node_i], np.searchsorted(b, node_i) - 1, k_seg)
        pn_idx = np.column_stack([2 * k_wp, 2 * k_wp + 1, 2 * K + k_seg])
        n_p = 3 * K + 6
        pg_idx = np.arange(3 * K, 3 * K + 6)

        def gather(v: Any, idx: np.ndarray) -> Any:  # (M, n) indices -> (n, M)
            return ca.reshape(v[idx.ravel().tolist()], idx.shape[1], idx.shape[0])

        fmap = nf["f"].map(M)
        sym = ca.SX if stagewise else ca.MX
        w = sym.sym("w", n_w)
        P = sym.sym("p", n_p)
        Z, XP = gather(w, zidx), gather(w, xpidx)
        PN, PG = gather(P, pn_idx), P[pg_idx.tolist()]
        pxy = gather(w, pxy_idx)
        evaluators = [self._hc_sx, self._hg_sx][: self._n_surfaces]  # terrain rows 0-5, 6-11

        # row r of g: entry perm[r] of vertcat(vec(G), [segment steps], X_0)
        perm = np.empty(n_g, int)
        perm[grow[keep]] = np.flatnonzero(keep.ravel())
        nxt = M * NG
        i_ss = node_i[ss_cols]
        nxt_dt = np.array([idtn[i] if i in idtn else idt[i] for i in i_ss], int)
        if ss_cols.size:
            perm[ss_rows] = nxt + np.arange(ss_cols.size)
            nxt += ss_cols.size
        perm[init_row:] = nxt + np.arange(NXV)

        def stack(G: Any, wv: Any) -> Any:
            """The constraint vector g in its row order, from the node rows ``G`` and the variables ``wv``."""
            src = [ca.vec(G), wv[xvar[0].tolist()]]
            if ss_cols.size:
                src.insert(1, wv[idt[i_ss - 1].tolist()] - wv[nxt_dt.tolist()])
            return ca.vertcat(*src)[perm.tolist()]

        def assemble(hd: Any) -> tuple[Any, Any, Any]:
            if stagewise:
                G, Tm = fmap(Z, XP, hd, PN, PG)
            else:
                G, Tm = nf["g"].map(M)(Z, XP, hd, PN, PG), nf["t"].map(M)(Z, XP, hd, PN, PG)
            terms = ca.sum2(Tm)
            return ca.sum1(terms), stack(G, w), terms

        def reference() -> dict[str, Any]:
            """The same NLP in SX with the heights from casadi's spline (for the tests)."""
            ws, Ps = ca.SX.sym("w", n_w), ca.SX.sym("p", n_p)
            Zs, XPs = gather(ws, zidx), gather(ws, xpidx)
            PNs, PGs = gather(Ps, pn_idx), Ps[pg_idx.tolist()]
            pxys = gather(ws, pxy_idx)
            hd = ca.vertcat(*[ca.vertcat(ev(pxys[0, :], pxys[1, :]), ca.SX(5, M)) for ev in evaluators])
            G, Tm = fmap(Zs, XPs, hd, PNs, PGs)
            return {"x": ws, "p": Ps, "f": ca.sum1(ca.sum2(Tm)), "g": stack(G, ws)}

        opts: dict[str, Any] = {}
        callback = None
        if stagewise:
            hd = ca.vertcat(
                *[ca.vertcat(ev.differentiable(pxy[0, :], pxy[1, :]), ca.SX(5, M)) for ev in evaluators]
            )
            J, g, terms_e = assemble(hd)
            nlp = {"x": w, "p": P, "f": J, "g": g}
            # path rows (not the gaps)
            opts = self._fatrop_options(
                shape, M, nx_st, nu_st, [int(n) for n in n_rows - NXV - has_ss] + [NXV]
            )
            solver = ca.nlpsol("planner", "fatrop", nlp, opts)
        else:
            # everything but the terrain is one function of (w, p, terrain rows): expanded to SX
            # (straight-line code, evaluated as fast as the per-node SX build) up to
            # EXPAND_MAX_NODES nodes, a graph of mapped calls above (expansion grows with the nodes)
            hd_s = ca.MX.sym("hd", 6 * len(evaluators), M)
            J_s, g_s, terms_s = assemble(hd_s)
            expand = M <= EXPAND_MAX_NODES

            def fn(name: str, ins: list[Any], outs: list[Any]) -> ca.Function:
                f = ca.Function(name, ins, outs)
                return f.expand() if expand else f

            # (6, M) per surface: one cached NumPy evaluation each
            hd = ca.vertcat(*[ev.derivatives(pxy[0, :], pxy[1, :], 2) for ev in evaluators])
            J = fn("tf_f", [w, P, hd_s], [J_s])(w, P, hd)
            g = fn("tf_g", [w, P, hd_s], [g_s])(w, P, hd)
            terms_e = fn("tf_terms", [w, P, hd_s], [terms_s])(w, P, hd)
            nlp = {"x": w, "p": P, "f": J, "g": g}
            opts = self._ipopt_options(shape, n_w, lbg, ubg)
            const = (  # constant Jacobian entries: the initial state's identity, the step ties
                np.concatenate([init_row + np.arange(NXV), ss_rows, ss_rows]),
                np.concatenate([xvar[0], idt[i_ss - 1], idt[i_ss]]),
                np.concatenate([np.ones(NXV), np.ones(ss_rows.size), -np.ones(ss_rows.size)]),
            )
            H_s, jac_s, grad_s, lam_f, lam_g = self._mapped_derivatives(
                nf, M, w, P, Z, XP, hd_s, PN, PG, zidx, xpidx, grow, keep, const, n_w, n_g
            )
            H = fn("tf_hess", [w, P, hd_s, lam_f, lam_g], [H_s])(w, P, hd, lam_f, lam_g)
            jac = fn("tf_jac", [w, P, hd_s], [jac_s])(w, P, hd)
            grad = fn("tf_grad", [w, P, hd_s], [grad_s])(w, P, hd)
            opts["hess_lag"] = ca.Function(
                "nlp_hess_l", [w, P, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]
            )
            opts["jac_g"] = ca.Function("nlp_jac_g", [w, P], [g, jac], ["x", "p"], ["g", "jac_g_x"])
            opts["grad_f"] = ca.Function("nlp_grad_f", [w, P], [J, grad], ["x", "p"], ["f", "grad_f_x"])
            if self.progress is not None:
                callback = _Progress("planner_progress", n_w, n_g, n_p)
                opts["iteration_callback"] = callback
            solver = ca.nlpsol("planner", "ipopt", nlp, opts)
            # after nlpsol: the plugin loads MUMPS' OpenBLAS (called before it, in a fresh process,
            # this found no library and cached that, and MUMPS ran on two threads: the 42-waypoint
            # survey took 16.2 s wall and 27.7 s CPU on an idle machine, against 12.1 s on one)
            _single_threaded_mumps_blas()

        terms = ca.Function("planner_cost_terms", [w, P], [terms_e], ["w", "p"], ["terms"])
        return _Nlp(
            shape=shape,
            solver=solver,
            n_w=n_w,
            n_g=n_g,
            ix=ix,
            iu=iu,
            idt=idt,
            idtn=idtn,
            isl=isl,
            lbx=np.concatenate(lbx_parts),
            ubx=np.concatenate(ubx_parts),
            lbg=lbg,
            ubg=ubg,
            g_kind=kinds.astype(str),
            g_node=gnode,
            g_height=height_rows.astype(int),
            g_initial=np.arange(init_row, init_row + NXV),
            build_time_s=time.perf_counter() - t_start,
            bounds_nodes=b,
            terms=terms,
            n_p=n_p,
            callback=callback,
            problem=nlp,
            options=opts,
            heights=(reference,),
        )

    @staticmethod
    def _mapped_derivatives(
        nf: dict[str, Any],
        M: int,
        w: ca.MX,
        P: ca.MX,
        Z: ca.MX,
        XP: ca.MX,
        HD: ca.MX,
        PN: ca.MX,
        PG: ca.MX,
        zidx: np.ndarray,
        xpidx: np.ndarray,
        grow: np.ndarray,
        keep: np.ndarray,
        const: tuple[np.ndarray, np.ndarray, np.ndarray],
        n_w: int,
        n_g: int,
    ) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX, ca.MX]:
        """IPOPT's Hessian of the Lagrangian, constraint Jacobian and cost gradient (expressions in
        ``w``, ``P``, the terrain rows ``HD`` and the returned multiplier symbols ``lam_f``, ``lam_g``):
        the mapped node derivatives scattered into the global patterns.

        The node derivatives already hold the terrain chain rule (see :meth:`_node_functions`);
        the scatter is a constant 0/1 matrix (it sums the per-segment step's entries of all its
        nodes) built in NumPy, so nothing here grows faster than the number of nodes.
        """
        yidx = np.hstack([xpidx, zidx])  # (M, NXV + nz) global columns of the node's y = (xp, z)
        # Jacobian: node entries (rows, cols in y), the initial rows' identity last
        jr, jc = nf["jac_sp"]
        rows = grow[:, jr]
        cols = yidx[:, jc]
        jkeep = rows >= 0
        r_all = np.concatenate([rows[jkeep], const[0]])
        c_all = np.concatenate([cols[jkeep], const[1]])
        key = c_all.astype(np.int64) * n_g + r_all
        order = np.argsort(key, kind="stable")
        assert np.all(np.diff(key[order]) != 0)  # no two entries at one place
        sp_j = ca.Sparsity.triplet(n_g, n_w, r_all[order].tolist(), c_all[order].tolist())
        Jnz, Gnz = nf["jac"].map(M)(Z, XP, HD, PN, PG), nf["grad"].map(M)(Z, XP, HD, PN, PG)
        src = ca.vertcat(ca.vec(Jnz)[np.flatnonzero(jkeep.ravel()).tolist()], ca.DM(const[2]))
        jac = ca.MX(sp_j, src[order.tolist()])

        def scatter(n_rows: int, r: np.ndarray) -> ca.DM:  # (n_rows, r.size) 0/1, sums duplicates
            return ca.DM(ca.Sparsity.triplet(n_rows, r.size, r.tolist(), list(range(r.size))), 1.0)

        gcols = zidx[:, nf["grad_sp"]].ravel()
        grad = ca.densify(ca.mtimes(scatter(n_w, gcols), ca.vec(Gnz)))
        # Hessian: the node's full symmetric block, upper triangle in the global order
        hr, hcl = nf["hess_sp"]
        R, C = zidx[:, hr], zidx[:, hcl]
        hkeep = (R <= C).ravel()
        R, C = R.ravel()[hkeep], C.ravel()[hkeep]
        hkey = C.astype(np.int64) * n_w + R
        srt = np.argsort(hkey, kind="stable")
        first = np.concatenate([[True], np.diff(hkey[srt]) != 0])
        ukey = hkey[srt][first]
        inv = np.empty(hkey.size, np.int64)
        inv[srt] = np.cumsum(first) - 1
        sp_h = ca.Sparsity.triplet(n_w, n_w, (ukey % n_w).tolist(), (ukey // n_w).tolist())
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", n_g)
        lidx = np.where(grow >= 0, grow, n_g)  # a dropped row reads a zero multiplier
        LAM = ca.reshape(ca.vertcat(lam_g, 0)[lidx.ravel().tolist()], grow.shape[1], M)
        Hnz = nf["hess"].map(M)(Z, HD, PN, PG, LAM, lam_f)
        hvals = ca.mtimes(scatter(ukey.size, inv), ca.vec(Hnz)[np.flatnonzero(hkeep).tolist()])
        H = ca.MX(sp_h, hvals)
        return H, jac, grad, lam_f, lam_g

    def _max_iter(self, shape: _Shape) -> int:
        """Iteration limit of a solve: ``max_iter``, twice that for the soft-h+ retry.

        With soft h+ the window is empty somewhere (a crest, a wall beside the footprint) and
        the slack and its penalty make a harder problem: across a 30 m ridge of Mount St. Helens
        it needed 749 iterations where the hard problems of the same terrain need 100-200.
        """
        return self.config.max_iter * (2 if shape.soft else 1)

    def _ipopt_options(self, shape: _Shape, n_w: int, lbg: np.ndarray, ubg: np.ndarray) -> dict[str, Any]:
        """IPOPT's options for both builds (``n_w`` variables, row bounds for the MUMPS ordering)."""
        cfg = self.config
        return {
            "ipopt": {
                "print_level": 0,
                "max_iter": self._max_iter(shape),
                "tol": cfg.tol,
                "acceptable_tol": max(cfg.tol * 100, 1e-4),
                "acceptable_iter": 10,
                # Fiacco-McCormick from mu = 1e-3: one factorization per iteration (the adaptive
                # oracle's extra solves cost more than they save here); measured on the paper's
                # scenarios: wall, low k_TF 42 -> 31 iterations at half the time, the others alike
                "mu_strategy": "monotone",
                "mu_init": 1e-3,
                "linear_solver": "mumps",
                "min_refinement_steps": 0,  # measured: -10..15 % solve time, same iterations
                # no MUMPS row/column scaling before each factorization: 4 % fewer instructions
                # per solve on scenario 1, 1.5 % on the walls (callgrind), same iterations and
                # optima (IPOPT's own gradient-based NLP scaling stays on)
                "mumps_scaling": 0,
                "mumps_permuting_scaling": 0,
                "mumps_pivot_order": _mumps_ordering(n_w, lbg, ubg),
                "sb": "yes",
            },
            "print_time": False,
            # no parameter sensitivities, no nlp_grad: nothing may differentiate the heights
            "calc_lam_p": False,
            "no_nlp_grad": True,
        }

    def _fatrop_options(
        self, shape: _Shape, M: int, nx: list[int], nu: list[int], ng: list[int]
    ) -> dict[str, Any]:
        """fatrop's options for both builds: the stage structure (``M`` intervals, states,
        inputs and path rows per stage) given by hand, as the NLP is laid out stage by stage."""
        return {
            "structure_detection": "manual",
            "N": M,
            "nx": nx,
            "nu": nu,
            "ng": ng,
            "print_time": False,
            "fatrop": {
                "print_level": 0,
                "max_iter": self._max_iter(shape),
                "tol": self.config.tol,
                "mu_init": 1e-3,
            },
        }

    def _shape(self, nodes: tuple[int, ...], soft: bool) -> _Shape:
        return _Shape(nodes=tuple(int(n) for n in nodes), solver=self.config.solver, soft=soft)

    def nlp_for(self, nodes: tuple[int, ...], soft: bool) -> _Nlp:
        """The NLP for this shape, built on first use and cached."""
        shape = self._shape(nodes, soft)
        if shape not in self._cache:
            # IPOPT: the mapped build (linear in the nodes); fatrop keeps the per-node SX build
            build = self._build_mapped if shape.solver == "ipopt" else self._build_sx
            self._cache[shape] = build(shape)
        return self._cache[shape]

    # -- initial guess ------------------------------------------------------ #
    def initial_guess(
        self, nlp: _Nlp, waypoints: np.ndarray, x0: np.ndarray, psi: np.ndarray | None = None
    ) -> np.ndarray:
        """Straight segments at the desired height, timed by the speed limits; hover inputs.

        Along each segment the line at ``desired_m`` above the clearance surface
        is walked at the cruise speed horizontally and 80 % of ``vz_max``
        vertically (whichever takes longer), and the N_k nodes are spread
        evenly in that time, so nodes gather where the terrain climbs (a wall)
        and the guessed velocities respect the limits.
        """
        lim = self.vehicle.planner_limits
        cruise = self.config.cruise_speed_mps or 0.8 * lim.vxy_max_mps
        climb = 0.8 * lim.vz_max_mps
        b = nlp.bounds_nodes
        M = int(b[-1])
        K = len(nlp.shape.nodes)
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
        w0 = np.zeros(nlp.n_w)
        w0[nlp.ix.ravel()] = X.ravel()
        w0[nlp.iu[1:].ravel()] = Uu[1:].ravel()
        w0[nlp.idt[1:]] = dt[1:]
        for i, j in nlp.idtn.items():
            w0[j] = dt[i - 1]
        if nlp.shape.soft:
            w0[nlp.isl[1:]] = 0.0
        return np.clip(w0, nlp.lbx, nlp.ubx)

    def _warm_from(self, nlp: _Nlp, plan: Plan) -> np.ndarray | None:
        M = int(nlp.bounds_nodes[-1])
        if plan.x.shape[0] != M + 1:
            return None
        w0 = np.zeros(nlp.n_w)
        w0[nlp.ix.ravel()] = plan.x.ravel()
        w0[nlp.iu[1:].ravel()] = plan.u[1:].ravel()
        dt = np.diff(plan.t)
        w0[nlp.idt[1:]] = dt
        for i, j in nlp.idtn.items():
            w0[j] = dt[i - 2]
        return np.clip(w0, nlp.lbx, nlp.ubx)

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
            from terrainflight.planning.windows import solve_windowed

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
    ) -> Plan:
        """One NLP over all of ``wp``: hard h+ first, the soft fallback per ``soft_max_height``."""
        mode = self.config.soft_max_height
        has_max = self.altitude.max_m is not None
        soft_first = has_max and mode == "always"
        attempts: list[dict[str, Any]] = []
        plan = self._attempt(wp, x0, nodes, soft_first, warm_start, attempts, psi, free_end)
        if not plan.ok and has_max and mode == "auto" and not soft_first:
            plan = self._attempt(wp, x0, nodes, True, warm_start, attempts, psi, free_end)
        plan.solver["attempts"] = attempts
        return plan

    def _report(self, plan: Plan) -> None:
        """The dense-check and soft-h+ warnings of a finished plan (in ``plan.warnings`` too)."""
        dense = plan.agl["dense_min_m"]
        if plan.ok and dense < self.altitude.min_m - DENSE_TOLERANCE_M:
            at = plan.agl["dense_min_at"]
            msg = (
                f"between nodes the path comes to {dense:.2f} m above the terrain (h- = {self.altitude.min_m} m) "
                f"at x {at[0]:.1f} m, y {at[1]:.1f} m, z {at[2]:.1f} m; more nodes per segment would help"
            )
            plan.warnings.append(msg)
            warnings.warn(msg, DenseClearanceWarning, stacklevel=3)
        if plan.soft_max_height and plan.soft_max_height.get("max_excess_m", 0.0) > 1e-3:
            s = plan.soft_max_height
            k = s.get("worst_segment")
            seg = f" of segment {k} (waypoint {k - 1} -> {k})" if k else ""
            msg = (
                f"h+ = {self.altitude.max_m} m could not be held: relaxed at {s['nodes_exceeded']} nodes, "
                f"by up to {s['max_excess_m']:.2f} m at node {s['worst_node']}{seg} "
                f"(x {s['worst_at'][0]:.1f} m, y {s['worst_at'][1]:.1f} m, t {s['worst_t_s']:.1f} s)"
            )
            if s.get("worst_window_gap_m", -1.0) > 0:
                msg += (
                    f"; the window is empty there: h- = {self.altitude.min_m} m above the footprint "
                    f"clearance surface lies {s['worst_window_gap_m']:.2f} m above h+ above the ground below"
                )
            plan.warnings.append(msg)
            warnings.warn(msg, SoftMaxHeightWarning, stacklevel=3)

    def _attempt(
        self,
        wp: np.ndarray,
        x0: np.ndarray,
        nodes: tuple[int, ...],
        soft: bool,
        warm_start: Plan | None,
        attempts: list[dict[str, Any]],
        psi: np.ndarray | None = None,
        free_end: bool = False,
    ) -> Plan:
        """One solve; ``psi`` overrides the yaw targets, ``free_end`` lifts Eq. 16's final bounds
        (a window that the next one continues: its last node keeps the ordinary state bounds)."""
        built_now = self._shape(nodes, soft) not in self._cache
        nlp = self.nlp_for(nodes, soft)
        w0 = None
        duals: dict[str, np.ndarray] = {}
        solver = nlp.solver
        prev = warm_start._solution if warm_start is not None else None
        if prev is not None and prev["shape"] == nlp.shape:
            w0 = np.clip(prev["w"], nlp.lbx, nlp.ubx)
            duals = {"lam_x0": prev["lam_x"], "lam_g0": prev["lam_g"]}
            solver = nlp.warm()
        elif warm_start is not None:
            w0 = self._warm_from(nlp, warm_start)
        if w0 is None:
            w0 = self.initial_guess(nlp, wp, x0, psi)
        p = self._params(wp, self.config.soft_penalty, psi)
        lbx, ubx = nlp.lbx, nlp.ubx
        if free_end:
            M = int(nlp.bounds_nodes[-1])
            lbx, ubx = lbx.copy(), ubx.copy()
            lbx[nlp.ix[M]], ubx[nlp.ix[M]] = nlp.lbx[nlp.ix[M - 1]], nlp.ubx[nlp.ix[M - 1]]
            w0 = np.clip(w0, lbx, ubx)
        lbg, ubg = nlp.lbg.copy(), nlp.ubg.copy()
        lbg[nlp.g_initial] = x0[X_VARS]
        ubg[nlp.g_initial] = x0[X_VARS]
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
        ret = str(stats.get("return_status", "unknown"))
        if nlp.shape.solver == "ipopt":
            status: PlanStatus = _IPOPT_OK.get(ret, "failed")  # type: ignore[assignment]
        else:  # fatrop's own flag is a number; casadi's unified status names it
            status = "optimal" if stats.get("success", False) else "failed"
            ret = f"{stats.get('unified_return_status', 'unknown')} (fatrop flag {ret})"
        wopt = np.asarray(sol["x"]).ravel()
        gopt = np.asarray(sol["g"]).ravel()
        attempts.append(
            {
                "soft": soft,
                "return_status": ret,
                "iterations": int(stats.get("iter_count", -1)),
                "solve_time_s": solve_time,
                "solve_cpu_s": solve_cpu,
                "build_time_s": nlp.build_time_s if built_now else 0.0,
            }
        )
        plan = self._make_plan(nlp, wopt, gopt, p, lbg, ubg, status, ret, stats, solve_time, wp, lbx, ubx)
        plan.solver["solve_cpu_s"] = solve_cpu
        plan.solver["warm_start"] = (
            "primal-dual" if duals else ("primal" if warm_start is not None else "none")
        )
        if duals:
            plan.solver["warm_build_time_s"] = nlp.warm_build_time_s
        plan._solution = {
            "shape": nlp.shape,
            "w": wopt,
            "lam_x": np.asarray(sol["lam_x"]).ravel(),
            "lam_g": np.asarray(sol["lam_g"]).ravel(),
        }
        return plan

    # -- results ------------------------------------------------------------ #
    def _make_plan(
        self,
        nlp: _Nlp,
        w: np.ndarray,
        g: np.ndarray,
        p: np.ndarray,
        lbg: np.ndarray,
        ubg: np.ndarray,
        status: PlanStatus,
        ret: str,
        stats: dict[str, Any],
        solve_time: float,
        wp: np.ndarray,
        lbx: np.ndarray | None = None,
        ubx: np.ndarray | None = None,
    ) -> Plan:
        M = int(nlp.bounds_nodes[-1])
        X = w[nlp.ix]
        Uu = np.zeros((M + 1, NU))
        Uu[1:] = w[nlp.iu[1:]]
        Uu[0] = Uu[1]
        dt = w[nlp.idt[1:]]
        t = np.concatenate([[0.0], np.cumsum(dt)])
        terms = np.asarray(nlp.terms(w, p)).ravel()
        cost = {n: float(v) for n, v in zip(COST_TERMS, terms, strict=True)}
        cost["total"] = float(np.sum(terms))
        solver = {
            "name": nlp.shape.solver,
            "iterations": int(stats.get("iter_count", -1)),
            "solve_time_s": solve_time,
            "build_time_s": nlp.build_time_s,
            "return_status": ret,
            "soft_max_height": nlp.shape.soft,
            "variables": nlp.n_w,
            "constraints": nlp.n_g,
        }
        plan = self.plan_from_trajectory(t, X, Uu, wp, nlp.shape.nodes, cost, nlp.shape.soft, status, solver)
        if status == "failed":
            plan.diagnosis = self._diagnose(nlp, w, g, lbg, ubg, ret, X, t, lbx, ubx)
        return plan

    def cost_terms(
        self,
        t: np.ndarray,
        X: np.ndarray,
        Uu: np.ndarray,
        nodes: tuple[int, ...] | list[int],
        psi: np.ndarray,
        soft: bool,
    ) -> dict[str, float]:
        """The cost terms (Eq. 11, 14, 15 and the h+ penalty) of a trajectory, in NumPy.

        The same right-end rectangle rule as the NLP: node ``i`` of segment ``k`` weighs
        its step ``t_i - t_(i-1)``; the soft-h+ slack is taken as the excess over h+ (its
        value at a solution of the exact penalty). Used for stitched windowed plans, whose
        cost no single NLP holds; checked against the NLP's own terms in the tests.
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
        }
        if soft and self.altitude.max_m is not None:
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
        if self._n_surfaces == 1:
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
        cost: dict[str, float],
        soft: bool,
        status: PlanStatus,
        solver: dict[str, Any],
    ) -> Plan:
        """A :class:`Plan` from node times, states and inputs: waypoint errors, heights above the
        terrain and the clearance surface, the dense raw-DEM check, the soft-h+ report.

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
        if self._dense_check:
            dense_min, dense_at = dense_clearance(
                self.terrain, dense_path(t, X[:, S.sl("p")], X[:, S.sl("v")])
            )
        else:  # a window of a windowed plan: the stitched plan is checked once
            dense_min, dense_at = float("nan"), (float("nan"),) * 3
        agl = {
            "surface": "clearance" if self.terrain.footprint_radius_m > 0 else "terrain",
            "min_m": float(np.min(agl_c[1:])),
            "max_m": float(np.max(agl_c[1:])),
            "rms_error_m": float(np.sqrt(np.mean((agl_c[1:] - self.altitude.desired_m) ** 2))),
            # above the ground below (the B-spline of the DEM under the vehicle): what h+ and the
            # terrain cost refer to; the keys above are above the clearance surface (h-)
            "ground_min_m": float(np.min(agl_g[1:])),
            "ground_max_m": float(np.max(agl_g[1:])),
            "ground_rms_error_m": float(np.sqrt(np.mean((agl_g[1:] - self.altitude.desired_m) ** 2))),
            "min_above_terrain_m": float(np.min(X[1:, S.idx("z")] - terrain_z[1:])),
            "dense_min_m": dense_min,
            "dense_min_at": [float(v) for v in dense_at],
            "footprint_radius_m": float(self.terrain.footprint_radius_m),
        }
        soft_info = None
        if soft:
            h_hi = self.altitude.max_m if self.altitude.max_m is not None else np.inf
            excess = np.maximum(agl_g[1:] - h_hi, 0.0)  # h+ holds above the ground below
            worst = int(np.argmax(excess)) + 1
            over = np.flatnonzero(excess > 1e-3) + 1
            # where h- above the clearance surface lies above h+ above the ground below, no height
            # holds both: the window is empty there (beside a wall, on a steep ridge)
            gap = clear_z + self.altitude.min_m - (terrain_z + h_hi)
            soft_info = {
                "used": True,
                "max_excess_m": float(np.max(excess)),
                "nodes_exceeded": int(over.size),
                "worst_node": worst,
                "worst_segment": int(np.searchsorted(b, worst)),
                "worst_at": [float(v) for v in X[worst, :3]],
                "worst_t_s": float(t[worst]),
                "worst_window_gap_m": float(gap[worst]),
                "exceeded_nodes": [int(i) for i in over],
                "exceeded_segments": sorted({int(k) for k in np.searchsorted(b, over)}),
                "empty_window_nodes": int(np.sum(gap[1:] > 0)),
            }
        plan = Plan(
            status=status,
            t=t,
            x=X,
            u=Uu,
            waypoints=wp.copy(),
            nodes_per_segment=[int(n) for n in nodes],
            segment_durations_s=seg_dur,
            waypoint_errors_m=wp_err,
            cost=cost,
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

    def _diagnose(
        self,
        nlp: _Nlp,
        w: np.ndarray,
        g: np.ndarray,
        lbg: np.ndarray,
        ubg: np.ndarray,
        ret: str,
        X: np.ndarray,
        t: np.ndarray,
        lbx: np.ndarray | None = None,
        ubx: np.ndarray | None = None,
    ) -> dict[str, Any]:
        """Most violated constraint of the last iterate (constraints and bounds)."""
        lbx = nlp.lbx if lbx is None else lbx
        ubx = nlp.ubx if ubx is None else ubx
        viol_g = np.maximum(np.maximum(lbg - g, g - ubg), 0.0)
        viol_x = np.maximum(np.maximum(lbx - w, w - ubx), 0.0)
        entries: list[tuple[float, str, int]] = []
        if viol_g.size:
            r = int(np.argmax(viol_g))
            entries.append((float(viol_g[r]), str(nlp.g_kind[r]), int(nlp.g_node[r])))
        if viol_x.size and np.max(viol_x) > 0:
            j = int(np.argmax(viol_x))
            node, name = self._variable_name(nlp, j)
            entries.append((float(viol_x[j]), name, node))
        amount, name, node = max(entries) if entries else (0.0, "none", 0)
        pos = X[node, :3]
        return {
            "solver_status": ret,
            "constraint": name,
            "node": node,
            "t_s": float(t[node]),
            "position_m": [float(v) for v in pos],
            "violation": amount,
            "max_constraint_violation": float(max(np.max(viol_g, initial=0.0), np.max(viol_x, initial=0.0))),
            "message": (
                f"solver {nlp.shape.solver} ended with {ret}; most violated: {name} at node {node} "
                f"(x {pos[0]:.1f}, y {pos[1]:.1f}, z {pos[2]:.1f} m, t {t[node]:.1f} s) by {amount:.3g}"
            ),
        }

    @staticmethod
    def _variable_name(nlp: _Nlp, j: int) -> tuple[int, str]:
        hit = np.argwhere(nlp.ix == j)
        if hit.size:
            return int(hit[0, 0]), f"bound[{S.labels[hit[0, 1]]}]"
        hit = np.argwhere(nlp.iu == j)
        if hit.size:
            return int(hit[0, 0]), f"bound[{U.labels[hit[0, 1]]}]"
        hit = np.flatnonzero(nlp.idt == j)
        if hit.size:
            return int(hit[0]), "bound[dt]"
        for i, jj in nlp.idtn.items():
            if jj == j:
                return i, "bound[dt]"
        hit = np.flatnonzero(nlp.isl == j)
        return (int(hit[0]) if hit.size else 0), "bound[slack]"
