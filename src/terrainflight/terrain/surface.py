"""Cubic B-spline terrain surfaces, their fit close to the raw DEM, and the footprint clearance surface."""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy import ndimage
from scipy.interpolate import RectBivariateSpline

#: Vertical safety added to clearance nodes that the conservative correction raises [m].
CLEARANCE_EPS_M = 1e-3
#: Vertical allowance added to the clearance target for sampling between lattice points [m].
CLEARANCE_VERTICAL_M = 0.01
#: Deficit of the clearance spline below its target that counts as none (within the vertical allowance) [m].
CLEARANCE_TOL_M = 1e-3
#: Factor on the deficit by which nodes beside a dip are raised (> 1 converges in fewer rounds).
CLEARANCE_OVERSHOOT = 1.25
#: Rounds of local correction before the clearance surface is shifted globally.
CLEARANCE_ROUNDS = 3
RAW_TOLERANCE_M = 0.5
"""Largest departure of a DEM's surface from the raw DEM (its samples interpolated bilinearly)
within the corridor that :func:`fit_near_raw` allows [m] (docs/terrain.md)."""
REFINE_MAX_NODES = 1_000_000
"""Most nodes :func:`fit_near_raw` refines a grid to; beyond, the departure reached is noted."""
REFINE_MIN_SPACING_M = 0.5
"""Finest node spacing :func:`fit_near_raw` refines a grid to [m]."""
REFINE_ROUNDS = 4
"""Refinements :func:`fit_near_raw` tries before it keeps the departure it reached."""


# --------------------------------------------------------------------------- #
# grids and surfaces
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Grid:
    """A regular elevation grid in the local frame.

    Parameters
    ----------
    x : numpy.ndarray, shape (nx,)
        Node coordinates east [m], strictly increasing.
    y : numpy.ndarray, shape (ny,)
        Node coordinates north [m], strictly increasing.
    z : numpy.ndarray, shape (ny, nx)
        Elevation at ``(x[i], y[j])`` in ``z[j, i]`` [m]; NaN marks nodata.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray

    def __post_init__(self) -> None:
        if self.z.shape != (self.y.size, self.x.size):
            raise ValueError(f"grid shape {self.z.shape} does not match ({self.y.size}, {self.x.size})")
        if np.any(np.diff(self.x) <= 0) or np.any(np.diff(self.y) <= 0):
            raise ValueError("grid coordinates must be strictly increasing")

    @property
    def resolution(self) -> tuple[float, float]:
        """Mean node spacing east, north [m]."""
        return (float(np.mean(np.diff(self.x))), float(np.mean(np.diff(self.y))))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the nodes [m]."""
        return (float(self.x[0]), float(self.y[0]), float(self.x[-1]), float(self.y[-1]))

    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)`` number of nodes north, east."""
        return (self.y.size, self.x.size)

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        """Whether ``(x, y)`` lies inside the grid shrunk by ``margin`` [m]."""
        x0, y0, x1, y1 = self.bounds
        return (x0 + margin <= x <= x1 - margin) and (y0 + margin <= y <= y1 - margin)

    def slope_bound(self, x: np.ndarray, y: np.ndarray, radius: float) -> np.ndarray:
        """An upper bound of the bilinear surface's slope [m/m] within ``radius`` [m] of each point.

        In a cell, d/dx of the bilinear interpolant is the y-interpolation of the x-differences
        of its two edges, so it is bounded by the larger of them (likewise d/dy); the bound is
        the norm of the two, taken over every cell the disk touches. Points outside are clamped,
        as :meth:`bilinear` clamps them.

        Parameters
        ----------
        x, y : numpy.ndarray, shape (n,)
            Points [m].
        radius : float
            Disk radius [m].
        """
        z = self.z.T  # (nx, ny)
        ddx = np.abs(np.diff(z, axis=0)) / np.diff(self.x)[:, None]
        ddy = np.abs(np.diff(z, axis=1)) / np.diff(self.y)[None, :]
        gx = np.maximum(ddx[:, :-1], ddx[:, 1:])
        gy = np.maximum(ddy[:-1, :], ddy[1:, :])
        table = np.hypot(gx, gy)  # (nx - 1, ny - 1) cells
        return _bound_within(table, self.x, self.y, np.asarray(x, float), np.asarray(y, float), radius)

    def bilinear(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Piecewise bilinear interpolation of the nodes [m] at ``(x, y)`` [m].

        This is the "raw DEM" between nodes; points outside are clamped to
        the edge. Inputs broadcast.
        """
        xb, yb = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        ci = np.interp(xb.ravel(), self.x, np.arange(self.x.size))
        rj = np.interp(yb.ravel(), self.y, np.arange(self.y.size))
        out = ndimage.map_coordinates(self.z, [rj, ci], order=1, mode="nearest", prefilter=False)
        return out.reshape(xb.shape)


