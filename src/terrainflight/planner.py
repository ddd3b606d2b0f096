"""Time-elastic-band trajectory optimizer (paper Sec. 3, Eq. 4-18).

Given a :class:`~terrainflight.terrain.Terrain`, horizontal waypoints in the
local frame and an altitude window, :class:`TrajectoryPlanner` computes an
optimal, dynamically feasible trajectory of the planner model
(:func:`terrainflight.vehicle.planner_model`, Eq. 4-7) that passes every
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
height window (Eq. 12) ``h- <= z - h_c(x, y) <= h+`` holds at every node, where
``h_c`` is the footprint clearance surface of the terrain; Eq. 16 fixes the
initial state (hover at the first waypoint, ``desired_m`` above the terrain)
and bounds the final one (at rest); Eq. 17 limits the horizontal speed; Eq. 18
are the box bounds of :class:`~terrainflight.vehicle.PlannerLimits`. The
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

The terrain below all nodes enters as one call node (:class:`TerrainEvaluator`)
that evaluates the clearance surface's B-spline at all nodes at once in NumPy,
with its exact gradient and Hessian; the rest of the NLP is pure SX. IPOPT gets
the derivatives of the NLP assembled by hand around that one evaluation;
fatrop, which differentiates the NLP itself, goes through the same cached
evaluation by the call node's own forward and reverse derivatives.

The NLP is built once per problem shape (nodes per segment, solver, soft or
hard h+) and re-solved with parameters (waypoints, yaw targets, desired
height, weights) and numeric bounds (window, initial state), optionally
warm-started from an earlier :class:`Plan`.
"""

from __future__ import annotations

import copy
import csv
import ctypes
import io
import itertools
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache, cached_property
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np

from terrainflight.config import AltitudeConfig, Mission, PlannerConfig
from terrainflight.errors import InputError, MethodFailure
from terrainflight.files import atomic_write, atomic_write_text
from terrainflight.terrain import Surface, Terrain
from terrainflight.vehicle import (
    GRAVITY,
    PLANNER_INPUT,
    PLANNER_STATE,
    VehicleParams,
    planner_model,
)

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

TRAJECTORY_COLUMNS = (
    "t,x,y,z,vx,vy,vz,roll,pitch,yaw,thrust,roll_cmd,pitch_cmd,yaw_cmd,ax,ay,az,terrain_z,agl"
).split(",")
"""Columns of ``trajectory.csv`` (ARCHITECTURE.md)."""

PlanStatus = Literal["optimal", "acceptable", "failed"]

_IPOPT_OK = {"Solve_Succeeded": "optimal", "Solved_To_Acceptable_Level": "acceptable"}


class SoftMaxHeightWarning(UserWarning):
    """The maximum height h+ could not be held and was relaxed."""


class DenseClearanceWarning(UserWarning):
    """Between the nodes the path comes closer to the terrain than h- (too few nodes)."""


DENSE_TOLERANCE_M = 0.1
"""How far below h- the dense re-check may go before :class:`DenseClearanceWarning` [m]."""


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
    g_height: np.ndarray  # rows of the height window
    g_initial: np.ndarray  # rows fixing X_0 (its entries X_VARS)
    build_time_s: float
    bounds_nodes: np.ndarray  # waypoint nodes b_0..b_K
    terms: ca.Function  # (w, p) -> costs by term
    n_p: int = 0
    callback: Any = None
    problem: dict[str, Any] = field(default_factory=dict, repr=False)
    heights: tuple = field(default=(), repr=False)  # (J, g in symbolic heights, heights, node xy, evaluator)
    options: dict[str, Any] = field(default_factory=dict, repr=False)
    warm_solver: ca.Function | None = None
    warm_build_time_s: float = 0.0

    @cached_property
    def reference(self) -> dict[str, Any]:
        """The same NLP with the heights from casadi's own spline (the reference for tests)."""
        J_h, g_h, h_all, pxy, hc = self.heights
        J, g = ca.substitute([J_h, g_h], [h_all], [hc(pxy[0, :], pxy[1, :])])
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
            opts = copy.deepcopy(self.options)
            opts.pop("iteration_callback", None)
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


