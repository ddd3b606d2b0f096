"""One node of the time-elastic-band NLP (paper Eq. 5-18), written once.

Nodes ``i = 0..M`` with ``M = sum(N_k)``; waypoint ``k`` sits at node
``b_k = N_1 + ... + N_k`` (Eq. 10). Every segment ``k`` has its own node step
``dt_k = Delta T_k / N_k`` as a decision variable (Eq. 13). The dynamics are
collocated with backward Euler (Eq. 9)::

    X_i - X_{i-1} - dt_k f(X_i, U_i) = 0

and every integral cost is the matching right-end rectangle rule, so each
cost term depends on one node only: terrain following (Eq. 11) and the
acceleration and yaw costs (Eq. 15) with the yaw target the heading of the
segment (unwrapped), the time cost (Eq. 14) ``k_time sum_i dt_i``, and, beyond the paper,
the leg corridor's cost on the distance from the segment's line: free within the waypoint
tolerance, a weak spring beyond and a steep wall beyond ``leg_corridor_m`` (:func:`corridor_rate`). The
height window (Eq. 12) holds at every node: ``z - h_c(x, y) >= h-`` above the
footprint clearance surface ``h_c`` and ``z - h_g(x, y) <= h+`` above the ground
below ``h_g`` (the DEM's B-spline under the vehicle); the terrain cost pulls to
``desired_m`` above the ground below, or just above h- where the footprint needs
more (:func:`follow_height`). Without a footprint ``h_c = h_g`` and the window is
the one row ``h- <= z - h_g <= h+``. With ``soft_max_height: auto`` the upper row is held
below the ceiling ``max(h_g + h+, h_c + h- + margin)`` (:func:`ceiling_lift`): h+ itself
wherever the two surfaces leave the window open, raised exactly where they empty it, with no
slack and no penalty. Without h+ (``max_m`` null) the node has no ``height_max`` row at all: a row with an infinite bound still costs IPOPT a slack
and its multiplier per node. Eq. 16 fixes the initial state (hover at the
first waypoint at that height) and bounds the final one (at rest); Eq. 17 limits
the horizontal speed; Eq. 18 are the box bounds of
:class:`~terrainflight.vehicles.params.PlannerLimits`. The velocity integrator of
Eq. 6 is tied to the velocity by ``v_int = v`` at every node, so the acceleration
input is the true acceleration. That tie is substituted rather than imposed:
``v_int`` is not a variable (its entries of the state read ``v``'s), and the
integrator's rows of Eq. 9 become the path constraint ``a_i = dv/dt(X_i, U_i)`` --
the same NLP with three variables and three equality constraints fewer per node.

:class:`Formulation` holds this node as CasADi functions (:meth:`Formulation.node`) with
its bounds; the back-ends (:mod:`terrainflight.planning.backends`) only lay the nodes out
into one NLP and hand it to their solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from terrainflight.config import AltitudeConfig, PlannerConfig
from terrainflight.planning.terrain_eval import TerrainEvaluator
from terrainflight.vehicles.dynamics import PLANNER_INPUT, PLANNER_STATE, planner_model
from terrainflight.vehicles.params import VehicleParams

S = PLANNER_STATE
U = PLANNER_INPUT
NX = S.size
NU = U.size
X_VARS = np.array([j for j in range(NX) if j not in range(*S.sl("v_int").indices(NX))])
"""Entries of :data:`PLANNER_STATE` that are NLP variables: all but ``v_int``, which equals ``v``."""
_X_SRC = np.arange(NX)
_X_SRC[S.sl("v_int")] = _X_SRC[S.sl("v")]
X_POS = np.searchsorted(X_VARS, _X_SRC)
"""For each state entry, its position among the state variables (``v_int`` entries read ``v``'s)."""
NXV = X_VARS.size

COST_TERMS = ("terrain", "time", "accel", "yaw", "soft_max_height", "leg_corridor")
"""Names of the cost terms, in the order of the node function's ``terms`` output."""

TERRAIN_ROWS = 6
"""Terrain rows per surface in a node's input ``hd``: ``h, h_x, h_y, h_xx, h_xy, h_yy``."""

FOLLOW_BLEND_M = 0.1
"""Width of the smooth maximum in the terrain-following target (:func:`follow_height`) [m]."""
FOLLOW_MARGIN_M = 0.1
"""Where the footprint binds, the terrain cost pulls this far above h- (at most ``desired_m - min_m``),
so that the tracking error (a few cm, docs/tracker.md) does not take the flight below h- [m]."""
CEILING_MARGIN_M = 0.15
"""Narrowest height window [m]: where h- above the footprint clearance surface comes closer than this
to h+ above the ground below, the ceiling is raised to this far above h- (:func:`ceiling_lift`);
above the terrain cost's target there (:data:`FOLLOW_MARGIN_M` above h-, blend included)."""
CEILING_BLEND_M = 0.05
"""Width of the smooth maximum of the ceiling (:func:`ceiling_lift`) [m]."""
CEILING_PENALTY = 10.0
"""Cost of the ceiling's lift above h+, ``CEILING_PENALTY * sum_i dt_i lift_i`` [1/(m s)]: a function
of the node's position only, it steers the path round an empty window where that costs little and
lets it cross where it must; of the order of the terrain weight's default (``k_TF`` of a 1 m error),
far below an exact penalty, whose steep valley IPOPT crosses in many short steps."""
CORRIDOR_BLEND_M = 0.05
"""Width of the smooth maximum at the edge of the leg corridor (:func:`corridor_excess`) [m]."""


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
    fmin = ca.fmin if sx else np.minimum
    a, b = ground + h_des, clearance + h_min + fmin(FOLLOW_MARGIN_M, h_des - h_min)
    return smooth_max(a, b, FOLLOW_BLEND_M, sx)


def smooth_max(a: Any, b: Any, eps: float, sx: bool = False) -> Any:
    """``max(a, b)`` smoothed within ``eps`` of a tie: twice differentiable, at most ``eps / 6``
    above the maximum at a tie and exactly the maximum (value and derivatives) beyond ``eps``.

    ``sx`` takes CasADi expressions (``ca.fabs``, ``ca.fmax``) instead of NumPy.
    """
    fabs = ca.fabs if sx else np.abs
    fmax = ca.fmax if sx else np.maximum
    d = fabs(a - b)
    # max(a, b) as (a + b + |a - b|) / 2: derivative 1/2 each at an exact tie (ca.fmax takes one side)
    return 0.5 * (a + b + d) + fmax(eps - d, 0.0) ** 3 / (6.0 * eps**2)


def ceiling_lift(ground: Any, clearance: Any, h_min: float, h_max: float, sx: bool = False) -> Any:
    """How far the ceiling of the height window lies above h+ above the ground below [m].

    The ceiling is ``max(ground + h+, clearance + h- + CEILING_MARGIN_M)``: h+ above the ground
    below wherever that leaves the window at least :data:`CEILING_MARGIN_M` wide, else the
    margin above h- above the footprint clearance surface -- the lowest ceiling that keeps the
    window non-empty, a property of the two surfaces at the node's position, known before solving
    (beside a wall, on a slope steeper than the footprint allows). The returned lift is
    ``max(0, clearance + h- + CEILING_MARGIN_M - ground - h+)`` smoothed within
    :data:`CEILING_BLEND_M` (:func:`smooth_max`); it is exactly 0, with zero derivatives, where
    the window is wider than the margin and the blend, so the row ``z - ground - lift <= h+``
    is then bit for bit the plain h+ row.
    """
    q = clearance + h_min + CEILING_MARGIN_M - (ground + h_max)
    return smooth_max(0.0, q, CEILING_BLEND_M, sx)


def leg_offset(x: Any, y: Any, wx: Any, wy: Any, psi: Any, sx: bool = False) -> Any:
    """Signed distance [m] of ``(x, y)`` from the line through ``(wx, wy)`` with heading ``psi``
    [rad] (positive to the left of the heading).

    ``sx`` takes CasADi expressions instead of NumPy.
    """
    sin, cos = (ca.sin, ca.cos) if sx else (np.sin, np.cos)
    return (y - wy) * cos(psi) - (x - wx) * sin(psi)


def corridor_excess(x: Any, y: Any, wx: Any, wy: Any, psi: Any, half_width: float, sx: bool = False) -> Any:
    """How far a node lies outside the corridor of half-width ``half_width`` along its leg [m].

    The leg is the line through its end waypoint ``(wx, wy)`` with heading ``psi``; the node's
    distance ``e`` from it (:func:`leg_offset`) enters as ``max(0, |e| - half_width)`` smoothed
    within :data:`CORRIDOR_BLEND_M` (:func:`smooth_max`): exactly 0, with zero derivatives, inside
    the corridor less the blend. The paper's cost is blind to the distance from the leg; where
    every position costs time or ceiling lift (a line climbing a steep, rough slope at the vertical
    speed limit, an empty window on most of it) nodes then wander sideways in search of a cheaper
    climb -- a rough landscape IPOPT explores in hundreds of short steps, leaving the survey line.

    ``sx`` takes CasADi expressions instead of NumPy; ``half_width`` must exceed the blend.
    """
    return _beyond(_distance(x, y, wx, wy, psi, sx), half_width, sx)


def _distance(x: Any, y: Any, wx: Any, wy: Any, psi: Any, sx: bool) -> Any:
    """``|leg_offset|`` [m]."""
    return (ca.fabs if sx else np.abs)(leg_offset(x, y, wx, wy, psi, sx))


def _beyond(distance: Any, width: float, sx: bool) -> Any:
    """``max(0, distance - width)`` smoothed within :data:`CORRIDOR_BLEND_M` [m]."""
    return smooth_max(0.0, distance - width, CORRIDOR_BLEND_M, sx)


def corridor_rate(
    x: Any,
    y: Any,
    wx: Any,
    wy: Any,
    psi: Any,
    free_width: float,
    half_width: float,
    k_offset: float,
    k_corridor: float,
    sx: bool = False,
) -> Any:
    """The leg corridor's cost rate at ``(x, y)`` on the leg through ``(wx, wy)`` with heading ``psi`` [1/s].

    ``k_offset excess(free_width)^2 + k_corridor excess(half_width)^2`` with ``excess`` the
    :func:`corridor_excess` of the node's distance from the leg: free within ``free_width`` [m]
    of it (less the blend: a plan that keeps that close to its legs is the plan without the term,
    bit for bit), a weak spring ``k_offset`` [1/(m^2 s)] beyond, and the steep wall ``k_corridor``
    [1/(m^2 s)] beyond ``half_width`` [m].

    The spring keeps the lateral cost from being flat across the corridor. Where the other
    position costs (the ceiling's lift over a ridge of the clearance surface) have a lateral hump
    on the leg, a flat corridor has a minimum at each of its edges; a line then splits between the
    two, and the boundary between its halves moves along the line by about a node per IPOPT
    iteration (docs/planner.md, "Leg corridor"). The narrower the free band, the shallower its two
    minima; beyond it the spring's curvature ``2 k_offset`` offsets the hump's.

    ``sx`` takes CasADi expressions instead of NumPy.
    """
    d = _distance(x, y, wx, wy, psi, sx)  # once for both terms
    rate: Any = 0.0
    if k_offset > 0:
        rate = k_offset * _beyond(d, free_width, sx) ** 2
    if k_corridor > 0:
        rate = rate + k_corridor * _beyond(d, half_width, sx) ** 2
    return rate


@dataclass(frozen=True)
class NodeFunctions:
    """One node of Eq. 5-18 as CasADi functions of ``(z, xp, hd, pn, pg)``.

    Inputs of node ``i`` (stage ``M - i``): ``z = (X_i, U_i, dt_i[, s_i])`` (``nz`` entries;
    ``X_i`` without ``v_int``), ``xp = X_{i-1}``, ``hd`` the :data:`TERRAIN_ROWS` terrain rows
    below it (those of the clearance surface, then, with a footprint, those of the ground below),
    ``pn = (w_x, w_y, psi)`` of its segment and ``pg = (h_des, k_tf, k_time, k_a, k_psi, rho)``.
    Rows of ``g`` (``ng``): dynamics (NXV), a = dv/dt (3), the height rows
    (:meth:`Formulation.height_rows`), speed, waypoint (kept at waypoint nodes only); ``terms``
    the node's cost terms in the order of :data:`COST_TERMS`.
    """

    nz: int
    ng: int
    soft: bool
    f: ca.Function  # (z, xp, hd, pn, pg) -> (g, terms)
    g: ca.Function  # (z, xp, hd, pn, pg) -> g
    t: ca.Function  # (z, xp, hd, pn, pg) -> terms


class Formulation:
    """The node of the NLP, its bounds and the terrain it is evaluated on.

    Parameters
    ----------
    vehicle : VehicleParams
        Vehicle; its planner model and :attr:`VehicleParams.planner_limits` are used.
    altitude : AltitudeConfig
        h- above the clearance surface, desired height and h+ above the ground below.
    config : PlannerConfig
        Tolerances, step bounds, final-state tolerances.
    evaluators : tuple of TerrainEvaluator
        The clearance surface and, with a footprint, the ground below (one entry without one:
        then the clearance surface is the ground itself and the node has one height row).

    Attributes
    ----------
    ceiling : bool
        The ``height_max`` row is held below the ceiling of :func:`ceiling_lift` (``soft_max_height:
        auto`` with a footprint and an h+), its lift priced by :data:`CEILING_PENALTY`.
    has_corridor : bool
        The ``leg_corridor`` cost term is on (``planner.leg_corridor_m`` set and a positive
        ``weights.leg_corridor`` or ``weights.leg_offset``; :meth:`corridor`).
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        altitude: AltitudeConfig,
        config: PlannerConfig,
        evaluators: tuple[TerrainEvaluator, ...],
    ) -> None:
        self.vehicle = vehicle
        self.altitude = altitude
        self.config = config
        self.evaluators = evaluators
        self.n_surfaces = len(evaluators)
        self.model = planner_model(vehicle)
        self.has_max = altitude.max_m is not None
        # h+ below the ceiling of :func:`ceiling_lift` ('auto'): with two surfaces the window can be
        # empty (with one, h- and h+ are over the same surface)
        self.ceiling = self.has_max and self.n_surfaces == 2 and config.soft_max_height == "auto"
        # the leg corridor's cost (a constant of the node function, like the ceiling's price)
        wts = config.weights
        self.has_corridor = config.leg_corridor_m is not None and (wts.leg_corridor > 0 or wts.leg_offset > 0)
        self._nodes: dict[bool, NodeFunctions] = {}

    def height_rows(
        self, z: ca.SX, hc: ca.SX, hg: ca.SX, s: ca.SX | float, h_des: ca.SX
    ) -> tuple[ca.SX, ca.SX]:
        """The height rows of one node and its terrain-following error (Eq. 11, 12).

        With a footprint (two surfaces): ``z - h_c >= h-`` above the clearance surface and
        ``z - h_g - lift - s <= h+`` above the ground below (``lift`` the ceiling's
        :func:`ceiling_lift` with :attr:`ceiling`, else 0; ``s`` the soft-h+ slack, 0 when hard;
        the second row only with an h+); the error is taken from :func:`follow_height`. Without one
        (``h_c = h_g``): the single row ``h- <= z - h - s <= h+`` and the error ``z - h - h_des``.
        Bounds and names: :meth:`height_bounds`.

        Returns
        -------
        rows : casadi.SX, shape (1,) or (2,)
        error : casadi.SX
            Height minus the height Eq. 11 pulls to [m].
        """
        if self.n_surfaces == 1:
            return z - hc - s, z - hc - h_des
        err = z - follow_height(hg, hc, h_des, self.altitude.min_m, sx=True)
        if not self.has_max:
            return z - hc, err
        upper = z - hg
        if self.ceiling:
            upper = upper - self.lift(hc, hg)
        return ca.vertcat(z - hc, upper - s), err

    def lift(self, hc: ca.SX, hg: ca.SX) -> ca.SX:
        """The ceiling above h+ (:func:`ceiling_lift`) over the clearance surface ``hc`` and the
        ground below ``hg`` [m]."""
        return ceiling_lift(hg, hc, self.altitude.min_m, self.altitude.max_m, sx=True)  # type: ignore[arg-type]

    def corridor(self, x: ca.SX, y: ca.SX, pn: ca.SX) -> ca.SX:
        """The leg-corridor cost rate at ``(x, y)`` of a node with segment data ``pn`` (its end
        waypoint and heading) [1/s]: :func:`corridor_rate`, free within the waypoint tolerance of
        the leg, ``weights.leg_offset`` beyond it, ``weights.leg_corridor`` beyond
        ``planner.leg_corridor_m``."""
        cfg = self.config
        half = cfg.leg_corridor_m
        assert half is not None  # has_corridor
        w = cfg.weights
        free = cfg.waypoint_tolerance_m
        return corridor_rate(x, y, pn[0], pn[1], pn[2], free, half, w.leg_offset, w.leg_corridor, sx=True)

    def height_bounds(self) -> tuple[list[float], list[float], list[str]]:
        """Lower and upper bounds and names of :meth:`height_rows`' rows [m]."""
        h_lo, h_hi = self.altitude.min_m, (np.inf if self.altitude.max_m is None else self.altitude.max_m)
        if self.n_surfaces == 1:
            return [h_lo], [h_hi], ["height_window"]
        if not self.has_max:
            return [h_lo], [np.inf], ["height_min"]
        return [h_lo, -np.inf], [np.inf, h_hi], ["height_min", "height_max"]

    def height_max_row(self) -> int:
        """Index of the ``height_max`` row among a node's rows (with a footprint and an h+)."""
        if self.n_surfaces == 1 or not self.has_max:
            raise ValueError("Formulation.height_max_row: no height_max row without a footprint and an h+")
        return NXV + 3 + 1

    def row_bounds(self) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Bounds and names of the node function's rows of ``g`` (the waypoint row unnamed:
        it is named by its waypoint where it is kept)."""
        h_lo, h_hi, h_names = self.height_bounds()
        vxy2 = self.vehicle.planner_limits.vxy_max_mps**2
        sig2 = self.config.waypoint_tolerance_m**2
        lo = np.array([0.0] * NXV + [0.0] * 3 + h_lo + [-np.inf, -np.inf])
        hi = np.array([0.0] * NXV + [0.0] * 3 + h_hi + [vxy2, sig2])
        names = (
            [f"dynamics[{S.labels[j]}]" for j in X_VARS]
            + [f"a=dv/dt[{lab}]" for lab in U.labels[U.sl("a")]]
            + h_names
            + ["speed_xy", ""]
        )
        return lo, hi, names

    def box_bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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

    def node(self, soft: bool) -> NodeFunctions:
        """The node functions (built once per soft flag, a few ms).

        ``soft`` adds the h+ slack ``s`` to ``z`` and its penalty to the terms; which nodes may use
        it is a bound of the NLP (the slack's upper bound is 0 where h+ is held), so one node
        function serves the nodes where h+ is relaxed and those where it is held.
        """
        if soft and not self.has_max:
            raise ValueError("Formulation.node: a soft h+ needs altitude.max_m")
        if soft in self._nodes:
            return self._nodes[soft]
        ns = self.n_surfaces
        nz = NXV + NU + 1 + (1 if soft else 0)
        z = ca.SX.sym("z", nz)
        xp = ca.SX.sym("xp", NXV)
        hd = ca.SX.sym("hd", TERRAIN_ROWS * ns)
        pn = ca.SX.sym("pn", 3)
        pg = ca.SX.sym("pg", 6)
        x, u, dt = z[:NXV], z[NXV : NXV + NU], z[NXV + NU]
        s = z[NXV + NU + 1] if soft else 0
        hdes, k_tf, k_time, k_a, k_psi, rho = (pg[j] for j in range(6))
        xf = x[X_POS.tolist()]
        heights = [hd[TERRAIN_ROWS * j] for j in range(ns)]  # (clearance[, ground below])
        fi = self.model(xf, u)
        # gap-closing constraint to node i-1 (explicit in reversed time)
        gap = xp - (x - dt * fi[X_VARS.tolist()])
        v = xf[S.sl("v")]
        rows, err = self.height_rows(xf[S.idx("z")], heights[0], heights[ns - 1], s, hdes)
        d = xf[S.sl("p")][:2] - pn[:2]
        # with v_int = v, the integrator's input is the model's acceleration (Eq. 6)
        a = u[U.sl("a")]
        g = ca.vertcat(gap, a - fi[S.sl("v")], rows, v[0] ** 2 + v[1] ** 2, ca.dot(d, d))
        terms = ca.vertcat(
            dt * k_tf * err**2,
            dt * k_time,
            dt * k_a * ca.dot(a, a),
            dt * k_psi * (xf[S.idx("yaw")] - pn[2]) ** 2,
            # the h+ penalty: on the slack of a soft h+, or on the ceiling's lift above h+ (a function
            # of the position: it steers the path off empty windows where it can go round them)
            dt * rho * s
            if soft
            else (dt * CEILING_PENALTY * self.lift(heights[0], heights[1]) if self.ceiling else ca.SX(0)),
            dt * self.corridor(xf[S.idx("x")], xf[S.idx("y")], pn) if self.has_corridor else ca.SX(0),
        )
        ins, names = [z, xp, hd, pn, pg], ["z", "xp", "hd", "pn", "pg"]
        # one function per output as well: a map call evaluates all of its outputs, and IPOPT asks
        # for the cost, the constraints and each derivative separately
        out = NodeFunctions(
            nz=nz,
            ng=int(g.numel()),
            soft=soft,
            f=ca.Function("tf_node", ins, [g, terms], names, ["g", "terms"]),
            g=ca.Function("tf_node_g", ins, [g]),
            t=ca.Function("tf_node_terms", ins, [terms]),
        )
        self._nodes[soft] = out
        return out
