"""Campaign throughput: one flight's real-time factor, per-run set-up, 2 workers against 1.

1. Runs of the demo mission's short form, as a campaign worker flies them one after
   another in one process (:func:`terrainflight.campaign.run.run_task`, the plan
   computed before): the first run (it compiles the NMPC and the EKF), two more of
   the same mission, and one with a tau / K mismatch of the NMPC's model. For each:
   the set-up (run start to the simulation's first control period, ``setup_time_s``),
   the run's wall time and the simulator's real-time factor.
2. The same campaign of ``RUNS`` seeded demo-short flights (wind 0-8 m/s, mass
   +-20 %) on a LocalCluster of 1 and of 2 worker processes; runs per hour =
   runs / campaign wall time (cluster start and the one plan included), and
   the ratio 2 workers / 1 (target >= 1.8); and the steady rate, from the moment
   every worker has finished its first run (the cluster start, the plan and each
   worker's one build behind it) to the last run, as a long campaign runs.
3. The same campaign on a cluster started the way a user starts a real one -- a
   ``dask scheduler`` and a ``dask worker`` process (2 worker processes of one
   thread) on 127.0.0.1, started here -- or on the one at ``--scheduler ADDRESS``,
   passed to :func:`~terrainflight.campaign.runner.run_campaign` as its address.

Usage::

    python benchmarks/bench_campaign.py [--scheduler tcp://127.0.0.1:8786]

Prints the figures and writes ``bench-results/campaign.json``. The machine's
load average (1 min) is recorded before and after every part: other jobs on a
shared 2-core machine take the second core from the 2-worker campaign.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml
from distributed import Client

from terrainflight.campaign.run import plan_task, run_task
from terrainflight.campaign.runner import run_campaign
from terrainflight.campaign.spec import load_campaign

OUT = Path(__file__).resolve().parents[1] / "bench-results" / "campaign.json"
RUNS = int(os.environ.get("BENCH_CAMPAIGN_RUNS", "16"))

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


def _run(run: dict, plan: dict) -> dict[str, float]:
    tic = time.perf_counter()
    row = run_task(run, plan, 600)
    wall = time.perf_counter() - tic
    if row["status"] != "ok":
        sys.exit(f"bench_campaign: the flight failed: {row['error']}")
    return {
        "setup_time_s": row["setup_time_s"],
        "run_wall_time_s": wall,
        "sim_time_s": row["sim_time_s"],
        "flight_real_time_factor": row["real_time_factor"],
        "run_real_time_factor": row["sim_time_s"] / wall,
        "exit_status": row["exit_status"],
    }


def one_flight(folder: Path) -> dict[str, object]:
    path = folder / "one.yaml"
    path.write_text(yaml.safe_dump({**CAMPAIGN, "samples": 1}))
    run = load_campaign(path).runs()[0]
    plan = plan_task(run.mission)
    one = {"run_id": run.run_id, "mission": run.mission}
    load0 = os.getloadavg()[0]
    first = _run(one, plan)  # compiles the NMPC and the EKF in this process
    later = [_run(one, plan) for _ in range(2)]
    mission = copy.deepcopy(run.mission)
    mismatch = mission.setdefault("simulation", {}).setdefault("mismatch", {})
    mismatch.update(tau_scale=1.3, gain_scale=0.9)
    tau = _run({"run_id": run.run_id, "mission": mission}, plan)
    return {
        "first_run": first,
        "later_runs": later,
        "tau_gain_mismatch_run": tau,
        "load_average_before": load0,
        "load_average_after": os.getloadavg()[0],
    }


def campaign(folder: Path, workers: int, scheduler: str | None = None) -> dict[str, object]:
    path = folder / "campaign.yaml"
    path.write_text(yaml.safe_dump(CAMPAIGN))
    load0 = os.getloadavg()[0]
    out = folder / (f"w{workers}" if scheduler is None else "scheduler")
    finished: list[float] = []  # when each run's row reached the disk [s, perf_counter]
    res = run_campaign(
        path,
        out,
        workers=workers,
        scheduler=scheduler,
        progress=False,
        summary=False,
        on_result=lambda row: finished.append(time.perf_counter()),
    )
    rows = res.table.to_pylist()
    # steady state: from the moment every worker has finished its first (compiling) run, so the
    # cluster start, the plan and the per-worker build are behind; what a long campaign runs at
    k = min(workers, len(finished) - 1)
    steady = 3600.0 * (len(finished) - k) / (finished[-1] - finished[k - 1]) if k >= 1 else None
    return {
        "workers": workers,
        "scheduler": scheduler or "LocalCluster in this process",
        "runs": res.table.num_rows,
        "flown": sum(r["status"] == "ok" for r in rows),
        "worker_processes": len({r["worker"] for r in rows}),
        "wall_time_s": res.wall_time_s,
        "runs_per_hour": 3600.0 * res.table.num_rows / res.wall_time_s,
        "steady_runs_per_hour": steady,
        "load_average_before": load0,
        "load_average_after": os.getloadavg()[0],
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def separate_cluster(folder: Path, workers: int) -> dict[str, object]:
    """A ``dask scheduler`` and a ``dask worker`` process on 127.0.0.1, as a user starts them."""
    dask = shutil.which("dask") or str(Path(sys.executable).with_name("dask"))
    address = f"tcp://127.0.0.1:{_free_port()}"
    port = address.rsplit(":", 1)[1]
    log = (folder / "dask.log").open("w")
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard"],
            stdout=log,
            stderr=log,
        )
    ]
    try:
        time.sleep(2.0)
        procs.append(
            subprocess.Popen(
                [dask, "worker", address, "--nworkers", str(workers), "--nthreads", "1", "--no-dashboard"],
                stdout=log,
                stderr=log,
            )
        )
        with Client(address, timeout=60) as client:
            client.wait_for_workers(workers, timeout=120)
        return campaign(folder, workers, scheduler=address)
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scheduler", help="address of a running Dask scheduler; default: start one here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp:
        folder = Path(tmp)
        flight = one_flight(folder)
        c1 = campaign(folder, 1)
        c2 = campaign(folder, 2)
        cs = campaign(folder, 2, scheduler=args.scheduler) if args.scheduler else separate_cluster(folder, 2)
    res = {
        "runs_on_one_worker_demo_short": flight,
        "campaign_1_worker": c1,
        "campaign_2_workers": c2,
        "campaign_scheduler_address": cs,
        "speedup_2_over_1": c2["runs_per_hour"] / c1["runs_per_hour"],
        "speedup_scheduler_over_1": cs["runs_per_hour"] / c1["runs_per_hour"],
        "steady_speedup_2_over_1": c2["steady_runs_per_hour"] / c1["steady_runs_per_hour"],
        "steady_speedup_scheduler_over_1": cs["steady_runs_per_hour"] / c1["steady_runs_per_hour"],
        "target_speedup": 1.8,
        "cpus": os.cpu_count(),
        "notes": f"{RUNS} demo-short runs (wind 0-8 m/s, mass +-20 %); runs per hour over the whole campaign "
        "(cluster start and plan included); shared machine: see the load averages",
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
