"""What a worker does: plan a mission once, fly one seeded run, measure it.

Both tasks take and return plain JSON-able data (missions as dicts, plans as the
text of their ``plan.json`` and ``trajectory.csv``), so they run unchanged on a
thread, a local process or a remote Dask worker without a shared file system.
A run flies exactly what ``terrainflight fly MISSION --plan PLAN`` flies: the
same :func:`~terrainflight.flight.fly_mission` on the mission's own terrain,
with the plan read back from its files -- or, with the factor ``strategy``, the
flight of that strategy of ``terrainflight compare``
(:mod:`terrainflight.flight.compare`) on the same plan, wind and seed.
"""

from __future__ import annotations

import math
import os
import socket
import tempfile
import threading
import time
import traceback
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from terrainflight.campaign.spec import _stable_hash
from terrainflight.config import Mission, mission_from_dict
from terrainflight.errors import TerrainflightError
from terrainflight.flight import fly_mission
from terrainflight.flight.compare import compare_context, strategy
from terrainflight.flight.mission_flight import MISSION_PHASE
from terrainflight.flight.summary import summarize_flight
from terrainflight.io.plan_files import PLAN_JSON, TRAJECTORY_CSV, read_plan, write_plan
from terrainflight.planning.mission import flight_terrain, plan_mission
from terrainflight.sim.log import ExitStatus
from terrainflight.terrain.degrade import planning_terrain

WINDOW_TOLERANCE_M = 0.3
"""A window violation is a height above the clearance surface below h- minus this [m]."""

PLAN_FILES = (PLAN_JSON, TRAJECTORY_CSV)

_TERRAINS: OrderedDict[str, Any] = OrderedDict()
_TERRAIN_LOCK = threading.Lock()
_TERRAIN_CACHE_SIZE = 4


class RunTimeout(Exception):
    """A run passed its wall-clock limit."""


def _terrain_key(m: Mission) -> str:
    t = m.model_dump(mode="json")
    t["terrain"].pop("planning", None)
    t["terrain"].pop("uncertainty_m", None)
    return _stable_hash({k: t[k] for k in ("terrain", "waypoints", "vehicle")})


def true_terrain(m: Mission) -> Any:
    """The mission's own terrain, loaded once per worker process (a few kept, least recently used out)."""
    key = _terrain_key(m)
    with _TERRAIN_LOCK:
        if key in _TERRAINS:
            _TERRAINS.move_to_end(key)
            return _TERRAINS[key]
    terrain = flight_terrain(m)
    with _TERRAIN_LOCK:
        _TERRAINS[key] = terrain
        while len(_TERRAINS) > _TERRAIN_CACHE_SIZE:
            _TERRAINS.popitem(last=False)
    return terrain


def _one_line(exc: BaseException) -> str:
    msg = " ".join(str(exc).split())
    text = f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__
    return text[:500]


def plan_task(mission: dict[str, Any]) -> dict[str, Any]:
    """Plan a mission (on its planning terrain) and return the plan's files as text.

    Returns
    -------
    dict
        ``status`` (the plan's, or ``error``), ``error`` (one line or None),
        ``files`` (``plan.json`` and ``trajectory.csv`` text, or empty),
        ``wall_time_s``.
    """
    tic = time.perf_counter()
    try:
        m = mission_from_dict(mission)
        plan = plan_mission(m, planning_terrain(m, true_terrain(m)))
    except Exception as exc:
        return {
            "status": "error",
            "error": _one_line(exc),
            "files": {},
            "wall_time_s": time.perf_counter() - tic,
        }
    error = None
    if not plan.ok:
        error = f"plan {plan.status}: {plan.diagnosis.message if plan.diagnosis else ''}".strip()
    with tempfile.TemporaryDirectory(prefix="terrainflight-plan-") as tmp:
        plan.terrain = None  # the files the flight needs; terrain.npz is not one of them
        write_plan(plan, tmp)
        files = {name: (Path(tmp) / name).read_text() for name in PLAN_FILES}
    return {"status": plan.status, "error": error, "files": files, "wall_time_s": time.perf_counter() - tic}


