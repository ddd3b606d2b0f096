"""The NMPC's QP in one sparse matrix, solved through ``casadi.conic`` (qpOASES, or HPIPM through CasADi)."""

from __future__ import annotations

import functools
import math
from typing import Literal

import casadi as ca
import numpy as np

from terrainflight.config import ControllerConfig
from terrainflight.control.qp.base import (
    QP_STAGE_INPUT,
    SLACKS,
    SOFT_ROWS,
    QpData,
    QpSolution,
    QpStructure,
    compiled_preparation,
)
from terrainflight.vehicles.dynamics import MPC_INPUT, MPC_STATE


@functools.lru_cache(maxsize=8)
def _preparation(structure: QpStructure) -> tuple[ca.Function, ca.Sparsity, ca.Sparsity]:
    """The sparse QP's preparation and the sparsities of its Hessian and constraint matrix.

    Built once per structure: ``mpc_prep(w_prev, step_data, vehicle) -> (a, h, g, lba, uba,
    w_bar)``, the soft bounds read from ``vehicle``.
    """
    s = structure
    N, nx, nu = s.horizon, s.nx, s.nu
    ctrl = MPC_INPUT.size
    n_soft = len(SOFT_ROWS)
    w = ca.SX.sym("w", s.nw)
    a_blk = ca.SX.sym("a_blk", nx, nx * N)
    b_blk = ca.SX.sym("b_blk", nx, ctrl * N)
    rows: list[ca.SX] = []
    for k in range(N):
        xk, uk = w[s.xo(k) : s.xo(k) + nx], w[s.uo(k) : s.uo(k) + nu]
        xk1 = w[s.xo(k + 1) : s.xo(k + 1) + nx]
        rows.append(
            ca.mtimes(a_blk[:, k * nx : (k + 1) * nx], xk)
            + ca.mtimes(b_blk[:, k * ctrl : (k + 1) * ctrl], uk[:ctrl])
            - xk1
        )
        if k >= 1:  # soft state bounds on nodes 1..N-1: x - s <= max and x + s >= -max
            i_x, i_in = MPC_STATE.idx, QP_STAGE_INPUT.idx
            rows.append(ca.vertcat(*[xk[i_x(st)] - uk[i_in(hi)] for st, _, hi in SOFT_ROWS]))
            rows.append(ca.vertcat(*[xk[i_x(st)] + uk[i_in(lo)] for st, lo, _ in SOFT_ROWS]))
    jac = ca.jacobian(ca.vertcat(*rows), w)
    assemble = ca.Function("mpc_assemble", [a_blk, b_blk], [jac])

    # cost: 1/2 (w - w_ref)' H (w - w_ref) + l1 * slacks
    stage_diag = np.r_[s.q_diag, s.r_diag, [s.slack_l2] * len(SLACKS)]
    lin_cost = np.zeros(s.nw)
    for k in range(N):
        for lab in SLACKS:
            lin_cost[s.uo(k) + QP_STAGE_INPUT.idx(lab)] = s.slack_l1
    p_sym = ca.SX.sym("p_n", nx, nx)
    w_ref_s = ca.SX.sym("w_ref", s.nw)
    hess = ca.diagcat(*([ca.SX(ca.diag(ca.DM(stage_diag)))] * N), p_sym)
    cost = ca.Function("mpc_cost", [p_sym, w_ref_s], [hess, -ca.mtimes(hess, w_ref_s) + ca.DM(lin_cost)])

    inf = ca.MX(ca.DM([math.inf] * n_soft))
    soft_lo = ca.vertcat(-inf, -s.soft_max)
    soft_hi = ca.vertcat(s.soft_max, inf)
    lba_parts: list[ca.MX] = []
    uba_parts: list[ca.MX] = []
    for k in range(N):
        lba_parts.append(s.c_all[:, k])
        uba_parts.append(s.c_all[:, k])
        if k >= 1:
            lba_parts.append(soft_lo)
            uba_parts.append(soft_hi)
    h_qp, g_qp = cost(s.p_n, s.w_ref)
    a_qp = assemble(s.a_all, s.b_all)
    prep = ca.Function(
        "mpc_prep",
        [s.w_prev, s.step_data, s.vehicle],
        [a_qp, h_qp, g_qp, ca.vertcat(*lba_parts), ca.vertcat(*uba_parts), s.w_bar],
        ["w_prev", "step_data", "vehicle"],
        ["a", "h", "g", "lba", "uba", "w_bar"],
    )
    return compiled_preparation(prep, s), hess.sparsity(), jac.sparsity()


