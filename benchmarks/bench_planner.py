"""Benchmark of the trajectory optimizer against the paper's computation times.

For each paper scenario (examples/scenario1_ned.yaml on the real DEM,
examples/wall_low_ktf.yaml, examples/wall_high_ktf.yaml) and each solver
(IPOPT, fatrop) the NLP is built once, then solved ``--solves`` times:

* ``cold``: every solve starts from the initial guess (what the paper's
  "mean computation time over 50 optimizations" measures);
* ``warm``: re-plans with the waypoints moved by up to 0.2 m (seeded), each
  started from the previous plan.

Then a scaling run: 2, 4, ... 64 segments of a seeded zig-zag over hills,
solve time per segment.

Prints the figures next to the paper's (0.842 s, 5.719 s, 10.526 s on an
i7-9750H) and the targets, and writes ``bench-results/planner.json``.
Timing on a shared machine is noisy: the load average is recorded.

    .venv/bin/python benchmarks/bench_planner.py [--solves 50] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from terrainflight.config import load_mission, mission_from_dict
from terrainflight.planning.mission import flight_terrain
from terrainflight.planning.nlp import TrajectoryPlanner

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
OUT = REPO / "bench-results" / "planner.json"

SCENARIOS = {
    "scenario1": ("scenario1_ned.yaml", 0.842, 0.10),
    "wall_low_ktf": ("wall_low_ktf.yaml", 5.719, 0.5),
    "wall_high_ktf": ("wall_high_ktf.yaml", 10.526, 0.5),
}
"""name -> (mission file, paper's mean solve time [s], target median [s])."""


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, float)
    return {
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def bench_scenario(name: str, solver: str, solves: int, seed: int = 0) -> dict:
    """Build once, then ``solves`` cold and ``solves`` warm solves."""
    path, paper, target = SCENARIOS[name]
    mission = load_mission(EXAMPLES / path)
    mission = mission.model_copy(update={"planner": mission.planner.model_copy(update={"solver": solver})})
    terrain = flight_terrain(mission)
    wp = terrain.waypoints_local
    planner = TrajectoryPlanner(terrain, mission.vehicle_params(), mission.altitude, mission.planner)
    t0 = time.perf_counter()
    first = planner.solve(wp)
    first_wall = time.perf_counter() - t0
    cold_t, cold_cpu, cold_it, statuses = [], [], [], []
    for _ in range(solves):
        p = planner.solve(wp)
        cold_t.append(p.solver.solve_time_s)
        cold_cpu.append(p.solver.solve_cpu_s)
        cold_it.append(p.solver.iterations)
        statuses.append(p.status)
    rng = np.random.default_rng(seed)
    warm_t, warm_cpu, warm_it = [], [], []
    prev = first
    for _ in range(solves):
        moved = wp + np.vstack([[0.0, 0.0], rng.uniform(-0.2, 0.2, (wp.shape[0] - 1, 2))])
        p = planner.solve(moved, warm_start=prev if prev.ok else None)
        warm_t.append(p.solver.solve_time_s)
        warm_cpu.append(p.solver.solve_cpu_s)
        warm_it.append(p.solver.iterations)
        statuses.append(p.status)
        prev = p
    cold = _stats(cold_t)
    return {
        "scenario": name,
        "solver": solver,
        "nodes": int(sum(first.nodes_per_segment)),
        "variables": first.solver.variables,
        "build_time_s": first.solver.build_time_s,
        "first_solve_wall_s": first_wall,
        "cold_solve_s": cold,
        "cold_solve_cpu_s": _stats(cold_cpu),
        "cold_iterations_median": float(np.median(cold_it)),
        "warm_solve_s": _stats(warm_t),
        "warm_solve_cpu_s": _stats(warm_cpu),
        "warm_iterations_median": float(np.median(warm_it)),
        "warm_build_time_s": p.solver.warm_build_time_s or 0.0,
        "statuses": {s: statuses.count(s) for s in sorted(set(statuses))},
        "duration_s": first.duration,
        "paper_mean_s": paper,
        "target_median_s": target,
        "meets_target_cold": cold["median"] <= target,
        "meets_target_warm": float(np.median(warm_t)) <= target,
    }


def bench_terrain_eval(name: str, nodes: int = 240, repeats: int = 200) -> dict:
    """Heights, gradients and Hessians below ``nodes`` points: NumPy (what the solvers use) vs casadi.

    The casadi side is what the planner used before: the derivatives of the mapped
    ``casadi.interpolant`` (second order for the Hessian, first order for the
    Jacobian and the gradient) evaluated separately.
    """
    import casadi as ca

    from terrainflight.planning.terrain_eval import TerrainEvaluator

    mission = load_mission(EXAMPLES / SCENARIOS[name][0])
    terrain = flight_terrain(mission)
    surface = terrain.clearance
    x0, y0, x1, y1 = surface.grid.bounds
    rng = np.random.default_rng(0)
    xy = np.vstack([rng.uniform(x0, x1, nodes), rng.uniform(y0, y1, nodes)])
    ev = TerrainEvaluator(surface, "interpolant")
    p = ca.MX.sym("xy", 2)
    h = ev._casadi_spline()(p)
    hess, grad = ca.hessian(h, p)
    d2 = ca.Function("d2", [p], [ca.vertcat(h, grad, hess[0, 0], hess[0, 1], hess[1, 1])]).map(nodes)
    d1 = ca.Function("d1", [p], [ca.vertcat(h, grad)]).map(nodes)

    def timed(fn) -> float:
        fn()
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        return (time.perf_counter() - t0) / repeats

    t_np = timed(lambda: surface.derivatives(xy[0], xy[1]))
    t_ca = timed(lambda: (d2(xy), d1(xy), d1(xy)))
    ref = np.asarray(d2(xy)).T
    err = float(np.abs(surface.derivatives(xy[0], xy[1]) - ref).max())
    print(
        f"  {name:14s} grid {surface.grid.z.size:6d} nodes, {nodes} points: NumPy {t_np * 1e3:6.3f} ms, "
        f"casadi interpolant derivatives {t_ca * 1e3:6.3f} ms per iteration's evaluations "
        f"({t_ca / t_np:4.1f}x); largest difference {err:.1e}",
        flush=True,
    )
    return {
        "scenario": name,
        "grid_nodes": int(surface.grid.z.size),
        "points": nodes,
        "numpy_s": t_np,
        "casadi_interpolant_s": t_ca,
        "max_abs_difference": err,
    }


def zigzag_mission(segments: int, nodes: int) -> object:
    """A seeded zig-zag of ``segments`` segments (about 12 m each) over hills."""
    rng = np.random.default_rng(segments)
    pts = [np.array([0.0, 0.0])]
    heading = 0.0
    for k in range(segments):
        heading += (1 if k % 2 else -1) * rng.uniform(0.4, 0.9)
        pts.append(pts[-1] + 12.0 * np.array([np.cos(heading), np.sin(heading)]))
    p = np.asarray(pts)
    p -= 0.5 * (p.min(axis=0) + p.max(axis=0))
    span = float(np.max(np.ptp(p, axis=0))) + 80.0
    return mission_from_dict(
        {
            "name": f"zigzag{segments}",
            "terrain": {
                "synthetic": {
                    "kind": "hills",
                    "size_m": [span, span],
                    "resolution_m": 2.0,
                    "height_m": 4.0,
                    "hill_sigma_m": 12.0,
                    "hills": 8,
                    "seed": 1,
                },
                "footprint": {"enabled": False},
            },
            "waypoints": {"crs": "local", "points": p.tolist()},
            "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 3.5},
            "planner": {"nodes_per_segment": nodes},
        }
    )


def _growth(rows: list[dict]) -> tuple[float, float]:
    """Least-squares slopes of log(solve time) and log(time per iteration) over log(segments)."""
    lk = np.log([r["segments"] for r in rows])
    t = np.array([r["solve_median_s"] for r in rows])
    it = np.array([r["iterations_median"] for r in rows])
    return float(np.polyfit(lk, np.log(t), 1)[0]), float(np.polyfit(lk, np.log(t / it), 1)[0])


def bench_scaling(solver: str, sizes: list[int], nodes: int, solves: int) -> list[dict]:
    rows = []
    for k in sizes:
        m = zigzag_mission(k, nodes)
        m = m.model_copy(update={"planner": m.planner.model_copy(update={"solver": solver})})
        terrain = flight_terrain(m)
        planner = TrajectoryPlanner(terrain, m.vehicle_params(), m.altitude, m.planner)
        first = planner.solve(terrain.waypoints_local)
        times, cpu, iters, ok = [], [], [], []
        for _ in range(solves):
            p = planner.solve(terrain.waypoints_local)
            times.append(p.solver.solve_time_s)
            cpu.append(p.solver.solve_cpu_s)
            iters.append(p.solver.iterations)
            ok.append(p.ok)
        med = float(np.median(times))
        med_cpu = float(np.median(cpu))
        rows.append(
            {
                "solver": solver,
                "segments": k,
                "nodes": k * nodes,
                "build_time_s": first.solver.build_time_s,
                "solve_median_s": med,
                "solve_per_segment_s": med / k,
                "solve_cpu_median_s": med_cpu,
                "solve_cpu_per_segment_s": med_cpu / k,
                "iterations_median": float(np.median(iters)),
                "all_ok": bool(all(ok)),
            }
        )
        print(
            f"  {solver:6s} {k:3d} segments {k * nodes:5d} nodes  build {first.solver.build_time_s:6.2f} s  "
            f"solve {med:7.3f} s  per segment {1e3 * med / k:7.2f} ms  CPU per segment {1e3 * med_cpu / k:7.2f} ms  "
            f"it {np.median(iters):5.0f}  "
            f"{'ok' if all(ok) else 'FAILED'}",
            flush=True,
        )
    fit = [r for r in rows if r["segments"] >= 4] or rows  # 2 segments are start-up dominated
    if len(fit) >= 2:
        expo, expo_it = _growth(fit)
        # the larger sizes alone: the instructions per segment and iteration do not grow
        # from 4 segments on (benchmarks/instructions_planner.py), the time per segment is
        # not, where the working set outgrows the CPU's caches
        late = [r for r in fit if r["segments"] >= 16]
        expo_late, expo_it_late = _growth(late) if len(late) >= 2 else (None, None)
        late_txt = (
            "n/a (needs two sizes)" if expo_late is None else f"^{expo_it_late:.2f} and ^{expo_late:.2f}"
        )
        verdict = ", ".join(
            f"{what} {'meets' if e <= 1.1 else 'MISSES'}"
            for what, e in (("per iteration", expo_it), ("solve", expo))
        )
        print(
            f"  {solver:6s} growth {fit[0]['segments']} -> {fit[-1]['segments']} segments (log-log fit): "
            f"time per iteration ~ segments^{expo_it:.2f}, solve time ~ segments^{expo:.2f} (iterations "
            f"{fit[0]['iterations_median']:.0f} -> {fit[-1]['iterations_median']:.0f}); from 16 segments on "
            f"{late_txt} (target: linear, exponent <= 1; up to 1.1 taken as timing noise); "
            f"{fit[0]['segments']} -> {fit[-1]['segments']} fit: {verdict}",
            flush=True,
        )
        for r in rows:
            r["growth_exponent"] = expo
            r["growth_exponent_per_iteration"] = expo_it
            r["growth_exponent_from_16"] = expo_late
            r["growth_exponent_per_iteration_from_16"] = expo_it_late
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--solves", type=int, default=50, help="solves per scenario and mode")
    ap.add_argument("--quick", action="store_true", help="5 solves per scenario, scaling up to 16 segments")
    ap.add_argument("--solvers", default="ipopt,fatrop")
    ap.add_argument("--scaling-only", action="store_true", help="run only the segment scaling")
    args = ap.parse_args()
    solves = 5 if args.quick else args.solves
    solvers = args.solvers.split(",")
    sizes = [2, 4, 8, 16] if args.quick else [2, 4, 8, 16, 32, 64]
    warnings.simplefilter("ignore")
    load0 = os.getloadavg()[0]
    results: list[dict] = []
    print(f"trajectory optimizer benchmark: {solves} solves per case, load average {load0:.2f}, "
          f"{os.cpu_count()} cores (timings on a shared machine are noisy)")  # fmt: skip
    print("wall-clock solve times [s]; 'cpu' = process CPU time of the median solve; targets on the median")
    print(f"{'scenario':14s} {'solver':6s} {'nodes':>5s} {'build':>6s} | {'cold mean':>9s} {'median':>7s} "
          f"{'p95':>7s} {'cpu':>6s} {'it':>4s} | {'warm mean':>9s} {'median':>7s} {'p95':>7s} {'cpu':>6s} "
          f"{'it':>4s} | {'paper':>6s} {'target':>6s} cold/warm")  # fmt: skip
    for name, (path, _, _) in [] if args.scaling_only else SCENARIOS.items():
        m = load_mission(EXAMPLES / path)
        dem = m.dem_path()
        if dem is not None and not dem.is_file():
            print(f"{name:14s} skipped: {dem} not found")
            continue
        for solver in solvers:
            r = bench_scenario(name, solver, solves)
            results.append(r)
            c, w = r["cold_solve_s"], r["warm_solve_s"]
            cc, wc = r["cold_solve_cpu_s"], r["warm_solve_cpu_s"]
            verdict = "/".join(
                "meets" if r[k] else "MISSES" for k in ("meets_target_cold", "meets_target_warm")
            )
            print(
                f"{name:14s} {solver:6s} {r['nodes']:5d} {r['build_time_s']:6.2f} | {c['mean']:9.3f} "
                f"{c['median']:7.3f} {c['p95']:7.3f} {cc['median']:6.3f} {r['cold_iterations_median']:4.0f} | "
                f"{w['mean']:9.3f} {w['median']:7.3f} {w['p95']:7.3f} {wc['median']:6.3f} "
                f"{r['warm_iterations_median']:4.0f} | {r['paper_mean_s']:6.3f} {r['target_median_s']:6.2f} "
                f"{verdict} {r['statuses']}",
                flush=True,
            )
    print("terrain evaluation per solver iteration: heights, gradients, Hessians below the nodes")
    terrain_eval: list[dict] = []
    for name in () if args.scaling_only else ("scenario1", "wall_high_ktf"):
        m = load_mission(EXAMPLES / SCENARIOS[name][0])
        if m.dem_path() is None or m.dem_path().is_file():
            terrain_eval.append(bench_terrain_eval(name))
    print("scaling (20 nodes per segment, solve time per segment; target: no worse than linear growth)")
    scaling: list[dict] = []
    for solver in solvers:
        scaling += bench_scaling(solver, sizes, 20, 7)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(
        json.dumps(
            {
                "benchmark": "planner",
                "machine": {
                    "platform": platform.platform(),
                    "cpus": os.cpu_count(),
                    "load_average_start": load0,
                    "load_average_end": os.getloadavg()[0],
                },
                "solves": solves,
                "scenarios": results,
                "terrain_eval": terrain_eval,
                "scaling": scaling,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
