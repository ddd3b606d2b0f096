"""The figures of ``flight.json``: the log's statistics plus the mission's own."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from terrainflight.config import Mission
from terrainflight.io.flight_files import EkfSummary, FlightSummary
from terrainflight.planning.plan import Plan
from terrainflight.sim.log import FlightLog

#: where the EKF is judged: airborne, from hand-over to the end of the plan (on the ground the
#: contact force is an external force the filter rightly sees)
EKF_PHASES = ("handover", "follow")


def summary_options(mission: Mission) -> dict[str, Any]:
    """How a mission's flight is summarized: tracking over ``follow``, height after hand-over."""
    return {
        "desired_agl_m": mission.altitude.desired_m,
        "tracking_phases": ["follow"],
        "agl_phases": ["handover", "follow"],
    }


def summarize_flight(mission: Mission, plan: Plan, log: FlightLog) -> FlightSummary:
    """The figures of ``flight.json``: the log's, the EKF over :data:`EKF_PHASES`, the mission's own.

    The mission adds ``landing_error_m`` (horizontal distance from the last position to the
    last waypoint [m]), ``plan`` (status, duration [s]) and ``altitude`` (the plan's window [m]).
    """
    summary = log.summarize(**summary_options(mission))
    extra: dict[str, Any] = {}
    wp = plan.waypoints
    final = summary.final_position_m
    if final.x is not None and final.y is not None:
        extra["landing_error_m"] = float(math.hypot(final.x - wp[-1, 0], final.y - wp[-1, 1]))
    extra["plan"] = {"status": plan.status, "duration_s": plan.duration}
    extra["altitude"] = plan.altitude
    rows = log.rows_in(EKF_PHASES) & (log["airborne"] > 0.5)
    err = np.column_stack([log[f"f{a}_est"] - log[f"f{a}_true"] for a in "xyz"])[rows]
    err = err[np.all(np.isfinite(err), axis=1)]
    ekf = EkfSummary(
        force_rms_error_n=float(np.sqrt(np.mean(np.sum(err**2, axis=1)))) if err.size else None,
        samples=int(err.shape[0]),
        phases=EKF_PHASES,
    )
    return dataclasses.replace(summary, ekf=ekf, extra={**summary.extra, **extra})
