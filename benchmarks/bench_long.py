"""Benchmark of long missions: lawnmower surveys on every shared DEM, and on Sagehen Creek.

``--suite dems`` (the default; issue 24): on every DEM in ``../shared/data/dem/``
(``*.tif`` and ``*.dem``; skipped cleanly when the folder is absent) a lawnmower
survey of 10 and of 40 waypoints -- 12 m line spacing, 240 m east-west lines,
window 2.5-4.0 m (desired 3.0 m), ``nodes_per_segment: auto``, the vehicle's
footprint -- centred on the steepest part of the DEM: the 240 m x 228 m box of
largest mean slope (finite-difference slope of the DEM, in metres on a
geographic DEM), at least ``EDGE_M`` inside its edges. Per DEM it reports the
planning cost per segment (total wall and CPU time over the segments), the
log-log slope of the total time against the segments, and the windows solved
twice (more than one solve of a window or of the one NLP; 0 expected). The
acceptance of issue 24: per-segment cost on the steepest DEM within 1.5x of
Sagehen's, slope <= 1.1 on each, no window solved twice.

``--suite sagehen``: each survey is a ``survey:`` block over the real Sagehen Creek DEM beside the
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

    .venv/bin/python benchmarks/bench_long.py [--suite dems|sagehen] [--sizes 10 20 42 100] [--full]

Writes ``bench-results/long.json`` (``long_dems.json`` for the DEM suite). Timing on a shared machine is noisy: the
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
DEM_DIR = REPO.parent / "shared" / "data" / "dem"
DEM = DEM_DIR / "sagehen_creek_ca_10m.tif"
OUT = REPO / "bench-results" / "long.json"
OUT_DEMS = REPO / "bench-results" / "long_dems.json"
X0, X1, Y0, SPACING = 217500.0, 217800.0, 4369500.0, 15.0
LINE_M, LINE_SPACING_M = 240.0, 12.0
"""The DEM suite's lawnmower: lines this long, this far apart [m]."""
DEM_SIZES = (10, 40)
"""Waypoints of the DEM suite's surveys (two per line)."""
EDGE_M = 60.0
"""Smallest distance of the survey box from the DEM's edge [m] (room for the terrain crop)."""


