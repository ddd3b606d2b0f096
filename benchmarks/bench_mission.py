"""Real-time factor of whole missions: plant 400 Hz, autopilot, EKF + NMPC at 50 Hz.

Flies the bundled demo mission (two segments on the USGS Sagehen crop, 4 m/s
wind with light turbulence) and the paper's polynomial test, and prints the
tracking figures and the speed. Writes ``bench-results/mission.json``.

What is timed, the same for both runs and the same as ``flight.json``'s
``sim`` section (the README quotes these): the simulator's own clocks around
its closed loop, from the first step of the first phase to the last step of
landing (plant, autopilot, EKF, NMPC, logging).

- real-time factor = simulated time / wall time of that loop;
- cpu real-time factor = simulated time / process CPU time of that loop;
- controller share = EKF + NMPC wall time / wall time of the loop.

Not timed in those: planning, building and JIT-compiling the NMPC and EKF,
loading the DEM, writing files. They are printed apart as ``set-up`` (wall
time of the whole call minus the loop), so nothing is hidden and nothing is
mixed in. Target real-time factor >= 10x on the 2-core development machine.
"""

from __future__ import annotations

import json
import platform
import sys
import tempfile
import time
from pathlib import Path

from terrainflight.flight import polynomial_test, run_demo
from terrainflight.io.flight_files import FlightSummary

OUT = Path(__file__).resolve().parents[1] / "bench-results" / "mission.json"
TARGET_RTF = 10.0


def _figures(summary: FlightSummary, call_wall_s: float) -> dict[str, float]:
    sim = summary.sim
    return {
        "sim_time_s": sim["sim_time_s"],
        "loop_wall_time_s": sim["wall_time_s"],
        "loop_cpu_time_s": sim["cpu_time_s"],
        "real_time_factor": sim["sim_time_s"] / sim["wall_time_s"],
        "real_time_factor_cpu": sim["sim_time_s"] / sim["cpu_time_s"],
        "controller_share": sim["controller_time_s"] / sim["wall_time_s"],
        "setup_wall_time_s": call_wall_s - sim["wall_time_s"],
        "mpc_step_p50_ms": summary.mpc.solve_time_ms.p50,
        "mpc_step_p99_ms": summary.mpc.solve_time_ms.p99,
        "tracking_rms_m": summary.tracking.rms_m,
        "tracking_max_m": summary.tracking.max_m,
        "exit_status": summary.exit_status,
    }


def bench_demo(short: bool) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        c0 = time.perf_counter()
        result = run_demo(tmp, short=short)  # set-up includes planning and the report
        wall = time.perf_counter() - c0
    return _figures(result.summary, wall)


def bench_polynomial() -> dict[str, float]:
    c0 = time.perf_counter()
    log, _ = polynomial_test()
    wall = time.perf_counter() - c0
    return _figures(log.summarize(desired_agl_m=3.0, tracking_phases=["follow"]), wall)


def main() -> None:
    short = "--short" in sys.argv
    results = {"demo": bench_demo(short), "polynomial": bench_polynomial()}
    print(
        f"mission real-time factor (target >= {TARGET_RTF:.0f}x; 2-core machine, {platform.machine()}); "
        "timed: the simulator's closed loop, take-off to landed (as flight.json's sim); "
        "set-up (planning, NMPC/EKF build and JIT, files) apart"
    )
    for name, r in results.items():
        print(
            f"  {name:11s} sim {r['sim_time_s']:6.1f} s  real-time factor {r['real_time_factor']:5.1f}x "
            f"(cpu {r['real_time_factor_cpu']:5.1f}x)  controller share {100 * r['controller_share']:4.1f} %  "
            f"set-up {r['setup_wall_time_s']:5.1f} s  "
            f"MPC step p50 {r['mpc_step_p50_ms']:.2f} ms p99 {r['mpc_step_p99_ms']:.2f} ms  "
            f"tracking RMS {100 * r['tracking_rms_m']:.1f} cm max {100 * r['tracking_max_m']:.1f} cm  "
            f"{r['exit_status']}"
        )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    timed = (
        "real_time_factor: sim_time_s / loop_wall_time_s, the simulator's closed loop from take-off to "
        "landed (flight.json sim.wall_time_s); setup_wall_time_s: the rest of the call (planning, "
        "NMPC/EKF build and JIT, DEM, files)"
    )
    OUT.write_text(
        json.dumps(
            {"target_real_time_factor": TARGET_RTF, "timed": timed, **results}, indent=2, default=float
        )
    )
    print(
        f"  written to {OUT.name}; all complete: {all(r['exit_status'] == 'complete' for r in results.values())}"
    )


if __name__ == "__main__":
    main()
