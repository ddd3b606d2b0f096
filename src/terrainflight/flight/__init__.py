"""Flying a reference on the simulated vehicle with the tracker.

The layer between the simulator and control below it and the command line above:
the tracker as the simulator's offboard controller (:mod:`.adapters`), the phases of a
mission flight and their limits (:mod:`.fly`, :mod:`.phases`), the figures of
``flight.json`` (:mod:`.summary`), plan and plan-fly-report into a folder (:mod:`.run`), the
bundled demo (:mod:`.demo`) and the paper's polynomial test (:mod:`.polynomial`).
"""

from terrainflight.flight.adapters import DisturbanceObserver, LinkLoss, MpcOffboard, measurement_of
from terrainflight.flight.demo import demo_mission, demo_mission_file
from terrainflight.flight.fly import FlightResult, Progress, fly_mission, mismatched_params
from terrainflight.flight.phases import (
    CLIMB_MARGIN,
    FOLLOW_SETTLE_S,
    GROUND_S,
    HANDOVER_SETTLE_S,
    PhaseLimits,
    phase_limits,
)
from terrainflight.flight.polynomial import POLYNOMIAL_TEST, polynomial_test
from terrainflight.flight.run import require_ok, run_demo, run_fly, run_plan
from terrainflight.flight.summary import summarize_flight, summary_options

__all__ = [
    "CLIMB_MARGIN",
    "FOLLOW_SETTLE_S",
    "GROUND_S",
    "HANDOVER_SETTLE_S",
    "POLYNOMIAL_TEST",
    "DisturbanceObserver",
    "FlightResult",
    "LinkLoss",
    "MpcOffboard",
    "PhaseLimits",
    "Progress",
    "demo_mission",
    "demo_mission_file",
    "fly_mission",
    "measurement_of",
    "mismatched_params",
    "phase_limits",
    "polynomial_test",
    "require_ok",
    "run_demo",
    "run_fly",
    "run_plan",
    "summarize_flight",
    "summary_options",
]
