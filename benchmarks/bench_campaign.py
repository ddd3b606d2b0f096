"""Campaign throughput: one flight's real-time factor, and a campaign on 2 workers against 1.

1. One run of the demo mission's short form, as a campaign worker flies it
   (:func:`terrainflight.campaign.run.run_task`, its plan computed before):
   the simulator's real-time factor (simulated time / wall time of the flight
   loop) and the run's whole wall time, NMPC build included.
2. The same campaign of ``RUNS`` seeded demo-short flights (wind 0-8 m/s, mass
   +-20 %) on a LocalCluster of 1 and of 2 worker processes; runs per hour =
   runs / campaign wall time (cluster start and the one plan included), and
   the ratio 2 workers / 1 (target >= 1.8).

Prints the figures and writes ``bench-results/campaign.json``. The machine's
load average is printed with them: other jobs on a shared 2-core machine take
the second core from the 2-worker campaign.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import yaml

from terrainflight.campaign.run import plan_task, run_task
from terrainflight.campaign.runner import run_campaign
from terrainflight.campaign.spec import load_campaign

OUT = Path(__file__).resolve().parents[1] / "bench-results" / "campaign.json"
RUNS = int(os.environ.get("BENCH_CAMPAIGN_RUNS", "6"))

CAMPAIGN = {
    "name": "bench",
    "seed": 1,
    "samples": RUNS,
    "missions": ["demo-short"],
    "factors": {
        "wind_speed_mps": {"uniform": [0, 8]},
        "wind_direction_deg": {"uniform": [0, 360]},
        "mass_scale": {"uniform": [0.8, 1.2]},
    },
}


def one_flight(folder: Path) -> dict[str, float]:
    path = folder / "one.yaml"
    path.write_text(yaml.safe_dump({**CAMPAIGN, "samples": 1}))
    run = load_campaign(path).runs()[0]
    plan = plan_task(run.mission)
    run_task({"run_id": run.run_id, "mission": run.mission}, plan, 600)  # warm: compiled EKF, imports
    tic = time.perf_counter()
    row = run_task({"run_id": run.run_id, "mission": run.mission}, plan, 600)
    wall = time.perf_counter() - tic
    if row["status"] != "ok":
        sys.exit(f"bench_campaign: the flight failed: {row['error']}")
    return {
        "sim_time_s": row["sim_time_s"],
        "flight_real_time_factor": row["real_time_factor"],
        "run_wall_time_s": wall,
        "run_real_time_factor": row["sim_time_s"] / wall,
        "exit_status": row["exit_status"],
    }


def campaign(folder: Path, workers: int) -> dict[str, float]:
    path = folder / "campaign.yaml"
    path.write_text(yaml.safe_dump(CAMPAIGN))
    load0 = os.getloadavg()[0]
    res = run_campaign(path, folder / f"w{workers}", workers=workers, progress=False, summary=False)
    ok = sum(r["status"] == "ok" for r in res.table.to_pylist())
    return {
        "workers": workers,
        "runs": res.table.num_rows,
        "flown": ok,
        "wall_time_s": res.wall_time_s,
        "runs_per_hour": 3600.0 * res.table.num_rows / res.wall_time_s,
        "load_average_before": load0,
    }


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp:
        folder = Path(tmp)
        flight = one_flight(folder)
        c1 = campaign(folder, 1)
        c2 = campaign(folder, 2)
    res = {
        "one_flight_demo_short": flight,
        "campaign_1_worker": c1,
        "campaign_2_workers": c2,
        "speedup_2_over_1": c2["runs_per_hour"] / c1["runs_per_hour"],
        "target_speedup": 1.8,
        "cpus": os.cpu_count(),
        "notes": f"{RUNS} demo-short runs (wind 0-8 m/s, mass +-20 %); runs per hour over the whole campaign "
        "(cluster start and plan included); shared machine: see load_average_before",
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    for k, v in res.items():
        print(f"{k:28s} {v}")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