class ConicQp:
    """The QP back-ends ``qpoases`` and ``hpipm-casadi``: one sparse QP for ``casadi.conic``.

    Variables ``w = [x0 u0 x1 u1 ... xN]`` with the slacks of the soft
    bounds among the stage inputs (:data:`QP_STAGE_INPUT`: one per row, with
    the L1 and L2 weights of the direct form, so both are the same QP); x0 is
    embedded as its bound.

    Parameters
    ----------
    config : ControllerConfig
        ``qp_max_iter``; for HPIPM also ``hpipm_mode``, ``qp_tol`` and ``qp_warm_start``.
    plugin : {"hpipm", "qpoases"}
        The ``casadi.conic`` solver.
    """

    def __init__(self, config: ControllerConfig, plugin: Literal["hpipm", "qpoases"]) -> None:
        self._config = config
        self._plugin = plugin
        self.name = "hpipm-casadi" if plugin == "hpipm" else plugin

    def build(self, structure: QpStructure, data: QpData) -> None:
        """Bind the sparse QP's preparation to ``data`` and make the ``casadi.conic`` solver for its sparsity."""
        s = structure
        cfg, N, nx, nu = self._config, s.horizon, s.nx, s.nu
        n_soft = len(SOFT_ROWS)
        prep, hess_sp, jac_sp = _preparation(s)

        # the QP solver, built once for this sparsity
        ng = [0] + [2 * n_soft] * (N - 1) + [0]
        if self._plugin == "hpipm":
            opts: dict[str, object] = {
                "N": N,
                "nx": [nx] * (N + 1),
                "nu": [nu] * N + [0],
                "ng": ng,
                # finite stand-in for the one-sided bounds: 1e8 (the default) keeps the
                # complementarity residual from converging; every real bound here is < 1e2
                "inf": 1e4,
                "hpipm": {
                    "mode": cfg.hpipm_mode,
                    "iter_max": cfg.qp_max_iter,
                    "warm_start": int(cfg.qp_warm_start),
                    **{f"res_{r}_max": cfg.qp_tol for r in "gbdm"},
                },
            }
        else:
            opts = {"printLevel": "none", "nWSR": 10 * cfg.qp_max_iter, "sparse": True}
        opts["error_on_fail"] = False
        self._qp = ca.conic("mpc_qp", self._plugin, {"h": hess_sp, "a": jac_sp}, opts)

        # variable bounds: inputs hard (Eq. 23a), slacks >= 0, x0 overwritten per step
        u_lo, u_hi = data.u_lo, data.u_hi
        lbx = np.full(s.nw, -math.inf)
        ubx = np.full(s.nw, math.inf)
        for k in range(N):
            lbx[s.uo(k) : s.uo(k) + nu] = np.r_[u_lo, np.zeros(len(SLACKS))]
            ubx[s.uo(k) : s.uo(k) + nu] = np.r_[u_hi, np.full(len(SLACKS), math.inf)]
        for lab in SLACKS:  # node 0 has no state bound, hence no slack
            lbx[s.uo(0) + QP_STAGE_INPUT.idx(lab)] = ubx[s.uo(0) + QP_STAGE_INPUT.idx(lab)] = 0.0
        self._lbx, self._ubx, self._nx = lbx, ubx, nx

        # numpy buffers: the preparation writes the QP data, the QP reads them in place
        out = {name: np.zeros(prep.nnz_out(i)) for i, name in enumerate(prep.name_out())}
        self._prep_buf, self._prep_eval = prep.buffer()
        self._prep_buf.set_arg(0, memoryview(data.w_in))
        self._prep_buf.set_arg(1, memoryview(data.data))
        self._prep_buf.set_arg(2, memoryview(data.vehicle))
        for i, name in enumerate(prep.name_out()):
            self._prep_buf.set_res(i, memoryview(out[name]))
        self.w_bar = out["w_bar"]
        qp_in = {
            **{k: out[k] for k in ("h", "g", "a", "lba", "uba")},
            "lbx": lbx,
            "ubx": ubx,
            "x0": out["w_bar"],
        }
        # the QP is called the ordinary way: through a Function.buffer, casadi 3.8's HPIPM
        # interface keeps returning its first solution (qpOASES does not; this path is not hot)
        self._qp_in = qp_in
        self._qp_sparse = {k: self._qp.sparsity_in(k) for k in ("h", "a")}

    def prepare(self) -> None:
        """Evaluate the preparation into the arrays the QP reads."""
        self._prep_eval()

    def solve(self, x0: np.ndarray) -> QpSolution:
        """Embed ``x0`` as the bound of the first state and solve, started from the shifted solution."""
        self._lbx[: self._nx] = x0
        self._ubx[: self._nx] = x0
        args = {
            k: ca.DM(self._qp_sparse[k], v) if k in self._qp_sparse else v for k, v in self._qp_in.items()
        }
        sol = self._qp(**args)
        qst = self._qp.stats()
        iters = int(qst.get("iter_count", 0) or 0)
        status = str(qst.get("return_status", "unknown"))
        if not qst.get("success", False):
            return QpSolution(None, status, iters, f"QP solver failed (status {status})")
        w = np.asarray(sol["x"], dtype=float).ravel()
        if not math.isfinite(float(w.sum())):
            return QpSolution(None, status, iters, "QP solution is not finite")
        return QpSolution(w, status, iters)

    def clear_warm_start(self) -> None:
        """Nothing to forget: each solve starts from the shifted solution (``x0``) only."""

    def prepared_qp(self) -> None:
        """Not kept stage-wise here (see :class:`~terrainflight.control.qp.hpipm.HpipmDirectQp`)."""
        return None