def steepest_box(path: Path, width_m: float, height_m: float) -> dict:
    """The centre of the ``width_m`` x ``height_m`` box of largest mean slope in the DEM at ``path``.

    The slope is the norm of the DEM's central differences [m/m], in metres per metre on a
    geographic DEM too (the degrees scaled at the box's latitude); boxes touching no-data cells or
    within :data:`EDGE_M` of the edge are left out.

    Returns
    -------
    dict
        ``crs`` (a projected CRS the box is axis-aligned in: the DEM's, or the UTM zone of a
        geographic DEM), ``centre`` (in that CRS) [m], ``mean_slope_deg`` of the box.
    """
    import pyproj
    import rasterio
    from scipy import ndimage

    with rasterio.open(path) as ds:
        z = ds.read(1, masked=True).astype(float).filled(np.nan)
        tr, crs = ds.transform, ds.crs
    z[~np.isfinite(z) | (np.abs(z) > 1e5)] = np.nan
    rows, cols = z.shape
    lat0 = None
    if crs.is_geographic:
        lat0 = tr.f + tr.e * rows / 2
        dx = abs(tr.a) * 111_320.0 * np.cos(np.radians(lat0))
        dy = abs(tr.e) * 110_540.0
    else:
        dx, dy = abs(tr.a), abs(tr.e)
    gy, gx = np.gradient(z, dy, dx)
    slope = np.hypot(gx, gy)
    valid = np.isfinite(slope)
    bw, bh = max(1, round(width_m / dx)), max(1, round(height_m / dy))
    mean = ndimage.uniform_filter(np.where(valid, slope, 0.0), size=(bh, bw), mode="constant")
    frac = ndimage.uniform_filter(valid.astype(float), size=(bh, bw), mode="constant")
    ex, ey = int(np.ceil((EDGE_M + width_m / 2) / dx)), int(np.ceil((EDGE_M + height_m / 2) / dy))
    score = np.where(frac > 1.0 - 1e-9, mean, -np.inf)
    score[:ey], score[rows - ey :], score[:, :ex], score[:, cols - ex :] = -np.inf, -np.inf, -np.inf, -np.inf
    r, c = np.unravel_index(int(np.argmax(score)), score.shape)
    if not np.isfinite(score[r, c]):
        raise SystemExit(f"bench_long: {path.name} has no {width_m:g} m x {height_m:g} m box of valid cells")
    x, y = tr * (c + 0.5, r + 0.5)
    out_crs = crs.to_string()
    if crs.is_geographic:
        zone = int((x + 180.0) // 6) + 1
        out_crs = f"EPSG:{32600 + zone if y >= 0 else 32700 + zone}"
        x, y = pyproj.Transformer.from_crs(crs.to_string(), out_crs, always_xy=True).transform(x, y)
    return {
        "crs": out_crs,
        "centre": [float(x), float(y)],
        "mean_slope_deg": float(np.degrees(np.arctan(score[r, c]))),
    }


def box_slope_deg(path: Path, box: dict, width_m: float, height_m: float) -> float:
    """Mean slope [deg] of the DEM (projected, in metres) over the box centred at ``box['centre']``."""
    import rasterio

    with rasterio.open(path) as ds:
        z = ds.read(1, masked=True).astype(float).filled(np.nan)
        tr = ds.transform
    gy, gx = np.gradient(z, abs(tr.e), abs(tr.a))
    cx, cy = box["centre"]
    c0, r0 = ~tr * (cx - width_m / 2, cy + height_m / 2)
    c1, r1 = ~tr * (cx + width_m / 2, cy - height_m / 2)
    sl = np.hypot(gx, gy)[int(r0) : int(np.ceil(r1)), int(c0) : int(np.ceil(c1))]
    return float(np.degrees(np.arctan(np.nanmean(sl))))


def dem_mission_text(path: Path, box: dict, n_wp: int) -> str:
    """A lawnmower survey of ``n_wp`` waypoints (two per line) centred on ``box`` over the DEM ``path``."""
    lines = n_wp // 2
    cx, cy = box["centre"]
    # n lines span (n - 1) spacings; a hair more so that floor(W / spacing) + 1 = n exactly
    half_w, half_h = LINE_M / 2, ((lines - 1) * LINE_SPACING_M + 0.5) / 2
    poly = [
        [cx - half_w, cy - half_h],
        [cx + half_w, cy - half_h],
        [cx + half_w, cy + half_h],
        [cx - half_w, cy + half_h],
    ]
    return f"""name: {path.stem}-survey-{n_wp}
terrain:
  dem: {path}
survey:
  crs: {box["crs"]}
  polygon: {json.dumps(poly)}
  spacing_m: {LINE_SPACING_M}
  heading_deg: 90
  start: south-west
altitude: {{desired_m: 3.0, min_m: 2.5, max_m: 4.0}}
planner: {{nodes_per_segment: auto}}
vehicle: friends-hexacopter
"""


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
    att = plan.solver.attempts
    wins = plan.solver.windows or ()
    # a window (or the one NLP) solved more than once
    twice = sum(w.get("solves", 1) > 1 for w in wins) if wins else int(len(att) > 1)
    print(
        json.dumps(
            {
                "waypoints": len(wp),
                "segments": len(wp) - 1,
                "nodes": int(sum(plan.nodes_per_segment)),
                "windows": len(plan.solver.windows or ()) or None,
                "route_m": float(np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1))),
                "plan_duration_s": float(plan.t[-1]),
                "status": plan.status,
                "cost": float(plan.cost.total),
                "load_s": t_load,
                "build_s": float(sum(a["build_time_s"] for a in att)),
                "solve_s": float(sum(a["solve_time_s"] for a in att)),
                "solve_cpu_s": float(sum(a.get("solve_cpu_s", 0.0) for a in att)),
                "total_s": total,
                "total_cpu_s": time.process_time() - c0,
                "iterations": int(sum(a["iterations"] for a in att)),
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "waypoint_error_max_m": float(np.max(plan.waypoint_errors_m)),
                "dense_min_m": float(plan.agl.dense_min_m),
                # the plan's quality: heights above the clearance surface and the ground below [m]
                "agl_min_m": float(plan.agl.min_m),
                "ground_min_m": float(plan.agl.ground_min_m),
                "ground_max_m": float(plan.agl.ground_max_m),
                "ground_rms_error_m": float(plan.agl.ground_rms_error_m),
                "ceiling_raised_max_m": max(
                    plan.solver.relaxed_h_plus.raised_m if plan.solver.relaxed_h_plus else (), default=0.0
                ),
                "solved_twice": twice,
                "relaxed_h_plus_nodes": len(plan.solver.relaxed_h_plus.nodes)
                if plan.solver.relaxed_h_plus
                else 0,
                "h_plus_exceeded_nodes": plan.soft_max_height.nodes_exceeded if plan.soft_max_height else 0,
                "diagnosis": plan.diagnosis.message if plan.diagnosis else None,
            }
        )
    )


