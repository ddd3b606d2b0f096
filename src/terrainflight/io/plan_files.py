"""A plan's files: the one writer and reader of ``plan.json``, ``trajectory.csv`` and ``terrain.npz``.

The file names and the ``trajectory.csv`` columns are defined here (ARCHITECTURE.md,
"Contracts"); :mod:`terrainflight.io.results` reads the same folder for reports and
exports with these names. ``failed_iterate.json``, the last iterate of a plan that did
not converge, is written here as well.

The plan's summaries (``solver``, ``agl``, ``cost``, ``soft_max_height``, ``diagnosis``) are the
frozen dataclasses of :mod:`terrainflight.planning.plan`, written by :func:`plan_summary` and read
by :func:`plan_from_files` through :mod:`terrainflight.io.sections`: the keys are the fields'
names, those every earlier version wrote; a key an older file lacks takes the field's default.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from terrainflight._util.files import atomic_write, atomic_write_text
from terrainflight._util.jsonio import jsonable
from terrainflight.errors import InputError
from terrainflight.io.sections import section_from_json, section_to_json
from terrainflight.planning.plan import (
    Plan,
    PlanAglSummary,
    PlanCost,
    PlanDiagnosis,
    SoftMaxHeightSummary,
    SolverSummary,
)
from terrainflight.vehicles.dynamics import PLANNER_INPUT, PLANNER_STATE

S = PLANNER_STATE
U = PLANNER_INPUT

PLAN_JSON = "plan.json"
TRAJECTORY_CSV = "trajectory.csv"
TERRAIN_NPZ = "terrain.npz"
FAILED_ITERATE_JSON = "failed_iterate.json"

TRAJECTORY_COLUMNS = (
    "t,x,y,z,vx,vy,vz,roll,pitch,yaw,thrust,roll_cmd,pitch_cmd,yaw_cmd,ax,ay,az,terrain_z,agl"
).split(",")
"""Columns of ``trajectory.csv`` (ARCHITECTURE.md)."""


# --------------------------------------------------------------------------- #
# writing
# --------------------------------------------------------------------------- #
def plan_summary(plan: Plan) -> dict[str, Any]:
    """The content of ``plan.json``: status, solver, timing, waypoints, heights, costs, mission."""
    return {
        "status": plan.status,
        "solver": section_to_json(plan.solver),
        "total_time_s": plan.duration,
        "segment_durations_s": [float(v) for v in plan.segment_durations_s],
        "nodes_per_segment": [int(n) for n in plan.nodes_per_segment],
        "waypoints_local_m": plan.waypoints.tolist(),
        "waypoint_tolerance_m": plan.waypoint_tolerance_m,
        "waypoint_errors_m": [float(v) for v in plan.waypoint_errors_m],
        "agl": section_to_json(plan.agl),
        "altitude": jsonable(plan.altitude),
        "cost": section_to_json(plan.cost),
        "soft_max_height": section_to_json(plan.soft_max_height),
        "warnings": list(plan.warnings),
        "diagnosis": section_to_json(plan.diagnosis),
        "crs": plan.crs,
        "origin": jsonable(plan.origin),
        "state_layout": list(S.labels),
        "input_layout": list(U.labels),
        "nodes_clearance_agl_m": [float(v) for v in plan.x[:, S.idx("z")] - plan.clearance_z],
        "mission": plan.mission,
    }


def trajectory_table(plan: Plan) -> np.ndarray:
    """The ``trajectory.csv`` table, shape (n, 19), columns :data:`TRAJECTORY_COLUMNS` (SI units)."""
    agl = plan.x[:, S.idx("z")] - plan.terrain_z
    return np.column_stack(
        [
            plan.t,
            plan.x[:, S.sl("p")],
            plan.x[:, S.sl("v")],
            plan.x[:, S.sl("eta")],
            plan.u[:, U.sl("thrust")],
            plan.u[:, U.sl("eta_cmd")],
            plan.u[:, U.sl("a")],
            plan.terrain_z,
            agl,
        ]
    )


def write_plan(plan: Plan, out_dir: str | Path) -> list[Path]:
    """Write ``plan.json``, ``trajectory.csv`` and (with a terrain) ``terrain.npz`` into ``out_dir``.

    Each file goes to a temporary name first and is renamed, so nothing is
    left half-written. Floats are written with ``repr``, so :func:`read_plan`
    gets the same numbers back.

    Returns
    -------
    list of Path
        The files written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / PLAN_JSON, out / TRAJECTORY_CSV]
    atomic_write_text(written[0], json.dumps(plan_summary(plan), indent=2, allow_nan=False) + "\n")
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(TRAJECTORY_COLUMNS)
    for row in trajectory_table(plan):
        writer.writerow([repr(float(v)) for v in row])
    atomic_write_text(written[1], buf.getvalue())
    if plan.terrain is not None:
        g = plan.terrain.grid
        xx, yy = np.meshgrid(g.x, g.y)
        cz = plan.terrain.clearance_height(xx, yy)
        path = out / TERRAIN_NPZ
        atomic_write(
            path, lambda fh: np.savez_compressed(fh, x=g.x, y=g.y, z=g.z, clearance_z=cz), binary=True
        )
        written.append(path)
    return written


