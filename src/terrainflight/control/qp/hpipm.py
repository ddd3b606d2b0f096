"""The NMPC's QP in HPIPM's stage form, HPIPM's OCP QP called directly through ctypes.

:class:`HpipmOcpQp` is the binding (the library in the casadi wheel, all memory made once);
:class:`HpipmDirectQp` the QP back-end that lays the NMPC's QP out for it.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import math
from pathlib import Path

import casadi as ca
import numpy as np

from terrainflight.config import ControllerConfig
from terrainflight.control.qp.base import (
    SOFT_ROWS,
    QpBackendUnavailable,
    QpData,
    QpSolution,
    QpStructure,
    compiled_preparation,
)
from terrainflight.vehicles.dynamics import MPC_INPUT, MPC_STATE

log = logging.getLogger(__name__)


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
    "d_ocp_qp_set_b",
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
        self._set_b = fn("d_ocp_qp_set_b", None, ci, vp, vp)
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

    def load(self) -> None:
        """Copy the whole problem and the guess from their arrays into HPIPM's structures.

        Called once the preparation has written them, before the state estimate is known:
        the feedback then only replaces the first stage's offset (:meth:`set_first_offset`).
        """
        self._set_all(*self._set_args)
        self._sol_set(*self._sol_set_args)

    def set_first_offset(self, b0: np.ndarray) -> None:
        """Replace the offset ``b_0`` of the first stage's dynamics (``nx[1]`` entries, C-contiguous)."""
        self._set_b(0, b0.ctypes.data, self._qp)

    def solve(self) -> tuple[int, int]:
        """Solve the loaded problem, warm-started from the loaded guess; write the solution.

        Returns
        -------
        status : int
            HPIPM's status: 0 success, 1 iteration limit, 2 minimum step, 3 NaN,
            4 inconsistent equality constraints.
        iterations : int
        """
        self._solve(self._qp, self._sol, self._arg, self._ws)
        self._get_status(self._ws, self._status_p)
        self._get_iter(self._ws, self._iter_p)
        self._sol_get(*self._sol_get_args)
        return self._status.value, self._iter.value


@functools.lru_cache(maxsize=8)
def _preparation(structure: QpStructure) -> tuple[ca.Function, dict[str, tuple[int, int]]]:
    """The preparation writing HPIPM's per-step data into one array, and that array's layout.

    Built once per structure (the NMPC keeps one structure per horizon and weights in a
    process); the layout gives each part's ``(offset, size)``: the stage-wise dynamics
    ``A``, ``B``, ``b``, the gradients ``q``, ``r``, the terminal weight ``P``, the primal
    guess ``x_guess``, ``u_guess`` and the linearization point ``w_bar``.
    """
    s = structure
    N, nx, ctrl = s.horizon, s.nx, MPC_INPUT.size
    x_ref, u_ref, p_n, z_b = s.x_ref, s.u_ref, s.p_n, s.z_bar
    # x_k' Q x_k - 2 x_ref' Q x_k: gradients q_k = -Q x_ref_k, q_N = -P_N x_ref_N, r_k = -R u_ref_k
    grad_q = ca.horzcat(-ca.mtimes(ca.DM(np.diag(s.q_diag)), x_ref[:, :N]), -ca.mtimes(p_n, x_ref[:, N]))
    grad_r = -ca.mtimes(ca.DM(np.diag(s.r_diag)), u_ref)
    parts = {
        "A": s.a_all,
        "B": s.b_all,
        "b": -s.c_all,
        "q": grad_q,
        "r": grad_r,
        "P": p_n,
        "x_guess": z_b[:nx, :],
        "u_guess": z_b[nx : nx + ctrl, :N],
        "w_bar": s.w_bar,
    }
    layout, o = {}, 0
    for name, part in parts.items():
        layout[name] = (o, part.numel())
        o += part.numel()
    prep = ca.Function(
        "mpc_prep",
        [s.w_prev, s.step_data, s.vehicle],
        [ca.vertcat(*(ca.vec(part) for part in parts.values()))],
    )
    return compiled_preparation(prep, s), layout


