"""Paper Sec. 5.3: track a polynomial path with sharp corners under 4 m/s wind.

Run from the repository root:

    .venv/bin/python examples/polynomial_wind.py [OUT_DIR]

Flies the path twice in the closed-loop simulation (6-DOF hexarotor, PX4-like
autopilot, Dryden light turbulence, seeded): with the EKF's force estimate
fed forward to the NMPC, and without it. Prints the tracking errors and writes
flight.json and flight.csv (with the EKF) into OUT_DIR
(default out/polynomial_wind).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from terrainflight.mission import POLYNOMIAL_TEST, polynomial_test


def main(out_dir: Path) -> None:
    """Fly the polynomial test with and without the EKF and print the errors."""
    print(
        f"polynomial path under {POLYNOMIAL_TEST['wind']['mean_mps'][0]:.0f} m/s east wind, light turbulence"
    )
    for use_ekf in (True, False):
        log, reference = polynomial_test(use_ekf)
        rows = log.rows_in(["follow"])
        err = log.tracking_error()[rows]
        label = "with EKF   " if use_ekf else "without EKF"
        print(
            f"  {label}: {log.exit_status.value}, {len(reference.corners)} corners, {reference.duration:.1f} s, "
            f"tracking RMS {100 * np.sqrt(np.mean(err**2)):.1f} cm, max {100 * err.max():.1f} cm "
            "(paper: 20 cm max)"
        )
        if use_ekf:
            json_path, csv_path = log.write(out_dir, desired_agl_m=3.0, tracking_phases=["follow"])
            print(f"  wrote {json_path} and {csv_path}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("out/polynomial_wind"))
