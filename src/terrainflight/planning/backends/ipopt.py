"""IPOPT: the NLP from one node function mapped over all nodes, derivatives assembled by hand.

IPOPT needs no stage structure: it gets one step variable per segment (Eq. 13 as written), or per
run of :data:`STEP_CHUNK_NODES` nodes of a long segment tied by ``segment_step`` equalities, and
the variables and constraints in the same stage-by-stage order as fatrop's. The NLP and its
derivatives are MX graphs of a handful of nodes: the terrain call (one cached NumPy evaluation per
surface with its exact gradient and Hessian), the mapped node functions and a constant scatter of
their nonzeros into the global sparsity patterns, assembled in NumPy -- so the build does no
symbolic work per node and grows linearly with the mission. Up to :data:`EXPAND_MAX_NODES` nodes
the mapped functions are expanded to SX.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from terrainflight.planning.backends.base import Nlp, PlannerBackend, node_layout
from terrainflight.planning.formulation import NU, NXV, TERRAIN_ROWS, X_POS, X_VARS, NodeFunctions, S
from terrainflight.planning.index import NlpIndex
from terrainflight.planning.iterate import ProblemShape
from terrainflight.planning.linsolve import _mumps_ordering, _single_threaded_mumps_blas
from terrainflight.planning.plan import PlanStatus

EXPAND_MAX_NODES = 2000
"""NLPs up to this many nodes have their mapped functions expanded to SX (a window of a survey has
about 1 200); larger ones keep the graph of mapped calls, whose expansion time and memory grow
with the nodes."""
STEP_CHUNK_NODES = 25
"""Nodes per step variable in a segment longer than :data:`STEP_CHUNK_MIN_NODES`; the step
variables of one segment are tied by equalities (``segment_step`` rows). One step shared by
hundreds of nodes is a dense row of the KKT system, whose MUMPS analysis dominated the solve of a
long survey line (see docs/planner.md)."""
STEP_CHUNK_MIN_NODES = 200
"""Segments up to this many nodes keep one step variable (the paper's scenarios: 80, 200)."""

_IPOPT_OK = {"Solve_Succeeded": "optimal", "Solved_To_Acceptable_Level": "acceptable"}


class _Progress(ca.Callback):
    """IPOPT iteration callback forwarding (iteration, objective, infeasibility)."""

    def __init__(self, name: str, n_w: int, n_g: int, n_p: int) -> None:
        ca.Callback.__init__(self)
        self._n = (n_w, n_g, n_p)
        self.target: Callable[[int, float, float], None] | None = None
        self.lbg: np.ndarray | None = None
        self.ubg: np.ndarray | None = None
        self.iteration = 0
        self.construct(name, {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        n_w, n_g, n_p = self._n
        name = ca.nlpsol_out(i)
        size = {"x": n_w, "lam_x": n_w, "g": n_g, "lam_g": n_g, "p": n_p, "lam_p": n_p, "f": 1}[name]
        return ca.Sparsity.dense(size, 1)

    def eval(self, arg: list[ca.DM]) -> list[ca.DM]:
        if self.target is not None:
            g = np.asarray(arg[ca.nlpsol_out().index("g")]).ravel()
            viol = 0.0
            if self.lbg is not None and self.ubg is not None and g.size:
                viol = float(np.max(np.maximum(np.maximum(self.lbg - g, g - self.ubg), 0.0)))
            self.target(self.iteration, float(arg[ca.nlpsol_out().index("f")]), viol)
        self.iteration += 1
        return [ca.DM(0)]


@dataclass(frozen=True)
class NodeDerivatives:
    """A node's constraint Jacobian, cost gradient and Lagrangian Hessian with the terrain chain
    rule (functions of the node inputs, nonzeros only), and their sparsity triplets."""

    jac: ca.Function  # (z, xp, hd, pn, pg) -> nonzeros of dg/d(xp, z)
    grad: ca.Function  # (z, xp, hd, pn, pg) -> nonzeros of dJ/dz
    hess: ca.Function  # (z, hd, pn, pg, lam, lam_f) -> nonzeros of d2L/dz2
    jac_sp: tuple[np.ndarray, np.ndarray]  # (rows, cols in y = (xp, z))
    grad_sp: np.ndarray  # rows in z
    hess_sp: tuple[np.ndarray, np.ndarray]  # (rows, cols in z)


def node_derivatives(nf: NodeFunctions, ns: int) -> NodeDerivatives:
    """The derivatives of the node function ``nf`` on ``ns`` terrain surfaces.

    The heights ``h_j(x, y)`` enter the node as inputs; their chain rule is written out with the
    terrain rows: ``Jh = dh/dz`` (ns, nz) and ``T = sum_j L_h,j d2H_j`` in the Hessian, all local.
    """
    nz = nf.nz
    z = ca.SX.sym("z", nz)
    xp = ca.SX.sym("xp", NXV)
    hd = ca.SX.sym("hd", TERRAIN_ROWS * ns)
    pn = ca.SX.sym("pn", 3)
    pg = ca.SX.sym("pg", 6)
    g, terms = nf.f(z, xp, hd, pn, pg)
    J = ca.sum1(terms)
    heights = ca.vertcat(*[hd[TERRAIN_ROWS * j] for j in range(ns)])
    jx, jy = int(X_POS[S.idx("x")]), int(X_POS[S.idx("y")])
    Jhz = ca.SX(ns, nz)
    for j in range(ns):
        Jhz[j, jx], Jhz[j, jy] = hd[TERRAIN_ROWS * j + 1], hd[TERRAIN_ROWS * j + 2]
    y = ca.vertcat(xp, z)
    Jhy = ca.horzcat(ca.SX(ns, NXV), Jhz)
    hs = ca.SX.sym("h", ns)  # the heights as variables to differentiate by, then hd[0], hd[6]
    g_h, J_h = ca.substitute([g, J], [heights], [hs])
    jac = ca.jacobian(g_h, y) + ca.jacobian(g_h, hs) @ Jhy
    grad = ca.gradient(J_h, z) + Jhz.T @ ca.gradient(J_h, hs)
    lam = ca.SX.sym("lam", g.numel())
    lam_f = ca.SX.sym("lam_f")
    lag = lam_f * J_h + ca.dot(lam, g_h)
    L_zz, L_z = ca.hessian(lag, z)
    L_h = ca.gradient(lag, hs)
    L_hh = ca.jacobian(L_h, hs)
    L_zh = ca.jacobian(L_z, hs)
    T = ca.SX(nz, nz)
    txx = sum(L_h[j] * hd[TERRAIN_ROWS * j + 3] for j in range(ns))
    txy = sum(L_h[j] * hd[TERRAIN_ROWS * j + 4] for j in range(ns))
    tyy = sum(L_h[j] * hd[TERRAIN_ROWS * j + 5] for j in range(ns))
    T[jx, jx], T[jx, jy], T[jy, jx], T[jy, jy] = txx, txy, txy, tyy
    cross = L_zh @ Jhz
    H = L_zz + Jhz.T @ (L_hh @ Jhz) + cross + cross.T + T
    jac, grad, H = ca.substitute([jac, grad, H], [hs], [heights])
    return NodeDerivatives(
        jac=ca.Function("tf_node_jac", [z, xp, hd, pn, pg], [jac.nz[:]]),
        grad=ca.Function("tf_node_grad", [z, xp, hd, pn, pg], [grad.nz[:]]),
        hess=ca.Function("tf_node_hess", [z, hd, pn, pg, lam, lam_f], [H.nz[:]]),
        jac_sp=tuple(np.asarray(t) for t in jac.sparsity().get_triplet()),  # type: ignore[arg-type]
        grad_sp=np.asarray(grad.sparsity().get_triplet()[0]),
        hess_sp=tuple(np.asarray(t) for t in H.sparsity().get_triplet()),  # type: ignore[arg-type]
    )


@dataclass(frozen=True)
class MappedNodes:
    """The ``M`` node calls of a mapped NLP: where their inputs come from in ``w`` and their rows
    go in ``g``, and the constant Jacobian entries outside them.

    Column ``j`` of every mapped input holds node ``M - j``. ``grow[j, q]`` is the global row of
    local row ``q`` of that node (-1 where dropped: the waypoint row off the waypoints);
    ``const`` the (rows, columns, values) of the initial state's identity and the step ties.
    """

    nf: NodeFunctions
    nd: NodeDerivatives
    M: int
    n_w: int
    n_g: int
    zidx: np.ndarray  # (M, nz) indices of z in w
    xpidx: np.ndarray  # (M, NXV) indices of xp in w
    grow: np.ndarray  # (M, ng)
    const: tuple[np.ndarray, np.ndarray, np.ndarray]

    def derivatives(
        self, Z: ca.MX, XP: ca.MX, HD: ca.MX, PN: ca.MX, PG: ca.MX
    ) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX, ca.MX]:
        """IPOPT's Hessian of the Lagrangian, constraint Jacobian and cost gradient (expressions in
        the mapped inputs and the returned multiplier symbols ``lam_f``, ``lam_g``): the mapped node
        derivatives scattered into the global patterns.

        The node derivatives already hold the terrain chain rule (:func:`node_derivatives`); the
        scatter is a constant 0/1 matrix (it sums the per-segment step's entries of all its nodes)
        built in NumPy, so nothing here grows faster than the number of nodes.
        """
        nd, M, n_w, n_g, grow, const = self.nd, self.M, self.n_w, self.n_g, self.grow, self.const
        yidx = np.hstack([self.xpidx, self.zidx])  # (M, NXV + nz) global columns of y = (xp, z)
        # Jacobian: node entries (rows, cols in y), the initial rows' identity last
        jr, jc = nd.jac_sp
        rows = grow[:, jr]
        cols = yidx[:, jc]
        jkeep = rows >= 0
        r_all = np.concatenate([rows[jkeep], const[0]])
        c_all = np.concatenate([cols[jkeep], const[1]])
        key = c_all.astype(np.int64) * n_g + r_all
        order = np.argsort(key, kind="stable")
        assert np.all(np.diff(key[order]) != 0)  # no two entries at one place
        sp_j = ca.Sparsity.triplet(n_g, n_w, r_all[order].tolist(), c_all[order].tolist())
        Jnz, Gnz = nd.jac.map(M)(Z, XP, HD, PN, PG), nd.grad.map(M)(Z, XP, HD, PN, PG)
        src = ca.vertcat(ca.vec(Jnz)[np.flatnonzero(jkeep.ravel()).tolist()], ca.DM(const[2]))
        jac = ca.MX(sp_j, src[order.tolist()])

        def scatter(n_rows: int, r: np.ndarray) -> ca.DM:  # (n_rows, r.size) 0/1, sums duplicates
            return ca.DM(ca.Sparsity.triplet(n_rows, r.size, r.tolist(), list(range(r.size))), 1.0)

        gcols = self.zidx[:, nd.grad_sp].ravel()
        grad = ca.densify(ca.mtimes(scatter(n_w, gcols), ca.vec(Gnz)))
        # Hessian: the node's full symmetric block, upper triangle in the global order
        hr, hcl = nd.hess_sp
        R, C = self.zidx[:, hr], self.zidx[:, hcl]
        hkeep = (R <= C).ravel()
        R, C = R.ravel()[hkeep], C.ravel()[hkeep]
        hkey = C.astype(np.int64) * n_w + R
        srt = np.argsort(hkey, kind="stable")
        first = np.concatenate([[True], np.diff(hkey[srt]) != 0])
        ukey = hkey[srt][first]
        inv = np.empty(hkey.size, np.int64)
        inv[srt] = np.cumsum(first) - 1
        sp_h = ca.Sparsity.triplet(n_w, n_w, (ukey % n_w).tolist(), (ukey // n_w).tolist())
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", n_g)
        lidx = np.where(grow >= 0, grow, n_g)  # a dropped row reads a zero multiplier
        LAM = ca.reshape(ca.vertcat(lam_g, 0)[lidx.ravel().tolist()], grow.shape[1], M)
        Hnz = nd.hess.map(M)(Z, HD, PN, PG, LAM, lam_f)
        hvals = ca.mtimes(scatter(ukey.size, inv), ca.vec(Hnz)[np.flatnonzero(hkeep).tolist()])
        H = ca.MX(sp_h, hvals)
        return H, jac, grad, lam_f, lam_g


class IpoptBackend(PlannerBackend):
    """The mapped build solved by IPOPT with MUMPS (derivatives by hand, MUMPS ordering)."""

    name = "ipopt"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._derivs: dict[bool, NodeDerivatives] = {}

    def node_derivatives(self, soft: bool) -> NodeDerivatives:
        """:func:`node_derivatives` of the formulation's node (built once per soft flag)."""
        if soft not in self._derivs:
            form = self.formulation
            self._derivs[soft] = node_derivatives(form.node(soft), form.n_surfaces)
        return self._derivs[soft]

    def options(self, shape: ProblemShape, n_w: int, lbg: np.ndarray, ubg: np.ndarray) -> dict[str, Any]:
        """IPOPT's options (``n_w`` variables, row bounds for the MUMPS ordering)."""
        cfg = self.config
        return {
            "ipopt": {
                "print_level": 0,
                "max_iter": self.max_iter(shape),
                "tol": cfg.tol,
                "acceptable_tol": max(cfg.tol * 100, 1e-4),
                "acceptable_iter": 10,
                # Fiacco-McCormick from mu = 1e-3: one factorization per iteration (the adaptive
                # oracle's extra solves cost more than they save here): on the paper's scenarios
                # fewer iterations on the low-k_TF wall, the same on the others
                "mu_strategy": "monotone",
                "mu_init": 1e-3,
                "linear_solver": "mumps",
                "min_refinement_steps": 0,  # shorter solves, the same iterations
                # no MUMPS row/column scaling before each factorization: fewer instructions per
                # solve (benchmarks/instructions_planner.py), the same iterations and optima
                # (IPOPT's own gradient-based NLP scaling stays on)
                "mumps_scaling": 0,
                "mumps_permuting_scaling": 0,
                "mumps_pivot_order": _mumps_ordering(n_w, lbg, ubg),
                "sb": "yes",
            },
            "print_time": False,
            # no parameter sensitivities, no nlp_grad: nothing may differentiate the heights
            "calc_lam_p": False,
            "no_nlp_grad": True,
        }

    def warm(self, nlp: Nlp) -> ca.Function:
        """A second solver of the same NLP with ``warm_start_init_point`` and the previous
        multipliers, small ``mu_init`` and bound pushes (built on first use)."""
        if nlp.warm_solver is None:
            t0 = time.perf_counter()
            # the progress callback (a casadi Callback) cannot be deep-copied: copy the rest
            opts = copy.deepcopy({k: v for k, v in nlp.options.items() if k != "iteration_callback"})
            opts["ipopt"].update(
                {
                    "warm_start_init_point": "yes",
                    "mu_init": 1e-5,
                    "mu_strategy": "monotone",
                    "warm_start_bound_push": 1e-8,
                    "warm_start_bound_frac": 1e-8,
                    "warm_start_slack_bound_push": 1e-8,
                    "warm_start_slack_bound_frac": 1e-8,
                    "warm_start_mult_bound_push": 1e-8,
                }
            )
            nlp.warm_solver = ca.nlpsol("planner_warm", "ipopt", nlp.problem, opts)
            nlp.warm_build_time_s = time.perf_counter() - t0
        return nlp.warm_solver

    def status(self, stats: dict[str, Any]) -> tuple[PlanStatus, str]:
        ret = str(stats.get("return_status", "unknown"))
        return _IPOPT_OK.get(ret, "failed"), ret  # type: ignore[return-value]

    def build(self, shape: ProblemShape) -> Nlp:
        """The NLP from one node function mapped over all nodes (no per-node symbolic work).

        Same variables, constraints, bounds and order as fatrop's per-node assembly with one
        step per segment (:meth:`FatropBackend.assemble`), the steps of long segments chunked.
        """
        t_start = time.perf_counter()
        form = self.formulation
        cfg = self.config
        nodes = shape.nodes
        K = len(nodes)
        b, M, seg_of, is_wp = node_layout(nodes)  # seg_of[i]: segment of the step (i-1, i)
        soft = shape.soft
        nf = form.node(soft)
        NG = nf.ng

        # ---- variable layout (stage by stage from the last node), numbers only
        big = np.inf
        x_lo, x_hi, u_lo, u_hi, xf_lo, xf_hi = form.box_bounds()

        xoff = np.zeros(M + 1, int)
        iu = -np.ones((M + 1, NU), int)
        idt = -np.ones(M + 1, int)
        isl = -np.ones(M + 1, int)
        lbx_parts: list[np.ndarray] = []
        ubx_parts: list[np.ndarray] = []
        dt_index: dict[tuple[int, int], int] = {}
        # one step variable per segment, or per run of ``chunk`` nodes of a long segment tied by
        # "segment_step" equalities (a step shared by hundreds of nodes is a dense KKT column;
        # MUMPS' analysis of such columns grew 8x, see the notes)
        chunk = [STEP_CHUNK_NODES if n > STEP_CHUNK_MIN_NODES else n for n in nodes]
        off = 0

        def add(n: int, lo: np.ndarray, hi: np.ndarray) -> int:  # lo, hi: arrays of n
            nonlocal off
            lbx_parts.append(lo)
            ubx_parts.append(hi)
            off += n
            return off - n

        dt_lo, dt_hi = np.array([cfg.min_step_s]), np.array([cfg.max_step_s])
        s_lo, s_hi = np.zeros(1), np.full(1, big)
        x0_lo, x0_hi = np.full(NXV, -big), np.full(NXV, big)

        xv_lo, xv_hi = x_lo[X_VARS], x_hi[X_VARS]
        for i in range(M, -1, -1):
            if i == M:
                xoff[i] = add(NXV, xf_lo[X_VARS], xf_hi[X_VARS])
            elif i == 0:
                xoff[i] = add(NXV, x0_lo, x0_hi)
            else:
                xoff[i] = add(NXV, xv_lo, xv_hi)
            if i >= 1:
                k = int(seg_of[i])
                ck = (k, (int(b[k + 1]) - i) // chunk[k])
                if ck not in dt_index:
                    dt_index[ck] = add(1, dt_lo, dt_hi)
                idt[i] = dt_index[ck]
                iu[i] = add(NU, u_lo, u_hi) + np.arange(NU)
                if soft:
                    isl[i] = add(1, s_lo, s_hi)
        n_w = off
        xvar = xoff[:, None] + np.arange(NXV)[None, :]  # (M+1, NXV) indices of X_i's variables
        ix = xvar[:, X_POS]

        # ---- constraint layout: node rows (the waypoint row at waypoint nodes only), a
        # segment_step row after the dynamics where a new step variable starts inside a segment,
        # the initial state last
        node_i = np.arange(M, 0, -1)  # column j of the mapped functions holds node M - j
        has_ss = (
            (node_i - 1 >= 1)
            & (idt[node_i] != idt[np.maximum(node_i - 1, 0)])
            & (seg_of[node_i] == seg_of[np.maximum(node_i - 1, 0)])
        )
        # the node rows kept: the waypoint row at waypoint nodes only, the height_max row but
        # where h+ cannot bind (shape.no_max)
        kept = np.ones((M, NG), bool)
        kept[~is_wp[node_i], NG - 1] = False
        if shape.no_max:
            kept[np.isin(node_i, shape.no_max), form.height_max_row()] = False
        n_rows = kept.sum(axis=1) + has_ss.astype(int)
        rstart = np.concatenate([[0], np.cumsum(n_rows)])[:-1]
        n_g = int(n_rows.sum()) + NXV
        init_row = n_g - NXV
        q = np.arange(NG)
        # global row of local row q at column j (-1 where dropped)
        local = np.cumsum(kept, axis=1) - 1 + np.where(q[None, :] >= NXV, has_ss[:, None].astype(int), 0)
        grow = np.where(kept, rstart[:, None] + local, -1)
        lo_q, hi_q, names_q = form.row_bounds()
        lbg = np.zeros(n_g)
        ubg = np.zeros(n_g)
        kinds = np.empty(n_g, dtype=object)
        gnode = np.zeros(n_g, int)
        keep = grow >= 0
        lbg[grow[keep]] = np.broadcast_to(lo_q, grow.shape)[keep]
        ubg[grow[keep]] = np.broadcast_to(hi_q, grow.shape)[keep]
        gnode[grow[keep]] = np.broadcast_to(node_i[:, None], grow.shape)[keep]
        kinds[grow[keep]] = np.broadcast_to(np.array(names_q, dtype=object), grow.shape)[keep]
        wp_cols = np.flatnonzero(is_wp[node_i])
        kinds[grow[wp_cols, NG - 1]] = [f"waypoint[{int(np.searchsorted(b, node_i[j]))}]" for j in wp_cols]
        ss_cols = np.flatnonzero(has_ss)
        ss_rows = rstart[ss_cols] + NXV
        kinds[ss_rows] = "segment_step"
        gnode[ss_rows] = node_i[ss_cols]
        kinds[init_row:] = [f"initial_state[{S.labels[j]}]" for j in X_VARS]
        gnode[init_row:] = 0
        height_rows = grow[:, NXV + 3]

        # ---- gathers of the node inputs from w and p (column j = node M - j)
        zidx = np.column_stack([xvar[node_i], iu[node_i], idt[node_i]] + ([isl[node_i]] if soft else []))
        xpidx = xvar[node_i - 1]
        pxy_idx = np.column_stack([ix[node_i, S.idx("x")], ix[node_i, S.idx("y")]])
        k_seg = seg_of[node_i]
        pn_idx = np.column_stack([2 * k_seg, 2 * k_seg + 1, 2 * K + k_seg])
        n_p = 3 * K + 6
        pg_idx = np.arange(3 * K, 3 * K + 6)

        def gather(v: Any, idx: np.ndarray) -> Any:  # (M, n) indices -> (n, M)
            return ca.reshape(v[idx.ravel().tolist()], idx.shape[1], idx.shape[0])

        def inputs(wv: Any, pv: Any) -> tuple[Any, Any, Any, Any, Any]:
            return (
                gather(wv, zidx),
                gather(wv, xpidx),
                gather(pv, pn_idx),
                pv[pg_idx.tolist()],
                gather(wv, pxy_idx),
            )

        w = ca.MX.sym("w", n_w)
        P = ca.MX.sym("p", n_p)
        Z, XP, PN, PG, pxy = inputs(w, P)
        evaluators = form.evaluators  # terrain rows 0-5, 6-11

        # row r of g: entry perm[r] of vertcat(vec(G), [segment steps], X_0)
        perm = np.empty(n_g, int)
        perm[grow[keep]] = np.flatnonzero(keep.ravel())
        nxt = M * NG
        i_ss = node_i[ss_cols]
        if ss_cols.size:
            perm[ss_rows] = nxt + np.arange(ss_cols.size)
            nxt += ss_cols.size
        perm[init_row:] = nxt + np.arange(NXV)

        def stack(G: Any, wv: Any) -> Any:
            """The constraint vector g in its row order, from the node rows ``G`` and the variables ``wv``."""
            src = [ca.vec(G), wv[xvar[0].tolist()]]
            if ss_cols.size:
                src.insert(1, wv[idt[i_ss - 1].tolist()] - wv[idt[i_ss].tolist()])
            return ca.vertcat(*src)[perm.tolist()]

        def reference() -> dict[str, Any]:
            """The same NLP in SX with the heights from casadi's spline (for the tests)."""
            ws, Ps = ca.SX.sym("w", n_w), ca.SX.sym("p", n_p)
            Zs, XPs, PNs, PGs, pxys = inputs(ws, Ps)
            pad = ca.SX(TERRAIN_ROWS - 1, M)
            hd = ca.vertcat(*[ca.vertcat(ev(pxys[0, :], pxys[1, :]), pad) for ev in evaluators])
            G, Tm = nf.f.map(M)(Zs, XPs, hd, PNs, PGs)
            return {"x": ws, "p": Ps, "f": ca.sum1(ca.sum2(Tm)), "g": stack(G, ws)}

        # everything but the terrain is one function of (w, p, terrain rows): expanded to SX
        # (straight-line code, evaluated as fast as the per-node SX build) up to
        # EXPAND_MAX_NODES nodes, a graph of mapped calls above (expansion grows with the nodes)
        hd_s = ca.MX.sym("hd", TERRAIN_ROWS * len(evaluators), M)
        G_s, Tm_s = nf.g.map(M)(Z, XP, hd_s, PN, PG), nf.t.map(M)(Z, XP, hd_s, PN, PG)
        terms_s = ca.sum2(Tm_s)
        J_s, g_s = ca.sum1(terms_s), stack(G_s, w)
        expand = M <= EXPAND_MAX_NODES

        def fn(name: str, ins: list[Any], outs: list[Any]) -> ca.Function:
            f = ca.Function(name, ins, outs)
            return f.expand() if expand else f

        # (6, M) per surface: one cached NumPy evaluation each
        hd = ca.vertcat(*[ev.derivatives(pxy[0, :], pxy[1, :], 2) for ev in evaluators])
        J = fn("tf_f", [w, P, hd_s], [J_s])(w, P, hd)
        g = fn("tf_g", [w, P, hd_s], [g_s])(w, P, hd)
        terms_e = fn("tf_terms", [w, P, hd_s], [terms_s])(w, P, hd)
        problem = {"x": w, "p": P, "f": J, "g": g}
        opts = self.options(shape, n_w, lbg, ubg)
        mapped = MappedNodes(
            nf=nf,
            nd=self.node_derivatives(soft),
            M=M,
            n_w=n_w,
            n_g=n_g,
            zidx=zidx,
            xpidx=xpidx,
            grow=grow,
            # constant Jacobian entries: the initial state's identity, the step ties
            const=(
                np.concatenate([init_row + np.arange(NXV), ss_rows, ss_rows]),
                np.concatenate([xvar[0], idt[i_ss - 1], idt[i_ss]]),
                np.concatenate([np.ones(NXV), np.ones(ss_rows.size), -np.ones(ss_rows.size)]),
            ),
        )
        H_s, jac_s, grad_s, lam_f, lam_g = mapped.derivatives(Z, XP, hd_s, PN, PG)
        H = fn("tf_hess", [w, P, hd_s, lam_f, lam_g], [H_s])(w, P, hd, lam_f, lam_g)
        jac = fn("tf_jac", [w, P, hd_s], [jac_s])(w, P, hd)
        grad = fn("tf_grad", [w, P, hd_s], [grad_s])(w, P, hd)
        opts["hess_lag"] = ca.Function(
            "nlp_hess_l", [w, P, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]
        )
        opts["jac_g"] = ca.Function("nlp_jac_g", [w, P], [g, jac], ["x", "p"], ["g", "jac_g_x"])
        opts["grad_f"] = ca.Function("nlp_grad_f", [w, P], [J, grad], ["x", "p"], ["f", "grad_f_x"])
        callback = None
        if self.progress is not None:
            callback = _Progress("planner_progress", n_w, n_g, n_p)
            opts["iteration_callback"] = callback
        solver = ca.nlpsol("planner", "ipopt", problem, opts)
        # after nlpsol: the plugin loads MUMPS' OpenBLAS (called before it, in a fresh process,
        # this found no library and cached that, and MUMPS ran on two threads, slower in wall
        # time than one and at twice the CPU time)
        _single_threaded_mumps_blas()

        index = NlpIndex(
            ix=ix,
            iu=iu,
            idt=idt,
            idtn={},
            isl=isl,
            bounds_nodes=b,
            g_kind=kinds.astype(str),
            g_node=gnode,
            g_height=height_rows.astype(int),
            g_initial=np.arange(init_row, init_row + NXV),
        )
        return Nlp(
            shape=shape,
            solver=solver,
            index=index,
            n_w=n_w,
            n_g=n_g,
            n_p=n_p,
            lbx=np.concatenate(lbx_parts),
            ubx=np.concatenate(ubx_parts),
            lbg=lbg,
            ubg=ubg,
            terms=ca.Function("planner_cost_terms", [w, P], [terms_e], ["w", "p"], ["terms"]),
            build_time_s=time.perf_counter() - t_start,
            problem=problem,
            options=opts,
            callback=callback,
            reference_fn=reference,
        )
