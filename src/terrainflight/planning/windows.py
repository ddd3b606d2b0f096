"""Windowed (receding-horizon) planning of long missions.

A mission of many segments is planned as a chain of small NLPs: a window of
``planner.window_segments`` segments is solved from the current state; its first
``planner.window_commit`` segments are kept; the state at the last kept waypoint
node -- position, velocity, attitude and rates, the whole state -- is the fixed
initial state (Eq. 16) of the next window, which starts there. The last window
runs to the end of the mission and keeps Eq. 16's final bounds (at rest); the
others leave their last node free (ordinary state bounds), so a window does not
plan to stop where the mission goes on.

What the full problem guarantees holds for the stitched plan:

- every kept node is a node of a solved window, so the height window, the speed
  limit, the box bounds and the dynamics (Eq. 9, 12, 17, 18) hold at every node,
  and every waypoint node lies within the waypoint tolerance (Eq. 10);
- a join is a node of both windows with the same state, so position, velocity
  and attitude are continuous there (exactly, not to a tolerance);
- h+ is relaxed where the window is empty by the ceiling of every node's height row
  (:func:`~terrainflight.planning.formulation.ceiling_lift`, a function of the node's
  position known before solving), and the stitched plan reports where and by how much;
  every window is solved once;
- the dense raw-DEM check runs on the stitched trajectory, as on a full plan.

The windows are solved one after the other: each starts where the previous one
was cut, so none is independent of the one before it. Its first segments are the
previous window's last ones (the overlap: planned but not kept there), and they
start from that window's solution -- states, inputs and node steps -- instead of
the straight-line guess; only the segments new to the window start from the
guess. (Primal only: the multipliers of the overlap alone are no warm start for
IPOPT's whole-problem warm-start mode.) The work grows with the
number of windows, i.e. linearly in the mission, and each window's NLP has a
few hundred nodes whatever the mission's length (the figures are in
docs/planner.md).
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any, Protocol

import numpy as np

from terrainflight.config import PlannerConfig
from terrainflight.planning.assessment import TrajectoryAssessment
from terrainflight.planning.iterate import ProblemShape
from terrainflight.planning.plan import Plan, RelaxedHPlus, SolverSummary
from terrainflight.vehicles.dynamics import PLANNER_INPUT, PLANNER_STATE


class WindowPlanner(Protocol):
    """What the windowed solve uses of the planner (:class:`~terrainflight.planning.nlp.TrajectoryPlanner`,
    which calls it: a protocol here, so that this module does not import the one that imports it)."""

    config: PlannerConfig
    assessment: TrajectoryAssessment

    def headings(self, waypoints: np.ndarray) -> np.ndarray: ...
    def cached_shapes(self) -> list[ProblemShape]: ...
    def release(self, shape: ProblemShape) -> None: ...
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
    ) -> Plan: ...


S = PLANNER_STATE
U = PLANNER_INPUT


def window_starts(segments: int, window: int, commit: int) -> list[tuple[int, int, int]]:
    """The windows of a mission: ``(first segment, end segment, segments kept)`` each.

    Every window but the last keeps ``commit`` segments; the last one runs to the end and
    keeps all of its segments.
    """
    out = []
    k = 0
    while k < segments:
        end = min(k + window, segments)
        keep = end - k if end == segments else commit
        out.append((k, end, keep))
        k += keep
    return out


def solve_windowed(
    planner: WindowPlanner,
    wp: np.ndarray,
    x0: np.ndarray,
    nodes: tuple[int, ...],
    warm_overlap: bool = True,
) -> Plan:
    """Plan ``wp`` window by window and stitch the kept parts into one :class:`Plan`.

    Parameters
    ----------
    planner : WindowPlanner
        The planner; its config gives ``window_segments`` and ``window_commit``.
    wp : numpy.ndarray, shape (K+1, 2)
        Local waypoints [m].
    x0 : numpy.ndarray, shape (15,)
        Initial state.
    nodes : tuple of int
        Nodes per segment of the whole mission (each window takes its own).
    warm_overlap : bool
        Start each window's overlap with its predecessor from the predecessor's solution
        (False: every window from the straight-line guess, for comparison).

    Returns
    -------
    Plan
        The stitched plan; ``solver.windows`` lists every window (segments,
        solves (always 1), iterations, solve and CPU time, build time, where h+ was
        relaxed, how it was started), ``solver.windows_solved_twice`` counts the
        windows solved more than once (0). A window that fails ends the chain: the
        plan is then 'failed' with that window's diagnosis.
    """
    cfg = planner.config
    psi_all = planner.headings(wp)
    chunks_t: list[np.ndarray] = [np.zeros(1)]
    chunks_x: list[np.ndarray] = [np.asarray(x0, float)[None, :]]
    chunks_u: list[np.ndarray] = []
    info: list[dict[str, Any]] = []
    attempts: list[dict[str, Any]] = []
    x = np.asarray(x0, float)
    t_end = 0.0
    soft = False
    status = "optimal"
    failed: Plan | None = None
    kept_nodes: list[int] = []
    relaxed: list[int] = []
    raised: list[float] = []
    form = "held"
    prefix: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    t_start, c_start = time.perf_counter(), time.process_time()
    plan_windows = window_starts(len(nodes), cfg.window_segments, cfg.window_commit)
    for n, (k, end, keep) in enumerate(plan_windows):
        last = end == len(nodes)
        sub_nodes = tuple(nodes[k:end])
        # keep only the NLPs the next windows can reuse: memory stays that of one window
        wanted = {tuple(nodes[a:e]) for a, e, _ in plan_windows[n : n + 2]}
        for shape in planner.cached_shapes():
            if shape.nodes not in wanted:
                planner.release(shape)
        # the stitched plan is checked once, below
        part = planner.solve_fixed(
            wp[k : end + 1],
            x,
            sub_nodes,
            psi=psi_all[k:end],
            free_end=not last,
            dense_check=False,
            start_prefix=prefix if warm_overlap else None,
        )
        soft = soft or part.solver.soft_max_height
        tries = list(part.solver.attempts)
        attempts += tries
        first = int(sum(kept_nodes))  # node 0 of this window in the stitched plan
        rel = part.solver.relaxed_h_plus
        assert rel is not None  # solve_fixed records it
        form = rel.form
        where = [first + i for i in rel.nodes]
        kept_where = [j for j, i in enumerate(where) if i <= first + int(sum(sub_nodes[:keep]))]
        relaxed += [where[j] for j in kept_where]
        raised += [rel.raised_m[j] for j in kept_where]
        info.append(
            {
                "segments": [k, end],
                "kept": keep,
                "status": part.status,
                "solves": len(tries),
                "iterations": part.solver.iterations,
                "solve_time_s": part.solver.solve_time_s,
                "solve_cpu_s": float(sum(a["solve_cpu_s"] for a in tries)),
                "build_time_s": sum(a["build_time_s"] for a in tries),
                "soft_max_height": part.solver.soft_max_height,
                "relaxed_h_plus_nodes": where,
                "start": "previous window's overlap" if prefix is not None and warm_overlap else "guess",
            }
        )
        if not part.ok:
            failed = part
            status = "failed"
            break
        if part.status == "acceptable":
            status = "acceptable"
        bc = int(sum(sub_nodes[:keep]))
        chunks_t.append(t_end + part.t[1 : bc + 1])
        chunks_x.append(part.x[1 : bc + 1])
        chunks_u.append(part.u[1 : bc + 1])
        kept_nodes += list(sub_nodes[:keep])
        t_end += float(part.t[bc])
        x = part.x[bc].copy()
        # the overlap (planned here, not kept) starts the next window
        prefix = (part.x[bc:].copy(), part.u[bc:].copy(), np.diff(part.t[bc:]))
    wall, cpu = time.perf_counter() - t_start, time.process_time() - c_start
    twice = sum(w["solves"] > 1 for w in info)
    if failed is not None:
        # in the mission's nodes and segments
        k_fail = info[-1]["segments"][0]
        rel = failed.solver.relaxed_h_plus
        assert rel is not None  # solve_fixed records it
        failed.solver = failed.solver.updated(
            windows=tuple(info),
            attempts=tuple(attempts),
            windows_solved_twice=twice,
            relaxed_h_plus=replace(
                rel,
                nodes=tuple(info[-1]["relaxed_h_plus_nodes"]),
                segments=tuple(k_fail + j for j in rel.segments),
            ),
        )
        if failed.diagnosis is not None:
            k0 = info[-1]["segments"][0]
            failed.diagnosis = replace(
                failed.diagnosis,
                window_segments=tuple(info[-1]["segments"]),
                message=f"window of segments {k0 + 1}..{info[-1]['segments'][1]}: {failed.diagnosis.message}",
            )
        return failed
    t = np.concatenate(chunks_t)
    X = np.concatenate(chunks_x)
    Uu = np.concatenate([chunks_u[0][:1], *chunks_u])  # u[0] = u[1], as in a full plan
    assert tuple(kept_nodes) == tuple(nodes)  # every segment kept once, in order
    cost = planner.assessment.cost_terms(t, X, Uu, kept_nodes, psi_all, soft, waypoints=wp)
    solver = SolverSummary(
        name=cfg.solver,
        iterations=int(sum(w["iterations"] for w in info)),
        solve_time_s=float(sum(w["solve_time_s"] for w in info)),
        solve_cpu_s=float(sum(w["solve_cpu_s"] for w in info)),
        build_time_s=float(sum(w["build_time_s"] for w in info)),
        wall_time_s=wall,
        cpu_time_s=cpu,
        return_status=f"windowed: {len(info)} windows",
        soft_max_height=soft,
        variables=None,
        constraints=None,
        windows=tuple(info),
        windows_solved_twice=twice,
        attempts=tuple(attempts),
        relaxed_h_plus=RelaxedHPlus(
            mode=cfg.soft_max_height,
            form=form,
            nodes=tuple(relaxed),
            segments=tuple(sorted({int(j) for j in np.searchsorted(np.cumsum([0, *nodes]), relaxed)})),
            raised_m=tuple(raised),
        ),
    )
    return planner.assessment.plan_from_trajectory(t, X, Uu, wp, kept_nodes, cost, soft, status, solver)  # type: ignore[arg-type]
