"""Side by side with what surveyors fly today: one mission, wind and seed flown several ways.

Strategies (each a :class:`Strategy`: a name and ``fly(context) -> Flown``):

* ``qgc-1``, ``qgc-3``, ``qgc-10`` -- QGroundControl's terrain-following survey items
  (:mod:`terrainflight.planning.qgc_survey`) at a tolerance of 1, 3 or 10 m, placed on a
  30 m resampling of the mission's DEM (the grid of QGroundControl's own terrain tiles),
  flown in AUTO.MISSION;
* ``qgc-3-own-dem`` -- the same at 3 m on the mission's own DEM (its best case);
* ``plan-mission`` -- terrainflight's plan thinned to a tolerance as ``terrainflight export``
  thins it (Douglas-Peucker in 3-D, the mission's waypoints kept, a leg split where it would
  pass lower above the clearance surface than the plan), flown in AUTO.MISSION: what a user
  without a companion computer gets;
* ``nmpc`` -- terrainflight's plan tracked by the NMPC + EKF in offboard
  (:func:`~terrainflight.flight.fly_mission`).

Every strategy flies the same vehicle (true and modelled), autopilot, state estimate and
the same :class:`~terrainflight.sim.wind.Wind` realisation (:class:`CompareContext`), at
the same cruise speed: the plan's mean horizontal speed, which ``export`` also writes as
the mission's speed.

The figures (:func:`strategy_figures`) are taken over the *survey window* of each flight:
the airborne rows after take-off (phases ``handover``/``follow``/``land`` or
``mission``/``land``) from the last row within :data:`WINDOW_RADIUS_M` (horizontally) of
the first mission waypoint, up to and including the first later row within that radius
of the last mission waypoint (the end of the flight if it never arrives). A collision is
a crash exit or a height above the true ground below 0 in any airborne row after take-off.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from terrainflight._util.files import atomic_write_text
from terrainflight._util.jsonio import jsonable
from terrainflight.config import DEFAULT_MAX_DURATION_S, Mission, PlanningDemConfig
from terrainflight.errors import InputError
from terrainflight.flight.fly import Progress, fly_mission
from terrainflight.flight.mission_flight import ItemMission, fly_items
from terrainflight.flight.phases import phase_limits
from terrainflight.flight.run import require_ok
from terrainflight.flight.summary import summarize_flight
from terrainflight.io.compare_figures import COMPARE_JSON, compare_figure, compare_rows
from terrainflight.io.export import MissionExport, MissionItem, clearance_guard, qgc_plan, thin_path
from terrainflight.io.plan_files import write_plan
from terrainflight.io.report import build_report
from terrainflight.planning.mission import flight_terrain, mission_waypoints, plan_mission
from terrainflight.planning.plan import Plan
from terrainflight.planning.qgc_survey import (
    QGC_TERRAIN_SPACING_M,
    QgcSurveySettings,
    qgc_survey,
    transects_of,
)
from terrainflight.sim.authority import check_wind
from terrainflight.sim.log import ExitStatus, FlightLog
from terrainflight.sim.wind import Wind
from terrainflight.terrain.degrade import planning_terrain
from terrainflight.terrain.model import Terrain
from terrainflight.vehicles.dynamics import PLANNER_STATE

WINDOW_RADIUS_M = 1.0
"""Horizontal distance from the first/last mission waypoint that opens/closes the survey window [m]."""
DEFAULT_TOLERANCE_M = 0.25
"""Default thinning tolerance of ``plan-mission`` (``terrainflight export``'s default) [m]."""
QGC_TOLERANCES_M = (1.0, 3.0, 10.0)
"""Tolerances of the QGroundControl baselines flown by default [m]."""
NMPC_PHASES = ("handover", "follow", "land")
"""Phases after take-off of an NMPC flight."""
MISSION_PHASES = ("mission", "land")
"""Phases after take-off of an AUTO.MISSION flight."""
STRATEGY_NAMES = ("nmpc", "plan-mission", "qgc-1", "qgc-3", "qgc-10", "qgc-3-own-dem")
"""The strategies of ``terrainflight compare`` and of the campaign factor ``strategy``, in table order."""


# --------------------------------------------------------------------------- #
# context and strategies
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Flown:
    """One strategy's flight.

    Attributes
    ----------
    log : FlightLog
    waypoints : int
        Waypoint items flown (the plan's waypoints for ``nmpc``).
    phases : tuple of str
        The phases after take-off (where the survey window is looked for).
    items : ItemMission, optional
        The items flown; None for ``nmpc``.
    """

    log: FlightLog
    waypoints: int
    phases: tuple[str, ...]
    items: ItemMission | None = None


@dataclass
class CompareContext:
    """What every strategy flies with: mission, true terrain, plan, and one wind realisation.

    Build it with :func:`compare_context`. The wind is the one
    :func:`~terrainflight.flight.fly_mission` builds for the plan (a table of
    ``wind_duration_s``; a seed's turbulence depends on the table's length), so the
    ``nmpc`` flight is exactly what ``terrainflight fly`` flies and every other strategy
    meets the same air; a flight lasting longer meets the last turbulence sample after it.
    """

    mission: Mission
    terrain: Terrain
    plan: Plan
    plan_terrain: Terrain
    wind_duration_s: float
    progress: Progress | None = None

    @property
    def cruise_mps(self) -> float:
        """The plan's mean horizontal speed (above 0.05 m/s), as ``export`` writes it [m/s]."""
        v = self.plan.x[:, PLANNER_STATE.sl("v")]
        vh = np.hypot(v[:, 0], v[:, 1])
        moving = vh > 0.05
        if np.any(moving):
            return round(float(np.mean(vh[moving])), 2)
        p = self.plan.positions
        length = float(np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)))
        return round(length / max(self.plan.duration, 1e-9), 2)

    @cached_property
    def wind(self) -> Wind:
        """The wind of every flight."""
        return Wind.from_config(
            self.mission.wind,
            1.0 / self.mission.simulation.plant_rate_hz,
            self.wind_duration_s,
            self.mission.altitude.desired_m,
        )

    @cached_property
    def waypoints(self) -> np.ndarray:
        """The mission's local waypoints, shape (n, 2) [m]."""
        return np.asarray(mission_waypoints(self.mission, self.terrain), float)[:, :2]


