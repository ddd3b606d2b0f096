"""Real-time factor of whole missions: plant 400 Hz, autopilot, EKF + NMPC at 50 Hz.

Flies the bundled demo mission (two segments on the USGS Sagehen crop, 4 m/s
wind with light turbulence) and the paper's polynomial test, and prints
real-time factor = simulated time / wall time (target >= 10x on this 2-core
machine), the share of it spent in the controller (EKF + NMPC), and the
tracking figures. Writes ``bench-results/mission.json``.
"""

from __future__ import annotations

import json
import platform
import sys
import tempfile
import time
from pathlib import Path

from terrainflight.app.mission import polynomial_test, run_demo

OUT = Path(__file__).resolve().parents[1] / "bench-results" / "mission.json"
TARGET_RTF = 10.0


def _figures(summary: dict, wall_s: float, cpu_s: float) -> dict[str, float]:
    sim = summary["sim"]
    return {
        "sim_time_s": sim["sim_time_s"],
        "real_time_factor": sim["sim_time_s"] / wall_s,
        "real_time_factor_cpu": sim["sim_time_s"] / cpu_s,
        "controller_share": sim["controller_time_s"] / sim["wall_time_s"],
        "mpc_step_p50_ms": summary["mpc"]["solve_time_ms"]["p50"],
        "mpc_step_p99_ms": summary["mpc"]["solve_time_ms"]["p99"],
        "tracking_rms_m": summary["tracking"]["rms_m"],
        "tracking_max_m": summary["tracking"]["max_m"],
        "exit_status": summary["exit_status"],
    }


def bench_demo(short: bool) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        result = run_demo(tmp, short=short)  # plans too; the flight's own timer excludes planning
    s = result.summary
    return _figures(s, s["sim"]["wall_time_s"], s["sim"]["wall_time_s"])


def bench_polynomial() -> dict[str, float]:
    c0, p0 = time.perf_counter(), time.process_time()
    log, _ = polynomial_test()
    wall, cpu = time.perf_counter() - c0, time.process_time() - p0
    summary = log.summary(desired_agl_m=3.0, tracking_phases=["follow"])
    return _figures(summary, wall, cpu)


def main() -> None:
    short = "--short" in sys.argv
    results = {"demo": bench_demo(short), "polynomial": bench_polynomial()}
    print(f"mission real-time factor (target >= {TARGET_RTF:.0f}x; 2-core machine, {platform.machine()})")
    for name, r in results.items():
        print(
            f"  {name:11s} sim {r['sim_time_s']:6.1f} s  real-time factor {r['real_time_factor']:5.1f}x "
            f"(cpu {r['real_time_factor_cpu']:5.1f}x)  controller share {100 * r['controller_share']:4.1f} %  "
            f"MPC step p50 {r['mpc_step_p50_ms']:.2f} ms p99 {r['mpc_step_p99_ms']:.2f} ms  "
            f"tracking RMS {100 * r['tracking_rms_m']:.1f} cm max {100 * r['tracking_max_m']:.1f} cm  "
            f"{r['exit_status']}"
        )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"target_real_time_factor": TARGET_RTF, **results}, indent=2, default=float))
    print(
        f"  written to {OUT.name}; all complete: {all(r['exit_status'] == 'complete' for r in results.values())}"
    )


if __name__ == "__main__":
    main()