def run_child(path: Path, mode: str, timeout_s: float | None = None) -> dict:
    """Plan the mission at ``path`` in a fresh process (``windows`` = ``mode``); its JSON row
    (``timeout`` set when the plan took longer than ``timeout_s``)."""
    env = {**os.environ, "PYTHONPATH": str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    la0 = os.getloadavg()[0]
    cmd = [sys.executable, __file__, "--child", str(path), mode]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"status": f"timeout ({timeout_s:g} s)", "timeout": True, "loadavg": [la0, os.getloadavg()[0]]}
    if out.returncode != 0:
        tail = "\n".join(out.stderr.strip().splitlines()[-3:])
        raise SystemExit(f"bench_long: {path.name} ({mode}) failed:\n{tail}")
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row["loadavg"] = [la0, os.getloadavg()[0]]
    return row


def dem_suite(timeout_s: float, only: list[str] | None = None, reference: bool = True) -> None:
    """The DEM suite: per shared DEM, surveys of :data:`DEM_SIZES` waypoints on its steepest part
    (a plan taking longer than ``timeout_s`` is stopped and reported as such); ``only`` keeps the
    DEMs whose file name contains one of its strings, ``reference`` the Sagehen reference."""
    dems = sorted([*DEM_DIR.glob("*.tif"), *DEM_DIR.glob("*.dem")]) if DEM_DIR.is_dir() else []
    if not dems:
        print(f"bench_long: no DEM in {DEM_DIR} (skipped)")
        return
    rows: list[dict] = []
    summary: dict[str, dict] = {}
    height = (max(DEM_SIZES) // 2 - 1) * LINE_SPACING_M
    # Sagehen's survey box of issue 14 (its gentle middle, the 13 s survey) as the reference, then
    # the steepest part of every DEM
    cases = [("sagehen (issue 14 box)", DEM, {"crs": "EPSG:26911", "centre": [(X0 + X1) / 2, Y0 + 150.0]})]
    cases = cases if reference else []
    cases += [(dem.name, dem, None) for dem in dems if not only or any(o in dem.name for o in only)]
    with tempfile.TemporaryDirectory() as tmp:
        for label, dem, fixed in cases:
            if not dem.is_file():
                continue
            box = fixed or steepest_box(dem, LINE_M, height)
            if "mean_slope_deg" not in box:
                box["mean_slope_deg"] = box_slope_deg(dem, box, LINE_M, height)
            sel = []
            for n in DEM_SIZES:
                path = Path(tmp) / f"{dem.stem}_{n}_{len(rows)}.yaml"
                path.write_text(dem_mission_text(dem, box, n))
                row = run_child(path, "auto", timeout_s)
                row.update(dem=label, box=box, waypoints=row.get("waypoints", n))
                rows.append(row)
                if row.get("timeout"):
                    print(f"{label:34s} {n:3d} wp: {row['status']}, load {row['loadavg'][0]:.1f}", flush=True)
                    continue
                sel.append(row)
                print(
                    f"{label:34s} {n:3d} wp {row['segments']:3d} seg {row['nodes']:5d} nodes "
                    f"{row['windows'] or 1:2d} NLP(s): total {row['total_s']:6.1f} s (cpu {row['total_cpu_s']:6.1f} s), "
                    f"{row['total_s'] / row['segments']:5.2f} s/seg (cpu {row['total_cpu_s'] / row['segments']:5.2f}), "
                    f"{row['iterations']:4d} it, h+ relaxed at {row['relaxed_h_plus_nodes']} nodes "
                    f"(exceeded at {row['h_plus_exceeded_nodes']}), solved twice {row['solved_twice']}, "
                    f"above ground {row['ground_min_m']:.2f}-{row['ground_max_m']:.2f} m "
                    f"(RMS {row['ground_rms_error_m']:.2f}), above clearance >= {row['agl_min_m']:.2f} m, "
                    f"dense {row['dense_min_m']:.2f} m, "
                    f"{row['status']}, load {row['loadavg'][0]:.1f}",
                    flush=True,
                )
            if len(sel) < len(DEM_SIZES):
                summary[label] = {"mean_slope_deg": box["mean_slope_deg"], "timeout": True}
                continue
            seg = [r["segments"] for r in sel]
            big = sel[-1]
            summary[label] = {
                "mean_slope_deg": box["mean_slope_deg"],
                "per_segment_wall_s": big["total_s"] / big["segments"],
                "per_segment_cpu_s": big["total_cpu_s"] / big["segments"],
                "slope_total_wall": slope(seg, [r["total_s"] for r in sel]),
                "slope_total_cpu": slope(seg, [r["total_cpu_s"] for r in sel]),
                "solved_twice": int(sum(r["solved_twice"] for r in sel)),
                "ok": all(r["status"] != "failed" for r in sel),
            }
    others = [k for k in summary if k != "sagehen (issue 14 box)"]
    steep = max(others, key=lambda k: summary[k]["mean_slope_deg"]) if others else None
    ref = summary.get("sagehen (issue 14 box)")
    print(f"\n{'DEM':34s} {'slope':>6s} {'s/seg':>6s} {'cpu/seg':>7s} {'log-log':>7s} {'cpu':>5s} twice")
    for name, r in summary.items():
        if r.get("timeout"):
            print(f"{name:34s} {r['mean_slope_deg']:5.1f}d  timeout")
            continue
        print(
            f"{name:34s} {r['mean_slope_deg']:5.1f}d {r['per_segment_wall_s']:6.2f} {r['per_segment_cpu_s']:7.2f} "
            f"{r['slope_total_wall']:7.2f} {r['slope_total_cpu']:5.2f} {r['solved_twice']:5d}"
            + ("" if r["ok"] else "  FAILED")
        )
    accept: dict[str, object] = {"steepest": steep}
    if ref is not None and steep is not None and not ref.get("timeout") and not summary[steep].get("timeout"):
        ratio = summary[steep]["per_segment_cpu_s"] / ref["per_segment_cpu_s"]
        ratio_wall = summary[steep]["per_segment_wall_s"] / ref["per_segment_wall_s"]
        accept.update(steepest_over_sagehen_cpu=ratio, steepest_over_sagehen_wall=ratio_wall)
        print(
            f"steepest ({steep}) per segment: {ratio:.2f}x Sagehen's (cpu), {ratio_wall:.2f}x (wall); target <= 1.5"
        )
    done = [r for r in summary.values() if not r.get("timeout")]
    accept["max_slope"] = max(
        (max(r["slope_total_wall"], r["slope_total_cpu"]) for r in done), default=float("nan")
    )
    accept["solved_twice"] = int(sum(r["solved_twice"] for r in done))
    print(
        f"largest log-log slope {accept['max_slope']:.2f} (target <= 1.1); windows solved twice {accept['solved_twice']}"
    )
    OUT_DEMS.parent.mkdir(parents=True, exist_ok=True)
    OUT_DEMS.write_text(
        json.dumps(
            {
                "machine": platform.processor() or platform.machine(),
                "runs": rows,
                "summary": summary,
                "acceptance": accept,
            },
            indent=1,
        )
    )
    print(f"wrote {OUT_DEMS}")


def slope(segments: list[int], times: list[float]) -> float:
    """Least-squares slope of log(time) against log(segments)."""
    if len(segments) < 2:
        return float("nan")
    return float(np.polyfit(np.log(segments), np.log(times), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 42, 100], help="waypoints (even)")
    ap.add_argument("--full", action="store_true", help="also plan each survey as one NLP")
    ap.add_argument("--suite", choices=["dems", "sagehen"], default="dems", help="which surveys (see above)")
    ap.add_argument(
        "--timeout", type=float, default=900.0, help="DEM suite: longest plan [s] before it is stopped"
    )
    ap.add_argument(
        "--dems", nargs="+", help="DEM suite: only the DEMs whose file name contains one of these"
    )
    ap.add_argument(
        "--no-reference", action="store_true", help="DEM suite: leave out Sagehen's reference box"
    )
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(*a.child)
        return
    if a.suite == "dems":
        dem_suite(a.timeout, a.dems, not a.no_reference)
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