def compare_context(
    mission: Mission, terrain: Terrain, plan: Plan, plan_terrain: Terrain, progress: Progress | None = None
) -> CompareContext:
    """The context of a comparison; its wind lasts as long as :func:`~terrainflight.flight.fly_mission`'s for ``plan``."""
    sim = mission.simulation
    if sim.max_duration_s is not None:
        duration = sim.max_duration_s
    else:
        end = plan.sample(plan.duration)[0][PLANNER_STATE.sl("p")]
        takeoff_h = sim.takeoff_height_m or mission.altitude.desired_m
        land_xy = plan.waypoints[-1, :2]
        land_z = float(terrain.clearance.height_at(float(land_xy[0]), float(land_xy[1])))
        limits = phase_limits(
            plan.duration, takeoff_h, float(end[2] - land_z), float(np.hypot(*(end[:2] - land_xy)))
        )
        duration = max(limits.flight_s, DEFAULT_MAX_DURATION_S)
    return CompareContext(mission, terrain, plan, plan_terrain, float(duration), progress)


class Strategy(Protocol):
    """A way of flying the mission: a name and a flight."""

    name: str

    def fly(self, ctx: CompareContext) -> Flown:
        """Fly the mission in ``ctx``'s wind."""
        ...


@dataclass
class NmpcStrategy:
    """terrainflight's plan tracked by the NMPC + EKF in offboard."""

    name: str = "nmpc"

    def fly(self, ctx: CompareContext) -> Flown:
        """Fly the plan with :func:`~terrainflight.flight.fly_mission` (which builds the context's wind)."""
        log = fly_mission(ctx.mission, ctx.plan, ctx.terrain, progress=ctx.progress)
        return Flown(log, len(ctx.plan.waypoints), NMPC_PHASES)