class HpipmDirectQp:
    """The QP back-end ``hpipm``: the stage-wise QP, x0 eliminated, the soft bounds as HPIPM slacks.

    Stage 0 has no state (``x1 = B_0 u_0 + (A_0 x0 + b_0)``: the feedback
    only adds ``A_0 x0``); stages 1..N-1 bound vx, vy, vz, roll, pitch
    softly (L1 + L2 penalty on separate lower and upper slacks); stage N has
    the terminal weight. The preparation function writes every per-step
    number into one array HPIPM reads through pointers.

    Parameters
    ----------
    config : ControllerConfig
        ``hpipm_mode``, ``qp_max_iter``, ``qp_tol`` and ``qp_warm_start`` are used.
    """

    name = "hpipm"

    def __init__(self, config: ControllerConfig) -> None:
        self._config = config
        self._warm = int(config.qp_warm_start)
        self._duals: dict[str, np.ndarray] = {}  # HPIPM's dual guess and solution
        self._dual_buf = np.zeros(0)  # the storage of every array in _duals
        self._duals_ok = False  # HPIPM's dual guess is the solution of the QP just before

    def build(self, structure: QpStructure, data: QpData) -> None:
        """Lay the QP out for HPIPM and make its memory (:class:`QpBackendUnavailable` without the library)."""
        lib = _load_hpipm()
        if lib is None:
            raise QpBackendUnavailable("HPIPM cannot be called directly")
        s = structure
        N, nx, ctrl = s.horizon, s.nx, MPC_INPUT.size
        prep, layout = _preparation(s)
        offsets = {name: o for name, (o, _) in layout.items()}
        self._qpd = np.zeros(sum(size for _, size in layout.values()))
        self._qp_layout = layout
        self._prep_buf, self._prep_eval = prep.buffer()
        self._prep_buf.set_arg(0, memoryview(data.w_in))
        self._prep_buf.set_arg(1, memoryview(data.data))
        self._prep_buf.set_arg(2, memoryview(data.vehicle))
        self._prep_buf.set_res(0, memoryview(self._qpd))

        def view(name: str, size: int) -> np.ndarray:
            return self._qpd[offsets[name] : offsets[name] + size]

        self._A0 = view("A", nx * nx).reshape(nx, nx, order="F")
        self._b0_lin = view("b", nx)
        self._b0 = np.zeros(nx)
        self.w_bar = view("w_bar", s.nw)
        self._u_out = np.zeros((N, ctrl))
        self._x_out = np.zeros((N + 1, nx))
        self._nw, self._x_idx, self._u_idx = s.nw, s.x_idx, s.u_idx
        self._horizon, self._u_lo, self._u_hi = N, data.u_lo, data.u_hi

        n_soft = len(SOFT_ROWS)
        soft = data.soft_max
        const = {
            "Q": np.tile(np.diag(s.q_diag).ravel(order="F"), N),
            "R": np.tile(np.diag(s.r_diag).ravel(order="F"), N),
            "lbu": data.u_lo,
            "ubu": data.u_hi,
            "lbx": -soft,
            "ubx": soft,
            "Z": np.full(n_soft, s.slack_l2),
            "z": np.full(n_soft, s.slack_l1),
            "idxbu": np.arange(ctrl, dtype=np.int32),
            "idxbx": np.array([MPC_STATE.idx(st) for st, _, _ in SOFT_ROWS], dtype=np.int32),
            "idxs": np.arange(ctrl, ctrl + n_soft, dtype=np.int32),  # soft rows among [u bounds, x bounds]
            "idxs_rev": np.r_[[-1] * ctrl, np.arange(n_soft)].astype(np.int32),
            "zero": np.zeros(256),  # read for empty or unused entries; never written
            "scratch": np.zeros(256),  # HPIPM writes the unused parts of its solution here
        }
        self._const = const  # HPIPM holds pointers into these arrays

        def at(arr: np.ndarray, offset: int = 0) -> int:
            return int(arr.ctypes.data) + arr.itemsize * offset

        qpd, zero, scratch = self._qpd, const["zero"], const["scratch"]
        stages = range(N + 1)
        inner = [0] + [1] * (N - 1) + [0]  # stages with soft state bounds
        dims = {
            "nx": [0] + [nx] * N,
            "nu": [ctrl] * N + [0],
            "nbx": [n_soft * i for i in inner],
            "nbu": [ctrl] * N + [0],
            "ng": [0] * (N + 1),
            "ns": [n_soft * i for i in inner],
        }
        block = {"A": nx * nx, "B": nx * ctrl, "r": ctrl}  # sizes of the per-stage blocks in qpd
        data = {
            k: [at(qpd, offsets[k] + size * i) if i < N else at(zero) for i in stages]
            for k, size in block.items()
        }
        data["b"] = [at(self._b0)] + [at(qpd, offsets["b"] + nx * i) for i in range(1, N)] + [at(zero)]
        data["Q"] = [at(const["Q"], nx * nx * i) for i in range(N)] + [at(qpd, offsets["P"])]
        data["R"] = [at(const["R"], ctrl * ctrl * i) for i in range(N)] + [at(zero)]
        data["q"] = [at(qpd, offsets["q"] + nx * i) for i in stages]
        for k, src in (("Zl", "Z"), ("Zu", "Z"), ("zl", "z"), ("zu", "z")):
            data[k] = [at(const[src])] * (N + 1)
        for k in ("lbu", "ubu", "lbx", "ubx", "idxbu", "idxbx", "idxs", "idxs_rev"):
            data[k] = [at(const[k])] * (N + 1)
        for k in ("S", "C", "D", "lg", "ug", "ls", "us"):
            data[k] = [at(zero)] * (N + 1)
        # the dual guess is the last dual solution (and slacks), as HPIPM wrote it: same arrays
        dual_size = {"ls": n_soft, "us": n_soft, "pi": nx, "lam_lb": ctrl + n_soft, "lam_ub": ctrl + n_soft}
        dual_size.update(lam_ls=n_soft, lam_us=n_soft)
        # one buffer for all of them, so that the finiteness check after a solve is one sum
        self._dual_buf = np.zeros((N + 1) * sum(dual_size.values()))
        self._duals, o = {}, 0
        for k, size in dual_size.items():
            self._duals[k] = self._dual_buf[o : o + (N + 1) * size].reshape(N + 1, size)
            o += (N + 1) * size
        guess = {k: [at(zero)] * (N + 1) for k in _SOL_FIELDS}
        solution = {k: [at(scratch)] * (N + 1) for k in _SOL_FIELDS}
        for k, arr in self._duals.items():
            guess[k] = solution[k] = [at(arr, arr.shape[1] * i) for i in stages]
        guess["u"] = [at(qpd, offsets["u_guess"] + ctrl * i) for i in range(N)] + [at(zero)]
        guess["x"] = [at(qpd, offsets["x_guess"] + nx * i) for i in stages]
        solution["u"] = [at(self._u_out, ctrl * i) for i in range(N)] + [at(scratch)]
        solution["x"] = [at(self._x_out, nx * i) for i in stages]
        cfg = self._config
        self._hpipm = HpipmOcpQp(
            lib,
            dims,
            data,
            guess,
            solution,
            mode=cfg.hpipm_mode,
            iter_max=cfg.qp_max_iter,
            tol=cfg.qp_tol,
            warm_start=self._warm,
        )

    def prepare(self) -> None:
        """Evaluate the preparation into the arrays HPIPM reads, and load them into HPIPM.

        Everything but the first stage's offset (which needs the state estimate) is in
        HPIPM's structures after this, so the feedback copies 9 numbers, not the problem.
        """
        self._prep_eval()
        self._hpipm.load()

    def evaluate(self) -> None:
        """The first half of :meth:`prepare`: the QP data into the arrays, not into HPIPM."""
        self._prep_eval()

    def load(self) -> None:
        """The second half of :meth:`prepare`: the arrays into HPIPM's structures."""
        self._hpipm.load()

    def stage_data(self) -> tuple[np.ndarray, dict[str, tuple[int, int]]]:
        """The array the preparation writes (HPIPM reads it through pointers) and its layout:
        each part's ``(offset, size)``, blocks column-major stage after stage (see
        :func:`_preparation`). The array itself, not a copy."""
        return self._qpd, dict(self._qp_layout)

    def solve(self, x0: np.ndarray) -> QpSolution:
        """Embed ``x0`` into the first stage's offset and solve, warm-started.

        The primal guess is the shifted solution; the dual guess is the last QP's solution if
        that one solved (else the primal only). A failed or non-finite solve clears the duals.
        """
        np.matmul(self._A0, x0, out=self._b0)
        self._b0 += self._b0_lin  # x1 = B0 u0 + (A0 x0 + b0)
        self._hpipm.set_first_offset(self._b0)
        warm = self._warm
        self._hpipm.set_warm_start(2 if warm and self._duals_ok else warm)
        status, iters = self._hpipm.solve()
        if status != 0:
            self.clear_warm_start()
            return QpSolution(None, status, iters, f"QP solver failed (HPIPM status {status})")
        self._duals_ok = True
        self._x_out[0] = x0
        w = np.zeros(self._nw)
        w[self._x_idx] = self._x_out.ravel()
        w[self._u_idx] = self._u_out.ravel()
        if not math.isfinite(float(w.sum()) + self._duals_sum()):
            self.clear_warm_start()
            return QpSolution(None, status, iters, "QP solution is not finite")
        return QpSolution(w, status, iters)

    def clear_warm_start(self) -> None:
        """Zero HPIPM's dual guess (multipliers and slacks) and start the next QP from the primal only.

        HPIPM writes its solution, NaN included, into the arrays it reads its next guess from,
        and takes its starting slacks from there even when warm-started from the primal only:
        after a failed solve they must be cleared, or the failure repeats forever.
        """
        self._duals_ok = False
        self._dual_buf.fill(0.0)

    def _duals_sum(self) -> float:
        """Sum of every entry of HPIPM's dual solution (NaN or inf if any is)."""
        return float(self._dual_buf.sum())

    def prepared_qp(self) -> dict[str, np.ndarray]:
        """The QP the last :meth:`prepare` made, stage-wise, before the feedback embeds the state.

        ``x_{k+1} = A[k] x_k + B[k] u_k + b[k]`` (x0 the state estimate), gradients ``q``
        (N+1, 9) and ``r`` (N, 3), terminal weight ``P`` (9, 9), input bounds ``u_lo``/``u_hi``
        (3,). Copies.
        """
        N, nx, nu = self._horizon, MPC_STATE.size, MPC_INPUT.size
        shapes = {
            "A": (N, nx, nx),
            "B": (N, nu, nx),
            "b": (N, nx),
            "q": (N + 1, nx),
            "r": (N, nu),
            "P": (nx, nx),
        }
        out = {}
        for name, shape in shapes.items():
            o, size = self._qp_layout[name]
            block = self._qpd[o : o + size].reshape(shape)
            out[name] = np.swapaxes(block, -1, -2).copy() if name in ("A", "B", "P") else block.copy()
        out["u_lo"], out["u_hi"] = self._u_lo.copy(), self._u_hi.copy()
        return out
