"""The NMPC's QP back-ends: the Riccati recursion first, HPIPM called directly, casadi's conic interface.

Each back-end follows :class:`QpBackend` (build once from a :class:`QpStructure`, then
``prepare`` and ``solve`` per control step, giving a :class:`QpSolution`);
:func:`qp_backend_for` picks one for a :class:`~terrainflight.config.ControllerConfig`.
"""

from terrainflight.control.qp.base import (
    QP_STAGE_INPUT,
    QpBackend,
    QpBackendUnavailable,
    QpData,
    QpSolution,
    QpStructure,
)
from terrainflight.control.qp.conic import ConicQp
from terrainflight.control.qp.factory import QP_BACKENDS, qp_backend_for
from terrainflight.control.qp.hpipm import HpipmDirectQp, HpipmOcpQp
from terrainflight.control.qp.riccati import RiccatiFirstQp, RiccatiUnavailable

__all__ = [
    "QP_BACKENDS",
    "QP_STAGE_INPUT",
    "ConicQp",
    "HpipmDirectQp",
    "HpipmOcpQp",
    "QpBackend",
    "QpBackendUnavailable",
    "QpData",
    "QpSolution",
    "QpStructure",
    "RiccatiFirstQp",
    "RiccatiUnavailable",
    "qp_backend_for",
]