@dataclass
class _ItemStrategy:
    """A strategy flying waypoint items in AUTO.MISSION (subclasses build the items)."""

    name: str

    def items(self, ctx: CompareContext) -> ItemMission:  # pragma: no cover - abstract
        """The items to fly."""
        raise NotImplementedError

    def fly(self, ctx: CompareContext) -> Flown:
        """Fly the items with :func:`~terrainflight.flight.mission_flight.fly_items` in the context's wind."""
        items = self.items(ctx)
        log = fly_items(ctx.mission, items, ctx.terrain, wind=ctx.wind, progress=ctx.progress)
        return Flown(log, items.count, MISSION_PHASES, items)


@dataclass
class QgcStrategy(_ItemStrategy):
    """QGroundControl's terrain-following survey at ``tolerance_m``, on its 30 m terrain or the mission's DEM."""

    tolerance_m: float = 3.0
    own_dem: bool = False

    def items(self, ctx: CompareContext) -> ItemMission:
        """The survey's items on the terrain QGroundControl would query, at the plan's cruise speed."""
        terrain = ctx.terrain if self.own_dem else qgc_terrain(ctx.mission, ctx.terrain)
        settings = QgcSurveySettings(
            height_m=ctx.mission.altitude.desired_m, tolerance_m=self.tolerance_m, speed_mps=ctx.cruise_mps
        )
        survey = qgc_survey(
            transects_of(ctx.waypoints, ctx.mission.survey is not None),
            lambda x, y: np.asarray(terrain.height(x, y), float),
            settings,
        )
        return ItemMission(survey.points, ctx.cruise_mps)


@dataclass
class PlanMissionStrategy(_ItemStrategy):
    """terrainflight's plan thinned to ``tolerance_m`` as mission items (``terrainflight export``)."""

    tolerance_m: float = DEFAULT_TOLERANCE_M

    def items(self, ctx: CompareContext) -> ItemMission:
        """The plan's thinned points, headings and waypoint tolerance as acceptance radius."""
        plan = ctx.plan
        pts = np.asarray(plan.positions, float)
        keep = _nearest_in_order(pts[:, :2], plan.waypoints[:, :2])
        guard = clearance_guard(ctx.plan_terrain.clearance_height, pts, (plan.altitude or {}).get("min_m"))
        idx = thin_path(pts, self.tolerance_m, keep=keep, accept=guard)
        yaw = plan.x[idx, PLANNER_STATE.idx("yaw")]
        sigma = float(ctx.mission.planner.waypoint_tolerance_m)
        return ItemMission(pts[idx], ctx.cruise_mps, acceptance_m=sigma, yaw=np.asarray(yaw, float))


def _nearest_in_order(xy: np.ndarray, waypoints: np.ndarray) -> np.ndarray:
    """Index of the sample nearest to each waypoint, searched forward (as ``export`` keeps them)."""
    out, start = [], 0
    for w in waypoints:
        k = start + int(np.argmin(np.hypot(*(xy[start:] - w).T)))
        out.append(k)
        start = k
    return np.asarray(out, int)


def qgc_terrain(mission: Mission, truth: Terrain) -> Terrain:
    """The terrain QGroundControl queries: the mission's DEM resampled to its 30 m grid."""
    spec = PlanningDemConfig(resolution_m=QGC_TERRAIN_SPACING_M)
    m = mission.model_copy(update={"terrain": mission.terrain.model_copy(update={"planning": spec})})
    try:
        return planning_terrain(m, truth)
    except InputError as exc:
        raise InputError(f"QGroundControl's {QGC_TERRAIN_SPACING_M:g} m terrain of this DEM: {exc}") from None


