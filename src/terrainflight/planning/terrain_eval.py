"""The terrain below all nodes as one CasADi call node, with exact derivatives."""

from __future__ import annotations

import casadi as ca
import numpy as np

from terrainflight.terrain.surface import Surface


class _TerrainDerivatives(ca.Callback):
    """Heights or their derivatives below ``m`` nodes, from NumPy.

    ``xy`` (2, m) -> (len(rows), m): the ``rows`` of ``h, dh/dx, dh/dy,
    d2h/dx2, d2h/dxdy, d2h/dy2``, evaluated by :meth:`Surface.derivatives`
    (vectorized de Boor) through casadi's buffer interface. The last
    evaluation is shared by all instances of one :class:`TerrainEvaluator`:
    a solver asks for the cost, the constraints, their derivatives and the
    Hessian at the same point, which then costs one evaluation.

    With ``next_order`` (the callback of the next derivatives) it is
    differentiable: the height through the gradient, the gradient through
    the Hessian, as products of the cached derivatives with the seeds, so
    casadi's own AD (fatrop's Hessian and Jacobian) never evaluates the spline
    once per direction.
    """

    def __init__(
        self,
        name: str,
        evaluator: TerrainEvaluator,
        m: int,
        rows: tuple[int, ...],
        next_order: _TerrainDerivatives | None = None,
    ) -> None:
        ca.Callback.__init__(self)
        self._ev, self._m, self._rows, self._next = evaluator, m, list(rows), next_order
        self._derivs: list[ca.Function] = []  # keep the derivative functions alive
        self.construct(name, {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(2, self._m)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(len(self._rows), self._m)

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg: list[memoryview], res: list[memoryview]) -> int:
        xy = np.frombuffer(arg[0], dtype=float).reshape(self._m, 2)  # column-major (2, m)
        d = self._ev.evaluate(xy)
        np.frombuffer(res[0], dtype=float).reshape(self._m, len(self._rows))[:] = d[:, self._rows]
        return 0

    def has_jac_sparsity(self, oind: int, iind: int) -> bool:
        return True

    def get_jac_sparsity(self, oind: int, iind: int, symmetric: bool) -> ca.Sparsity:
        """Node j's outputs depend on node j's x and y only (so casadi colours the derivatives)."""
        r, m = len(self._rows), self._m
        node_of_out = np.arange(r * m) // r  # column-major (r, m): entry k belongs to node k // r
        rows = np.repeat(np.arange(r * m), 2)
        cols = (2 * np.repeat(node_of_out, 2) + np.tile([0, 1], r * m)).astype(int)
        return ca.Sparsity.triplet(r * m, 2 * m, rows.tolist(), cols.tolist())

    def _jacobian_times(self, xy: ca.MX, seed: ca.MX, n: int) -> ca.MX:
        """Directional derivatives for ``n`` seeds (2, m*n); the Jacobian is symmetric in xy."""
        assert self._next is not None
        d = ca.repmat(self._next(xy), 1, n)
        sx, sy = seed[0, :], seed[1, :]
        if len(self._rows) == 1:  # height: gradient . seed
            return d[0, :] * sx + d[1, :] * sy
        # gradient: the (symmetric) Hessian times the seed
        return ca.vertcat(d[0, :] * sx + d[1, :] * sy, d[1, :] * sx + d[2, :] * sy)

    def _derivative(
        self, name: str, n: int, names: tuple[list[str], list[str]], opts: dict, reverse: bool
    ) -> ca.Function:
        """Forward or reverse derivative function for ``n`` seeds, on the cached next derivatives."""
        assert self._next is not None
        xy = ca.MX.sym("xy", 2, self._m)
        out = ca.MX.sym("out", len(self._rows), self._m)
        seed = ca.MX.sym("seed", len(self._rows) if reverse else 2, self._m * n)
        if reverse and len(self._rows) == 1:  # the transpose of (1 x 2) per node
            d = ca.repmat(self._next(xy), 1, n)
            res = ca.vertcat(d[0, :] * seed, d[1, :] * seed)
        else:  # the height's forward derivative, or the gradient's (its Jacobian is symmetric)
            res = self._jacobian_times(xy, seed, n)
        f = ca.Function(name, [xy, out, seed], [res], *names, opts)
        self._derivs.append(f)
        return f

    def has_forward(self, nfwd: int) -> bool:
        return self._next is not None

    def get_forward(
        self, nfwd: int, name: str, inames: list[str], onames: list[str], opts: dict
    ) -> ca.Function:
        return self._derivative(name, nfwd, (inames, onames), opts, reverse=False)

    def has_reverse(self, nadj: int) -> bool:
        return self._next is not None

    def get_reverse(
        self, nadj: int, name: str, inames: list[str], onames: list[str], opts: dict
    ) -> ca.Function:
        return self._derivative(name, nadj, (inames, onames), opts, reverse=True)


INTERPOLANT_MAX_NODES = 80_000
"""Largest grid fitted with ``casadi.interpolant`` by ``TerrainEvaluator(how='auto')`` (its fit is slow)."""


class TerrainEvaluator:
    """Clearance height below many nodes at once, callable inside SX graphs.

    The solvers get the heights from NumPy (:meth:`Surface.derivatives`, one
    vectorized evaluation per point shared by every function a solver calls
    there): :meth:`derivatives` for IPOPT's hand-assembled chain rule and
    :meth:`differentiable` for fatrop, which differentiates the NLP itself.
    Calling the evaluator gives the same heights from casadi's own spline
    (the reference the tests check those against).

    Parameters
    ----------
    surface : Surface
        The surface to evaluate.
    how : {'auto', 'interpolant', 'bspline'}
        casadi's spline for the reference: ``'interpolant'`` fits
        ``casadi.interpolant('bspline')`` to the surface's grid (the same
        interpolating cubic spline as scipy's, to 1e-12 m; its fit grows
        steeply with the grid, about 1 s at 64 000 nodes), ``'bspline'`` wraps
        the surface's own ``Function.bspline``; ``'auto'`` takes the
        interpolant up to :data:`INTERPOLANT_MAX_NODES` grid nodes. Built on
        first use.
    """

    def __init__(self, surface: Surface, how: str = "auto") -> None:
        if how == "auto":
            how = "interpolant" if surface.grid.z.size <= INTERPOLANT_MAX_NODES else "bspline"
        if how not in ("interpolant", "bspline"):
            raise ValueError(f"unknown terrain evaluation {how!r}; use 'auto', 'interpolant' or 'bspline'")
        self.how = how
        self.bounds = surface.grid.bounds
        self._surface = surface
        self._f: ca.Function | None = None
        self._maps: dict[int, ca.Function] = {}
        self._dmaps: dict[tuple[int, int], _TerrainDerivatives] = {}
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._diff: dict[int, tuple[_TerrainDerivatives, ...]] = {}

    def _casadi_spline(self) -> ca.Function:
        if self._f is None:
            g = self._surface.grid
            if self.how == "interpolant":
                self._f = ca.interpolant("clearance", "bspline", [g.x, g.y], g.z.T.ravel(order="F"))
            else:
                xs, ys = ca.MX.sym("x"), ca.MX.sym("y")
                inner = self._surface.casadi_function("clearance_surface")
                self._f = ca.Function(
                    "clearance", [ca.vertcat(xs, ys)], [inner(xs, ys)], ["xy"], ["h"], {"never_inline": True}
                )
        return self._f

    def differentiable(self, px: ca.SX, py: ca.SX) -> ca.SX:
        """Heights (1, m) [m] at SX rows ``px``, ``py`` (1, m) [m] from NumPy, differentiable twice.

        One call node whose derivatives are the cached gradient and Hessian
        times the seeds (see :class:`_TerrainDerivatives`); what fatrop's
        casadi-generated derivatives go through.
        """
        m = int(px.numel())
        if m not in self._diff:
            hess = _TerrainDerivatives(f"clearance_hess_{m}", self, m, (3, 4, 5))
            grad = _TerrainDerivatives(f"clearance_grad_{m}", self, m, (1, 2), hess)
            self._diff[m] = (_TerrainDerivatives(f"clearance_h_{m}", self, m, (0,), grad), grad, hess)
        return self._diff[m][0](ca.vertcat(px, py))

    def __call__(self, px: ca.SX, py: ca.SX) -> ca.SX:
        """Heights (1, m) [m] at SX rows ``px``, ``py`` (1, m) [m] from casadi's spline (one mapped call)."""
        m = int(px.numel())
        if m not in self._maps:
            self._maps[m] = self._casadi_spline().map(m)
        x0, y0, x1, y1 = self.bounds
        xy = ca.vertcat(ca.fmin(ca.fmax(px, x0), x1), ca.fmin(ca.fmax(py, y0), y1))
        return self._maps[m](xy)

    def evaluate(self, xy: np.ndarray) -> np.ndarray:
        """Heights and derivatives (n, 6) at points ``xy`` (n, 2) [m]; the last result is reused."""
        last = self._last
        if last is not None and last[0].shape == xy.shape and np.array_equal(last[0], xy):
            return last[1]
        d = self._surface.derivatives(xy[:, 0], xy[:, 1])
        self._last = (xy.copy(), d)
        return d

    def derivatives(self, px: ca.SX, py: ca.SX, order: int = 2) -> ca.SX:
        """Heights and their exact derivatives at SX rows ``px``, ``py`` (1, m) [m].

        The same spline as the value (the surface's, which the interpolant
        reproduces to 1e-12 m), evaluated in NumPy by :meth:`Surface.derivatives`:
        faster than casadi's derivatives of the interpolant, and one
        evaluation serves the Hessian, the Jacobian and the gradient at a point.

        Returns
        -------
        casadi.SX, shape (6, m), or (3, m) for ``order=1``, (1, m) for ``order=0``
            Rows ``h, dh/dx, dh/dy, d2h/dx2, d2h/dxdy, d2h/dy2``, one call node
            (meant for hand-assembled derivatives: it is not differentiated further).
        """
        key = (int(px.numel()), order)
        if key not in self._dmaps:
            rows = tuple(range({0: 1, 1: 3, 2: 6}[order]))
            self._dmaps[key] = _TerrainDerivatives(f"clearance_d{order}_{key[0]}", self, key[0], rows)
        return self._dmaps[key](ca.vertcat(px, py))
