"""Benchmark of long missions: lawnmower surveys of 10, 20, 42 and 100 waypoints.

Each survey is a ``survey:`` block over the real Sagehen Creek DEM beside the
repository (``../shared/data/dem/sagehen_creek_ca_10m.tif``, EPSG:26911): lines
15 m apart across x 217500-217800, as many lines as the size needs (21 lines =
42 waypoints = the 300 m x 300 m box of issue 14, 6.6 km; 100 waypoints = 50
lines, the box extended north), ``nodes_per_segment: auto``, 4 m/s wind.

Every size runs in a fresh child process (peak memory is per process) and is
timed as a user waits for it: load (mission file, survey, DEM), build (all NLPs
built) and solve (all IPOPT calls), total wall time, process CPU time,
iterations and peak resident memory. Then the log-log slope of the total time
against the number of segments (least squares over the sizes), for the
default planner (``windows: auto``: one NLP below 16 segments, windows from
16 on) and, with ``--full``, for the whole mission as one NLP.

    .venv/bin/python benchmarks/bench_long.py [--sizes 10 20 42 100] [--full]

Writes ``bench-results/long.json``. Timing on a shared machine is noisy: the
load average before and after each run is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEM = REPO.parent / "shared" / "data" / "dem" / "sagehen_creek_ca_10m.tif"
OUT = REPO / "bench-results" / "long.json"
X0, X1, Y0, SPACING = 217500.0, 217800.0, 4369500.0, 15.0


def mission_text(n_wp: int) -> str:
    """A survey mission of ``n_wp`` waypoints (two per line)."""
    lines = n_wp // 2
    y1 = Y0 + (lines - 1) * SPACING
    return f"""name: survey-{n_wp}
terrain:
  dem: {DEM}
survey:
  crs: EPSG:26911
  polygon: [[{X0}, {Y0}], [{X1}, {Y0}], [{X1}, {y1}], [{X0}, {y1}]]
  spacing_m: {SPACING}
  heading_deg: 90
  start: south-west
altitude: {{desired_m: 3.0, min_m: 2.5, max_m: 3.5}}
planner: {{nodes_per_segment: auto}}
wind: {{mean_mps: [4.0, 0.0, 0.0]}}
vehicle: friends-hexacopter
"""


def child(path: str, windows: str) -> None:
    """One timed plan in this process; prints a JSON line."""
    import warnings

    t0, c0 = time.perf_counter(), time.process_time()
    from terrainflight.config import load_mission
    from terrainflight.planning.mission import mission_terrain, mission_waypoints
    from terrainflight.planning.nlp import TrajectoryPlanner

    m = load_mission(path)
    m = m.model_copy(update={"planner": m.planner.model_copy(update={"windows": windows})})
    terrain = mission_terrain(m)
    wp = mission_waypoints(m, terrain)
    t_load = time.perf_counter() - t0
    pl = TrajectoryPlanner(terrain, m.vehicle_params(), m.altitude, m.planner)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = pl.solve(wp)
    total = time.perf_counter() - t0
    att = plan.solver.get("attempts", [])
    print(
        json.dumps(
            {
                "waypoints": len(wp),
                "segments": len(wp) - 1,
                "nodes": int(sum(plan.nodes_per_segment)),
                "windows": len(plan.solver.get("windows", [])) or None,
                "route_m": float(np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1))),
                "plan_duration_s": float(plan.t[-1]),
                "status": plan.status,
                "cost": float(plan.cost["total"]),
                "load_s": t_load,
                "build_s": float(sum(a["build_time_s"] for a in att)),
                "solve_s": float(sum(a["solve_time_s"] for a in att)),
                "solve_cpu_s": float(sum(a.get("solve_cpu_s", 0.0) for a in att)),
                "total_s": total,
                "total_cpu_s": time.process_time() - c0,
                "iterations": int(sum(a["iterations"] for a in att)),
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "waypoint_error_max_m": float(np.max(plan.waypoint_errors_m)),
                "dense_min_m": float(plan.agl["dense_min_m"]),
            }
        )
    )


def slope(segments: list[int], times: list[float]) -> float:
    """Least-squares slope of log(time) against log(segments)."""
    if len(segments) < 2:
        return float("nan")
    return float(np.polyfit(np.log(segments), np.log(times), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 42, 100], help="waypoints (even)")
    ap.add_argument("--full", action="store_true", help="also plan each survey as one NLP")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(*a.child)
        return
    if not DEM.is_file():
        print(f"bench_long: DEM not found: {DEM} (skipped)")
        return
    modes = ["auto"] + (["never"] if a.full else [])
    rows: list[dict] = []
    env = {**os.environ, "PYTHONPATH": str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in modes:
            for n in a.sizes:
                if n % 2:
                    raise SystemExit(f"bench_long: --sizes must be even (two waypoints per line), got {n}")
                path = Path(tmp) / f"survey_{n}.yaml"
                path.write_text(mission_text(n))
                la0 = os.getloadavg()[0]
                out = subprocess.run(
                    [sys.executable, __file__, "--child", str(path), mode],
                    capture_output=True,
                    text=True,
                    env=env,
                    check=False,
                )
                if out.returncode != 0:
                    tail = "\n".join(out.stderr.strip().splitlines()[-3:])
                    raise SystemExit(f"bench_long: {n} waypoints ({mode}) failed:\n{tail}")
                row = json.loads(out.stdout.strip().splitlines()[-1])
                row.update(
                    {"mode": "auto" if mode == "auto" else "full", "loadavg": [la0, os.getloadavg()[0]]}
                )
                rows.append(row)
                print(
                    f"{row['mode']:4s} {n:4d} wp {row['segments']:3d} seg {row['nodes']:6d} nodes "
                    f"{row['windows'] or 1:3d} NLP(s) "
                    f"{row['route_m'] / 1000:5.2f} km: load {row['load_s']:5.2f} s, build {row['build_s']:6.2f} s, "
                    f"solve {row['solve_s']:6.2f} s, total {row['total_s']:6.2f} s (cpu {row['total_cpu_s']:6.2f} s), "
                    f"{row['iterations']:4d} it, peak {row['peak_rss_mb']:6.0f} MB, {row['status']}, "
                    f"load avg {la0:.1f}",
                    flush=True,
                )
    summary = {}
    for mode in ("auto", "full"):
        sel = [r for r in rows if r["mode"] == mode]
        if sel:
            seg = [r["segments"] for r in sel]
            summary[mode] = {
                "slope_total_wall": slope(seg, [r["total_s"] for r in sel]),
                "slope_total_cpu": slope(seg, [r["total_cpu_s"] for r in sel]),
                "slope_peak_rss": slope(seg, [r["peak_rss_mb"] for r in sel]),
            }
            s = summary[mode]
            print(
                f"{mode}: log-log slope of total time against segments {s['slope_total_wall']:.2f} (wall), "
                f"{s['slope_total_cpu']:.2f} (cpu); of peak memory {s['slope_peak_rss']:.2f}  (target <= 1.1)"
            )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(
        json.dumps(
            {"machine": platform.processor() or platform.machine(), "runs": rows, "summary": summary},
            indent=1,
        )
    )
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
