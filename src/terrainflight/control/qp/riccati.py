"""The QP back-end ``hpipm-riccati``: the exact solution by a Riccati recursion when no bound binds, else HPIPM.

The NMPC's QP is a linear-quadratic optimal control problem with input bounds and soft state
bounds. In steady tracking none of them binds, and then the QP's solution is the minimizer of
the quadratic cost under the dynamics alone: the LQ problem, whose solution the Riccati
recursion gives exactly. Its backward pass (the feedback gains ``K_k`` and offsets ``k_k``)
needs no state estimate, so it belongs to the preparation phase of the real-time iteration;
the feedback phase is then the forward pass ``u_k = K_k x_k + k_k``, ``x_{k+1} = A_k x_k +
B_k u_k + b_k`` from the estimate, and a check of every bound. If every input bound and soft
state bound holds, that solution (with zero slacks) is the QP's optimum -- the QP is convex
and its unconstrained minimizer is feasible. Otherwise HPIPM solves the QP with its bounds,
as the ``hpipm`` back-end does.

Both passes are CasADi functions built once per :class:`~terrainflight.control.qp.base.QpStructure`
(the vehicle's numbers and the bounds are their inputs) and JIT-compiled; interpreted, they
would cost more than the interior point, so :func:`riccati_functions` returns None without
a compiler and the factory keeps ``hpipm``.
"""

from __future__ import annotations

import functools
import logging
import math

import casadi as ca
import numpy as np

from terrainflight._util.jit import compiled, jit_failure_reason
from terrainflight.config import ControllerConfig
from terrainflight.control.qp.base import SOFT_ROWS, QpBackendUnavailable, QpData, QpSolution, QpStructure
from terrainflight.control.qp.hpipm import HpipmDirectQp
from terrainflight.vehicles.dynamics import MPC_INPUT, MPC_STATE

log = logging.getLogger(__name__)


class RiccatiUnavailable(QpBackendUnavailable):
    """The Riccati recursion cannot be compiled here (HPIPM alone may still run)."""


UNCONSTRAINED = "unconstrained"
"""The :attr:`QpSolution.status` of a step the Riccati recursion solved (0 iterations)."""


def _backward_step(q_diag: np.ndarray, r_diag: np.ndarray) -> ca.Function:
    """One stage of the backward pass: ``(P', p', A, B, b, q, r) -> (P, p, K, k)``.

    Cost of a stage ``0.5 x'Qx + q'x + 0.5 u'Ru + r'u`` (HPIPM's convention), value to go
    ``0.5 x'P'x + p''x`` after it; ``u = K x + k`` minimizes their sum under
    ``x' = A x + B u + b``.
    """
    nx, nu = MPC_STATE.size, MPC_INPUT.size
    P1, A = ca.SX.sym("P1", nx, nx), ca.SX.sym("A", nx, nx)
    p1, b, q = ca.SX.sym("p1", nx), ca.SX.sym("b", nx), ca.SX.sym("q", nx)
    B, r = ca.SX.sym("B", nx, nu), ca.SX.sym("r", nu)
    Q, R = ca.diag(ca.DM(q_diag)), ca.diag(ca.DM(r_diag))
    PB = ca.mtimes(P1, B)
    huu = R + ca.mtimes(B.T, PB)
    hux = ca.mtimes(PB.T, A)
    g = ca.mtimes(P1, b) + p1
    hu = r + ca.mtimes(B.T, g)
    K = -ca.solve(huu, hux)
    k = -ca.solve(huu, hu)
    P = Q + ca.mtimes(A.T, ca.mtimes(P1, A)) + ca.mtimes(hux.T, K)
    P = 0.5 * (P + P.T)  # rounding would make the recursion drift from symmetric
    p = q + ca.mtimes(A.T, g) + ca.mtimes(hux.T, k)
    return ca.Function("riccati_back_step", [P1, p1, A, B, b, q, r], [P, p, K, k], {"cse": True})


