"""Where each part of the NLP lives in its variable vector ``w`` and constraint vector ``g``.

Both back-ends lay the nodes out stage by stage from the last node (stage 0) to the first; the
:class:`NlpIndex` they return is the one place that knows the layout: the planner packs initial
guesses and warm starts with it, unpacks solutions, and names the variable or row a diagnosis
points at.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from terrainflight.planning.formulation import NU, S, U
from terrainflight.planning.plan import PlanDiagnosis


@dataclass(frozen=True)
class NlpIndex:
    """Index map of one built NLP (indices into ``w`` and ``g``).

    Attributes
    ----------
    ix : numpy.ndarray, shape (M+1, NX)
        Index in ``w`` of each ``PLANNER_STATE`` entry of node ``i`` (``v_int`` entries read ``v``'s).
    iu : numpy.ndarray, shape (M+1, NU)
        Index of each input of node ``i`` (row 0 unused, -1).
    idt : numpy.ndarray, shape (M+1,)
        Index of the step of node ``i`` (-1 at node 0; IPOPT: shared by the nodes of a segment
        or of a run of its nodes).
    idtn : dict of int to int
        fatrop: node -> index of the "next segment" step control at a segment's first node.
    isl : numpy.ndarray, shape (M+1,)
        Index of the soft-h+ slack of node ``i`` (-1 when hard and at node 0).
    bounds_nodes : numpy.ndarray, shape (K+1,)
        The waypoint nodes ``b_0..b_K``.
    g_kind : numpy.ndarray, shape (n_g,)
        Name of each constraint row.
    g_node : numpy.ndarray, shape (n_g,)
        Node of each constraint row.
    g_height : numpy.ndarray, shape (M,)
        First height row of each node (``height_window``, or ``height_min`` with a footprint).
    g_initial : numpy.ndarray, shape (NXV,)
        Rows fixing ``X_0`` (its entries :data:`X_VARS`).
    """

    ix: np.ndarray
    iu: np.ndarray
    idt: np.ndarray
    idtn: dict[int, int]
    isl: np.ndarray
    bounds_nodes: np.ndarray
    g_kind: np.ndarray
    g_node: np.ndarray
    g_height: np.ndarray
    g_initial: np.ndarray

    @property
    def last_node(self) -> int:
        """``M``, the index of the last node."""
        return int(self.bounds_nodes[-1])

    def pack(self, n_w: int, X: np.ndarray, Uu: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """A variable vector from node states ``X`` (M+1, NX), inputs ``Uu`` (M+1, NU) (row 0
        unused) and node steps ``dt`` (M,) [s] (``dt[i - 1]`` the step into node ``i``); the
        slacks are 0."""
        w = np.zeros(n_w)
        w[self.ix.ravel()] = X.ravel()
        w[self.iu[1:].ravel()] = Uu[1:].ravel()
        w[self.idt[1:]] = dt
        for i, j in self.idtn.items():
            w[j] = dt[i - 2]  # the step of node i - 1, the last of the previous segment
        return w

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Node times ``t`` (M+1,) [s], states ``X`` (M+1, NX) and inputs ``Uu`` (M+1, NU) of ``w``
        (``Uu[0] = Uu[1]``: node 0 has no input of its own)."""
        X = w[self.ix]
        Uu = np.zeros((self.last_node + 1, NU))
        Uu[1:] = w[self.iu[1:]]
        Uu[0] = Uu[1]
        t = np.concatenate([[0.0], np.cumsum(w[self.idt[1:]])])
        return t, X, Uu

    def variable_name(self, j: int) -> tuple[int, str]:
        """Node and name of the bound on variable ``j`` of ``w``."""
        hit = np.argwhere(self.ix == j)
        if hit.size:
            return int(hit[0, 0]), f"bound[{S.labels[hit[0, 1]]}]"
        hit = np.argwhere(self.iu == j)
        if hit.size:
            return int(hit[0, 0]), f"bound[{U.labels[hit[0, 1]]}]"
        hit = np.flatnonzero(self.idt == j)
        if hit.size:
            return int(hit[0]), "bound[dt]"
        for i, jj in self.idtn.items():
            if jj == j:
                return i, "bound[dt]"
        hit = np.flatnonzero(self.isl == j)
        return (int(hit[0]) if hit.size else 0), "bound[slack]"

    def row_name(self, r: int) -> tuple[int, str]:
        """Node and name of row ``r`` of ``g``."""
        return int(self.g_node[r]), str(self.g_kind[r])

    def diagnose(
        self,
        solver: str,
        ret: str,
        w: np.ndarray,
        g: np.ndarray,
        bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        X: np.ndarray,
        t: np.ndarray,
    ) -> PlanDiagnosis:
        """Most violated constraint or bound of the iterate ``w`` (with ``g`` its constraints and
        ``bounds = (lbx, ubx, lbg, ubg)``), where it is and by how much."""
        lbx, ubx, lbg, ubg = bounds
        viol_g = np.maximum(np.maximum(lbg - g, g - ubg), 0.0)
        viol_x = np.maximum(np.maximum(lbx - w, w - ubx), 0.0)
        entries: list[tuple[float, str, int]] = []
        if viol_g.size:
            r = int(np.argmax(viol_g))
            node, name = self.row_name(r)
            entries.append((float(viol_g[r]), name, node))
        if viol_x.size and np.max(viol_x) > 0:
            j = int(np.argmax(viol_x))
            node, name = self.variable_name(j)
            entries.append((float(viol_x[j]), name, node))
        amount, name, node = max(entries) if entries else (0.0, "none", 0)
        pos = X[node, :3]
        return PlanDiagnosis(
            solver_status=ret,
            constraint=name,
            node=node,
            t_s=float(t[node]),
            position_m=tuple(float(v) for v in pos),
            violation=amount,
            max_constraint_violation=float(max(np.max(viol_g, initial=0.0), np.max(viol_x, initial=0.0))),
            message=(
                f"solver {solver} ended with {ret}; most violated: {name} at node {node} "
                f"(x {pos[0]:.1f}, y {pos[1]:.1f}, z {pos[2]:.1f} m, t {t[node]:.1f} s) by {amount:.3g}"
            ),
        )
