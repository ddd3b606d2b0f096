"""Linear-solver settings of IPOPT: MUMPS ordering and its BLAS threads."""

from __future__ import annotations

import ctypes
import os
import sys
from functools import cache
from pathlib import Path

import casadi as ca
import numpy as np

# --------------------------------------------------------------------------- #
# The planner
# --------------------------------------------------------------------------- #
_CASADI_OPENBLAS = "libcasadi-tp-openblas.so.0"
"""The soname MUMPS (and casadi's other plugins) link to in the Linux casadi wheel."""


MUMPS_QAMD_MAX_ROWS = 10_000
"""Largest KKT system (rows) ordered by QAMD; larger ones by AMF (see :func:`_mumps_ordering`)."""


def _mumps_ordering(n_w: int, lbg: np.ndarray, ubg: np.ndarray) -> int:
    """MUMPS fill-reducing ordering (ICNTL(7)) for IPOPT's KKT system of this NLP.

    The KKT system has a row per variable and equality, two per inequality
    (its slack and multiplier). MUMPS' own choice is QAMD where it finds
    quasi-dense rows (the per-segment steps of a mission with several
    segments), AMF otherwise, and METIS above 10^4 rows, where the time per
    segment rose from 8.9 to 18.5 ms from 8 to 16 segments of 20 nodes on the
    scaling run. Above 10^4 rows AMF is taken: its work per segment and
    iteration stays flat to 64 segments (QAMD took 14.2 ms per segment
    against AMF's 8.0 at 16 segments). Up to 10^4 rows QAMD is taken: on the
    paper's scenarios (7 600-9 200 rows) it does less work than AMF (scenario
    1 0.983 G instructions per solve against 1.052 G, the walls 1.919 and
    1.286 G against 2.224 and 1.651 G; callgrind).

    Parameters
    ----------
    n_w : int
        Number of NLP variables.
    lbg, ubg : numpy.ndarray, shape (n_g,)
        Constraint bounds as built (equal for equalities, +-inf where unbounded).

    Returns
    -------
    int
        6 (QAMD) up to :data:`MUMPS_QAMD_MAX_ROWS` rows, else 2 (AMF).
    """
    n_ineq = int(np.count_nonzero(lbg < ubg))
    rows = n_w + (lbg.size - n_ineq) + 2 * n_ineq
    return 6 if rows <= MUMPS_QAMD_MAX_ROWS else 2


@cache
def _single_threaded_mumps_blas() -> bool:
    """Run the OpenBLAS in the casadi wheel, MUMPS' BLAS, on one thread.

    MUMPS' fronts are far too small here for a second thread to pay: from
    32 segments on OpenBLAS used both cores for the same wall time, at twice
    the CPU time (the scaling run of ``bench_planner.py``). The setting is
    process-wide: it holds for every casadi plugin using that library
    (IPOPT/MUMPS, qpOASES, the LAPACK linear solvers). The copy already in
    the process is found by its soname, so the setting reaches the library
    MUMPS calls; left alone when ``OPENBLAS_NUM_THREADS``,
    ``GOTO_NUM_THREADS`` or ``OMP_NUM_THREADS`` is set, or off Linux. Called
    when an IPOPT planner NLP is built.

    Returns
    -------
    bool
        Whether the thread count was set.
    """
    if any(os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")):
        return False
    if not sys.platform.startswith("linux"):
        return False
    path = Path(ca.__file__).resolve().parent / _CASADI_OPENBLAS
    try:  # the loaded copy if there is one (its symbols stay local), else the one MUMPS will be given
        lib = ctypes.CDLL(_CASADI_OPENBLAS, mode=os.RTLD_NOLOAD)
    except (OSError, AttributeError):
        try:
            lib = ctypes.CDLL(str(path)) if path.is_file() else None
        except OSError:
            lib = None
    set_threads = getattr(lib, "openblas_set_num_threads", None)
    if set_threads is None:
        return False
    set_threads.argtypes = [ctypes.c_int]
    set_threads(1)
    return True