def _blocks(qpd: ca.MX, layout: dict[str, tuple[int, int]], horizon: int) -> dict[str, list[ca.MX]]:
    """The stage blocks of the HPIPM back-end's data array (column-major, as it lays them out)."""
    nx, nu = MPC_STATE.size, MPC_INPUT.size
    out: dict[str, list[ca.MX]] = {}
    for name, rows, cols, count in (
        ("A", nx, nx, horizon),
        ("B", nx, nu, horizon),
        ("b", nx, 1, horizon),
        ("q", nx, 1, horizon + 1),
        ("r", nu, 1, horizon),
        ("P", nx, nx, 1),
    ):
        o, size = layout[name]
        step = rows * cols
        if size != step * count:
            raise ValueError(f"riccati: the QP data's {name!r} has {size} entries, expected {step * count}")
        out[name] = [ca.reshape(qpd[o + step * i : o + step * (i + 1)], rows, cols) for i in range(count)]
    return out


@functools.lru_cache(maxsize=8)
def riccati_functions(
    structure: QpStructure, layout_items: tuple[tuple[str, tuple[int, int]], ...], jit: bool
) -> tuple[ca.Function, ca.Function] | None:
    """The backward and the forward pass for ``structure``, JIT-compiled; None if they cannot be.

    ``backward(qpd) -> gains``: the gains ``[K_0 k_0 ... K_{N-1} k_{N-1}]`` (each ``K_k``
    column-major) from the HPIPM back-end's data array laid out as ``layout_items``.
    ``forward(x0, qpd, gains, bounds) -> (w, violation)``: the solution ``w`` (the NMPC's
    layout, zero slacks) from the state ``x0`` and the largest bound violation (<= 0 when
    every bound holds); ``bounds`` is ``[u_lo, u_hi, soft_max]`` (3 + 3 + 5).
    """
    if not jit:
        return None
    s = structure
    layout = dict(layout_items)
    N, nx, nu = s.horizon, MPC_STATE.size, MPC_INPUT.size
    total = sum(size for _, size in layout.values())
    step = _backward_step(s.q_diag, s.r_diag)

    qpd = ca.MX.sym("qpd", total)
    blk = _blocks(qpd, layout, N)
    P, p = blk["P"][0], blk["q"][N]
    gains: list[ca.MX] = [ca.MX()] * N
    for k in range(N - 1, -1, -1):
        P, p, K, kk = step(P, p, blk["A"][k], blk["B"][k], blk["b"][k], blk["q"][k], blk["r"][k])
        gains[k] = ca.vertcat(ca.vec(K), kk)
    backward_expr = ca.vertcat(*gains)

    qs = ca.SX.sym("qpd", total)
    sblk = _blocks(qs, layout, N)  # type: ignore[arg-type]
    gs = ca.SX.sym("gains", N * (nu * nx + nu))
    bounds = ca.SX.sym("bounds", 2 * nu + len(SOFT_ROWS))
    x0 = ca.SX.sym("x0", nx)
    u_lo, u_hi, soft = bounds[0:nu], bounds[nu : 2 * nu], bounds[2 * nu :]
    soft_idx = [MPC_STATE.idx(st) for st, _, _ in SOFT_ROWS]
    slacks = ca.SX.zeros(s.nu - nu)
    x, parts, worst = x0, [], []
    g_len = nu * nx + nu
    for k in range(N):
        g = gs[g_len * k : g_len * (k + 1)]
        u = ca.mtimes(ca.reshape(g[: nu * nx], nu, nx), x) + g[nu * nx :]
        parts += [x, u, slacks]
        worst += [u - u_hi, u_lo - u]
        if k > 0:  # HPIPM's soft bounds: the inner stages
            xs = ca.vertcat(*(x[i] for i in soft_idx))
            worst += [xs - soft, -soft - xs]
        x = ca.mtimes(sblk["A"][k], x) + ca.mtimes(sblk["B"][k], u) + sblk["b"][k]
    parts.append(x)
    w = ca.vertcat(*parts)
    violation = ca.mmax(ca.vertcat(*worst))
    try:
        backward = compiled(ca.Function("riccati_backward", [qpd], [backward_expr]), ["-O2"])
        forward = compiled(
            ca.Function("riccati_forward", [x0, qs, gs, bounds], [w, violation], {"cse": True}), ["-O2"]
        )
    except RuntimeError as exc:
        log.warning(
            "NMPC: the Riccati recursion cannot be compiled (%s); HPIPM solves every QP",
            jit_failure_reason(exc),
        )
        return None
    return backward, forward


