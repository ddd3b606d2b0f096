"""Control: the NMPC (real-time iteration), the external-force EKF, reference adapters."""

from terrainflight.control.ekf import EKF_MEASUREMENT, DisturbanceEKF, UpdateResult
from terrainflight.control.nmpc import (
    NMPC,
    QP_STAGE_INPUT,
    Command,
    HoverReference,
    MpcStats,
    Reference,
    StepStatus,
    mpc_state_of,
)
from terrainflight.control.references import PolynomialReference

__all__ = [
    "EKF_MEASUREMENT",
    "NMPC",
    "QP_STAGE_INPUT",
    "Command",
    "DisturbanceEKF",
    "HoverReference",
    "MpcStats",
    "PolynomialReference",
    "Reference",
    "StepStatus",
    "UpdateResult",
    "mpc_state_of",
]
