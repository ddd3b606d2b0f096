"""The planner's result: :class:`Plan`, its typed summaries and the Hermite curve that samples it.

The summaries (:class:`SolverSummary`, :class:`PlanAglSummary`, :class:`PlanCost`,
:class:`SoftMaxHeightSummary`, :class:`PlanDiagnosis`) are frozen dataclasses whose field names
are the keys of their ``plan.json`` sections; the file is written and read by
:mod:`terrainflight.io.plan_files`, which gives every field an older file lacks its default.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from typing import Any, Literal

import numpy as np

from terrainflight.planning.iterate import PlanIterate
from terrainflight.terrain.model import Terrain
from terrainflight.vehicles.dynamics import PLANNER_STATE

S = PLANNER_STATE

PlanStatus = Literal["optimal", "acceptable", "failed"]

_OMIT_NONE = {"omit_none": True}
"""Field metadata: no key in ``plan.json`` while the value is None (a key only some plans have)."""


# --------------------------------------------------------------------------- #
# Plan summaries
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class RelaxedHPlus:
    """Where h+ was relaxed before solving (``planner.soft_max_height``).

    Attributes
    ----------
    mode : str
        ``auto``, ``always`` or ``never``.
    form : str
        How h+ was relaxed: ``ceiling`` (its hard row raised where the window is empty),
        ``slack`` (a priced slack) or ``held`` (nowhere).
    nodes, segments : tuple of int
        The nodes where h+ was relaxed and the segments they lie in.
    raised_m : tuple of float
        The ceiling above h+ at those nodes [m] (0 where a slack relaxes h+).
    """

    mode: str = "auto"
    form: str = "held"
    nodes: tuple[int, ...] = ()
    segments: tuple[int, ...] = ()
    raised_m: tuple[float, ...] = ()


@dataclass(frozen=True)
class SolverSummary:
    """How the plan was solved: the ``solver`` section of ``plan.json``.

    Attributes
    ----------
    name : str
        Back-end (``planner.solver``).
    iterations : int
        Iterations of the solve (a windowed plan: of all its windows); -1 if unknown.
    solve_time_s, solve_cpu_s, build_time_s : float or None
        Wall and CPU time of the solve and the time to build the NLP [s].
    return_status : str
        The solver's return status (a windowed plan: how many windows).
    soft_max_height : bool
        Whether h+ was soft anywhere.
    variables, constraints : int or None
        Size of the NLP (None for a windowed plan).
    warm_start : str or None
        ``primal-dual``, ``primal`` or ``none`` (a full solve only).
    warm_build_time_s : float or None
        Time to build the warm-started solver [s] (a primal-dual warm start only).
    wall_time_s, cpu_time_s : float or None
        Wall and CPU time of a windowed plan, all windows together [s].
    windows : tuple of mapping or None
        A windowed plan's windows (segments, solves, iterations, times, where h+ was relaxed,
        how each was started), JSON data.
    windows_solved_twice : int or None
        Windows solved more than once (a windowed plan).
    attempts : tuple of mapping
        Every solve (soft or not, rows dropped, return status, iterations, times), JSON data.
    h_max_rows_dropped : int or None
        ``height_max`` rows left out of the NLP (a full solve only).
    relaxed_h_plus : RelaxedHPlus or None
        Where h+ was relaxed before solving (None in older files).
    extra : mapping
        Further keys of the section (what a newer planner adds), kept as they are.
    """

    name: str = ""
    iterations: int = -1
    solve_time_s: float | None = None
    solve_cpu_s: float | None = None
    build_time_s: float | None = None
    wall_time_s: float | None = field(default=None, metadata=_OMIT_NONE)
    cpu_time_s: float | None = field(default=None, metadata=_OMIT_NONE)
    return_status: str = ""
    soft_max_height: bool = False
    variables: int | None = None
    constraints: int | None = None
    warm_start: str | None = field(default=None, metadata=_OMIT_NONE)
    warm_build_time_s: float | None = field(default=None, metadata=_OMIT_NONE)
    windows: tuple[Mapping[str, Any], ...] | None = field(default=None, metadata=_OMIT_NONE)
    windows_solved_twice: int | None = field(default=None, metadata=_OMIT_NONE)
    attempts: tuple[Mapping[str, Any], ...] = ()
    h_max_rows_dropped: int | None = field(default=None, metadata=_OMIT_NONE)
    relaxed_h_plus: RelaxedHPlus | None = field(default=None, metadata=_OMIT_NONE)
    extra: Mapping[str, Any] = field(default_factory=dict, metadata={"spread": True})

    def updated(self, **entries: Any) -> SolverSummary:
        """A copy with ``entries`` set: the fields' by name, any other key kept in ``extra``.

        Lets the planner add what it learns after a solve (attempts, warm start, ...) to a
        frozen summary, and keeps a key no field names instead of losing it.
        """
        names = {f.name for f in fields(self)} - {"extra"}
        known = {k: v for k, v in entries.items() if k in names}
        extra = {**self.extra, **{k: v for k, v in entries.items() if k not in names}}
        return replace(self, **known, extra=extra)


@dataclass(frozen=True)
class PlanAglSummary:
    """Heights of the plan's nodes (node 0, the start, excluded): the ``agl`` section of ``plan.json``.

    Attributes
    ----------
    surface : str
        What ``min_m``, ``max_m``, ``rms_error_m`` are above: ``clearance`` (the footprint
        clearance surface, with a footprint) or ``terrain``.
    min_m, max_m, rms_error_m : float or None
        Lowest and highest height above that surface (h-) and RMS of it minus the desired
        height [m].
    ground_min_m, ground_max_m, ground_rms_error_m : float or None
        The same above the ground below (the surface planned on: what h+ and the desired
        height refer to) [m].
    min_above_terrain_m : float or None
        Lowest height above the ground below the centre [m].
    dense_min_m : float or None
        Lowest height above the clearance of the raw DEM with the footprint on a dense
        resampling of the path [m] (None or NaN when not checked: a window of a windowed plan).
    dense_min_at : tuple of float
        Where that minimum is (x, y, z) [m].
    footprint_radius_m : float
        The vehicle's footprint radius [m].
    raw_min_m, raw_max_m, raw_rms_error_m : float or None
        The same above the raw DEM (its samples interpolated bilinearly, no spline) [m]; the
        window holds there within the surface's departure from it. None in older files.
    raw_departure_max_m : float or None
        Largest distance between the surface planned on (the ground below) and the raw DEM
        under the path, at the nodes and along the dense resampling [m]; at most
        :data:`~terrainflight.terrain.surface.RAW_TOLERANCE_M` on a DEM fitted as it is.
    """

    surface: str = "terrain"
    min_m: float | None = None
    max_m: float | None = None
    rms_error_m: float | None = None
    ground_min_m: float | None = None
    ground_max_m: float | None = None
    ground_rms_error_m: float | None = None
    min_above_terrain_m: float | None = None
    dense_min_m: float | None = None
    dense_min_at: tuple[float | None, ...] = ()
    footprint_radius_m: float = 0.0
    raw_min_m: float | None = field(default=None, metadata=_OMIT_NONE)
    raw_max_m: float | None = field(default=None, metadata=_OMIT_NONE)
    raw_rms_error_m: float | None = field(default=None, metadata=_OMIT_NONE)
    raw_departure_max_m: float | None = field(default=None, metadata=_OMIT_NONE)


@dataclass(frozen=True)
class PlanCost:
    """The cost terms of the plan (Eq. 11, 14, 15 and the h+ penalty): the ``cost`` section.

    Attributes
    ----------
    terrain, time, accel, yaw : float or None
        The terms of the objective (None in a file without them).
    soft_max_height : float
        The soft-h+ penalty (0 where h+ was held).
    leg_corridor : float or None
        The cost of the distance from the legs beyond the waypoint tolerance and beyond
        ``planner.leg_corridor_m`` (None in a file written before the term existed: left out of it
        while None).
    total : float or None
        Their sum.
    """

    terrain: float | None = None
    time: float | None = None
    accel: float | None = None
    yaw: float | None = None
    soft_max_height: float = 0.0
    leg_corridor: float | None = field(default=None, metadata={"omit_none": True})
    total: float | None = None


@dataclass(frozen=True)
class SoftMaxHeightSummary:
    """Where a soft h+ was exceeded: the ``soft_max_height`` section (None while h+ is hard).

    Attributes
    ----------
    used : bool
        h+ was soft.
    max_excess_m : float
        Largest height above h+ over the ground below [m].
    nodes_exceeded : int
        Nodes more than 1 mm above h+.
    worst_node, worst_segment : int
        Node of the largest excess and its segment.
    worst_at : tuple of float
        Its position (x, y, z) [m].
    worst_t_s : float
        Its time [s].
    worst_window_gap_m : float or None
        How far h- above the clearance surface lies above h+ there [m] (> 0: the window is
        empty).
    exceeded_nodes, exceeded_segments : tuple of int
        The nodes above h+ and their segments.
    empty_window_nodes : int
        Nodes where the window is empty.
    """

    used: bool = True
    max_excess_m: float = 0.0
    nodes_exceeded: int = 0
    worst_node: int = 0
    worst_segment: int = 0
    worst_at: tuple[float, ...] = ()
    worst_t_s: float = 0.0
    worst_window_gap_m: float | None = None
    exceeded_nodes: tuple[int, ...] = ()
    exceeded_segments: tuple[int, ...] = ()
    empty_window_nodes: int = 0


@dataclass(frozen=True)
class PlanDiagnosis:
    """Why a solve failed: its most violated constraint or bound (the ``diagnosis`` section).

    Attributes
    ----------
    solver_status : str
        The solver's return status.
    constraint : str
        Name of the most violated row or bound (``none`` if none is violated).
    node : int
        Its node.
    t_s : float or None
        The node's time [s].
    position_m : tuple of float
        The node's position (x, y, z) [m].
    violation : float or None
        By how much it is violated (the row's units).
    max_constraint_violation : float or None
        The largest violation of any row or bound.
    message : str
        One line saying all this, for the user.
    window_segments : tuple of int or None
        The segments of the window that failed (a windowed plan).
    """

    solver_status: str = ""
    constraint: str = "none"
    node: int = 0
    t_s: float | None = None
    position_m: tuple[float, ...] = ()
    violation: float | None = None
    max_constraint_violation: float | None = None
    message: str = ""
    window_segments: tuple[int, ...] | None = field(default=None, metadata=_OMIT_NONE)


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
        States in :data:`~terrainflight.vehicles.dynamics.PLANNER_STATE` layout.
    u : numpy.ndarray, shape (n, 7)
        Inputs in :data:`~terrainflight.vehicles.dynamics.PLANNER_INPUT` layout; ``u[i]``
        acts over ``(t[i-1], t[i]]`` (backward Euler); ``u[0] = u[1]``.
    waypoints : numpy.ndarray, shape (K+1, 2)
        Local waypoints [m]; the first is the start.
    nodes_per_segment : list of int
        Collocation nodes N_k per segment.
    segment_durations_s : numpy.ndarray, shape (K,)
        Delta T_k [s].
    waypoint_errors_m : numpy.ndarray, shape (K,)
        Horizontal distance of node ``b_k`` from waypoint ``k`` [m].
    cost : PlanCost
        The cost terms.
    solver : SolverSummary
        How it was solved.
    agl : PlanAglSummary
        Heights at the nodes above the clearance surface, the ground below and the raw DEM,
        and the dense re-check against the raw DEM with the footprint.
    altitude : dict
        The window used: ``desired_m``, ``min_m``, ``max_m``.
    terrain_z, clearance_z : numpy.ndarray, shape (n,)
        Terrain and clearance surface heights below each node [m].
    soft_max_height : SoftMaxHeightSummary or None
        Where a soft h+ was exceeded; None while h+ was held everywhere.
    diagnosis : PlanDiagnosis or None
        Why the solve failed; None for a plan that can be flown.
    iterate : PlanIterate or None
        The solver's last primal-dual iterate (a warm start of the same NLP); None for a
        stitched windowed plan, whose iterate no single NLP holds, and for a loaded plan.
    """

    status: PlanStatus
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    waypoints: np.ndarray
    nodes_per_segment: list[int]
    segment_durations_s: np.ndarray
    waypoint_errors_m: np.ndarray
    cost: PlanCost
    solver: SolverSummary
    agl: PlanAglSummary
    altitude: dict[str, float | None]
    terrain_z: np.ndarray
    clearance_z: np.ndarray
    waypoint_tolerance_m: float = 0.5
    warnings: list[str] = field(default_factory=list)
    soft_max_height: SoftMaxHeightSummary | None = None
    diagnosis: PlanDiagnosis | None = None
    crs: str | None = None
    origin: dict[str, float | None] = field(
        default_factory=lambda: {"x": 0.0, "y": 0.0, "lon": None, "lat": None}
    )
    mission: dict[str, Any] | None = None
    terrain: Terrain | None = field(default=None, repr=False)
    iterate: PlanIterate | None = field(default=None, repr=False)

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