def _cubic_basis(knots: list[float], u: float) -> tuple[int, tuple[float, float, float, float]]:
    """Knot span ``i`` and the four non-zero cubic B-spline basis values at ``u``.

    De Boor's recursion (Piegl and Tiller, algorithm A2.2); the span is the
    last ``i`` with ``knots[i] <= u < knots[i+1]``, limited to the valid range.
    """
    n = len(knots) - 5  # index of the last basis function
    i = bisect.bisect_right(knots, u) - 1
    i = 3 if i < 3 else (n if i > n else i)
    left = [0.0] * 4
    right = [0.0] * 4
    b = [1.0, 0.0, 0.0, 0.0]
    for d in range(1, 4):
        left[d] = u - knots[i + 1 - d]
        right[d] = knots[i + d] - u
        saved = 0.0
        for r in range(d):
            den = right[r + 1] + left[d - r]
            tmp = b[r] / den if den != 0.0 else 0.0
            b[r] = saved + right[r + 1] * tmp
            saved = left[d - r] * tmp
        b[d] = saved
    return i, (b[0], b[1], b[2], b[3])


def _span_polynomials(knots: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Power-basis coefficients of the four cubic B-splines that are non-zero on each span.

    Returns
    -------
    lo, width : numpy.ndarray, shape (S,)
        Left knot and width of each span ``i = 3 .. n`` (the valid spans of the spline).
    poly : numpy.ndarray, shape (S, 4, 4)
        ``poly[s, a, k]``: basis function ``i - 3 + a`` on span ``s`` is
        ``sum_k poly[s, a, k] * sigma**k`` with ``sigma = (u - lo[s]) / width[s]``
        (found from four exact de Boor evaluations per span; the local scaling keeps
        the fit well conditioned). Zero-width spans get zero polynomials.
    """
    tk = knots.tolist()
    n = len(tk) - 5
    spans = np.arange(3, n + 1)
    lo = knots[spans]
    width = knots[spans + 1] - lo
    sig = np.array([0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0])
    vander_inv = np.linalg.inv(np.vander(sig, 4, increasing=True))
    poly = np.zeros((spans.size, 4, 4))
    for s_i, (i, a, w) in enumerate(zip(spans, lo, width, strict=True)):
        if w <= 0.0:
            continue
        vals = np.empty((4, 4))  # (sample, basis)
        for r, sg in enumerate(sig):
            u = min(a + sg * w, float(np.nextafter(a + w, a)))  # stay inside span i at its right end
            j, b = _cubic_basis(tk, u)
            assert j == i
            vals[r] = b
        poly[s_i] = (vander_inv @ vals).T
    return lo, np.where(width > 0.0, width, 1.0), poly


def _bound_within(
    table: np.ndarray, edges_x: np.ndarray, edges_y: np.ndarray, x: np.ndarray, y: np.ndarray, radius: float
) -> np.ndarray:
    """The largest ``table`` entry of the cells that a disk of ``radius`` around each point touches.

    ``table[i, j]`` belongs to the cell ``edges_x[i] <= x < edges_x[i + 1]`` (likewise y). The
    table is dilated by as many cells as the widest disk spans, then read at each centre's cell:
    an upper bound (a few cells too many at most), for many points at once.
    """
    nx, ny = table.shape

    def cell(e: np.ndarray, u: np.ndarray, n: int) -> np.ndarray:
        return np.clip(np.searchsorted(e, u, side="right") - 1, 0, n - 1)

    lo_x, hi_x = edges_x[0], edges_x[-1]
    lo_y, hi_y = edges_y[0], edges_y[-1]
    cx = cell(edges_x, np.clip(x, lo_x, hi_x), nx)
    cy = cell(edges_y, np.clip(y, lo_y, hi_y), ny)
    kx = int(
        np.max(
            cell(edges_x, np.clip(x + radius, lo_x, hi_x), nx)
            - cell(edges_x, np.clip(x - radius, lo_x, hi_x), nx),
            initial=0,
        )
    )
    ky = int(
        np.max(
            cell(edges_y, np.clip(y + radius, lo_y, hi_y), ny)
            - cell(edges_y, np.clip(y - radius, lo_y, hi_y), ny),
            initial=0,
        )
    )
    dilated = ndimage.maximum_filter(table, size=(2 * kx + 1, 2 * ky + 1), mode="nearest")
    return dilated[cx, cy]


class Surface:
    """Tensor-product cubic B-spline surface ``h(x, y)`` fitted to a :class:`Grid`.

    Parameters
    ----------
    grid : Grid
        Elevation grid without NaN.
    smoothing : float, optional
        scipy's smoothing factor ``s``; 0 interpolates the nodes exactly.
    """

    degree = 3

    def __init__(self, grid: Grid, smoothing: float = 0.0) -> None:
        if not np.all(np.isfinite(grid.z)):
            raise ValueError("cannot fit a surface to a grid with nodata; fill it first")
        if grid.x.size < 4 or grid.y.size < 4:
            raise ValueError("a cubic surface needs at least 4 x 4 grid nodes")
        self.grid = grid
        self._spline = RectBivariateSpline(grid.x, grid.y, grid.z.T, kx=3, ky=3, s=smoothing)
        self.knots_x, self.knots_y = (np.asarray(k) for k in self._spline.get_knots())
        # scipy's full knot vectors (with repeated boundary knots) and coefficients
        tx, ty, c = self._spline.tck
        self._tx, self._ty = np.asarray(tx), np.asarray(ty)
        ncx, ncy = self._tx.size - 4, self._ty.size - 4
        self._coeffs = np.asarray(c).reshape(ncx, ncy)
        self._casadi: dict[str, ca.Function] = {}
        self._scalar: tuple | None = None
        self._poly: tuple | None = None
        self._slope_table: np.ndarray | None = None
        self._four = np.arange(4)

    # -- numeric ------------------------------------------------------------ #
    def _clip(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, x1, y1 = self.grid.bounds
        return np.clip(x, x0, x1), np.clip(y, y0, y1)

    def height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Surface height [m] at points ``(x, y)`` [m]; inputs broadcast.

        Points outside the grid are clamped to its edge.
        """
        xb, yb = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        xc, yc = self._clip(xb.ravel(), yb.ravel())
        return self._spline.ev(xc, yc).reshape(xb.shape)

    def height_at(self, x: float, y: float) -> float:
        """Surface height [m] at one point ``(x, y)`` [m], clamped to the grid.

        The same value as :meth:`height` (to rounding), evaluated in plain Python: the
        cell's bicubic in its own power basis (the span polynomials of :meth:`derivatives`
        contracted with the cell's 4 x 4 coefficients, made once per cell the point visits),
        by Horner's rule -- a few microseconds, which is what a simulation loop asks for.
        """
        if self._scalar is None:
            if self._poly is None:
                self._poly = (_span_polynomials(self._tx), _span_polynomials(self._ty))
            (lox, wx, _), (loy, wy, _) = self._poly
            self._scalar = (lox.tolist(), wx.tolist(), loy.tolist(), wy.tolist(), self.grid.bounds, {})
        lox, wx, loy, wy, (x0, y0, x1, y1), cells = self._scalar
        x = x0 if x < x0 else (x1 if x > x1 else x)
        y = y0 if y < y0 else (y1 if y > y1 else y)
        i = bisect.bisect_right(lox, x) - 1
        i = 0 if i < 0 else (len(lox) - 1 if i >= len(lox) else i)
        j = bisect.bisect_right(loy, y) - 1
        j = 0 if j < 0 else (len(loy) - 1 if j >= len(loy) else j)
        c = cells.get((i, j))
        if c is None:
            c = cells[(i, j)] = self._cell_polynomial(i, j)
        sx = (x - lox[i]) / wx[i]
        sy = (y - loy[j]) / wy[j]
        r0, r1, r2, r3 = (((r[3] * sy + r[2]) * sy + r[1]) * sy + r[0] for r in c)
        return ((r3 * sx + r2) * sx + r1) * sx + r0

    def _cell_polynomial(self, i: int, j: int) -> tuple[tuple[float, ...], ...]:
        """Power-basis coefficients ``c[k][l]`` of the surface on spans ``i`` (x) and ``j`` (y):
        ``h = sum c[k][l] sx**k sy**l`` with the spans' local coordinates in [0, 1]."""
        assert self._poly is not None
        px, py = self._poly[0][2][i], self._poly[1][2][j]  # (4 basis, 4 powers)
        patch = self._coeffs[i : i + 4, j : j + 4]
        c = px.T @ patch @ py
        return tuple(tuple(row) for row in c.tolist())

    def derivatives(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height and its first and second derivatives at many points at once.

        Vectorized de Boor on the fitted knots and coefficients through per-span
        power-basis polynomials: one gather of the 4 x 4 coefficient patch per
        point, the same spline as :meth:`height` (to rounding). Points outside
        the grid are clamped to its edge and get zero derivatives across it, as
        clamping the inputs does in CasADi.

        Parameters
        ----------
        x, y : numpy.ndarray, shape (n,)
            Points [m].

        Returns
        -------
        numpy.ndarray, shape (n, 6)
            Columns ``h`` [m], ``dh/dx``, ``dh/dy`` [m/m], ``d2h/dx2``,
            ``d2h/dxdy``, ``d2h/dy2`` [1/m].
        """
        if self._poly is None:
            self._poly = (_span_polynomials(self._tx), _span_polynomials(self._ty))
        sx, sy = self._poly
        x = np.asarray(x, float).ravel()
        y = np.asarray(y, float).ravel()
        xc, yc = self._clip(x, y)
        bx, ix = self._basis(*sx, xc)  # 3 x (n, 4): value, d/dx, d2/dx2 of the 4 basis functions
        by, iy = self._basis(*sy, yc)
        ncy = self._coeffs.shape[1]
        flat = (ix[:, None, None] + self._four[None, :, None]) * ncy + (
            iy[:, None, None] + self._four[None, None, :]
        )
        patch = self._coeffs.ravel().take(flat)  # (n, 4, 4)
        cy = [np.einsum("nab,nb->na", patch, b) for b in by]  # patch contracted with the y basis
        out = np.empty((x.size, 6))
        for col, (dx, dy) in enumerate(((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))):
            out[:, col] = np.einsum("na,na->n", bx[dx], cy[dy])
        x0, y0, x1, y1 = self.grid.bounds
        outside_x = (x < x0) | (x > x1)
        outside_y = (y < y0) | (y > y1)
        out[np.ix_(outside_x, [1, 3, 4])] = 0.0
        out[np.ix_(outside_y, [2, 4, 5])] = 0.0
        return out

    @staticmethod
    def _basis(
        lo: np.ndarray, width: np.ndarray, poly: np.ndarray, u: np.ndarray
    ) -> tuple[list[np.ndarray], np.ndarray]:
        """Basis values and derivatives (three arrays (n, 4)) at ``u``, and the first coefficient index."""
        s = np.clip(np.searchsorted(lo, u, side="right") - 1, 0, lo.size - 1)
        w = width[s][:, None]
        sg = ((u - lo[s]) / width[s])[:, None]
        p = poly[s]  # (n, 4 basis, 4 powers)
        p1, p2, p3 = p[..., 1], p[..., 2], p[..., 3]
        value = p[..., 0] + sg * (p1 + sg * (p2 + sg * p3))
        d1 = (p1 + sg * (2.0 * p2 + 3.0 * sg * p3)) / w
        d2 = (2.0 * p2 + 6.0 * sg * p3) / (w * w)
        return [value, d1, d2], s

    def gradient(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Partial derivatives ``(dh/dx, dh/dy)`` [m/m] at ``(x, y)`` [m]."""
        xb, yb = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        xc, yc = self._clip(xb.ravel(), yb.ravel())
        gx = self._spline.ev(xc, yc, dx=1).reshape(xb.shape)
        gy = self._spline.ev(xc, yc, dy=1).reshape(xb.shape)
        return gx, gy

    def slope_bound(self, x: np.ndarray, y: np.ndarray, radius: float) -> np.ndarray:
        """An upper bound of the surface's slope [m/m] within ``radius`` [m] of each point.

        The x-derivative of the tensor cubic B-spline is a spline of degree (2, 3) whose
        coefficients are the scaled differences of the fitted ones; on a knot span it lies
        within the range of the 3 x 4 coefficients supporting that span (the convex hull
        property), likewise the y-derivative. The bound is the norm of the two, taken over every
        span the disk touches. Points outside are clamped, as :meth:`height` clamps them.

        Parameters
        ----------
        x, y : numpy.ndarray, shape (n,)
            Points [m].
        radius : float
            Disk radius [m].
        """
        if self._slope_table is None:
            c, tx, ty = self._coeffs, self._tx, self._ty
            dx = np.abs(3.0 * np.diff(c, axis=0) / (tx[4:-1] - tx[1:-4])[:, None])  # (ncx - 1, ncy)
            dy = np.abs(3.0 * np.diff(c, axis=1) / (ty[4:-1] - ty[1:-4])[None, :])  # (ncx, ncy - 1)
            win = np.lib.stride_tricks.sliding_window_view
            gx = win(dx, (3, 4)).max(axis=(2, 3))  # (spans x, spans y)
            gy = win(dy, (4, 3)).max(axis=(2, 3))
            self._slope_table = np.hypot(gx, gy)
        # span s covers tx[s + 3] <= x < tx[s + 4]
        return _bound_within(
            self._slope_table,
            self._tx[3:-3],
            self._ty[3:-3],
            np.asarray(x, float),
            np.asarray(y, float),
            radius,
        )

    def height_grid(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Heights on the tensor grid ``x`` (nx,) by ``y`` (ny,) [m], shape (ny, nx).

        Much faster than :meth:`height` on meshgrids; ``x`` and ``y`` must be
        increasing and are clamped to the grid.
        """
        xc, yc = self._clip(np.asarray(x, float), np.asarray(y, float))
        return self._spline(xc, yc, grid=True).T

    def gradient_grid(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dh/dx, dh/dy)`` [m/m] on the tensor grid ``x`` by ``y``, each shape (ny, nx)."""
        xc, yc = self._clip(np.asarray(x, float), np.asarray(y, float))
        return self._spline(xc, yc, dx=1, grid=True).T, self._spline(xc, yc, dy=1, grid=True).T

    # -- symbolic ----------------------------------------------------------- #
    def casadi_function(self, name: str = "terrain") -> ca.Function:
        """CasADi function ``name(x, y) -> h`` with exact derivatives.

        Built once per name with ``casadi.Function.bspline`` from scipy's
        knots and coefficients; inputs are clamped to the grid so the solver
        never evaluates outside the fitted area.
        """
        if name not in self._casadi:
            coeffs = self._coeffs.ravel(order="F")  # CasADi: first dimension fastest
            bs = ca.Function.bspline(
                f"{name}_bspline", [self._tx.tolist(), self._ty.tolist()], coeffs.tolist(), [3, 3], 1, {}
            )
            xs, ys = ca.MX.sym("x"), ca.MX.sym("y")
            x0, y0, x1, y1 = self.grid.bounds
            xy = ca.vertcat(ca.fmin(ca.fmax(xs, x0), x1), ca.fmin(ca.fmax(ys, y0), y1))
            self._casadi[name] = ca.Function(name, [xs, ys], [bs(xy)], ["x", "y"], ["h"])
        return self._casadi[name]


# --------------------------------------------------------------------------- #
# a surface close to the raw DEM
# --------------------------------------------------------------------------- #
def refine_grid(grid: Grid, factor: int) -> Grid:
    """``grid``'s bilinear interpolant (the raw DEM) sampled ``factor`` times more finely on each axis.

    The original nodes are kept, so the refined grid's own bilinear interpolant is the
    original one exactly.
    """
    if factor == 1:
        return grid
    frac = np.arange(factor) / factor

    def axis(v: np.ndarray) -> np.ndarray:
        return np.concatenate([(v[:-1, None] + np.diff(v)[:, None] * frac).ravel(), v[-1:]])

    x, y = axis(grid.x), axis(grid.y)
    xx, yy = np.meshgrid(x, y)
    return Grid(x, y, grid.bilinear(xx, yy))


def raw_departure(surface: Surface, raw: Grid, cells: np.ndarray) -> float:
    """Largest ``|surface - raw DEM|`` [m] over the cells of ``raw`` where ``cells`` is True.

    Sampled at the nodes of the finer of ``surface.grid`` and ``raw`` and the midpoints between
    them (:func:`_lattice`), row of cells by row of cells; 0 without a cell.

    Parameters
    ----------
    surface : Surface
    raw : Grid
        The raw DEM: its nodes interpolated bilinearly (:meth:`Grid.bilinear`).
    cells : numpy.ndarray of bool, shape (ny - 1, nx - 1)
        The cells of ``raw`` that count (those of the corridor).
    """
    fine = surface.grid if min(surface.grid.resolution) < min(raw.resolution) else raw
    xs, ys = _lattice(fine.x), _lattice(fine.y)
    ci = np.clip(np.searchsorted(raw.x, xs, side="right") - 1, 0, raw.x.size - 2)
    rj = np.clip(np.searchsorted(raw.y, ys, side="right") - 1, 0, raw.y.size - 2)
    worst = 0.0
    for j in np.flatnonzero(cells.any(axis=1)):
        cols = np.flatnonzero(cells[j])
        sx = (ci >= cols[0]) & (ci <= cols[-1])
        sy = rj == j
        x, y = xs[sx], ys[sy]
        xx, yy = np.meshgrid(x, y)
        d = np.abs(surface.height_grid(x, y) - raw.bilinear(xx, yy))
        worst = max(worst, float(np.max(d[:, cells[j][ci[sx]]], initial=0.0)))
    return worst


def fit_near_raw(
    raw: Grid, cells: np.ndarray, tolerance_m: float = RAW_TOLERANCE_M
) -> tuple[Surface, int, float]:
    """The interpolating surface of ``raw``, fitted to a refined copy until it lies within
    ``tolerance_m`` of the raw DEM over ``cells``.

    A cubic spline through coarse samples swings between them: over a ridge of a 30 m DEM it
    lies metres above the raw DEM (the samples interpolated bilinearly), so a plan that holds
    its height window on the spline leaves it on the raw DEM. Fitted instead to the raw DEM
    sampled ``factor`` times more finely (:func:`refine_grid`), the spline passes through the
    raw DEM every ``spacing / factor`` and departs from it only near the raw DEM's creases, by
    an amount that falls with the refined spacing. The smallest factor found whose departure
    (:func:`raw_departure`) is within the tolerance is kept; :data:`REFINE_MAX_NODES` and
    :data:`REFINE_MIN_SPACING_M` bound the refinement, after :data:`REFINE_ROUNDS` tries the
    departure reached is kept.

    Parameters
    ----------
    raw : Grid
        The raw DEM's nodes (filled, cropped) [m].
    cells : numpy.ndarray of bool, shape (ny - 1, nx - 1)
        The cells where the departure counts (the corridor).
    tolerance_m : float
        Largest departure allowed [m].

    Returns
    -------
    surface : Surface
        The fitted surface; ``surface.grid`` is the grid it interpolates (``raw`` itself
        when no refinement was needed).
    factor : int
        The refinement (1: none).
    departure_m : float
        Its largest departure from the raw DEM over ``cells`` [m].
    """
    ny, nx = raw.shape
    limit = min(
        math.isqrt(max(REFINE_MAX_NODES // max(nx * ny, 1), 1)),
        max(1, math.floor(min(raw.resolution) / REFINE_MIN_SPACING_M)),
    )
    factor = 1
    surface = Surface(raw)
    departure = raw_departure(surface, raw, cells)
    for _ in range(REFINE_ROUNDS):
        if departure <= tolerance_m or factor >= limit:
            break
        # the departure falls a little faster than the refined spacing (the coarse spline swings
        # most); a first factor that undershoots is raised in the next round
        factor = min(limit, max(factor + 1, math.ceil(0.6 * factor * departure / tolerance_m)))
        surface = Surface(refine_grid(raw, factor))
        departure = raw_departure(surface, raw, cells)
    return surface, factor, departure


# --------------------------------------------------------------------------- #
# numerical building blocks
# --------------------------------------------------------------------------- #
def _disk_stencil(radius: float, spacing: float) -> np.ndarray:
    """Offsets (M, 2) [m] of a polar stencil filling a disk: centre plus rings."""
    pts = [(0.0, 0.0)]
    if radius > 0:
        rings = max(1, math.ceil(radius / spacing))
        for k in range(1, rings + 1):
            rk = radius * k / rings
            n = max(6, math.ceil(2 * math.pi * rk / spacing))
            a = np.linspace(0, 2 * math.pi, n, endpoint=False)
            pts.extend(zip(rk * np.cos(a), rk * np.sin(a), strict=True))
    return np.asarray(pts)


def disk_max_filter(z: np.ndarray, dx: float, dy: float, radius: float) -> np.ndarray:
    """Maximum of ``z`` over a disk of ``radius`` [m] around every node.

    A morphological dilation on a regular grid with spacings ``dx`` (columns)
    and ``dy`` (rows) [m]: the disk is a stack of row segments, each a 1-D
    running maximum (van Herk, O(n) per row offset). Edge values are
    replicated beyond the grid.

    Parameters
    ----------
    z : numpy.ndarray, shape (ny, nx)
    dx, dy : float
        Node spacing [m].
    radius : float
        Disk radius [m]; nodes at distance <= radius count.

    Returns
    -------
    numpy.ndarray, shape (ny, nx)
    """
    ny, _ = z.shape
    m = math.floor(radius / dy + 1e-9)
    out = z.copy()
    rows = np.arange(ny)
    cache: dict[int, np.ndarray] = {}
    for j in range(-m, m + 1):
        half = math.floor(math.sqrt(max(radius**2 - (j * dy) ** 2, 0.0)) / dx + 1e-9)
        if half not in cache:
            cache[half] = (
                z if half == 0 else ndimage.maximum_filter1d(z, 2 * half + 1, axis=1, mode="nearest")
            )
        h = cache[half]
        np.maximum(out, h[np.clip(rows + j, 0, ny - 1)], out=out)
    return out


def _lattice(v: np.ndarray) -> np.ndarray:
    """Nodes and the midpoints between them, shape (2 n - 1,)."""
    out = np.empty(2 * v.size - 1)
    out[0::2] = v
    out[1::2] = 0.5 * (v[:-1] + v[1:])
    return out


def _dip_allowance(f: np.ndarray) -> np.ndarray:
    """How far a smooth surface sampled as ``f`` (regular lattice) may dip between samples [m].

    Per axis and interval, a parabola through the two samples with the local
    convexity (largest second difference ``c`` of its end samples) dips below
    the lower sample by ``c / 8 * (1 - 2 d / c)^2`` when ``d = |f1 - f0| < c / 2``
    (an interior minimum), else not at all. Each sample gets the larger dip of
    the intervals beside it, summed over the two axes. ``_dip_allowance(-f)``
    is how far the surface may rise above its samples. Computed in float32
    (meant for small quantities such as differences of two surfaces).
    """
    f = np.asarray(f, dtype=np.float32)
    out = np.zeros(f.shape, dtype=np.float32)
    for axis in (0, 1):
        g = f if axis == 0 else np.ascontiguousarray(f.T)
        n = g.shape[0]
        if n < 3:
            continue
        curv = np.zeros_like(g)
        np.subtract(g[:-2] + g[2:], 2 * g[1:-1], out=curv[1:-1])
        np.maximum(curv, 0.0, out=curv)
        c = np.maximum(curv[:-1], curv[1:])  # per interval
        d = np.abs(g[1:] - g[:-1])
        # (1 - 2 d / c)^+ ^2 * c / 8, zero where c == 0
        q = np.divide(d, c, out=np.full_like(c, np.inf), where=c > 0)
        np.multiply(q, -2.0, out=q)
        q += 1.0
        np.maximum(q, 0.0, out=q)
        dip = q * q * c * 0.125
        side = np.empty_like(g)
        side[0] = dip[0]
        side[-1] = dip[-1]
        np.maximum(dip[:-1], dip[1:], out=side[1:-1])  # the larger of the intervals on both sides
        out += side if axis == 0 else side.T
    return out


def _deficit(clear_l: np.ndarray, target_l: np.ndarray) -> np.ndarray:
    """How far the clearance may lie below the target around each lattice sample [m] (<= 0: safe)."""
    excess = clear_l - target_l
    return _dip_allowance(excess) - excess


def _fine_bump(clear: Surface, fine: Grid, g: Grid) -> np.ndarray:
    """Deficit of ``clear`` below the point targets ``fine`` (finer grid), on the corners of their cells."""
    d = np.maximum(fine.z + CLEARANCE_VERTICAL_M - clear.height_grid(fine.x, fine.y), 0.0)
    ci = np.clip(np.searchsorted(g.x, fine.x) - 1, 0, g.x.size - 2)
    cj = np.clip(np.searchsorted(g.y, fine.y) - 1, 0, g.y.size - 2)
    jj, ii = np.meshgrid(cj, ci, indexing="ij")
    bump = np.zeros(g.shape)
    for oj in (0, 1):
        for oi in (0, 1):
            np.maximum.at(bump, (jj + oj, ii + oi), d)
    return bump


def clearance_surface(
    surface: Surface,
    radius_m: float,
    base: Grid | None = None,
    fine: Grid | None = None,
) -> tuple[Surface, Grid, list[str]]:
    """Footprint clearance surface: the highest terrain within ``radius_m``, fitted as a B-spline.

    The target is the maximum of the terrain surface over a disk of
    ``radius_m`` around every point, sampled on the lattice of nodes and cell
    midpoints (spacing h/2): by a disk maximum filter of the lattice samples
    (radius widened by the lattice half-diagonal) when the disk is larger than
    the lattice, else by a polar stencil of the disk around every sample; a
    curvature allowance covers peaks between samples.

    1. Nodes: the target at the nodes (the maximum filter *before* the fit),
       never below the terrain nodes nor ``base`` (the DEM's own nodes dilated
       at their resolution, when the planning grid was resampled).
    2. Fit an interpolating cubic B-spline to them.
    3. Conservative correction: where the fitted spline's lower envelope dips
       below the target on the lattice (spline ringing next to steps), the
       nodes beside the dip are raised and the spline refitted; after
       ``CLEARANCE_ROUNDS`` rounds any remaining deficit is removed by a global
       shift (exact for an interpolating spline).

    Parameters
    ----------
    surface : Surface
        The terrain surface (planning grid).
    radius_m : float
        Vehicle radius plus margin [m].
    base : Grid, optional
        Lower bound of the nodes on ``surface.grid`` [m].
    fine : Grid, optional
        Point targets on a finer grid (the DEM's own nodes dilated at their
        resolution, when the planning grid is coarser) that the clearance
        surface must not pass below [m].

    Returns
    -------
    (Surface, Grid, list of str)
        Clearance surface, its nodes, notes.
    """
    g = surface.grid
    dx, dy = g.resolution
    xl, yl = _lattice(g.x), _lattice(g.y)
    hx, hy = 0.5 * dx, 0.5 * dy
    half_diag = 0.5 * math.hypot(hx, hy)
    if radius_m >= 2 * half_diag:
        # lattice finer than the disk: disk maximum over lattice samples, radius widened by
        # the half-diagonal so that no point of the disk is farther than that from a sample
        spline_l = surface.height_grid(xl, yl)
        peaks = spline_l + _dip_allowance(-spline_l)  # the surface may peak between samples
        target = disk_max_filter(peaks, hx, hy, radius_m + half_diag)
    else:
        # disk smaller than a cell (coarse DEM): maximum over a polar stencil around every sample
        # (the rim in the steepest-ascent direction, h + r |grad h|, is exact for a plane)
        gx, gy = surface.gradient_grid(xl, yl)
        target = surface.height_grid(xl, yl) + radius_m * np.hypot(gx, gy)
        for ox, oy in _disk_stencil(radius_m, 0.5 * radius_m):
            np.maximum(target, surface.height_grid(xl + ox, yl + oy), out=target)
    target += CLEARANCE_VERTICAL_M
    zc = np.maximum(target[0::2, 0::2], g.z)
    if base is not None:
        zc = np.maximum(zc, base.z)
    notes: list[str] = []
    clear = Surface(Grid(g.x, g.y, zc))
    raised = 0
    for _ in range(CLEARANCE_ROUNDS):
        deficit = _deficit(clear.height_grid(xl, yl), target)
        bump = ndimage.maximum_filter(np.maximum(deficit, 0.0), size=3, mode="nearest")[0::2, 0::2]
        if fine is not None:
            np.maximum(bump, _fine_bump(clear, fine, g), out=bump)
        if bump.max() <= CLEARANCE_TOL_M:
            break
        hit = bump > CLEARANCE_TOL_M
        raised += int(hit.sum())
        zc = zc + np.where(hit, CLEARANCE_OVERSHOOT * bump + CLEARANCE_EPS_M, 0.0)
        clear = Surface(Grid(g.x, g.y, zc))
    deficit = float(_deficit(clear.height_grid(xl, yl), target).max())
    if fine is not None:
        deficit = max(deficit, float(_fine_bump(clear, fine, g).max()))
    if deficit > CLEARANCE_TOL_M:
        zc = zc + deficit + CLEARANCE_EPS_M
        clear = Surface(Grid(g.x, g.y, zc))
        notes.append(
            f"clearance surface shifted up by {deficit + CLEARANCE_EPS_M:.3f} m to stay conservative"
        )
    if raised:
        notes.append(f"clearance surface: {raised} node raise(s) against spline overshoot")
    return clear, Grid(g.x, g.y, zc), notes
