"""HPIPM's OCP QP called directly through ctypes (the library in the casadi wheel)."""

from __future__ import annotations

import ctypes
import functools
import logging
from pathlib import Path

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- #
# The controller
# --------------------------------------------------------------------------- #
# --------------------------------------------------------------------------- #
# HPIPM's stage-wise QP interface, called directly
# --------------------------------------------------------------------------- #
_HPIPM_MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}
_QP_FIELDS = (
    *("A", "B", "b", "Q", "S", "R", "q", "r", "idxbx", "lbx", "ubx", "idxbu", "lbu", "ubu"),
    *("C", "D", "lg", "ug", "Zl", "Zu", "zl", "zu", "idxs", "idxs_rev", "ls", "us"),
)
"""Arguments of ``d_ocp_qp_set_all`` in order: one pointer per stage each (column-major data)."""
_SOL_FIELDS = ("u", "x", "ls", "us", "pi", "lam_lb", "lam_ub", "lam_lg", "lam_ug", "lam_ls", "lam_us")
"""Arguments of ``d_ocp_qp_sol_set_all`` / ``d_ocp_qp_sol_get_all`` in order."""


_HPIPM_SYMBOLS = (
    *(
        f"d_ocp_qp_{obj}_{what}"
        for obj in ("dim", "sol", "ipm_arg", "ipm_ws")
        for what in ("strsize", "memsize")
    ),
    *("d_ocp_qp_strsize", "d_ocp_qp_memsize"),
    *(f"d_ocp_qp{obj}_create" for obj in ("_dim", "", "_sol", "_ipm_arg", "_ipm_ws")),
    *("d_ocp_qp_dim_set_all", "d_ocp_qp_set_all", "d_ocp_qp_sol_set_all", "d_ocp_qp_sol_get_all"),
    *("d_ocp_qp_ipm_arg_set_default", "d_ocp_qp_ipm_arg_set_iter_max", "d_ocp_qp_ipm_arg_set_warm_start"),
    *(f"d_ocp_qp_ipm_arg_set_tol_{what}" for what in ("stat", "eq", "ineq", "comp")),
    *("d_ocp_qp_ipm_solve", "d_ocp_qp_ipm_get_status", "d_ocp_qp_ipm_get_iter"),
)
"""Every HPIPM entry point :class:`HpipmOcpQp` calls (a library lacking one is not used)."""

_HPIPM_CASADI_VERSIONS = ("3.8.",)
"""casadi releases whose ``libhpipm`` has the C interface used here (``d_ocp_qp_set_all`` with
``idxs_rev``): checked by the tests; HPIPM has no version symbol to check at run time."""


@functools.cache
def _load_hpipm() -> ctypes.CDLL | None:
    """HPIPM as shipped in the casadi wheel, or None if it is not there, does not load, or is untested."""
    if not ca.__version__.startswith(_HPIPM_CASADI_VERSIONS):
        log.warning(
            "NMPC: direct HPIPM calls are tested with casadi %s, found %s",
            "/".join(v + "x" for v in _HPIPM_CASADI_VERSIONS),
            ca.__version__,
        )
        return None
    folder = Path(ca.__file__).resolve().parent
    for pattern in ("libhpipm.so*", "libhpipm*.dylib", "libhpipm*.dll", "hpipm*.dll"):
        for path in sorted(folder.glob(pattern)):
            try:
                lib = ctypes.CDLL(str(path))
            except OSError:
                continue
            missing = [name for name in _HPIPM_SYMBOLS if not hasattr(lib, name)]
            if not missing:
                return lib
            log.warning("NMPC: %s lacks %s", path.name, ", ".join(missing))
    return None