def strategy(name: str, tolerance_m: float = DEFAULT_TOLERANCE_M) -> Strategy:
    """The strategy called ``name`` (one of :data:`STRATEGY_NAMES`).

    ``tolerance_m`` is the thinning tolerance of ``plan-mission`` [m].

    Raises
    ------
    InputError
        An unknown name.
    """
    if name == "nmpc":
        return NmpcStrategy()
    if name == "plan-mission":
        return PlanMissionStrategy("plan-mission", tolerance_m=tolerance_m)
    for tol in QGC_TOLERANCES_M:
        if name == f"qgc-{tol:g}":
            return QgcStrategy(name, tolerance_m=tol)
    if name == "qgc-3-own-dem":
        return QgcStrategy(name, tolerance_m=3.0, own_dem=True)
    raise InputError(f"unknown strategy {name!r}; known: {', '.join(STRATEGY_NAMES)}")


# --------------------------------------------------------------------------- #
# the figures of a flight
# --------------------------------------------------------------------------- #
def survey_window(log: FlightLog, phases: Sequence[str], waypoints: np.ndarray) -> np.ndarray:
    """Boolean mask of the survey window's rows (see the module docstring)."""
    candidates = np.flatnonzero(log.rows_in(phases) & (log["airborne"] > 0.5))
    mask = np.zeros(len(log), bool)
    if candidates.size == 0:
        return mask
    xy = np.column_stack([log["x"], log["y"]])[candidates]
    first, last = np.asarray(waypoints[0], float), np.asarray(waypoints[-1], float)
    at_end = np.flatnonzero(np.hypot(*(xy - last).T) <= WINDOW_RADIUS_M)
    end = int(at_end[0]) if at_end.size else len(candidates) - 1
    at_start = np.flatnonzero(np.hypot(*(xy[: end + 1] - first).T) <= WINDOW_RADIUS_M)
    start = int(at_start[-1]) if at_start.size else 0
    mask[candidates[start : end + 1]] = True
    return mask


def strategy_figures(flown: Flown, mission: Mission, waypoints: np.ndarray) -> dict[str, Any]:
    """The table's figures of one flight.

    Over the survey window (:func:`survey_window`): height above the ground below
    (``z - terrain_z``: RMS error against ``altitude.desired_m``, min, max), time and
    horizontal distance below h- above the clearance surface (``agl < altitude.min_m``;
    each row counts for the step to the next row), clearance violations (``agl < 0``, time
    and rows), the window's duration and ground distance. ``collision``: a crash exit or a
    height above the true ground below 0 in any airborne row after take-off.
    """
    log = flown.log
    rows = survey_window(log, flown.phases, waypoints)
    idx = np.flatnonzero(rows)
    t = log["t"]
    ground = log["z"] - log["terrain_z"]
    agl = log["agl"]
    desired, h_min = mission.altitude.desired_m, mission.altitude.min_m
    out: dict[str, Any] = {
        "exit_status": log.exit_status.value,
        "reason": log.reason,
        "waypoints": flown.waypoints,
        "window_rows": int(idx.size),
        "flight_s": float(t[-1] - t[0]) if len(t) else 0.0,
    }
    air = log.rows_in(flown.phases) & (log["airborne"] > 0.5)
    crashed = log.exit_status is ExitStatus.CRASHED
    out["collision"] = bool(crashed or (np.any(air) and float(np.nanmin(ground[air])) < 0.0))
    if idx.size < 2:
        out.update(
            window_s=0.0, distance_m=0.0, ground_rms_error_m=None, ground_min_m=None, ground_max_m=None,
            below_h_min_s=0.0, below_h_min_m=0.0, clearance_violation_s=0.0, clearance_violations=0,
        )  # fmt: skip
        return out
    # each window row stands for the step to the next row; the last one's step leaves the window
    xy = np.column_stack([log["x"], log["y"]])
    nxt = np.minimum(idx + 1, len(t) - 1)
    inside = np.arange(idx.size) < idx.size - 1
    step = np.where(inside, np.hypot(*(xy[nxt] - xy[idx]).T), 0.0)
    dt = np.where(inside, t[nxt] - t[idx], 0.0)
    h = ground[idx]
    below = agl[idx] < h_min
    violation = agl[idx] < 0.0
    out.update(
        window_s=float(t[idx[-1]] - t[idx[0]]),
        distance_m=float(np.sum(step)),
        ground_rms_error_m=float(np.sqrt(np.mean((h - desired) ** 2))),
        ground_min_m=float(np.min(h)),
        ground_max_m=float(np.max(h)),
        below_h_min_s=float(np.sum(dt[below])),
        below_h_min_m=float(np.sum(step[below])),
        clearance_violation_s=float(np.sum(dt[violation])),
        clearance_violations=int(np.count_nonzero(violation)),
    )
    return out