class RiccatiFirstQp:
    """The QP back-end ``hpipm-riccati``: the Riccati recursion's solution when it satisfies every
    bound, HPIPM (:class:`~terrainflight.control.qp.hpipm.HpipmDirectQp`) when not.

    Parameters
    ----------
    config : ControllerConfig
        As for ``hpipm`` (its settings apply to the steps HPIPM solves); ``jit`` must be set.
    """

    name = "hpipm-riccati"

    def __init__(self, config: ControllerConfig) -> None:
        self._config = config
        self._hpipm = HpipmDirectQp(config)
        self._hpipm_duals_stale = False  # steps solved here since HPIPM's last solve

    def build(self, structure: QpStructure, data: QpData) -> None:
        """Build HPIPM's back-end, then the two passes on its data array (raises
        :class:`QpBackendUnavailable` if HPIPM cannot run here, :class:`RiccatiUnavailable`
        if the passes cannot be compiled)."""
        self._hpipm.build(structure, data)
        qpd, layout = self._hpipm.stage_data()
        fns = riccati_functions(structure, tuple(layout.items()), bool(self._config.jit))
        if fns is None:
            raise RiccatiUnavailable("the Riccati recursion is not compiled")
        backward, forward = fns
        self.w_bar = self._hpipm.w_bar
        N, nx, nu = structure.horizon, MPC_STATE.size, MPC_INPUT.size
        self._gains = np.zeros(N * (nu * nx + nu))
        self._x0 = np.zeros(nx)
        self._bounds = np.r_[data.u_lo, data.u_hi, data.soft_max].astype(float)
        self._w = np.zeros(structure.nw)
        self._worst = np.zeros(1)
        self._back_buf, self._back_eval = backward.buffer()
        self._back_buf.set_arg(0, memoryview(qpd))
        self._back_buf.set_res(0, memoryview(self._gains))
        self._fwd_buf, self._fwd_eval = forward.buffer()
        for i, arr in enumerate((self._x0, qpd, self._gains, self._bounds)):
            self._fwd_buf.set_arg(i, memoryview(arr))
        self._fwd_buf.set_res(0, memoryview(self._w))
        self._fwd_buf.set_res(1, memoryview(self._worst))

    def prepare(self) -> None:
        """HPIPM's data (not yet loaded into HPIPM), then the backward pass on it."""
        self._hpipm.evaluate()
        self._back_eval()

    def solve(self, x0: np.ndarray) -> QpSolution:
        """The forward pass from ``x0``; its solution if every bound holds, else HPIPM's."""
        self._x0[:] = x0
        self._fwd_eval()
        worst = float(self._worst[0])
        if worst <= 0.0 and math.isfinite(float(self._w.sum())):
            self._hpipm_duals_stale = True
            return QpSolution(self._w.copy(), UNCONSTRAINED, 0)
        if self._hpipm_duals_stale:  # HPIPM's dual guess is of a QP some steps ago: start from the primal
            self._hpipm.clear_warm_start()
            self._hpipm_duals_stale = False
        self._hpipm.load()
        return self._hpipm.solve(x0)

    def clear_warm_start(self) -> None:
        """Forget HPIPM's dual warm start (the recursion keeps none)."""
        self._hpipm.clear_warm_start()

    def prepared_qp(self) -> dict[str, np.ndarray] | None:
        """The prepared QP stage-wise, as the ``hpipm`` back-end gives it."""
        return self._hpipm.prepared_qp()
