"""Instructions per planner solve, counted by valgrind's callgrind (deterministic).

Wall-clock times on a shared machine drift (by up to 1.5x within minutes on
the development machine), which hides changes of a few per cent and mixes
the memory hierarchy into the scaling. Callgrind counts the instructions executed
inside the solver call (``casadi::Nlpsol::eval``: the solver, its linear
algebra and every function it evaluates; not the NLP build), the same on
every run of the same code.

For each case the NLP is built and solved once from the initial guess in a
child process under callgrind (about 50x slower than native: the 32-segment
cases take a few minutes each). Prints instructions per solve, per iteration
and per segment and iteration, and the exponent of a log-log fit of the
latter over the segment counts (0 = the work per segment and iteration is
constant, i.e. linear growth). Writes ``bench-results/planner_instructions.json``.
Needs ``valgrind`` on the PATH; skips otherwise.

    .venv/bin/python benchmarks/instructions_planner.py [--segments 4,8,16,32] [--solvers ipopt,fatrop]
        [--scenarios scenario1,wall_low_ktf,wall_high_ktf]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_planner import EXAMPLES, SCENARIOS, zigzag_mission
from terrainflight.config import load_mission

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench-results" / "planner_instructions.json"


def child(solver: str, case: str) -> None:
    """Build the NLP of ``case`` (a scenario name or a segment count), solve it once, print JSON."""
    from terrainflight.planning.mission import flight_terrain
    from terrainflight.planning.nlp import TrajectoryPlanner

    warnings.simplefilter("ignore")
    if case.isdigit():
        mission = zigzag_mission(int(case), 20)
    else:
        mission = load_mission(EXAMPLES / SCENARIOS[case][0])
    mission = mission.model_copy(update={"planner": mission.planner.model_copy(update={"solver": solver})})
    terrain = flight_terrain(mission)
    planner = TrajectoryPlanner(terrain, mission.vehicle_params(), mission.altitude, mission.planner)
    plan = planner.solve(terrain.waypoints_local)
    print(
        "RESULT "
        + json.dumps(
            {
                "iterations": plan.solver.iterations,
                "status": plan.status,
                "nodes": int(sum(plan.nodes_per_segment)),
                "cost": plan.cost.total,
            }
        ),
        flush=True,
    )


def count(solver: str, case: str) -> dict:
    """Run :func:`child` under callgrind.

    Returns
    -------
    dict
        ``instructions`` (executed inside ``casadi::Nlpsol::eval``, a count),
        ``iterations``, ``status``, ``nodes``, ``cost``, ``solver``, ``case``.

    Raises
    ------
    RuntimeError
        The run failed or counted nothing (the solver call was not found).
    """
    with tempfile.TemporaryDirectory(prefix="tf-callgrind-") as tmp:
        cmd = [
            "valgrind",
            "--tool=callgrind",
            "--collect-atstart=no",
            "--toggle-collect=casadi::Nlpsol::eval(*",
            f"--callgrind-out-file={Path(tmp) / 'callgrind.out'}",
            sys.executable,
            str(Path(__file__).resolve()),
            "--child",
            solver,
            case,
        ]
        # one BLAS thread and a fixed hash seed: the same work on every run
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONHASHSEED="0")
        run = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    result = re.search(r"^RESULT (.*)$", run.stdout, re.M)
    collected = re.search(r"^==\d+== Collected : (\d+)", run.stderr, re.M)
    if run.returncode != 0 or result is None or collected is None or int(collected.group(1)) == 0:
        own = [line for line in run.stderr.splitlines() if not re.match(r"^==\d+==", line)]
        tail = (own or run.stdout.splitlines())[-5:]
        raise RuntimeError(f"{solver} {case}: callgrind run failed or counted nothing: " + " | ".join(tail))
    out = json.loads(result.group(1))
    if not out["iterations"] > 0:
        raise RuntimeError(f"{solver} {case}: the solver made no iteration ({out['status']})")
    out["cost"] = out["cost"] if math.isfinite(out["cost"]) else None
    out.update(solver=solver, case=case, instructions=int(collected.group(1)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--segments", default="4,8,16,32", help="segment counts of the scaling run (20 nodes each)"
    )
    ap.add_argument("--solvers", default="ipopt,fatrop")
    ap.add_argument("--scenarios", default="", help="paper scenarios to count as well, comma-separated")
    ap.add_argument("--child", nargs=2, metavar=("SOLVER", "CASE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    if shutil.which("valgrind") is None:
        print("instructions_planner: valgrind not found on the PATH; skipped")
        return
    segments = [int(s) for s in args.segments.split(",") if s]
    scenarios = [s for s in args.scenarios.split(",") if s]
    rows: list[dict] = []
    print("instructions inside the solver call (callgrind), one solve from the initial guess")
    for solver in args.solvers.split(","):
        for name in scenarios:
            dem = load_mission(EXAMPLES / SCENARIOS[name][0]).dem_path()
            if dem is not None and not dem.is_file():
                print(f"  {solver:6s} {name:14s} skipped: {dem} not found", flush=True)
                continue
            r = count(solver, name)
            rows.append(r)
            print(
                f"  {solver:6s} {name:14s} {r['nodes']:5d} nodes  {r['instructions'] / 1e9:7.3f} G instructions  "
                f"it {r['iterations']:3d}  {r['instructions'] / r['iterations'] / 1e6:8.2f} M per iteration  "
                f"{r['status']}",
                flush=True,
            )
        scaling = []
        for k in segments:
            r = count(solver, str(k))
            r["segments"] = k
            r["per_segment_iteration"] = r["instructions"] / k / r["iterations"]
            rows.append(r)
            scaling.append(r)
            print(
                f"  {solver:6s} {k:3d} segments {r['nodes']:5d} nodes  {r['instructions'] / 1e9:7.3f} G instructions  "
                f"it {r['iterations']:3d}  {r['per_segment_iteration'] / 1e6:6.2f} M per segment and iteration  "
                f"{r['status']}",
                flush=True,
            )
        if len(scaling) >= 2:
            lk = np.log([r["segments"] for r in scaling])
            expo = float(np.polyfit(lk, np.log([r["per_segment_iteration"] for r in scaling]), 1)[0])
            for r in scaling:
                r["per_segment_iteration_exponent"] = expo
            print(
                f"  {solver:6s} instructions per segment and iteration ~ segments^{expo:+.3f} "
                f"(0: linear growth of the work per iteration)",
                flush=True,
            )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(
        json.dumps({"benchmark": "planner_instructions", "runs": rows}, indent=2, allow_nan=False) + "\n"
    )
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