class HpipmOcpQp:
    """One structured QP solved by HPIPM's OCP interface (``d_ocp_qp_*``), all memory made once.

    The problem (stages ``k = 0..N``, ``nx[k]`` states, ``nu[k]`` inputs)::

        min  sum_k 1/2 x'Q x + q'x + 1/2 u'R u + r'u  + 1/2 s'Z s + z's
        s.t. x_{k+1} = A_k x_k + B_k u_k + b_k
             lbu_k <= u_k[idxbu_k] <= ubu_k,  lbx_k <= x_k[idxbx_k] <= ubx_k
             (the ``ns[k]`` box rows listed in ``idxs`` soft, with slacks s >= ls/us)

    HPIPM reads the problem data through per-stage pointers into arrays the
    caller owns and overwrites between solves (no copies in Python); the
    solution is written into the caller's arrays as well.

    Parameters
    ----------
    lib : ctypes.CDLL
        The HPIPM library (:func:`_load_hpipm`).
    dims : dict of str to list of int
        ``nx, nu, nbx, nbu, ng, ns``, each of length N+1.
    data : dict of str to list of int
        For every name in :data:`_QP_FIELDS`, N+1 addresses (stage-wise arrays).
    guess, solution : dict of str to list of int
        For every name in :data:`_SOL_FIELDS`, N+1 addresses: the warm start read
        before the solve and where the solution is written after it.
    mode : str
        HPIPM preset (``speed_abs``, ``speed``, ``balance``, ``robust``).
    iter_max : int
    tol : float
        Stationarity, equality, inequality and complementarity tolerance.
    warm_start : int
        0 cold, 1 from the primal guess, 2 also from the dual guess (see :meth:`set_warm_start`).
    """

    def __init__(
        self,
        lib: ctypes.CDLL,
        dims: dict[str, list[int]],
        data: dict[str, list[int]],
        guess: dict[str, list[int]],
        solution: dict[str, list[int]],
        *,
        mode: str,
        iter_max: int,
        tol: float,
        warm_start: int,
    ) -> None:
        vp, sz, ci = ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int

        def fn(name: str, restype: object, *argtypes: object) -> ctypes._CFuncPtr:
            if name not in _HPIPM_SYMBOLS:  # the list _load_hpipm checks must be complete
                raise RuntimeError(f"HpipmOcpQp: {name} is missing from _HPIPM_SYMBOLS")
            f = getattr(lib, name)
            f.restype, f.argtypes = restype, list(argtypes)
            return f

        n = len(dims["nx"]) - 1
        self._keep: list[object] = []  # everything HPIPM holds a pointer to

        def mem(size: int) -> int:  # zeroed memory, its address aligned to 64 bytes (HPIPM needs >= 8)
            buf = np.zeros(int(size) + 64, dtype=np.uint8)
            self._keep.append(buf)
            return (int(buf.ctypes.data) + 63) & ~63

        def ints(values: list[int]) -> int:
            arr = np.ascontiguousarray(values, dtype=np.int32)
            self._keep.append(arr)
            return int(arr.ctypes.data)

        def ptrs(addresses: list[int]) -> int:
            arr = (ctypes.c_void_p * (n + 1))(*addresses)
            self._keep.append(arr)
            return ctypes.addressof(arr)

        dim = mem(fn("d_ocp_qp_dim_strsize", sz)())
        fn("d_ocp_qp_dim_create", None, ci, vp, vp)(n, dim, mem(fn("d_ocp_qp_dim_memsize", sz, ci)(n)))
        fn("d_ocp_qp_dim_set_all", None, vp, vp, vp, vp, vp, vp, vp)(
            *(ints(dims[k]) for k in ("nx", "nu", "nbx", "nbu", "ng", "ns")), dim
        )
        self._qp = mem(fn("d_ocp_qp_strsize", sz)())
        fn("d_ocp_qp_create", None, vp, vp, vp)(dim, self._qp, mem(fn("d_ocp_qp_memsize", sz, vp)(dim)))
        self._sol = mem(fn("d_ocp_qp_sol_strsize", sz)())
        fn("d_ocp_qp_sol_create", None, vp, vp, vp)(
            dim, self._sol, mem(fn("d_ocp_qp_sol_memsize", sz, vp)(dim))
        )
        self._arg = mem(fn("d_ocp_qp_ipm_arg_strsize", sz)())
        fn("d_ocp_qp_ipm_arg_create", None, vp, vp, vp)(
            dim, self._arg, mem(fn("d_ocp_qp_ipm_arg_memsize", sz, vp)(dim))
        )
        fn("d_ocp_qp_ipm_arg_set_default", None, ci, vp)(_HPIPM_MODES[mode], self._arg)
        self._iter_max = ctypes.c_int(iter_max)
        self._warm = ctypes.c_int(warm_start)
        self._tol = ctypes.c_double(tol)
        fn("d_ocp_qp_ipm_arg_set_iter_max", None, vp, vp)(ctypes.addressof(self._iter_max), self._arg)
        self._fn_warm = fn("d_ocp_qp_ipm_arg_set_warm_start", None, vp, vp)
        self._fn_warm(ctypes.addressof(self._warm), self._arg)
        for what in ("stat", "eq", "ineq", "comp"):
            fn(f"d_ocp_qp_ipm_arg_set_tol_{what}", None, vp, vp)(ctypes.addressof(self._tol), self._arg)
        self._ws = mem(fn("d_ocp_qp_ipm_ws_strsize", sz)())
        fn("d_ocp_qp_ipm_ws_create", None, vp, vp, vp, vp)(
            dim, self._arg, self._ws, mem(fn("d_ocp_qp_ipm_ws_memsize", sz, vp, vp)(dim, self._arg))
        )
        self._set_all = fn("d_ocp_qp_set_all", None, *([vp] * (len(_QP_FIELDS) + 1)))
        self._set_args = (*(ptrs(data[k]) for k in _QP_FIELDS), self._qp)
        self._sol_set = fn("d_ocp_qp_sol_set_all", None, *([vp] * (len(_SOL_FIELDS) + 1)))
        self._sol_set_args = (*(ptrs(guess[k]) for k in _SOL_FIELDS), self._sol)
        self._sol_get = fn("d_ocp_qp_sol_get_all", None, *([vp] * (len(_SOL_FIELDS) + 1)))
        self._sol_get_args = (self._sol, *(ptrs(solution[k]) for k in _SOL_FIELDS))
        self._solve = fn("d_ocp_qp_ipm_solve", None, vp, vp, vp, vp)
        self._get_status = fn("d_ocp_qp_ipm_get_status", None, vp, vp)
        self._get_iter = fn("d_ocp_qp_ipm_get_iter", None, vp, vp)
        self._status, self._iter = ctypes.c_int(0), ctypes.c_int(0)
        self._status_p, self._iter_p = ctypes.addressof(self._status), ctypes.addressof(self._iter)

    def set_warm_start(self, level: int) -> None:
        """0 cold start, 1 from the primal guess, 2 from the primal and the dual guess.

        With 2, HPIPM also keeps its own inequality slacks of the last solve, so use it only
        after a successful one.
        """
        if level != self._warm.value:
            self._warm.value = level
            self._fn_warm(ctypes.addressof(self._warm), self._arg)

    def solve(self) -> tuple[int, int]:
        """Read the data and the guess, solve, write the solution.

        Returns
        -------
        status : int
            HPIPM's status: 0 success, 1 iteration limit, 2 minimum step, 3 NaN,
            4 inconsistent equality constraints.
        iterations : int
        """
        self._set_all(*self._set_args)
        self._sol_set(*self._sol_set_args)
        self._solve(self._qp, self._sol, self._arg, self._ws)
        self._get_status(self._ws, self._status_p)
        self._get_iter(self._ws, self._iter_p)
        self._sol_get(*self._sol_get_args)
        return self._status.value, self._iter.value
