"""Instructions per control step of the public ``Tracker`` (EKF + NMPC), counted by callgrind.

Wall-clock times on a shared machine drift by tens of per cent within minutes, which
hides a change of a few per cent; instruction counts do not drift. The loop is the one
``bench_mpc.py`` times: the hexacopter's MPC model as the plant under a constant external
force, seeded measurement noise, a planner plan over a gentle slope as the reference,
``Tracker.update`` at 50 Hz (stage linearization and EKF step JIT-compiled).

A child process plans, builds the tracker, and flies ``k`` steps under callgrind, once
with ``k = --steps`` and once with ``2 * --steps``; the difference of the two totals over
``--steps`` is the cost of one step without the set-up (imports, plan, build, JIT). The
figure counts everything the process executes in a step: Python, numpy, casadi, HPIPM.

It uses only public names that every version of the package has, so the same script
measures another tree: ``PYTHONPATH=OTHER/src python benchmarks/instructions_tracker.py``.
Writes ``bench-results/tracker_instructions.json`` (only for this repository's tree).
Needs ``valgrind`` on the PATH; skips otherwise.

    .venv/bin/python benchmarks/instructions_tracker.py [--steps 300]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

import terrainflight
from terrainflight import vehicles as V
from terrainflight.config import ControllerConfig, mission_from_dict
from terrainflight.control.tracker import Measurement, Tracker
from terrainflight.planning.mission import plan_mission

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench-results" / "tracker_instructions.json"
DT = 0.02
F_TRUE = np.array([1.5, -2.5, 0.0])  # constant external force on the plant [N]
NOISE = np.r_[[0.005] * 3, [0.01] * 3, [0.002] * 3]  # measurement noise std (p, v, eta)


def child(steps: int) -> None:
    """Plan, build the tracker, fly ``steps`` control steps, print the last position (a check)."""
    warnings.simplefilter("ignore")
    mission = mission_from_dict(
        {
            "terrain": {
                "synthetic": {"kind": "slope", "size_m": [120, 120], "resolution_m": 2.0, "slope_deg": 5}
            },
            "waypoints": {"crs": "local", "points": [[-20, -10], [0, 8], [20, 0]]},
            "planner": {"nodes_per_segment": 40},
        }
    )
    plan = plan_mission(mission)
    params = V.FRIENDS_HEXACOPTER
    tracker = Tracker(params, ControllerConfig()).track(plan)
    plant = V.rk4_step(V.mpc_model(params), DT, 2)
    rng = np.random.default_rng(0)
    xr0, _ = plan.sample(0.0)
    s = V.PLANNER_STATE
    x = np.r_[xr0[s.sl("p")], xr0[s.sl("v")], xr0[s.sl("eta")]]
    for i in range(steps):
        z = x + rng.normal(0.0, NOISE)
        sp = tracker.update(i * DT, Measurement(z[0:3], z[3:6], z[6:9]))
        x = np.asarray(
            plant(x, [sp.thrust_mps2, sp.roll, sp.pitch], np.r_[F_TRUE, sp.yaw]), dtype=float
        ).ravel()
    print(json.dumps({"steps": steps, "p_end": x[:3].tolist()}))


def count(steps: int, env: dict[str, str]) -> int:
    """Total instructions of one child run under callgrind."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "callgrind.out"
        cmd = [
            "valgrind",
            "--tool=callgrind",
            f"--callgrind-out-file={out}",
            sys.executable,
            __file__,
            "--child",
            str(steps),
        ]
        subprocess.run(cmd, check=True, env=env, capture_output=True, text=True)
        m = re.search(r"^(?:summary|totals): (\d+)", out.read_text(), re.MULTILINE)
        if m is None:
            raise SystemExit("callgrind wrote no total")
        return int(m.group(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--steps", type=int, default=300, help="steps of the shorter run (the longer flies twice as many)"
    )
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        child(args.child)
        return
    if shutil.which("valgrind") is None:
        print("valgrind not on the PATH: skipped")
        return
    src = Path(terrainflight.__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(src), OMP_NUM_THREADS="1")
    k = args.steps
    short, long = count(k, env), count(2 * k, env)
    per_step = (long - short) / k
    print(f"tree {src.parent.name}: {short / 1e9:.3f} G ({k} steps), {long / 1e9:.3f} G ({2 * k} steps)")
    print(f"Tracker.update (EKF + NMPC, JIT): {per_step / 1e6:.3f} M instructions per step")
    if src.parent == REPO:
        OUT.parent.mkdir(parents=True, exist_ok=True)
        result = {
            "timed": "instructions per Tracker.update step (callgrind; difference of two run lengths)",
            "steps": [k, 2 * k],
            "instructions_per_step_m": per_step / 1e6,
        }
        OUT.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {OUT.relative_to(REPO)}")


if __name__ == "__main__":
    main()