def chainage(xy: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance along the polyline ``line`` of each point's projection, searched forward [m].

    The projection stays on the current segment or moves to a later one (the nearer of
    the current and the next), so a lawnmower's parallel lines are not confused.
    """
    line = np.asarray(line, float)
    if len(line) < 2:
        return np.zeros(len(xy))
    seg = np.diff(line, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    start = np.concatenate([[0.0], np.cumsum(seg_len)])
    out = np.empty(len(xy))
    k = 0

    def project(p: np.ndarray, j: int) -> tuple[float, float]:
        L = max(seg_len[j], 1e-9)
        s = float(np.clip((p - line[j]) @ seg[j] / L**2, 0.0, 1.0))
        return float(np.hypot(*(p - line[j] - s * seg[j]))), start[j] + s * seg_len[j]

    for i, p in enumerate(np.asarray(xy, float)):
        d, s = project(p, k)
        while k + 1 < len(seg):
            d2, s2 = project(p, k + 1)
            if d2 >= d:
                break
            k, d, s = k + 1, d2, s2
        out[i] = s
    return out


# --------------------------------------------------------------------------- #
# the command
# --------------------------------------------------------------------------- #
def default_strategies(tolerance_m: float) -> list[Strategy]:
    """What ``terrainflight compare`` flies: every name of :data:`STRATEGY_NAMES`."""
    return [strategy(n, tolerance_m) for n in STRATEGY_NAMES]


@dataclass
class Comparison:
    """A comparison's flights and table."""

    context: CompareContext
    flights: dict[str, Flown]
    table: list[dict[str, Any]]
    files: list[Path] = field(default_factory=list)


def compare_strategies(
    mission: Mission,
    strategies: Sequence[Strategy],
    *,
    terrain: Terrain | None = None,
    plan: Plan | None = None,
    progress: Progress | None = None,
    plan_progress: Callable[[int, float, float], None] | None = None,
) -> Comparison:
    """Plan once (unless ``plan`` is given), then fly every strategy in the same wind and time limit.

    Raises
    ------
    InputError
        Bad mission or DEM; a wind beyond the vehicle's authority.
    MethodFailure
        The plan failed.
    """
    check_wind(mission.vehicle_params(), mission.wind.mean_mps)
    truth = terrain if terrain is not None else flight_terrain(mission)
    plan_terrain = planning_terrain(mission, truth)
    if plan is None:
        plan = plan_mission(mission, plan_terrain, progress=plan_progress)
        if not plan.ok:
            with tempfile.TemporaryDirectory(prefix="terrainflight-compare-") as tmp:
                require_ok(plan, tmp)  # raises MethodFailure with the diagnosis
    ctx = compare_context(mission, truth, plan, plan_terrain, progress)
    flights = {s.name: s.fly(ctx) for s in strategies}
    table = [{"strategy": name, **strategy_figures(f, mission, ctx.waypoints)} for name, f in flights.items()]
    return Comparison(ctx, flights, table)


def run_compare(
    mission: Mission,
    out_dir: str | Path,
    *,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    report: bool = True,
    self_contained: bool = False,
    progress: Progress | None = None,
    plan_progress: Callable[[int, float, float], None] | None = None,
) -> Comparison:
    """``terrainflight compare``: fly every strategy and write the table, the plot and the report.

    Writes into ``out_dir``: ``compare.json`` and ``compare.csv`` (the table),
    ``compare_agl.png``, terrainflight's plan and its NMPC flight as a result folder
    (``plan.json``, ``trajectory.csv``, ``flight.json``, ``flight.csv``, ...), each other
    strategy's flight under ``flights/NAME/`` and ``report.html`` (the table and the plot
    first; with ``self_contained`` one file with plotly.js and the figures inside, see
    :func:`terrainflight.io.report.build_report`). Everything is written to a temporary
    folder beside ``out_dir`` first and moved in at the end, so a failure leaves nothing
    half-written.

    Raises
    ------
    InputError
        Bad mission, DEM, tolerance or output folder.
    MethodFailure
        The plan failed.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    if not (tolerance_m > 0 and math.isfinite(tolerance_m)):
        raise InputError(f"--tolerance must be a positive number of metres, got {tolerance_m}")
    cmp = compare_strategies(
        mission, default_strategies(tolerance_m), progress=progress, plan_progress=plan_progress
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        names = _write(cmp, mission, tmp, tolerance_m)
        out.mkdir(exist_ok=True)
        for name in names:
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            os.replace(tmp / name, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    cmp.files = [out / n for n in names]
    if report:
        cmp.files.append(build_report(out, self_contained=self_contained))
    return cmp


def _write(cmp: Comparison, mission: Mission, folder: Path, tolerance_m: float) -> list[str]:
    """Write the comparison's files into ``folder``; returns the top-level names written."""
    ctx = cmp.context
    written = [p.name for p in write_plan(ctx.plan, folder)]
    nmpc = cmp.flights.get("nmpc")
    if nmpc is not None:
        written += [
            p.name for p in nmpc.log.write(folder, summary=summarize_flight(mission, ctx.plan, nmpc.log))
        ]
    for name, f in cmp.flights.items():
        if name == "nmpc":
            continue
        sub = folder / "flights" / name
        f.log.write(sub, desired_agl_m=mission.altitude.desired_m, agl_phases=list(f.phases))
        if f.items is not None:
            atomic_write_text(sub / "items.csv", _items_csv(f.items.points))
            doc = items_plan(f.items, ctx.terrain, mission.vehicle_params().airframe.rotor_count)
            if doc is not None:
                atomic_write_text(sub / "mission.plan", json.dumps(doc, indent=2, allow_nan=False) + "\n")
    if any(n != "nmpc" for n in cmp.flights):
        written.append("flights")
    wind = ctx.wind
    doc = {
        "mission": mission.name,
        "strategies": cmp.table,
        "desired_m": mission.altitude.desired_m,
        "h_min_m": mission.altitude.min_m,
        "plan_mission_tolerance_m": tolerance_m,
        "cruise_mps": ctx.cruise_mps,
        "wind": {"config": mission.wind.model_dump(mode="json"), "mean_mps": wind.mean.tolist()},
        "simulation_seed": mission.simulation.seed,
        "wind_duration_s": ctx.wind_duration_s,
        "window": (
            "airborne rows after take-off, from the last row within "
            f"{WINDOW_RADIUS_M:g} m of the first waypoint to the first later row within "
            f"{WINDOW_RADIUS_M:g} m of the last waypoint"
        ),
    }
    atomic_write_text(folder / COMPARE_JSON, json.dumps(jsonable(doc), indent=2, allow_nan=False) + "\n")
    buf = io.StringIO()
    rows = compare_rows(cmp.table)
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerows(rows)
    atomic_write_text(folder / "compare.csv", buf.getvalue())
    written += [COMPARE_JSON, "compare.csv"]
    written.append(_figure(cmp, mission, folder).name)
    return written


def items_plan(items: ItemMission, terrain: Terrain, rotor_count: int | None = None) -> dict[str, Any] | None:
    """A QGroundControl ``.plan`` of ``items`` (take-off, speed, the waypoints AMSL, land), as ``export`` writes one.

    None for a terrain without georeference (synthetic).
    """
    if terrain.crs is None:
        return None
    p = np.asarray(items.points, float)
    lonlat = terrain.to_lonlat(p[:, :2])
    ground = np.asarray(terrain.height(p[[0, -1], 0], p[[0, -1], 1]), float)
    heading = np.full(len(p), math.nan) if items.yaw is None else np.mod(90.0 - np.degrees(items.yaw), 360.0)
    acc = items.acceptance_m or 0.0
    glob = mavlink.MAV_FRAME_GLOBAL
    entries = [
        MissionItem(
            mavlink.MAV_CMD_NAV_TAKEOFF,
            glob,
            (0.0, 0.0, 0.0, float(heading[0])),
            lonlat[0, 1],
            lonlat[0, 0],
            p[0, 2],
        ),
        MissionItem(
            mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_FRAME_MISSION, (1.0, items.cruise_mps, -1.0, 0.0)
        ),
        *(
            MissionItem(
                mavlink.MAV_CMD_NAV_WAYPOINT,
                glob,
                (0.0, acc, 0.0, float(h)),
                float(ll[1]),
                float(ll[0]),
                float(z),
            )
            for ll, z, h in zip(lonlat, p[:, 2], heading, strict=True)
        ),
        MissionItem(
            mavlink.MAV_CMD_NAV_LAND,
            glob,
            (0.0, 0.0, 0.0, float(heading[-1])),
            lonlat[-1, 1],
            lonlat[-1, 0],
            ground[1],
        ),
    ]
    export = MissionExport(
        home=(float(lonlat[0, 1]), float(lonlat[0, 0]), float(ground[0])),
        items=entries,
        cruise_speed_mps=items.cruise_mps,
        kept=np.arange(len(p)),
        max_deviation_m=0.0,
        rotor_count=rotor_count,
    )
    return qgc_plan(export)


def _items_csv(points: np.ndarray) -> str:
    lines = ["x,y,z"] + [",".join(repr(float(v)) for v in p) for p in points]
    return "\n".join(lines) + "\n"


def _figure(cmp: Comparison, mission: Mission, folder: Path) -> Path:
    ctx = cmp.context
    line = ctx.waypoints
    tracks = {}
    for name, f in cmp.flights.items():
        rows = survey_window(f.log, f.phases, line)
        xy = np.column_stack([f.log["x"], f.log["y"]])[rows]
        tracks[name] = (chainage(xy, line), f.log["z"][rows], (f.log["z"] - f.log["terrain_z"])[rows])
    seg = np.hypot(*np.diff(line, axis=0).T)
    total = float(np.sum(seg))
    s = np.linspace(0.0, total, max(2, int(total / 0.5) + 1))
    starts = np.concatenate([[0.0], np.cumsum(seg)])
    k = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(seg) - 1)
    f = ((s - starts[k]) / np.maximum(seg[k], 1e-9))[:, None]
    pxy = line[k] + f * (line[k + 1] - line[k])
    profile = (s, np.asarray(ctx.terrain.height(pxy[:, 0], pxy[:, 1]), float))
    return compare_figure(
        folder, tracks, profile, mission.altitude.desired_m, title=f"{mission.name}: height above the ground"
    )


__all__ = [
    "DEFAULT_TOLERANCE_M",
    "STRATEGY_NAMES",
    "CompareContext",
    "Comparison",
    "Flown",
    "NmpcStrategy",
    "PlanMissionStrategy",
    "QgcStrategy",
    "Strategy",
    "chainage",
    "compare_context",
    "compare_strategies",
    "qgc_terrain",
    "run_compare",
    "strategy",
    "strategy_figures",
    "survey_window",
]