def _load_plan(files: dict[str, str]) -> Any:
    with tempfile.TemporaryDirectory(prefix="terrainflight-plan-") as tmp:
        for name, text in files.items():
            (Path(tmp) / name).write_text(text)
        return read_plan(tmp)


def _finite_min(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(a.min()) if a.size else None


TERRAIN_FOLLOWING = ("handover", "follow")
"""Phases of an NMPC flight the campaign measures (terrain following, not take-off or landing)."""


def _rms_error(values: np.ndarray, target: float) -> float | None:
    v = values[np.isfinite(values)]
    return float(np.sqrt(np.mean((v - target) ** 2))) if v.size else None


FAULT_LANDING = "fault_land"
"""The phase of a fault landing (``flight/fly.py``: climb, hold, land where the vehicle is)."""
LANDING_PHASES = ("land", FAULT_LANDING)
"""Phases that descend to the ground on purpose (left out of the lowest height after a fault)."""
OUTCOMES = ("continued", "landed", "crashed", "unfinished")
"""Fault outcomes of a flown run (:func:`fault_outcome`)."""
TRACKER_COUNTERS = ("qp_failures", "ekf_rejections", "ekf_inflations", "ekf_reinits")
"""The tracker's counters a row keeps (:class:`~terrainflight.control.tracker.TrackerCounters`)."""


def fault_outcome(log: Any, collision: bool) -> str:
    """How a flight ended, from its phases and end state.

    ``crashed``: a collision (a crash, or the centre below the true terrain while it followed or
    held after a fault) or an unstable end (non-finite state, turned over); ``landed``: otherwise,
    a fault landing (phase ``fault_land``) that ended complete; ``continued``: otherwise, the
    mission's own landing ended complete; ``unfinished``: a phase ran out of time or could not
    start.
    """
    if collision or log.exit_status in (ExitStatus.CRASHED, ExitStatus.UNSTABLE):
        return "crashed"
    if log.exit_status is not ExitStatus.COMPLETE:
        return "unfinished"
    return "landed" if any(p.name == FAULT_LANDING for p in log.phases) else "continued"


def _fault_times(events: list[dict[str, Any]]) -> tuple[float | None, float | None]:
    """``(onset, detection)`` [s]: the first injected fault's start, the first detection at or after it
    (``fault_detected``; any detection when nothing was injected); None where there is none."""
    onsets = [float(e["t"]) for e in events if e.get("kind") == "fault"]
    onset = min(onsets) if onsets else None
    seen = [float(e["t"]) for e in events if e.get("kind") == "fault_detected"]
    seen = [t for t in seen if onset is None or t >= onset - 1e-9]
    return onset, (min(seen) if seen else None)


def _counters(log: Any) -> dict[str, int | None]:
    c = log.meta.get("tracker") or {}
    return {k: (int(c[k]) if c.get(k) is not None else None) for k in TRACKER_COUNTERS}


def measure(m: Mission, plan: Any, log: Any, phases: tuple[str, ...] = TERRAIN_FOLLOWING) -> dict[str, Any]:
    """The campaign's figures of one flight (see :data:`~terrainflight.campaign.store.SCHEMA`).

    ``phases`` are the terrain-following phases measured (an AUTO.MISSION flight's: ``mission``).
    After an injected fault (the first ``fault`` event) the lowest height above the true terrain
    is taken over every airborne row outside the landings (:data:`LANDING_PHASES`): the rest of
    the follow phase and the fault hold.
    """
    s = summarize_flight(m, plan, log)
    air = log["airborne"] > 0.5
    height = log["z"] - log["terrain_z"]  # above the true terrain below the centre
    rows = log.rows_in(list(phases)) & air
    min_h = _finite_min(height[rows])
    min_c = _finite_min(log["agl"][rows])  # above the true footprint clearance surface
    onset, detected = _fault_times(log.events)
    min_after = None
    if onset is not None:
        after = air & (log["t"] >= onset) & ~log.rows_in(list(LANDING_PHASES))
        min_after = _finite_min(height[after])
    crashed = log.exit_status is ExitStatus.CRASHED
    collision = crashed or any(h is not None and h < 0.0 for h in (min_h, min_after))
    h_min = m.altitude.min_m
    window = min_c is not None and min_c < h_min - WINDOW_TOLERANCE_M
    complete = log.exit_status is ExitStatus.COMPLETE
    return {
        "exit_status": log.exit_status.value,
        "reason": str(log.reason or ""),
        "success": bool(complete and not collision and not window),
        "collision": bool(collision),
        "window_violation": bool(window),
        "min_height_above_terrain_m": min_h,
        "min_clearance_m": min_c,
        "h_min_m": h_min,
        "tracking_rms_m": s.tracking.rms_m,
        "tracking_max_m": s.tracking.max_m,
        # where it landed, not crashed
        "landing_error_m": s.extra.get("landing_error_m") if complete else None,
        "agl_rms_error_m": _rms_error(log["agl"][rows], m.altitude.desired_m),
        "ground_rms_error_m": _rms_error(height[rows], m.altitude.desired_m),
        "mpc_failures": s.mpc.failures,
        "sim_time_s": float(s.sim.get("sim_time_s") or 0.0),
        "plan_duration_s": float(plan.duration),
        "plan_min_m": (plan.altitude or {}).get("min_m"),
        "real_time_factor": s.sim.get("real_time_factor"),
        "outcome": fault_outcome(log, collision),
        "fault_time_s": onset,
        "fault_detected": detected is not None,
        "time_to_detect_s": None if onset is None or detected is None else detected - onset,
        "min_height_after_fault_m": min_after,
        **_counters(log),
    }


def run_task(run: dict[str, Any], plan: dict[str, Any], timeout_s: float) -> dict[str, Any]:
    """Fly one run; never raises (an error or a timeout is returned in the row).

    Parameters
    ----------
    run : dict
        ``run_id``, ``mission`` (dict) and optionally ``strategy`` (a name of
        :data:`~terrainflight.flight.compare.STRATEGY_NAMES`; default ``nmpc``).
    plan : dict
        What :func:`plan_task` returned for the run's plan key.
    timeout_s : float
        Wall-clock limit of the flight [s].

    Returns
    -------
    dict
        ``status`` (``ok``, ``error``, ``timeout``, ``plan_failed``), ``error``, the
        figures of :func:`measure` (None where the run did not fly) and ``setup_time_s``:
        wall time from the run's start to the simulation's first control period [s]
        (reading the mission and the plan, the terrain, building tracker and simulator;
        None if the run did not get there).

    Notes
    -----
    A worker process keeps what it built for earlier runs: the terrains
    (:func:`true_terrain`), the NMPC's compiled functions (one per horizon and weights,
    the vehicle's numbers are their parameters) and the EKF's. Only the first run on a
    worker compiles.
    """
    tic = time.perf_counter()
    row: dict[str, Any] = {"status": "ok", "error": None, "setup_time_s": None}
    try:
        if plan.get("error"):
            row.update(status="plan_failed", error=str(plan["error"]))
        else:
            m = mission_from_dict(run["mission"])
            terrain = true_terrain(m)
            p = _load_plan(plan["files"])
            deadline = tic + timeout_s

            def watch(phase: str, t: float, total: float) -> None:
                now = time.perf_counter()
                if row["setup_time_s"] is None:
                    row["setup_time_s"] = now - tic
                if now > deadline:
                    raise RunTimeout(f"run passed its {timeout_s:g} s limit at t = {t:.1f} s ({phase})")

            name = run.get("strategy") or "nmpc"
            if name == "nmpc":
                row.update(measure(m, p, fly_mission(m, p, terrain, progress=watch)))
            else:
                ctx = compare_context(m, terrain, p, planning_terrain(m, terrain), progress=watch)
                flown = strategy(name).fly(ctx)
                row.update(measure(m, p, flown.log, (MISSION_PHASE,)))
    except RunTimeout as exc:
        row.update(status="timeout", error=_one_line(exc))
    except Exception as exc:
        row.update(status="error", error=_one_line(exc))
        if not isinstance(exc, TerrainflightError):
            tb = traceback.extract_tb(exc.__traceback__)
            if tb:
                row["error"] = f"{row['error']} (at {Path(tb[-1].filename).name}:{tb[-1].lineno})"[:600]
    row["wall_time_s"] = time.perf_counter() - tic
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    if row.get("real_time_factor") is not None and not math.isfinite(row["real_time_factor"]):
        row["real_time_factor"] = None
    return row
