"""The registered QP back-ends and the one place that picks one (with its fallback chain)."""

from __future__ import annotations

import ctypes
import functools
import logging
from collections.abc import Callable

from terrainflight.config import ControllerConfig
from terrainflight.control.qp.base import QpBackend, QpBackendUnavailable, QpData, QpStructure
from terrainflight.control.qp.conic import ConicQp
from terrainflight.control.qp.hpipm import HpipmDirectQp
from terrainflight.control.qp.riccati import RiccatiFirstQp, RiccatiUnavailable

log = logging.getLogger(__name__)

QP_BACKENDS: dict[str, Callable[[ControllerConfig], QpBackend]] = {
    "hpipm-riccati": RiccatiFirstQp,
    "hpipm": HpipmDirectQp,
    "hpipm-casadi": functools.partial(ConicQp, plugin="hpipm"),
    "qpoases": functools.partial(ConicQp, plugin="qpoases"),
}
"""Every QP back-end by name: the Riccati recursion with HPIPM for the steps where a bound binds,
HPIPM called directly, HPIPM through ``casadi.conic``, qpOASES."""


def _built(backend: QpBackend, structure: QpStructure, data: QpData) -> QpBackend:
    backend.build(structure, data)
    return backend


def qp_backend_for(
    config: ControllerConfig, structure: QpStructure, data: QpData, name: str | None = None
) -> QpBackend:
    """The QP back-end for ``config`` (or the one called ``name``), built for ``structure`` and ``data``.

    ``qp_solver = "qpoases"`` is qpOASES through ``casadi.conic``. ``qp_solver = "hpipm"`` is
    the Riccati recursion first, HPIPM called directly for the steps where a bound binds
    (``hpipm-riccati``; with ``riccati_first`` and a C compiler), else HPIPM called directly
    for every step; when HPIPM's library cannot be called (missing, untested casadi
    release) or its set-up fails (an entry point lacking), HPIPM through ``casadi.conic``
    instead, with a one-line warning: the same QP, slower.

    Parameters
    ----------
    config : ControllerConfig
    structure : QpStructure
    data : QpData
    name : str, optional
        A key of :data:`QP_BACKENDS`: exactly that back-end, no fallback (raises
        :class:`QpBackendUnavailable` if it cannot run here).
    """
    if name is not None:
        if name not in QP_BACKENDS:
            raise ValueError(f"unknown QP back-end {name!r}: expected one of {', '.join(QP_BACKENDS)}")
        return _built(QP_BACKENDS[name](config), structure, data)
    if config.qp_solver == "qpoases":
        return _built(QP_BACKENDS["qpoases"](config), structure, data)
    try:
        if config.riccati_first:
            try:
                return _built(QP_BACKENDS["hpipm-riccati"](config), structure, data)
            except RiccatiUnavailable:
                pass  # HPIPM alone (the reason is logged once where the passes are built)
        return _built(QP_BACKENDS["hpipm"](config), structure, data)
    except QpBackendUnavailable:
        log.warning("NMPC: HPIPM cannot be called directly; using casadi's HPIPM interface (slower)")
    except (AttributeError, OSError, ValueError, ctypes.ArgumentError) as exc:
        reason = f"{type(exc).__name__}: {(str(exc).strip().splitlines() or [''])[0]}"
        log.warning("NMPC: direct HPIPM set-up failed (%s); using casadi's HPIPM interface", reason)
    return _built(QP_BACKENDS["hpipm-casadi"](config), structure, data)