class _TerrainDerivatives(ca.Callback):
    """Heights or their derivatives below ``m`` nodes, from NumPy.

    ``xy`` (2, m) -> (len(rows), m): the ``rows`` of ``h, dh/dx, dh/dy,
    d2h/dx2, d2h/dxdy, d2h/dy2``, evaluated by :meth:`Surface.derivatives`
    (vectorized de Boor) through casadi's buffer interface. The last
    evaluation is shared by all instances of one :class:`TerrainEvaluator`:
    a solver asks for the cost, the constraints, their derivatives and the
    Hessian at the same point, which then costs one evaluation.

    With ``next_order`` (the callback of the next derivatives) it is
    differentiable: the height through the gradient, the gradient through
    the Hessian, as products of the cached derivatives with the seeds, so
    casadi's own AD (fatrop's Hessian and Jacobian) never evaluates the spline
    once per direction.
    """

    def __init__(
        self,
        name: str,
        evaluator: TerrainEvaluator,
        m: int,
        rows: tuple[int, ...],
        next_order: _TerrainDerivatives | None = None,
    ) -> None:
        ca.Callback.__init__(self)
        self._ev, self._m, self._rows, self._next = evaluator, m, list(rows), next_order
        self._derivs: list[ca.Function] = []  # keep the derivative functions alive
        self.construct(name, {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(2, self._m)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(len(self._rows), self._m)

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg: list[memoryview], res: list[memoryview]) -> int:
        xy = np.frombuffer(arg[0], dtype=float).reshape(self._m, 2)  # column-major (2, m)
        d = self._ev.evaluate(xy)
        np.frombuffer(res[0], dtype=float).reshape(self._m, len(self._rows))[:] = d[:, self._rows]
        return 0

    def has_jac_sparsity(self, oind: int, iind: int) -> bool:
        return True

    def get_jac_sparsity(self, oind: int, iind: int, symmetric: bool) -> ca.Sparsity:
        """Node j's outputs depend on node j's x and y only (so casadi colours the derivatives)."""
        r, m = len(self._rows), self._m
        node_of_out = np.arange(r * m) // r  # column-major (r, m): entry k belongs to node k // r
        rows = np.repeat(np.arange(r * m), 2)
        cols = (2 * np.repeat(node_of_out, 2) + np.tile([0, 1], r * m)).astype(int)
        return ca.Sparsity.triplet(r * m, 2 * m, rows.tolist(), cols.tolist())

    def _jacobian_times(self, xy: ca.MX, seed: ca.MX, n: int) -> ca.MX:
        """Directional derivatives for ``n`` seeds (2, m*n); the Jacobian is symmetric in xy."""
        assert self._next is not None
        d = ca.repmat(self._next(xy), 1, n)
        sx, sy = seed[0, :], seed[1, :]
        if len(self._rows) == 1:  # height: gradient . seed
            return d[0, :] * sx + d[1, :] * sy
        # gradient: the (symmetric) Hessian times the seed
        return ca.vertcat(d[0, :] * sx + d[1, :] * sy, d[1, :] * sx + d[2, :] * sy)

    def _derivative(
        self, name: str, n: int, names: tuple[list[str], list[str]], opts: dict, reverse: bool
    ) -> ca.Function:
        """Forward or reverse derivative function for ``n`` seeds, on the cached next derivatives."""
        assert self._next is not None
        xy = ca.MX.sym("xy", 2, self._m)
        out = ca.MX.sym("out", len(self._rows), self._m)
        seed = ca.MX.sym("seed", len(self._rows) if reverse else 2, self._m * n)
        if reverse and len(self._rows) == 1:  # the transpose of (1 x 2) per node
            d = ca.repmat(self._next(xy), 1, n)
            res = ca.vertcat(d[0, :] * seed, d[1, :] * seed)
        else:  # the height's forward derivative, or the gradient's (its Jacobian is symmetric)
            res = self._jacobian_times(xy, seed, n)
        f = ca.Function(name, [xy, out, seed], [res], *names, opts)
        self._derivs.append(f)
        return f

    def has_forward(self, nfwd: int) -> bool:
        return self._next is not None

    def get_forward(
        self, nfwd: int, name: str, inames: list[str], onames: list[str], opts: dict
    ) -> ca.Function:
        return self._derivative(name, nfwd, (inames, onames), opts, reverse=False)

    def has_reverse(self, nadj: int) -> bool:
        return self._next is not None

    def get_reverse(
        self, nadj: int, name: str, inames: list[str], onames: list[str], opts: dict
    ) -> ca.Function:
        return self._derivative(name, nadj, (inames, onames), opts, reverse=True)


INTERPOLANT_MAX_NODES = 80_000
"""Largest grid fitted with ``casadi.interpolant`` by ``TerrainEvaluator(how='auto')`` (its fit is slow)."""


class TerrainEvaluator:
    """Clearance height below many nodes at once, callable inside SX graphs.

    The solvers get the heights from NumPy (:meth:`Surface.derivatives`, one
    vectorized evaluation per point shared by every function a solver calls
    there): :meth:`derivatives` for IPOPT's hand-assembled chain rule and
    :meth:`differentiable` for fatrop, which differentiates the NLP itself.
    Calling the evaluator gives the same heights from casadi's own spline
    (the reference the tests check those against).

    Parameters
    ----------
    surface : Surface
        The surface to evaluate.
    how : {'auto', 'interpolant', 'bspline'}
        casadi's spline for the reference: ``'interpolant'`` fits
        ``casadi.interpolant('bspline')`` to the surface's grid (the same
        interpolating cubic spline as scipy's, to 1e-12 m; its fit grows
        steeply with the grid, about 1 s at 64 000 nodes), ``'bspline'`` wraps
        the surface's own ``Function.bspline``; ``'auto'`` takes the
        interpolant up to :data:`INTERPOLANT_MAX_NODES` grid nodes. Built on
        first use.
    """

    def __init__(self, surface: Surface, how: str = "auto") -> None:
        if how == "auto":
            how = "interpolant" if surface.grid.z.size <= INTERPOLANT_MAX_NODES else "bspline"
        if how not in ("interpolant", "bspline"):
            raise ValueError(f"unknown terrain evaluation {how!r}; use 'auto', 'interpolant' or 'bspline'")
        self.how = how
        self.bounds = surface.grid.bounds
        self._surface = surface
        self._f: ca.Function | None = None
        self._maps: dict[int, ca.Function] = {}
        self._dmaps: dict[tuple[int, int], _TerrainDerivatives] = {}
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._diff: dict[int, tuple[_TerrainDerivatives, ...]] = {}

    def _casadi_spline(self) -> ca.Function:
        if self._f is None:
            g = self._surface.grid
            if self.how == "interpolant":
                self._f = ca.interpolant("clearance", "bspline", [g.x, g.y], g.z.T.ravel(order="F"))
            else:
                xs, ys = ca.MX.sym("x"), ca.MX.sym("y")
                inner = self._surface.casadi_function("clearance_surface")
                self._f = ca.Function(
                    "clearance", [ca.vertcat(xs, ys)], [inner(xs, ys)], ["xy"], ["h"], {"never_inline": True}
                )
        return self._f

    def differentiable(self, px: ca.SX, py: ca.SX) -> ca.SX:
        """Heights (1, m) [m] at SX rows ``px``, ``py`` (1, m) [m] from NumPy, differentiable twice.

        One call node whose derivatives are the cached gradient and Hessian
        times the seeds (see :class:`_TerrainDerivatives`); what fatrop's
        casadi-generated derivatives go through.
        """
        m = int(px.numel())
        if m not in self._diff:
            hess = _TerrainDerivatives(f"clearance_hess_{m}", self, m, (3, 4, 5))
            grad = _TerrainDerivatives(f"clearance_grad_{m}", self, m, (1, 2), hess)
            self._diff[m] = (_TerrainDerivatives(f"clearance_h_{m}", self, m, (0,), grad), grad, hess)
        return self._diff[m][0](ca.vertcat(px, py))

    def __call__(self, px: ca.SX, py: ca.SX) -> ca.SX:
        """Heights (1, m) [m] at SX rows ``px``, ``py`` (1, m) [m] from casadi's spline (one mapped call)."""
        m = int(px.numel())
        if m not in self._maps:
            self._maps[m] = self._casadi_spline().map(m)
        x0, y0, x1, y1 = self.bounds
        xy = ca.vertcat(ca.fmin(ca.fmax(px, x0), x1), ca.fmin(ca.fmax(py, y0), y1))
        return self._maps[m](xy)

    def evaluate(self, xy: np.ndarray) -> np.ndarray:
        """Heights and derivatives (n, 6) at points ``xy`` (n, 2) [m]; the last result is reused."""
        last = self._last
        if last is not None and last[0].shape == xy.shape and np.array_equal(last[0], xy):
            return last[1]
        d = self._surface.derivatives(xy[:, 0], xy[:, 1])
        self._last = (xy.copy(), d)
        return d

    def derivatives(self, px: ca.SX, py: ca.SX, order: int = 2) -> ca.SX:
        """Heights and their exact derivatives at SX rows ``px``, ``py`` (1, m) [m].

        The same spline as the value (the surface's, which the interpolant
        reproduces to 1e-12 m), evaluated in NumPy by :meth:`Surface.derivatives`:
        about 5x faster than casadi's derivatives of the interpolant, and one
        evaluation serves the Hessian, the Jacobian and the gradient at a point.

        Returns
        -------
        casadi.SX, shape (6, m), or (3, m) for ``order=1``, (1, m) for ``order=0``
            Rows ``h, dh/dx, dh/dy, d2h/dx2, d2h/dxdy, d2h/dy2``, one call node
            (meant for hand-assembled derivatives: it is not differentiated further).
        """
        key = (int(px.numel()), order)
        if key not in self._dmaps:
            rows = tuple(range({0: 1, 1: 3, 2: 6}[order]))
            self._dmaps[key] = _TerrainDerivatives(f"clearance_d{order}_{key[0]}", self, key[0], rows)
        return self._dmaps[key](ca.vertcat(px, py))


# --------------------------------------------------------------------------- #
# Plan result
# --------------------------------------------------------------------------- #
@dataclass
class Plan:
    """Result of the trajectory optimizer.

    Attributes
    ----------
    status : {'optimal', 'acceptable', 'failed'}
        Outcome of the (last) solve.
    t : numpy.ndarray, shape (n,)
        Node times [s], ``t[0] = 0``.
    x : numpy.ndarray, shape (n, 15)
        States in :data:`~terrainflight.vehicle.PLANNER_STATE` layout.
    u : numpy.ndarray, shape (n, 7)
        Inputs in :data:`~terrainflight.vehicle.PLANNER_INPUT` layout; ``u[i]``
        acts over ``(t[i-1], t[i]]`` (backward Euler); ``u[0] = u[1]``.
    waypoints : numpy.ndarray, shape (K+1, 2)
        Local waypoints [m]; the first is the start.
    nodes_per_segment : list of int
        Collocation nodes N_k per segment.
    segment_durations_s : numpy.ndarray, shape (K,)
        Delta T_k [s].
    waypoint_errors_m : numpy.ndarray, shape (K,)
        Horizontal distance of node ``b_k`` from waypoint ``k`` [m].
    cost : dict
        ``terrain``, ``time``, ``accel``, ``yaw``, ``soft_max_height``, ``total``.
    solver : dict
        ``name``, ``iterations``, ``solve_time_s``, ``build_time_s``,
        ``return_status``, ``attempts``.
    agl : dict
        ``min_m``, ``max_m``, ``rms_error_m`` at the nodes above the clearance
        surface, ``dense_min_m`` on a dense resampling against the raw DEM with
        the footprint, ``dense_min_at`` where that minimum occurs.
    altitude : dict
        The window used: ``desired_m``, ``min_m``, ``max_m``.
    terrain_z, clearance_z : numpy.ndarray, shape (n,)
        Terrain and clearance surface heights below each node [m].
    """

    status: PlanStatus
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    waypoints: np.ndarray
    nodes_per_segment: list[int]
    segment_durations_s: np.ndarray
    waypoint_errors_m: np.ndarray
    cost: dict[str, float]
    solver: dict[str, Any]
    agl: dict[str, Any]
    altitude: dict[str, float | None]
    terrain_z: np.ndarray
    clearance_z: np.ndarray
    waypoint_tolerance_m: float = 0.5
    warnings: list[str] = field(default_factory=list)
    soft_max_height: dict[str, Any] | None = None
    diagnosis: dict[str, Any] | None = None
    crs: str | None = None
    origin: dict[str, float | None] = field(
        default_factory=lambda: {"x": 0.0, "y": 0.0, "lon": None, "lat": None}
    )
    mission: dict[str, Any] | None = None
    terrain: Terrain | None = field(default=None, repr=False)
    _solution: dict[str, Any] | None = field(default=None, repr=False)

    # -- queries ------------------------------------------------------------ #
    @property
    def ok(self) -> bool:
        """Whether the plan can be flown (optimal or acceptable)."""
        return self.status != "failed"

    @property
    def duration(self) -> float:
        """Total time [s]."""
        return float(self.t[-1])

    @property
    def positions(self) -> np.ndarray:
        """Node positions, shape (n, 3) [m]."""
        return self.x[:, S.sl("p")]

    def _weights(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tc = np.minimum(np.maximum(np.asarray(t, float), 0.0), self.duration)
        k = np.minimum(np.maximum(np.searchsorted(self.t, tc, side="right") - 1, 0), self.t.size - 2)
        h = self.t[k + 1] - self.t[k]
        w = np.where(h > 0, (tc - self.t[k]) / np.where(h > 0, h, 1.0), 0.0)
        return k, w

    @cached_property
    def _curve(self) -> HermiteCurve:
        return HermiteCurve(self.t, self.x[:, S.sl("p")], self.x[:, S.sl("v")])

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference state and input at time ``t`` [s] (clamped to [0, duration]).

        Position and velocity come from a C1 cubic Hermite curve through the node
        positions (:class:`HermiteCurve`), so the reference velocity is the
        derivative of the reference position -- also at the start, where the plan
        leaves hover. The curve passes every node exactly and departs from the
        backward-Euler polyline by at most ``a_max dt^2 / 8`` between nodes. The
        other states and the inputs are interpolated linearly.

        Returns
        -------
        x : numpy.ndarray, shape (15,)
        u : numpy.ndarray, shape (7,)
        """
        xs, us = self.sample_many(np.array([t], float))
        return xs[0], us[0]

    def sample_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorized :meth:`sample`: shapes (m, 15) and (m, 7) for ``t`` (m,)."""
        tq = np.atleast_1d(np.asarray(t, float))
        k, w = self._weights(tq)
        w = w[:, None]
        xs = (1 - w) * self.x[k] + w * self.x[k + 1]
        us = (1 - w) * self.u[k] + w * self.u[k + 1]
        p, v = self._curve.evaluate(k, w[:, 0])
        xs[:, S.sl("p")] = p
        xs[:, S.sl("v")] = v
        xs[:, S.sl("v_int")] = v
        return xs, us

    # -- files -------------------------------------------------------------- #
    def summary(self) -> dict[str, Any]:
        """The content of ``plan.json``."""
        return {
            "status": self.status,
            "solver": _jsonable(self.solver),
            "total_time_s": self.duration,
            "segment_durations_s": [float(v) for v in self.segment_durations_s],
            "nodes_per_segment": [int(n) for n in self.nodes_per_segment],
            "waypoints_local_m": self.waypoints.tolist(),
            "waypoint_tolerance_m": self.waypoint_tolerance_m,
            "waypoint_errors_m": [float(v) for v in self.waypoint_errors_m],
            "agl": _jsonable(self.agl),
            "altitude": _jsonable(self.altitude),
            "cost": {k: float(v) for k, v in self.cost.items()},
            "soft_max_height": _jsonable(self.soft_max_height),
            "warnings": list(self.warnings),
            "diagnosis": _jsonable(self.diagnosis),
            "crs": self.crs,
            "origin": _jsonable(self.origin),
            "state_layout": list(S.labels),
            "input_layout": list(U.labels),
            "nodes_clearance_agl_m": [float(v) for v in self.x[:, S.idx("z")] - self.clearance_z],
            "mission": self.mission,
        }

    def trajectory_rows(self) -> np.ndarray:
        """The ``trajectory.csv`` table, shape (n, 19), columns :data:`TRAJECTORY_COLUMNS`."""
        agl = self.x[:, S.idx("z")] - self.terrain_z
        return np.column_stack(
            [
                self.t,
                self.x[:, S.sl("p")],
                self.x[:, S.sl("v")],
                self.x[:, S.sl("eta")],
                self.u[:, U.sl("thrust")],
                self.u[:, U.sl("eta_cmd")],
                self.u[:, U.sl("a")],
                self.terrain_z,
                agl,
            ]
        )

    def write(self, out_dir: str | Path) -> list[Path]:
        """Write ``plan.json``, ``trajectory.csv`` and (with a terrain) ``terrain.npz``.

        Each file goes to a temporary name first and is renamed, so nothing is
        left half-written.

        Returns
        -------
        list of Path
            The files written.
        """
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        written = [out / "plan.json", out / "trajectory.csv"]
        atomic_write_text(written[0], json.dumps(self.summary(), indent=2, allow_nan=False) + "\n")
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(TRAJECTORY_COLUMNS)
        for row in self.trajectory_rows():
            writer.writerow([repr(float(v)) for v in row])
        atomic_write_text(written[1], buf.getvalue())
        if self.terrain is not None:
            g = self.terrain.grid
            xx, yy = np.meshgrid(g.x, g.y)
            cz = self.terrain.clearance_height(xx, yy)
            path = out / "terrain.npz"
            atomic_write(
                path, lambda fh: np.savez_compressed(fh, x=g.x, y=g.y, z=g.z, clearance_z=cz), binary=True
            )
            written.append(path)
        return written

    @classmethod
    def load(cls, path: str | Path) -> Plan:
        """Read a plan back from its folder or its ``plan.json``.

        The full state is rebuilt from ``trajectory.csv``: attitude rates from
        the backward-Euler relation ``w_i = (eta_i - eta_{i-1}) / dt`` and the
        velocity integrator from ``v_int = v``.

        Raises
        ------
        InputError
            Missing or malformed files.
        """
        p = Path(path)
        pj = p / "plan.json" if p.is_dir() else p
        csv_path = pj.parent / "trajectory.csv"
        try:
            info = json.loads(pj.read_text())
        except FileNotFoundError:
            raise InputError(f"{pj}: plan file not found") from None
        except json.JSONDecodeError as exc:
            raise InputError(f"{pj}: not valid JSON (line {exc.lineno})") from None
        try:
            with csv_path.open() as fh:
                header = fh.readline().strip().split(",")
                table = np.loadtxt(fh, delimiter=",", ndmin=2)
        except FileNotFoundError:
            raise InputError(f"{csv_path}: trajectory file not found") from None
        except ValueError as exc:
            raise InputError(f"{csv_path}: malformed table ({exc})") from None
        if header != TRAJECTORY_COLUMNS:
            raise InputError(f"{csv_path}: columns do not match {','.join(TRAJECTORY_COLUMNS)}")
        col = {name: table[:, j] for j, name in enumerate(header)}
        n = table.shape[0]
        x = np.zeros((n, NX))
        u = np.zeros((n, NU))
        t = col["t"]
        for lab in ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw"):
            x[:, S.idx(lab)] = col[lab]
        x[:, S.sl("v_int")] = x[:, S.sl("v")]
        dt = np.diff(t)
        x[1:, S.sl("w")] = np.diff(x[:, S.sl("eta")], axis=0) / np.where(dt > 0, dt, np.inf)[:, None]
        for lab in ("thrust", "roll_cmd", "pitch_cmd", "yaw_cmd", "ax", "ay", "az"):
            u[:, U.idx(lab)] = col[lab]
        terrain_z = col["terrain_z"]
        try:
            clearance_z = x[:, S.idx("z")] - _agl_nodes_from(info, x, terrain_z)
            return cls(
                status=info["status"],
                t=t,
                x=x,
                u=u,
                waypoints=np.asarray(info["waypoints_local_m"], float),
                nodes_per_segment=list(info["nodes_per_segment"]),
                segment_durations_s=np.asarray(info["segment_durations_s"], float),
                waypoint_errors_m=np.asarray(info["waypoint_errors_m"], float),
                cost=dict(info["cost"]),
                solver=dict(info["solver"]),
                agl=dict(info["agl"]),
                altitude=dict(info.get("altitude", {})),
                terrain_z=terrain_z,
                clearance_z=clearance_z,
                waypoint_tolerance_m=float(info.get("waypoint_tolerance_m", 0.5)),
                warnings=list(info.get("warnings", [])),
                soft_max_height=info.get("soft_max_height"),
                diagnosis=info.get("diagnosis"),
                crs=info.get("crs"),
                origin=dict(info.get("origin", {})),
                mission=info.get("mission"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{pj}: missing or malformed entry ({exc})") from None


def _agl_nodes_from(info: dict[str, Any], x: np.ndarray, terrain_z: np.ndarray) -> np.ndarray:
    """Height above the clearance surface at the nodes, if stored, else above terrain."""
    nodes = info.get("nodes_clearance_agl_m")
    if nodes is not None and len(nodes) == x.shape[0]:
        return np.asarray(nodes, float)
    return x[:, S.idx("z")] - terrain_z


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    return obj


# --------------------------------------------------------------------------- #
# Dense clearance check
# --------------------------------------------------------------------------- #
class HermiteCurve:
    """C1 cubic Hermite curve through the plan's node positions, precomputed once.

    The tangent at an interior node is the weighted mean of the backward-Euler
    velocities of its two steps (the three-point derivative on an uneven
    grid); at the first and last node it is the node's own velocity (hover at
    the start, rest at the end).

    Parameters
    ----------
    t_nodes : numpy.ndarray, shape (n,)
        Node times [s], increasing.
    p_nodes, v_nodes : numpy.ndarray, shape (n, 3)
        Node positions [m] and backward-Euler velocities [m/s] (``v_i`` is the
        velocity over ``(t_{i-1}, t_i]``).
    """

    def __init__(self, t_nodes: np.ndarray, p_nodes: np.ndarray, v_nodes: np.ndarray) -> None:
        t_nodes = np.asarray(t_nodes, float)
        h = np.diff(t_nodes)
        tangent = np.array(v_nodes, dtype=float, copy=True)
        if t_nodes.size > 2:
            h0, h1 = h[:-1, None], h[1:, None]
            tangent[1:-1] = (h1 * v_nodes[1:-1] + h0 * v_nodes[2:]) / np.where(h0 + h1 > 0, h0 + h1, 1.0)
        p0, p1 = p_nodes[:-1], p_nodes[1:]
        m0, m1 = tangent[:-1] * h[:, None], tangent[1:] * h[:, None]
        # p(s) = c0 + c1 s + c2 s^2 + c3 s^3 on each step, s in [0, 1]
        self._c = np.stack([p0, m0, 3 * (p1 - p0) - 2 * m0 - m1, 2 * (p0 - p1) + m0 + m1], axis=1)
        self._t = t_nodes
        self._inv_h = np.where(h > 0, 1.0 / np.where(h > 0, h, 1.0), 0.0)

    def evaluate(self, k: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position [m] and velocity [m/s], shapes (m, 3), on steps ``k`` at fractions ``s`` (m,)."""
        c = self._c[k]
        sc = s[:, None]
        p = ((c[:, 3] * sc + c[:, 2]) * sc + c[:, 1]) * sc + c[:, 0]
        dp = (3 * c[:, 3] * sc + 2 * c[:, 2]) * sc + c[:, 1]
        return p, dp * self._inv_h[k][:, None]

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at times ``t`` (m,) [s], clamped to the plan."""
        tc = np.minimum(np.maximum(np.asarray(t, float), self._t[0]), self._t[-1])
        k = np.minimum(np.maximum(np.searchsorted(self._t, tc, side="right") - 1, 0), self._t.size - 2)
        return self.evaluate(k, (tc - self._t[k]) * self._inv_h[k])


def dense_path(
    t_nodes: np.ndarray, p_nodes: np.ndarray, v_nodes: np.ndarray, step_m: float = 0.1
) -> np.ndarray:
    """Points on the :class:`HermiteCurve` of the nodes no more than about ``step_m`` [m] apart, shape (m, 3)."""
    length = np.linalg.norm(np.diff(p_nodes, axis=0), axis=1)
    parts = [np.array([t_nodes[0]])]
    for i, d in enumerate(length):
        m = max(2, math.ceil(1.5 * d / step_m))
        parts.append(np.linspace(t_nodes[i], t_nodes[i + 1], m + 1)[1:])
    p, _ = HermiteCurve(t_nodes, p_nodes, v_nodes)(np.concatenate(parts))
    return p


def dense_clearance(
    terrain: Terrain, positions: np.ndarray, spacing_m: float | None = None
) -> tuple[float, np.ndarray]:
    """Minimum height above the raw DEM along a path, footprint included.

    The path between the given points is the straight segment (pass
    :func:`dense_path` points to check the curve the reference follows); it is
    resampled every ``spacing_m`` and
    each sample is compared with :meth:`Terrain.max_height_within` over the
    footprint radius: the highest of the spline surface and the bilinear raw
    DEM anywhere within the vehicle's radius.

    Parameters
    ----------
    terrain : Terrain
    positions : array_like, shape (n, 3)
        Points of the path [m], e.g. :func:`dense_path`'s.
    spacing_m : float, optional
        Resampling distance [m]; default a quarter of the grid spacing, at most 0.25 m.

    Returns
    -------
    min_agl : float
        Smallest height above the terrain within the footprint [m].
    where : numpy.ndarray, shape (3,)
        Position of that minimum [m].

    Raises
    ------
    ValueError
        No positions, a shape other than (n, 3), non-finite positions or
        ``spacing_m <= 0``.
    """
    positions = np.asarray(positions, float)
    if positions.ndim != 2 or positions.shape[0] < 1 or positions.shape[1] != 3:
        raise ValueError(f"dense_clearance: positions must have shape (n >= 1, 3), got {positions.shape}")
    if not np.all(np.isfinite(positions)):
        raise ValueError("dense_clearance: positions must be finite")
    grid = terrain.raw_grid if terrain.raw_grid is not None else terrain.grid
    res = min(grid.resolution)
    step = spacing_m if spacing_m is not None else min(0.25, res / 4)
    if not step > 0:
        raise ValueError(f"dense_clearance: spacing_m must be > 0, got {spacing_m}")
    seg = np.diff(positions, axis=0)
    m = np.maximum(1, np.ceil(np.linalg.norm(seg, axis=1) / step)).astype(int)
    # sample j of segment i at the fraction (j + 1) / m_i, all segments at once
    i = np.repeat(np.arange(seg.shape[0]), m)
    frac = (np.arange(i.size) - np.repeat(np.cumsum(m) - m, m) + 1) / m[i]
    p = np.vstack([positions[:1], positions[i] + frac[:, None] * seg[i]])
    agl = p[:, 2] - terrain.max_height_within(p[:, 0], p[:, 1], raw=True)
    k = int(np.argmin(agl))
    return float(agl[k]), p[k]


# --------------------------------------------------------------------------- #
# The planner
# --------------------------------------------------------------------------- #
_CASADI_OPENBLAS = "libcasadi-tp-openblas.so.0"
"""The soname MUMPS (and casadi's other plugins) link to in the Linux casadi wheel."""


MUMPS_QAMD_MAX_ROWS = 10_000
"""Largest KKT system (rows) ordered by QAMD; larger ones by AMF (see :func:`_mumps_ordering`)."""


def _mumps_ordering(n_w: int, lbg: np.ndarray, ubg: np.ndarray) -> int:
    """MUMPS fill-reducing ordering (ICNTL(7)) for IPOPT's KKT system of this NLP.

    The KKT system has a row per variable and equality, two per inequality
    (its slack and multiplier). MUMPS' own choice is QAMD where it finds
    quasi-dense rows (the per-segment steps of a mission with several
    segments), AMF otherwise, and METIS above 10^4 rows, where the time per
    segment rose from 8.9 to 18.5 ms from 8 to 16 segments of 20 nodes on the
    scaling run. Above 10^4 rows AMF is taken: its work per segment and
    iteration stays flat to 64 segments (QAMD took 14.2 ms per segment
    against AMF's 8.0 at 16 segments). Up to 10^4 rows QAMD is taken: on the
    paper's scenarios (7 600-9 200 rows) it does less work than AMF (scenario
    1 0.983 G instructions per solve against 1.052 G, the walls 1.919 and
    1.286 G against 2.224 and 1.651 G; callgrind).

    Parameters
    ----------
    n_w : int
        Number of NLP variables.
    lbg, ubg : numpy.ndarray, shape (n_g,)
        Constraint bounds as built (equal for equalities, +-inf where unbounded).

    Returns
    -------
    int
        6 (QAMD) up to :data:`MUMPS_QAMD_MAX_ROWS` rows, else 2 (AMF).
    """
    n_ineq = int(np.count_nonzero(lbg < ubg))
    rows = n_w + (lbg.size - n_ineq) + 2 * n_ineq
    return 6 if rows <= MUMPS_QAMD_MAX_ROWS else 2


@cache
def _single_threaded_mumps_blas() -> bool:
    """Run the OpenBLAS in the casadi wheel, MUMPS' BLAS, on one thread.

    MUMPS' fronts are far too small here for a second thread to pay: from
    32 segments on OpenBLAS used both cores for the same wall time, at twice
    the CPU time (the scaling run of ``bench_planner.py``). The setting is
    process-wide: it holds for every casadi plugin using that library
    (IPOPT/MUMPS, qpOASES, the LAPACK linear solvers). The copy already in
    the process is found by its soname, so the setting reaches the library
    MUMPS calls; left alone when ``OPENBLAS_NUM_THREADS``,
    ``GOTO_NUM_THREADS`` or ``OMP_NUM_THREADS`` is set, or off Linux. Called
    when an IPOPT planner NLP is built.

    Returns
    -------
    bool
        Whether the thread count was set.
    """
    if any(os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")):
        return False
    if not sys.platform.startswith("linux"):
        return False
    path = Path(ca.__file__).resolve().parent / _CASADI_OPENBLAS
    try:  # the loaded copy if there is one (its symbols stay local), else the one MUMPS will be given
        lib = ctypes.CDLL(_CASADI_OPENBLAS, mode=os.RTLD_NOLOAD)
    except (OSError, AttributeError):
        try:
            lib = ctypes.CDLL(str(path)) if path.is_file() else None
        except OSError:
            lib = None
    set_threads = getattr(lib, "openblas_set_num_threads", None)
    if set_threads is None:
        return False
    set_threads.argtypes = [ctypes.c_int]
    set_threads(1)
    return True


class TrajectoryPlanner:
    """Time-elastic-band terrain-following trajectory optimizer.

    Parameters
    ----------
    terrain : Terrain
        Terrain in the local frame; the height window and the terrain cost are
        measured above ``terrain.clearance``.
    vehicle : VehicleParams
        Vehicle; its planner model and :attr:`VehicleParams.planner_limits` are used.
    altitude : AltitudeConfig
        Height window h-, h+ and desired height above the clearance surface.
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
        self._cache: dict[_Shape, _Nlp] = {}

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
        """Hover at the first waypoint, ``desired_m`` above clearance, facing segment 1."""
        x0, y0 = waypoints[0]
        z0 = float(self.terrain.clearance_height(x0, y0)) + self.altitude.desired_m
        return S.pack(p=[x0, y0, z0], eta=[0.0, 0.0, self.headings(waypoints)[0]])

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
    def _build(self, shape: _Shape) -> _Nlp:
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
        hc = self._hc_sx
        g_parts: list[ca.SX] = []
        lbg: list[float] = []
        ubg: list[float] = []
        kinds: list[str] = []
        gnode: list[int] = []
        height_rows: list[int] = []
        init_rows: list[int] = []
        J_terms = {"terrain": 0, "time": 0, "accel": 0, "yaw": 0, "soft_max_height": 0}
        row = 0
        h_lo, h_hi = self.altitude.min_m, (np.inf if self.altitude.max_m is None else self.altitude.max_m)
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
        h_all = ca.SX.sym("h_terrain", 1, M)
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
                pz = xi[S.idx("z")]
                hgt = pz - h_all[i - 1]
                hrow = con(hgt - (SL[i] if shape.soft else 0), h_lo, h_hi, "height_window", i)
                height_rows.append(hrow)
                ng_i += 1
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
                J_terms["terrain"] += dti * k_tf * (hgt - p_hdes) ** 2
                J_terms["time"] += dti * k_time
                J_terms["accel"] += dti * k_a * ca.dot(a, a)
                J_terms["yaw"] += dti * k_psi * (xi[S.idx("yaw")] - p_psi[k]) ** 2
                if shape.soft:
                    J_terms["soft_max_height"] += rho * SL[i]
            else:
                init_rows.append(con(X[0], 0.0, 0.0, [f"initial_state[{S.labels[j]}]" for j in X_VARS], 0))
                ng_i += NXV
            ng_st.append(ng_i)

        w = ca.vertcat(*w_parts)
        g_h = ca.vertcat(*g_parts)
        J_h = sum(J_terms.values())
        if shape.solver == "fatrop":
            # fatrop differentiates the NLP itself: through the NumPy heights whose
            # derivatives are the cached gradient and Hessian
            h_solve = hc.differentiable(pxy[0, :], pxy[1, :])
        else:
            # IPOPT differentiates nothing itself (the derivatives are assembled below), so
            # its cost and constraints take the heights from the NumPy evaluation too: one
            # evaluation then serves f, g and the derivatives at a point
            h_solve = hc.derivatives(pxy[0, :], pxy[1, :], 0)
        J, g, terms_h = ca.substitute([J_h, g_h, ca.vertcat(*J_terms.values())], [h_all], [h_solve])
        nlp = {"x": w, "p": P, "f": J, "g": g}
        opts: dict[str, Any] = {}
        callback = None
        if shape.solver == "ipopt":
            opts = {
                "ipopt": {
                    "print_level": 0,
                    "max_iter": cfg.max_iter,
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
                    "mumps_pivot_order": _mumps_ordering(int(w.numel()), np.asarray(lbg), np.asarray(ubg)),
                    "sb": "yes",
                },
                "print_time": False,
                # no parameter sensitivities, no nlp_grad: nothing may differentiate the heights
                "calc_lam_p": False,
                "no_nlp_grad": True,
            }
            opts.update(self._derivatives(w, P, J_h, g_h, h_all, pxy, ix))
            if self.progress is not None:
                callback = _Progress("planner_progress", int(w.numel()), int(g.numel()), int(P.numel()))
                opts["iteration_callback"] = callback
            _single_threaded_mumps_blas()
            solver = ca.nlpsol("planner", "ipopt", nlp, opts)
        elif shape.solver == "fatrop":
            opts = {
                "structure_detection": "manual",
                "N": M,
                "nx": nx_st,
                "nu": nu_st,
                "ng": ng_st,
                "print_time": False,
                "fatrop": {"print_level": 0, "max_iter": cfg.max_iter, "tol": cfg.tol, "mu_init": 1e-3},
            }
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
            heights=(J_h, g_h, h_all, pxy, hc),
        )

    def _derivatives(
        self, w: ca.SX, P: ca.SX, J: ca.SX, g: ca.SX, h: ca.SX, pxy: ca.SX, ix: np.ndarray
    ) -> dict[str, ca.Function]:
        """IPOPT's derivative functions with the terrain's chain rule written out.

        ``J`` and ``g`` depend on ``w`` and on the heights ``h`` (1, M) below
        nodes 1..M, ``h_i = H(x_i, y_i)``. With ``Jh = dh/dw`` (dH/dx, dH/dy of
        each node) and ``L = lam_f J + lam_g' g``::

            dg/dw   = g_w + g_h Jh
            dJ/dw   = J_w + Jh' J_h
            d2L/dw2 = L_ww + Jh' L_hh Jh + L_wh Jh + (L_wh Jh)' + sum_i L_h,i d2H_i

        Everything but one call of the mapped terrain derivatives
        (:meth:`TerrainEvaluator.derivatives`) is SX. Letting casadi
        differentiate through casadi's interpolant instead evaluated the
        terrain derivatives once per colour of the Jacobian and Hessian (the
        Hessian took about 2.5x longer on scenario 1). Checked against casadi's
        own AD through its spline to 1e-10 in the tests.

        Returns
        -------
        dict
            ``hess_lag``, ``jac_g``, ``grad_f`` for ``nlpsol('ipopt')`` options.
        """
        M = int(h.numel())
        hv = ca.vec(h)
        d = self._hc_sx.derivatives(pxy[0, :], pxy[1, :], 2)  # (6, M) for the Hessian
        d1 = self._hc_sx.derivatives(pxy[0, :], pxy[1, :], 1)  # (3, M) for first derivatives
        n_w = int(w.numel())
        cols_x = ix[1:, S.idx("x")].tolist()
        cols_y = ix[1:, S.idx("y")].tolist()

        def jh(dd: ca.SX) -> ca.SX:
            out = ca.SX(M, n_w)
            for i in range(M):
                out[i, cols_x[i]] = dd[1, i]
                out[i, cols_y[i]] = dd[2, i]
            return out

        Jh, Jh1 = jh(d), jh(d1)

        def at_terrain(*ex: ca.SX, dd: ca.SX = d) -> list[ca.SX]:
            return ca.substitute(list(ex), [hv], [ca.vec(dd[0, :])])

        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", g.numel())
        lag = lam_f * J + ca.dot(lam_g, g)
        L_ww, L_w = ca.hessian(lag, w)
        L_h = ca.gradient(lag, hv)
        L_hh = ca.jacobian(L_h, hv)
        L_wh = ca.jacobian(L_w, hv)
        T = ca.SX(n_w, n_w)
        for i in range(M):
            lh = L_h[i]
            T[cols_x[i], cols_x[i]] = lh * d[3, i]
            T[cols_x[i], cols_y[i]] = lh * d[4, i]
            T[cols_y[i], cols_x[i]] = lh * d[4, i]
            T[cols_y[i], cols_y[i]] = lh * d[5, i]
        cross = L_wh @ Jh
        (H,) = at_terrain(ca.triu(L_ww + Jh.T @ (L_hh @ Jh) + cross + cross.T + T))
        g_val, jac = at_terrain(g, ca.jacobian(g, w) + ca.jacobian(g, hv) @ Jh1, dd=d1)
        f_val, grad = at_terrain(J, ca.gradient(J, w) + Jh1.T @ ca.gradient(J, hv), dd=d1)
        return {
            "hess_lag": ca.Function(
                "nlp_hess_l", [w, P, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]
            ),
            "jac_g": ca.Function("nlp_jac_g", [w, P], [g_val, jac], ["x", "p"], ["g", "jac_g_x"]),
            "grad_f": ca.Function("nlp_grad_f", [w, P], [f_val, grad], ["x", "p"], ["f", "grad_f_x"]),
        }

    def _shape(self, nodes: tuple[int, ...], soft: bool) -> _Shape:
        return _Shape(nodes=tuple(int(n) for n in nodes), solver=self.config.solver, soft=soft)

    def nlp_for(self, nodes: tuple[int, ...], soft: bool) -> _Nlp:
        """The NLP for this shape, built on first use and cached."""
        shape = self._shape(nodes, soft)
        if shape not in self._cache:
            self._cache[shape] = self._build(shape)
        return self._cache[shape]

    # -- initial guess ------------------------------------------------------ #
    def initial_guess(self, nlp: _Nlp, waypoints: np.ndarray, x0: np.ndarray) -> np.ndarray:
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
        psi = self.headings(waypoints)
        xy = np.zeros((M + 1, 2))
        z = np.zeros(M + 1)
        dt = np.zeros(M + 1)
        seg = np.zeros(M + 1, int)
        h_des = self.altitude.desired_m
        res = min(self.terrain.clearance.grid.resolution)
        for k in range(K):
            n = int(b[k + 1] - b[k])
            a, e = waypoints[k], waypoints[k + 1]
            d = float(np.linalg.norm(e - a))
            nf = int(min(max(20 * n, math.ceil(4 * d / res)), 50_000))
            s_f = np.linspace(0.0, 1.0, nf + 1)
            xy_f = a + s_f[:, None] * (e - a)
            z_f = self.terrain.clearance_height(xy_f[:, 0], xy_f[:, 1]) + h_des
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
    def _params(self, waypoints: np.ndarray, soft_penalty: float) -> np.ndarray:
        wts = self.config.weights
        return np.concatenate(
            [
                waypoints[1:].ravel(),  # column-major (2, K): x1, y1, x2, y2, ...
                self.headings(waypoints),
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
        mode = self.config.soft_max_height
        has_max = self.altitude.max_m is not None
        soft_first = has_max and mode == "always"
        attempts: list[dict[str, Any]] = []
        plan = self._attempt(wp, x0, nodes, soft_first, warm_start, attempts)
        if not plan.ok and has_max and mode == "auto" and not soft_first:
            plan = self._attempt(wp, x0, nodes, True, warm_start, attempts)
        plan.solver["attempts"] = attempts
        dense = plan.agl["dense_min_m"]
        if plan.ok and dense < self.altitude.min_m - DENSE_TOLERANCE_M:
            at = plan.agl["dense_min_at"]
            msg = (
                f"between nodes the path comes to {dense:.2f} m above the terrain (h- = {self.altitude.min_m} m) "
                f"at x {at[0]:.1f} m, y {at[1]:.1f} m, z {at[2]:.1f} m; more nodes per segment would help"
            )
            plan.warnings.append(msg)
            warnings.warn(msg, DenseClearanceWarning, stacklevel=2)
        if plan.soft_max_height and plan.soft_max_height.get("max_excess_m", 0.0) > 1e-3:
            s = plan.soft_max_height
            msg = (
                f"h+ = {self.altitude.max_m} m could not be held: relaxed at {s['nodes_exceeded']} nodes, "
                f"by up to {s['max_excess_m']:.2f} m at node {s['worst_node']} "
                f"(x {s['worst_at'][0]:.1f} m, y {s['worst_at'][1]:.1f} m, t {s['worst_t_s']:.1f} s)"
            )
            plan.warnings.append(msg)
            warnings.warn(msg, SoftMaxHeightWarning, stacklevel=2)
        return plan

    def _attempt(
        self,
        wp: np.ndarray,
        x0: np.ndarray,
        nodes: tuple[int, ...],
        soft: bool,
        warm_start: Plan | None,
        attempts: list[dict[str, Any]],
    ) -> Plan:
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
            w0 = self.initial_guess(nlp, wp, x0)
        p = self._params(wp, self.config.soft_penalty)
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
            sol = solver(x0=w0, p=p, lbx=nlp.lbx, ubx=nlp.ubx, lbg=lbg, ubg=ubg, **duals)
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
        plan = self._make_plan(nlp, wopt, gopt, p, lbg, ubg, status, ret, stats, solve_time, wp)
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
    ) -> Plan:
        M = int(nlp.bounds_nodes[-1])
        X = w[nlp.ix]
        Uu = np.zeros((M + 1, NU))
        Uu[1:] = w[nlp.iu[1:]]
        Uu[0] = Uu[1]
        dt = w[nlp.idt[1:]]
        t = np.concatenate([[0.0], np.cumsum(dt)])
        b = nlp.bounds_nodes
        seg_dur = np.array([t[b[k + 1]] - t[b[k]] for k in range(len(b) - 1)])
        wp_err = np.linalg.norm(X[b[1:], :2] - wp[1:], axis=1)
        terrain_z = self.terrain.height(X[:, 0], X[:, 1])
        clear_z = self.terrain.clearance_height(X[:, 0], X[:, 1])
        agl_c = X[:, S.idx("z")] - clear_z
        terms = np.asarray(nlp.terms(w, p)).ravel()
        names = ("terrain", "time", "accel", "yaw", "soft_max_height")
        cost = {n: float(v) for n, v in zip(names, terms, strict=True)}
        cost["total"] = float(np.sum(terms))
        dense_min, dense_at = dense_clearance(self.terrain, dense_path(t, X[:, S.sl("p")], X[:, S.sl("v")]))
        agl = {
            "surface": "clearance" if self.terrain.footprint_radius_m > 0 else "terrain",
            "min_m": float(np.min(agl_c[1:])),
            "max_m": float(np.max(agl_c[1:])),
            "rms_error_m": float(np.sqrt(np.mean((agl_c[1:] - self.altitude.desired_m) ** 2))),
            "min_above_terrain_m": float(np.min(X[1:, S.idx("z")] - terrain_z[1:])),
            "dense_min_m": dense_min,
            "dense_min_at": [float(v) for v in dense_at],
            "footprint_radius_m": float(self.terrain.footprint_radius_m),
        }
        soft_info = None
        if nlp.shape.soft:
            h_hi = self.altitude.max_m if self.altitude.max_m is not None else np.inf
            excess = np.maximum(agl_c[1:] - h_hi, 0.0)
            worst = int(np.argmax(excess)) + 1
            soft_info = {
                "used": True,
                "max_excess_m": float(np.max(excess)),
                "nodes_exceeded": int(np.sum(excess > 1e-3)),
                "worst_node": worst,
                "worst_at": [float(v) for v in X[worst, :3]],
                "worst_t_s": float(t[worst]),
                "exceeded_nodes": [int(i) + 1 for i in np.flatnonzero(excess > 1e-3)],
            }
        plan = Plan(
            status=status,
            t=t,
            x=X,
            u=Uu,
            waypoints=wp.copy(),
            nodes_per_segment=list(nlp.shape.nodes),
            segment_durations_s=seg_dur,
            waypoint_errors_m=wp_err,
            cost=cost,
            solver={
                "name": nlp.shape.solver,
                "iterations": int(stats.get("iter_count", -1)),
                "solve_time_s": solve_time,
                "build_time_s": nlp.build_time_s,
                "return_status": ret,
                "soft_max_height": nlp.shape.soft,
                "variables": nlp.n_w,
                "constraints": nlp.n_g,
            },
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
        if status == "failed":
            plan.diagnosis = self._diagnose(nlp, w, g, lbg, ubg, ret, X, t)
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
    ) -> dict[str, Any]:
        """Most violated constraint of the last iterate (constraints and bounds)."""
        viol_g = np.maximum(np.maximum(lbg - g, g - ubg), 0.0)
        viol_x = np.maximum(np.maximum(nlp.lbx - w, w - nlp.ubx), 0.0)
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


# --------------------------------------------------------------------------- #
# Mission-level entry points (CLI, examples and tests share these)
# --------------------------------------------------------------------------- #
def mission_terrain(mission: Mission) -> Terrain:
    """The terrain of a mission (:func:`terrainflight.terrain.load_terrain`)."""
    from terrainflight.terrain import load_terrain

    return load_terrain(mission)


def mission_waypoints(mission: Mission, terrain: Terrain) -> np.ndarray:
    """Local waypoints (K+1, 2) [m] of a mission on its terrain."""
    if terrain.waypoints_local is not None:
        return np.asarray(terrain.waypoints_local, float)
    return terrain.to_local(mission.waypoints.points, mission.waypoints.crs)


def plan_mission(
    mission: Mission,
    terrain: Terrain | None = None,
    progress: Callable[[int, float, float], None] | None = None,
) -> Plan:
    """Plan a mission (does not raise on non-convergence; check ``plan.status``)."""
    terrain = mission_terrain(mission) if terrain is None else terrain
    wp = mission_waypoints(mission, terrain)
    planner = TrajectoryPlanner(
        terrain, mission.vehicle_params(), mission.altitude, mission.planner, progress
    )
    plan = planner.solve(wp)
    plan.mission = mission.model_dump(mode="json")
    return plan


def write_failed_iterate(plan: Plan, out_dir: str | Path) -> Path:
    """Save a failed plan's last iterate and diagnosis to ``out_dir/failed_iterate.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "failed_iterate.json"
    data = {
        "status": plan.status,
        "diagnosis": _jsonable(plan.diagnosis),
        "solver": _jsonable(plan.solver),
        "nodes_per_segment": plan.nodes_per_segment,
        "waypoints_local_m": plan.waypoints.tolist(),
        "state_layout": list(S.labels),
        "input_layout": list(U.labels),
        "t": _jsonable(plan.t),
        "x": _jsonable(plan.x),
        "u": _jsonable(plan.u),
    }
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")
    return path


def run_plan(
    mission: Mission,
    out_dir: str | Path,
    progress: Callable[[int, float, float], None] | None = None,
) -> Plan:
    """Plan a mission and write ``plan.json``, ``trajectory.csv``, ``terrain.npz``.

    Raises
    ------
    MethodFailure
        When the solver does not converge; ``failed_iterate.json`` is written
        to ``out_dir`` first and the message carries the diagnosis.
    """
    plan = require_ok(plan_mission(mission, progress=progress), out_dir)
    plan.write(out_dir)
    return plan


def require_ok(plan: Plan, out_dir: str | Path) -> Plan:
    """Return ``plan`` if it can be flown; else save its last iterate and raise.

    Raises
    ------
    MethodFailure
        With the solver's diagnosis, after ``out_dir/failed_iterate.json`` is written.
    """
    if not plan.ok:
        path = write_failed_iterate(plan, out_dir)
        diag = plan.diagnosis or {}
        raise MethodFailure(
            f"trajectory optimization failed: {diag.get('message', plan.status)}; last iterate in {path}"
        )
    return plan


__all__ = [
    "TRAJECTORY_COLUMNS",
    "DenseClearanceWarning",
    "Plan",
    "SoftMaxHeightWarning",
    "TerrainEvaluator",
    "TrajectoryPlanner",
    "dense_clearance",
    "mission_terrain",
    "mission_waypoints",
    "plan_mission",
    "require_ok",
    "run_plan",
    "write_failed_iterate",
]