def write_failed_iterate(plan: Plan, out_dir: str | Path) -> Path:
    """Save a failed plan's last iterate and diagnosis to ``out_dir/failed_iterate.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / FAILED_ITERATE_JSON
    data = {
        "status": plan.status,
        "diagnosis": section_to_json(plan.diagnosis),
        "solver": section_to_json(plan.solver),
        "nodes_per_segment": plan.nodes_per_segment,
        "waypoints_local_m": plan.waypoints.tolist(),
        "state_layout": list(S.labels),
        "input_layout": list(U.labels),
        "t": jsonable(plan.t),
        "x": jsonable(plan.x),
        "u": jsonable(plan.u),
    }
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")
    return path


# --------------------------------------------------------------------------- #
# reading
# --------------------------------------------------------------------------- #
def read_plan(path: str | Path) -> Plan:
    """Read a plan back from its folder or its ``plan.json``.

    The full state is rebuilt from ``trajectory.csv``: attitude rates from
    the backward-Euler relation ``w_i = (eta_i - eta_{i-1}) / dt`` and the
    velocity integrator from ``v_int = v``. The plan carries no terrain and no
    iterate.

    Raises
    ------
    InputError
        Missing or malformed files.
    """
    p = Path(path)
    pj = p / PLAN_JSON if p.is_dir() else p
    csv_path = pj.parent / TRAJECTORY_CSV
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
    return plan_from_files(info, {name: table[:, j] for j, name in enumerate(header)}, pj, csv_path)


def plan_from_files(
    info: Mapping[str, Any], columns: Mapping[str, np.ndarray], plan_path: Path, csv_path: Path
) -> Plan:
    """The :class:`Plan` of a parsed ``plan.json`` and the ``trajectory.csv`` columns.

    What :func:`read_plan` builds once it has read the files; a reader that already
    holds them (``Results.plan`` and ``Results.trajectory`` of
    :func:`~terrainflight.io.results.load_results`) builds the plan without reading again.

    Parameters
    ----------
    info : Mapping
        ``plan.json``.
    columns : Mapping of str to numpy.ndarray
        ``trajectory.csv`` columns in file order, each shape (n,).
    plan_path, csv_path : Path
        The files, for the messages.

    Raises
    ------
    InputError
        Columns other than :data:`TRAJECTORY_COLUMNS`, a non-numeric column, or a missing or
        malformed entry.
    """
    if list(columns) != TRAJECTORY_COLUMNS:
        raise InputError(f"{csv_path}: columns do not match {','.join(TRAJECTORY_COLUMNS)}")
    try:
        col = {name: np.asarray(v, dtype=float) for name, v in columns.items()}
    except (TypeError, ValueError) as exc:
        raise InputError(f"{csv_path}: malformed table ({exc})") from None
    n = col["t"].shape[0]
    x = np.zeros((n, S.size))
    u = np.zeros((n, U.size))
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
        return Plan(
            status=info["status"],
            t=t,
            x=x,
            u=u,
            waypoints=np.asarray(info["waypoints_local_m"], float),
            nodes_per_segment=list(info["nodes_per_segment"]),
            segment_durations_s=np.asarray(info["segment_durations_s"], float),
            waypoint_errors_m=np.asarray(info["waypoint_errors_m"], float),
            cost=section_from_json(PlanCost, info["cost"], f"{plan_path}: cost"),
            solver=section_from_json(SolverSummary, info["solver"], f"{plan_path}: solver"),
            agl=section_from_json(PlanAglSummary, info["agl"], f"{plan_path}: agl"),
            altitude=dict(info.get("altitude", {})),
            terrain_z=terrain_z,
            clearance_z=clearance_z,
            waypoint_tolerance_m=float(info.get("waypoint_tolerance_m", 0.5)),
            warnings=list(info.get("warnings", [])),
            soft_max_height=_optional(SoftMaxHeightSummary, info, "soft_max_height", plan_path),
            diagnosis=_optional(PlanDiagnosis, info, "diagnosis", plan_path),
            crs=info.get("crs"),
            origin=dict(info.get("origin", {})),
            mission=info.get("mission"),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{plan_path}: missing or malformed entry ({exc})") from None


def _optional(cls: type, info: Mapping[str, Any], key: str, plan_path: Path) -> Any:
    """The ``cls`` section ``key`` of ``plan.json``, None when absent or null."""
    data = info.get(key)
    return None if data is None else section_from_json(cls, data, f"{plan_path}: {key}")


def _agl_nodes_from(info: Mapping[str, Any], x: np.ndarray, terrain_z: np.ndarray) -> np.ndarray:
    """Height above the clearance surface at the nodes, if stored, else above terrain."""
    nodes = info.get("nodes_clearance_agl_m")
    if nodes is not None and len(nodes) == x.shape[0]:
        return np.asarray(nodes, float)
    return x[:, S.idx("z")] - terrain_z
