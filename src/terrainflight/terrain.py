"""Terrain: elevation grids in a local ENU frame and their B-spline surfaces.

The planner needs the terrain as a smooth surface with exact derivatives. A
:class:`Surface` is a tensor-product cubic B-spline fitted with scipy
(:class:`scipy.interpolate.RectBivariateSpline`) and evaluated both in NumPy
and in CasADi through ``casadi.Function.bspline`` with the same knots and
coefficients, so IPOPT gets exact first and second derivatives.

A :class:`Terrain` bundles the raw surface, the clearance surface the planner
constrains against (the footprint-dilated terrain, or the raw one for a point
vehicle) and the georeference of the local frame.

:func:`load_terrain` is the one entry point: it reads any GDAL raster through
rasterio (or builds a synthetic terrain), converts the waypoints to the local
frame, crops to the corridor, fills small nodata holes, optionally resamples,
builds the footprint clearance surface and fits both surfaces.

Local frame: x east, y north [m], origin given by :attr:`Terrain.origin` in
the metric CRS :attr:`Terrain.crs` (CRS = local + origin); heights are in the
DEM's vertical datum [m]. See ``docs/terrain.md``.
"""

from __future__ import annotations

import bisect
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
from scipy import ndimage, sparse
from scipy.interpolate import RectBivariateSpline
from scipy.sparse.linalg import spsolve

from terrainflight.config import SyntheticTerrain, TerrainConfig
from terrainflight.errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    from pyproj import CRS

    from terrainflight.config import Mission

#: Extra cells read around the corridor so the spline has support at its edge.
CROP_PAD_CELLS = 2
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
#: Values beyond this magnitude are nodata whatever the file declares [m].
NODATA_ABS_LIMIT = 1e6

_METRE_NAMES = {"", "m", "metre", "meter", "metres", "meters"}
_US_FOOT = 1200.0 / 3937.0
_FOOT_NAMES = {
    "ft": 0.3048,
    "foot": 0.3048,
    "feet": 0.3048,
    "international foot": 0.3048,
    "us survey foot": _US_FOOT,
    "us_survey_foot": _US_FOOT,
    "us-ft": _US_FOOT,
    "us ft": _US_FOOT,
    "ftus": _US_FOOT,
    "foot_us": _US_FOOT,
    "survey foot": _US_FOOT,
}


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

        The same value as :meth:`height`, evaluated in plain Python (de Boor's
        basis recursion on the fitted knots and coefficients): about four times
        faster for a single point, which is what a simulation loop asks for.
        """
        if self._scalar is None:
            self._scalar = (
                self._tx.tolist(),
                self._ty.tolist(),
                self._coeffs.tolist(),
                self.grid.bounds,
            )
        tx, ty, c, (x0, y0, x1, y1) = self._scalar
        x = x0 if x < x0 else (x1 if x > x1 else x)
        y = y0 if y < y0 else (y1 if y > y1 else y)
        i, bx = _cubic_basis(tx, x)
        j, by = _cubic_basis(ty, y)
        h = 0.0
        for a in range(4):
            row = c[i - 3 + a]
            h += bx[a] * (by[0] * row[j - 3] + by[1] * row[j - 2] + by[2] * row[j - 1] + by[3] * row[j])
        return h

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
# the terrain object
# --------------------------------------------------------------------------- #
@dataclass
class Terrain:
    """Terrain in the local frame with its georeference.

    Parameters
    ----------
    grid : Grid
        The (filled, cropped, possibly resampled) planning grid [m].
    surface : Surface
        B-spline of ``grid``.
    clearance : Surface
        Surface the planner keeps its height above: the footprint-dilated
        terrain, or ``surface`` itself for a point vehicle.
    crs : str or None
        Metric CRS of the local frame (e.g. ``"EPSG:32611"``); None for a
        synthetic terrain.
    origin : tuple of float
        CRS coordinates ``(x, y)`` of the local origin [m]: CRS = local + origin.
    origin_lonlat : tuple of float or None
        WGS84 longitude, latitude of the origin [deg].
    footprint_radius_m : float
        Vehicle radius used for the clearance surface [m] (0 for a point vehicle).
    source : str
        Where the terrain came from (file name or ``synthetic:<kind>``).
    raw_grid : Grid or None
        The filled, cropped grid at the DEM's own resolution (equal to
        ``grid`` unless resampled) [m].
    waypoints_local : numpy.ndarray or None, shape (K, 2)
        The mission's waypoints in the local frame [m] (set by :func:`load_terrain`).
    dem_crs : str or None
        The DEM file's own CRS (what waypoint CRS ``'dem'`` means).
    footprint_margin_m : float
        Horizontal margin added to the radius in the clearance surface [m].
    clearance_grid : Grid or None
        Nodes of the clearance surface [m].
    synthetic : SyntheticTerrain or None
        The specification of a synthetic terrain (its exact shape).
    notes : list of str
        What loading did (reprojection, filled holes, unit conversion, ...).
    timings : dict of str to float
        Wall-clock time of the loading steps [s] (``read_s``, ``fill_resample_s``,
        ``fit_s``, ``clearance_s``, ``total_s``).
    """

    grid: Grid
    surface: Surface
    clearance: Surface
    crs: str | None = None
    origin: tuple[float, float] = (0.0, 0.0)
    origin_lonlat: tuple[float, float] | None = None
    footprint_radius_m: float = 0.0
    source: str = ""
    raw_grid: Grid | None = field(default=None, repr=False)
    waypoints_local: np.ndarray | None = field(default=None, repr=False)
    dem_crs: str | None = None
    footprint_margin_m: float = 0.0
    clearance_grid: Grid | None = field(default=None, repr=False)
    synthetic: SyntheticTerrain | None = None
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    _transformers: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    # -- heights ------------------------------------------------------------ #
    def height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Raw terrain height [m] at local ``(x, y)`` [m] (B-spline surface)."""
        return self.surface.height(x, y)

    def gradient(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Terrain slope ``(dh/dx, dh/dy)`` [m/m] at local ``(x, y)`` [m]."""
        return self.surface.gradient(x, y)

    def clearance_height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Clearance-surface height [m] at local ``(x, y)`` [m]."""
        return self.clearance.height(x, y)

    def raw_height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Bilinear interpolation of the DEM's own nodes [m] at local ``(x, y)`` [m]."""
        return (self.raw_grid or self.grid).bilinear(x, y)

    def max_height_within(
        self,
        x: np.ndarray | float,
        y: np.ndarray | float,
        radius_m: float | None = None,
        raw: bool = False,
    ) -> np.ndarray:
        """Highest terrain within a disk around each point [m]: what a vehicle of that radius could touch.

        The maximum of the terrain surface over a polar stencil filling the
        disk (centre plus rings, spacing a quarter of the radius or of the grid
        cell, whichever is smaller).

        Parameters
        ----------
        x, y : array_like
            Local coordinates [m]; broadcast.
        radius_m : float, optional
            Disk radius [m]; default the footprint radius (0 for a point).
        raw : bool
            Also take the bilinear raw DEM (:meth:`raw_height`) into account.
        """
        r = self.footprint_radius_m if radius_m is None else float(radius_m)
        xb, yb = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        offsets = _disk_stencil(r, max(0.25 * min(r, *self.grid.resolution), 1e-3))
        px = xb.reshape(-1, 1) + offsets[:, 0]
        py = yb.reshape(-1, 1) + offsets[:, 1]
        h = self.height(px, py)
        if raw:
            h = np.maximum(h, self.raw_height(px, py))
        return h.max(axis=1).reshape(xb.shape)

    def casadi_height(self) -> ca.Function:
        """CasADi ``terrain(x, y) -> h`` of the raw surface (built once)."""
        return self.surface.casadi_function("terrain")

    def casadi_clearance(self) -> ca.Function:
        """CasADi ``clearance(x, y) -> h`` of the clearance surface (built once)."""
        return self.clearance.casadi_function("clearance")

    # -- coordinates -------------------------------------------------------- #
    def _transformer(self, other: str) -> Any:
        """pyproj transformer from :attr:`crs` to ``other`` (cached; used both ways for exact round trips)."""
        if other not in self._transformers:
            from pyproj import Transformer
            from pyproj.exceptions import CRSError

            try:
                self._transformers[other] = Transformer.from_crs(self.crs, other, always_xy=True)
            except CRSError:
                raise InputError(f"waypoints.crs: unknown CRS {other!r}") from None
        return self._transformers[other]

    def to_local(self, points: np.ndarray | list, crs: str = "local") -> np.ndarray:
        """Convert points to the local frame.

        Parameters
        ----------
        points : array_like, shape (N, 2)
            ``(x, y)`` in ``crs``; ``(lon, lat)`` [deg] for geographic CRSs.
        crs : str
            ``'local'`` (already local), ``'dem'`` (the DEM file's CRS) or any
            CRS pyproj understands (``'EPSG:4326'``, ``'EPSG:32611'``, ...).

        Returns
        -------
        numpy.ndarray, shape (N, 2)
            Local ``(x, y)`` [m].

        Raises
        ------
        InputError
            Unknown CRS, or a CRS other than ``'local'`` on a terrain without
            georeference.
        """
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        key = crs.strip()
        if key.lower() == "local":
            return pts.copy()
        if key.lower() == "dem":
            if self.crs is None:  # no georeference: the DEM frame is local + origin
                return pts - np.asarray(self.origin)
            key = self.dem_crs or self.crs
        if self.crs is None:
            raise InputError(f"waypoints.crs: {crs} needs a georeferenced DEM; {self.source} has none")
        return _inverse_transform(self._transformer(key), pts) - np.asarray(self.origin)

    def to_crs(self, xy: np.ndarray | list) -> np.ndarray:
        """Local ``(x, y)`` [m], shape (N, 2), to coordinates of :attr:`crs` [m]."""
        return np.atleast_2d(np.asarray(xy, dtype=float)) + np.asarray(self.origin)

    def to_lonlat(self, xy: np.ndarray | list) -> np.ndarray:
        """Local ``(x, y)`` [m], shape (N, 2), to WGS84 ``(lon, lat)`` [deg], shape (N, 2).

        Raises
        ------
        InputError
            For a terrain without georeference (synthetic).
        """
        if self.crs is None:
            raise InputError(f"{self.source}: terrain has no georeference; no longitude/latitude")
        c = self.to_crs(xy)
        lon, lat = self._transformer("EPSG:4326").transform(c[:, 0], c[:, 1])
        return np.column_stack([lon, lat])

    def summary(self) -> dict[str, Any]:
        """JSON-ready description: source, CRS, origin, grid and footprint."""
        x0, y0, x1, y1 = self.grid.bounds
        return {
            "source": self.source,
            "crs": self.crs,
            "dem_crs": self.dem_crs,
            "origin": {
                "x": self.origin[0],
                "y": self.origin[1],
                "lon": None if self.origin_lonlat is None else self.origin_lonlat[0],
                "lat": None if self.origin_lonlat is None else self.origin_lonlat[1],
            },
            "grid": {
                "shape": list(self.grid.shape),
                "resolution_m": list(self.grid.resolution),
                "bounds_m": [x0, y0, x1, y1],
                "z_min_m": float(np.min(self.grid.z)),
                "z_max_m": float(np.max(self.grid.z)),
            },
            "footprint": {"radius_m": self.footprint_radius_m, "margin_m": self.footprint_margin_m},
            "notes": list(self.notes),
        }


# --------------------------------------------------------------------------- #
# synthetic terrains
# --------------------------------------------------------------------------- #
def _smootherstep(t: np.ndarray) -> np.ndarray:
    """C2 ramp 0 -> 1 on [0, 1]: 6 t^5 - 15 t^4 + 10 t^3."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * t * (t * (6.0 * t - 15.0) + 10.0)


def _hill_centres(spec: SyntheticTerrain) -> np.ndarray:
    """Seeded hill centres (hills, 2) [m]."""
    sx, sy = spec.size_m
    rng = np.random.default_rng(spec.seed)
    return np.array([(rng.uniform(-sx / 2, sx / 2), rng.uniform(-sy / 2, sy / 2)) for _ in range(spec.hills)])


def synthetic_height(spec: SyntheticTerrain, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
    """Exact height [m] of a synthetic terrain at local ``(x, y)`` [m]; inputs broadcast.

    Shapes (``base_m`` added to all):

    * ``flat``: constant;
    * ``slope``: ``tan(slope_deg) * x``, rising toward +x;
    * ``hills``: ``hills`` Gaussian bumps of ``height_m`` and ``hill_sigma_m``,
      centres seeded with ``seed`` uniformly over ``size_m``;
    * ``wall``: across the whole y extent at x = ``position_m``; ``height_m`` on
      the box ``|x - position_m| <= width_m / 2`` (the paper's 7 m x 0.9 m
      wall) and, outside the box, C2 flanks (quintic smootherstep) falling to
      the base over ``edge_m``. The flanks lie outside the box, so the wall is
      never lower than the box; ``edge_m = 0`` gives the bare box.
    """
    xb, yb = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    z = np.full(xb.shape, spec.base_m, dtype=float)
    if spec.kind == "slope":
        z += np.tan(np.deg2rad(spec.slope_deg)) * xb
    elif spec.kind == "hills":
        for cx, cy in _hill_centres(spec):
            z += spec.height_m * np.exp(-((xb - cx) ** 2 + (yb - cy) ** 2) / (2 * spec.hill_sigma_m**2))
    elif spec.kind == "wall":
        d = np.abs(xb - spec.position_m) - spec.width_m / 2
        if spec.edge_m > 0:
            z += spec.height_m * _smootherstep(1.0 - d / spec.edge_m)
        else:
            z += spec.height_m * (d <= 1e-9)
    return z


def synthetic_grid(spec: SyntheticTerrain) -> Grid:
    """Elevation grid of a synthetic terrain, centred on the local origin.

    Parameters
    ----------
    spec : SyntheticTerrain
        ``flat``, ``slope``, ``hills`` or ``wall``; see :func:`synthetic_height`.
        Nodes are spaced ``resolution_m`` over ``size_m``; a wall's default
        spacing is 0.25 m so that its 1 m flanks span four cells.

    Returns
    -------
    Grid
    """
    sx, sy = spec.size_m
    res = spec.resolution_m
    x = np.arange(-sx / 2, sx / 2 + 1e-9, res)
    y = np.arange(-sy / 2, sy / 2 + 1e-9, res)
    return Grid(x=x, y=y, z=synthetic_height(spec, x[None, :], y[:, None]))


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


def _laplace_fill(z: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """Fill ``holes`` (bool mask) with the discrete harmonic interpolant of their rim."""
    ny, nx = z.shape
    idx = -np.ones(z.shape, dtype=np.int64)
    hj, hi = np.nonzero(holes)
    n = hj.size
    idx[hj, hi] = np.arange(n)
    rows, cols, vals = [], [], []
    rhs = np.zeros(n)
    deg = np.zeros(n)
    for dj, di in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        nj, ni = hj + dj, hi + di
        ok = (nj >= 0) & (nj < ny) & (ni >= 0) & (ni < nx)
        deg[ok] += 1
        k = np.nonzero(ok)[0]
        nb = idx[nj[k], ni[k]]
        unknown = nb >= 0
        rows.append(k[unknown])
        cols.append(nb[unknown])
        vals.append(-np.ones(int(unknown.sum())))
        np.add.at(rhs, k[~unknown], z[nj[k[~unknown]], ni[k[~unknown]]])
    a = sparse.csr_matrix(
        (
            np.concatenate([deg, *vals]),
            (np.concatenate([np.arange(n), *rows]), np.concatenate([np.arange(n), *cols])),
        ),
        shape=(n, n),
    )
    out = z.copy()
    out[hj, hi] = spsolve(a.tocsc(), rhs)
    return out


def _segment_distance(px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance [m] of points to the segment a-b."""
    ab = b - a
    t = np.clip(((px - a[0]) * ab[0] + (py - a[1]) * ab[1]) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
    return np.hypot(px - a[0] - t * ab[0], py - a[1] - t * ab[1])


def fill_nodata(
    grid: Grid,
    waypoints: np.ndarray,
    max_fill_cells: int,
    corridor_halfwidth_m: float,
    name: str = "DEM",
) -> tuple[Grid, list[str]]:
    """Fill nodata (NaN) in a grid; refuse a corridor that crosses a large hole.

    Holes (8-connected NaN areas) of at most ``max_fill_cells`` cells are
    filled with the harmonic (Laplace) interpolant of their rim. Larger holes
    are refused if any of their cells lies within ``corridor_halfwidth_m`` of
    a waypoint segment; otherwise (away from the flight) they are filled with
    the nearest valid value so the spline can be fitted.

    Parameters
    ----------
    grid : Grid
        Grid with NaN for nodata.
    waypoints : numpy.ndarray, shape (K, 2)
        Local waypoints [m].
    max_fill_cells : int
        Largest hole filled [cells].
    corridor_halfwidth_m : float
        Half-width of the corridor that must have data [m].
    name : str
        File name for messages.

    Returns
    -------
    (Grid, list of str)
        The filled grid and notes on what was filled.

    Raises
    ------
    InputError
        Naming the first waypoint segment whose corridor crosses a large hole,
        or when the grid has no data at all.
    """
    holes = ~np.isfinite(grid.z)
    if not holes.any():
        return grid, []
    if holes.all():
        raise InputError(f"{name}: no valid elevation in the area around the waypoints")
    labels, count = ndimage.label(holes, structure=np.ones((3, 3), dtype=bool))
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    sizes[0] = 0
    big = np.nonzero(sizes > max_fill_cells)[0]
    if big.size:
        big_mask = np.isin(labels, big)
        bj, bi = np.nonzero(big_mask)
        px, py = grid.x[bi], grid.y[bj]
        for k in range(len(waypoints) - 1):
            d = _segment_distance(px, py, waypoints[k], waypoints[k + 1])
            if np.any(d <= corridor_halfwidth_m):
                hit = labels[bj[np.argmin(d)], bi[np.argmin(d)]]
                raise InputError(
                    f"{name}: waypoints.points: segment {k}-{k + 1} (waypoint {k} to {k + 1}) crosses a nodata "
                    f"area of {sizes[hit]} cells (more than terrain.max_fill_cells = {max_fill_cells}) "
                    f"within {corridor_halfwidth_m:g} m of its line"
                )
    dx, dy = grid.resolution
    near = ndimage.distance_transform_edt(
        holes, sampling=(dy, dx), return_distances=False, return_indices=True
    )
    z = grid.z[tuple(near)]
    small = holes & ~np.isin(labels, big) if big.size else holes
    if small.any():
        z = _laplace_fill(z, small)
    notes = []
    n_small = int(np.count_nonzero(sizes[1:] <= max_fill_cells))
    if n_small:
        notes.append(f"filled {n_small} small nodata hole(s), {int(small.sum())} cells, from their rims")
    if big.size:
        notes.append(
            f"filled {big.size} large nodata area(s) away from the corridor, {int(sizes[big].sum())} cells, "
            "with the nearest value"
        )
    return Grid(grid.x, grid.y, z), notes


def resample_grid(grid: Grid, resolution_m: float, how: str = "terrain", crs: str | None = None) -> Grid:
    """Resample a regular grid to ``resolution_m`` with GDAL (rasterio.warp).

    The new nodes start at the first old node and stay inside the old extent.
    Coarsening averages the cells (``how='terrain'``) or takes their maximum
    (``how='max'``, conservative for a clearance surface); refining is bilinear.

    Parameters
    ----------
    grid : Grid
        Grid without NaN.
    resolution_m : float
        New node spacing [m].
    how : {'terrain', 'max'}
    crs : str, optional
        CRS given to GDAL (the same on both sides, so no reprojection).
    """
    from affine import Affine
    from rasterio.warp import Resampling, reproject

    dx, dy = grid.resolution
    x0, y0, x1, y1 = grid.bounds
    nx = math.floor((x1 - x0) / resolution_m + 1e-9) + 1
    ny = math.floor((y1 - y0) / resolution_m + 1e-9) + 1
    if nx < 4 or ny < 4:
        raise InputError(f"terrain.resolution_m: {resolution_m:g} m leaves fewer than 4 x 4 nodes")
    xn = x0 + resolution_m * np.arange(nx)
    yn = y0 + resolution_m * np.arange(ny)
    coarser = resolution_m > 1.0001 * max(dx, dy)
    method = (Resampling.max if how == "max" else Resampling.average) if coarser else Resampling.bilinear
    src_t = Affine(dx, 0.0, x0 - dx / 2, 0.0, -dy, y1 + dy / 2)
    dst_t = Affine(resolution_m, 0.0, x0 - resolution_m / 2, 0.0, -resolution_m, yn[-1] + resolution_m / 2)
    dst = np.empty((ny, nx), dtype=np.float64)
    gdal_crs = crs or "EPSG:3857"  # identical on both sides: GDAL only resamples
    reproject(
        np.ascontiguousarray(grid.z[::-1], dtype=np.float64),
        dst,
        src_transform=src_t,
        src_crs=gdal_crs,
        dst_transform=dst_t,
        dst_crs=gdal_crs,
        resampling=method,
        src_nodata=np.nan,
        dst_nodata=np.nan,
    )
    z = dst[::-1]
    if not np.all(np.isfinite(z)):  # nodes on the very edge: take the nearest value
        z = np.where(np.isfinite(z), z, grid.bilinear(xn[None, :], yn[:, None]))
    return Grid(xn, yn, z)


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


# --------------------------------------------------------------------------- #
# DEM files
# --------------------------------------------------------------------------- #
def _inverse_transform(tr: Any, points: np.ndarray, rounds: int = 2) -> np.ndarray:
    """Run a pyproj transformer backwards so that running it forwards gives ``points`` back.

    A 2-D datum shift (e.g. CH1903 -> WGS 84 by Helmert) drops the ellipsoid
    height it creates, so PROJ's inverse is off by about a millimetre. A
    fixed-point refinement ``q <- q0 - (inv(fwd(q)) - q)`` makes the local
    frame the exact inverse of :meth:`Terrain.to_lonlat` (round trips to ~1e-9 m).
    """

    def inv(p: np.ndarray) -> np.ndarray:
        return np.column_stack(tr.transform(p[:, 0], p[:, 1], direction="INVERSE"))

    def fwd(q: np.ndarray) -> np.ndarray:
        return np.column_stack(tr.transform(q[:, 0], q[:, 1]))

    q0 = inv(points)
    q = q0
    for _ in range(rounds):
        q = q0 - (inv(fwd(q)) - q)
    return q


def _crs_string(crs: CRS) -> str:
    auth = crs.to_authority(min_confidence=70)
    return f"{auth[0]}:{auth[1]}" if auth else crs.to_wkt()


def _is_metric(crs: CRS) -> bool:
    return crs.is_projected and all(
        (a.unit_name or "").lower() in ("metre", "meter") for a in crs.axis_info[:2]
    )


def _utm_for(crs: CRS, lon: float, lat: float) -> CRS:
    """UTM CRS of the point, in the datum of ``crs`` when pyproj knows one (else WGS 84)."""
    from pyproj import CRS as PCRS
    from pyproj.aoi import AreaOfInterest
    from pyproj.database import query_utm_crs_info

    aoi = AreaOfInterest(lon, lat, lon, lat)
    datum = crs.geodetic_crs.name if crs.geodetic_crs is not None else "WGS 84"
    for name in (datum, "WGS 84"):
        found = query_utm_crs_info(datum_name=name, area_of_interest=aoi)
        if found:
            return PCRS.from_authority(found[0].auth_name, found[0].code)
    raise InputError(f"no UTM zone found for lon {lon:.4f}, lat {lat:.4f}")  # pragma: no cover


def _vertical_scale(ds: Any, crs: CRS | None, name: str) -> tuple[float, list[str]]:
    """Factor from the file's vertical unit to metres, with a note when it is not 1."""
    unit = ""
    factor: float | None = None
    if crs is not None and crs.is_compound:
        for sub in crs.sub_crs_list:
            if sub.is_vertical and sub.axis_info:
                unit = sub.axis_info[0].unit_name or ""
                factor = sub.axis_info[0].unit_conversion_factor
    if not unit:
        unit = (ds.units[0] or "") if ds.units else ""
    key = unit.strip().lower()
    if key in _METRE_NAMES or factor == 1.0:
        return 1.0, []
    if factor is None:
        factor = _FOOT_NAMES.get(key)
    if factor is None:
        raise InputError(f"{name}: elevation unit {unit!r} is not supported; give the DEM in metres")
    msg = f"{name}: elevations declared in {unit!r}; converted to metres (x {factor:.10g})"
    warnings.warn(msg, UserWarning, stacklevel=3)
    return float(factor), [msg]


class _DemReader:
    """An open DEM in the working metric CRS (reprojected lazily through a WarpedVRT)."""

    def __init__(self, path: Path, resolution_m: float | None) -> None:
        import rasterio
        from rasterio.errors import RasterioIOError

        self.name = path.name
        if not path.exists():
            raise InputError(f"{path}: DEM file not found")
        try:
            self.ds = rasterio.open(path)
        except RasterioIOError as exc:
            raise InputError(f"{path}: not a raster GDAL can read ({str(exc).splitlines()[0]})") from None
        try:
            self._setup(resolution_m)
        except BaseException:
            self.ds.close()
            raise

    def _setup(self, resolution_m: float | None) -> None:
        from pyproj import CRS as PCRS
        from rasterio.vrt import WarpedVRT
        from rasterio.warp import Resampling, aligned_target, calculate_default_transform

        ds = self.ds
        self.notes: list[str] = []
        self.vrt: Any = None
        self.dem_crs: CRS | None = PCRS.from_user_input(ds.crs.to_wkt()) if ds.crs else None
        if self.dem_crs is None:
            msg = f"{self.name}: the DEM has no CRS; its coordinates are taken as metres"
            warnings.warn(msg, UserWarning, stacklevel=3)
            self.notes.append(msg)
        self.z_scale, more = _vertical_scale(ds, self.dem_crs, self.name)
        self.notes += more
        self.work_crs: CRS | None = self.dem_crs
        t = ds.transform
        north_up = t.b == 0 and t.d == 0 and t.e < 0 and t.a > 0
        if self.dem_crs is not None and not _is_metric(self.dem_crs):
            from pyproj import Transformer

            lon, lat = Transformer.from_crs(self.dem_crs, "EPSG:4326", always_xy=True).transform(
                0.5 * (ds.bounds.left + ds.bounds.right), 0.5 * (ds.bounds.bottom + ds.bounds.top)
            )
            self.work_crs = _utm_for(self.dem_crs, lon, lat)
        if self.work_crs is not self.dem_crs or not north_up:
            dst_crs = self.work_crs.to_wkt() if self.work_crs is not None else None
            if dst_crs is None:
                raise InputError(f"{self.name}: a rotated raster needs a CRS to be resampled north-up")
            tr, w, h = calculate_default_transform(ds.crs, dst_crs, ds.width, ds.height, *ds.bounds)
            # no coarser than the source's smallest pixel side, so that GDAL's bilinear is a
            # pointwise interpolation (when it downsamples it widens its kernel into a filter)
            res = resolution_m or float(f"{0.999 * self._pixel_size_m(dst_crs):.3g}")
            tr, w, h = aligned_target(tr, w, h, res)
            self.vrt = WarpedVRT(
                ds,
                crs=dst_crs,
                transform=tr,
                width=w,
                height=h,
                resampling=Resampling.bilinear,
                nodata=np.nan,
                dtype="float64",
                tolerance=1e-6,  # [pixel]; GDAL approximates the transformation to 0.125 px by default
            )
            self.notes.append(
                f"reprojected from {_crs_string(self.dem_crs)} to {_crs_string(self.work_crs)} "
                f"at {res:g} m (bilinear, GDAL)"
            )
        self.src = self.vrt if self.vrt is not None else ds
        b = self.src.bounds
        self.origin = (0.5 * (b.left + b.right), 0.5 * (b.bottom + b.top))

    def _pixel_size_m(self, dst_crs: str) -> float:
        """Smallest side of the source's centre pixel in the working CRS [m]."""
        from pyproj import Transformer

        ds = self.ds
        r, c = ds.height // 2, ds.width // 2
        corners = [ds.transform @ (c + dc, r + dr) for dc, dr in ((0, 0), (1, 0), (0, 1))]
        tr = Transformer.from_crs(ds.crs.to_wkt(), dst_crs, always_xy=True)
        (x0, x1, x2), (y0, y1, y2) = tr.transform(*zip(*corners, strict=True))
        return min(math.hypot(x1 - x0, y1 - y0), math.hypot(x2 - x0, y2 - y0))

    def close(self) -> None:
        if self.vrt is not None:
            self.vrt.close()
        self.ds.close()

    # -- coordinates -------------------------------------------------------- #
    def _transform(self, points: np.ndarray, src: Any, dst: Any, inverse: bool = False) -> np.ndarray:
        """Transform ``points`` from ``src`` to ``dst`` (or back with ``inverse``)."""
        from pyproj import Transformer
        from pyproj.exceptions import CRSError

        if src is dst:
            return points
        try:
            tr = Transformer.from_crs(src, dst, always_xy=True)
        except CRSError:
            raise InputError(f"waypoints.crs: unknown CRS {dst if inverse else src!r}") from None
        if inverse:
            return _inverse_transform(tr, points)
        return np.column_stack(tr.transform(points[:, 0], points[:, 1]))

    def _check_crs(self, crs: str) -> None:
        if self.dem_crs is None and crs not in ("local", "dem"):
            raise InputError(f"waypoints.crs: {crs} needs a georeferenced DEM; {self.name} has none")

    def dem_points(self, points: np.ndarray, crs: str) -> np.ndarray:
        """Waypoints (K, 2) in the DEM file's own CRS (for the inside check)."""
        self._check_crs(crs)
        if crs == "dem":
            return points
        if crs == "local":
            work = points + np.asarray(self.origin)
            return work if self.dem_crs is None else self._transform(work, self.work_crs, self.dem_crs)
        return self._transform(points, crs, self.dem_crs)

    def work_points(self, points: np.ndarray, crs: str) -> np.ndarray:
        """Waypoints (K, 2) in the working metric CRS [m]."""
        self._check_crs(crs)
        if crs == "local":
            return points + np.asarray(self.origin)
        if self.dem_crs is None:
            return points
        # the same transformer (work -> other, run backwards) as Terrain.to_local: exact round trips
        return self._transform(points, self.work_crs, self.dem_crs if crs == "dem" else crs, inverse=True)

    def check_inside(self, dem_pts: np.ndarray, given: np.ndarray, crs: str) -> None:
        """Refuse waypoints outside the DEM's node extent, naming the first one."""
        ds = self.ds
        t = ds.transform
        if t.b == 0 and t.d == 0:
            xs = sorted((t.c + 0.5 * t.a, t.c + (ds.width - 0.5) * t.a))
            ys = sorted((t.f + 0.5 * t.e, t.f + (ds.height - 0.5) * t.e))
        else:  # rotated: test in pixel space
            from rasterio.transform import rowcol

            r, c = rowcol(t, dem_pts[:, 0], dem_pts[:, 1], op=lambda v: v)
            inside = (np.asarray(c) >= 0.5) & (np.asarray(c) <= ds.width - 0.5)
            inside &= (np.asarray(r) >= 0.5) & (np.asarray(r) <= ds.height - 0.5)
            bad = np.nonzero(~inside)[0]
            if bad.size:
                k = int(bad[0])
                raise InputError(
                    f"{self.name}: waypoints.points[{k}]: waypoint {k} ({given[k, 0]:.8g}, {given[k, 1]:.8g} "
                    f"in {crs}) lies outside the DEM"
                )
            return
        for k, (px, py) in enumerate(dem_pts):
            if not (np.isfinite(px) and np.isfinite(py) and xs[0] <= px <= xs[1] and ys[0] <= py <= ys[1]):
                raise InputError(
                    f"{self.name}: waypoints.points[{k}]: waypoint {k} ({given[k, 0]:.8g}, {given[k, 1]:.8g} "
                    f"in {crs}) lies outside the DEM (x {xs[0]:.8g}..{xs[1]:.8g}, y {ys[0]:.8g}..{ys[1]:.8g} "
                    "in the DEM's CRS)"
                )

    # -- reading ------------------------------------------------------------ #
    def read_box(self, xmin: float, ymin: float, xmax: float, ymax: float) -> Grid:
        """Grid of the pixel centres inside the working-CRS box (clipped to the raster), local frame."""
        from rasterio.windows import Window

        src = self.src
        t = src.transform
        c0 = max(0, math.floor((xmin - t.c) / t.a - 0.5))
        c1 = min(src.width - 1, math.ceil((xmax - t.c) / t.a - 0.5))
        r0 = max(0, math.floor((ymax - t.f) / t.e - 0.5))
        r1 = min(src.height - 1, math.ceil((ymin - t.f) / t.e - 0.5))
        c0, c1 = _at_least_four(c0, c1, src.width)
        r0, r1 = _at_least_four(r0, r1, src.height)
        win = Window(c0, r0, c1 - c0 + 1, r1 - r0 + 1)
        a = src.read(1, window=win, masked=True)
        z = np.ma.filled(a.astype(np.float64), np.nan)
        z[~np.isfinite(z) | (np.abs(z) > NODATA_ABS_LIMIT)] = np.nan
        z *= self.z_scale
        x = t.c + (np.arange(c0, c1 + 1) + 0.5) * t.a - self.origin[0]
        y = t.f + (np.arange(r0, r1 + 1) + 0.5) * t.e - self.origin[1]
        return Grid(x=x, y=y[::-1].copy(), z=np.ascontiguousarray(z[::-1]))


def _at_least_four(lo: int, hi: int, n: int) -> tuple[int, int]:
    """Widen the index range [lo, hi] to at least four nodes inside [0, n)."""
    if n < 4:
        raise InputError(f"the DEM has only {n} nodes along one axis; a cubic surface needs 4")
    while hi - lo < 3:
        lo, hi = max(0, lo - 1), min(n - 1, hi + 1)
    return lo, hi


def _crop_grid(grid: Grid, xmin: float, ymin: float, xmax: float, ymax: float) -> Grid:
    """Nodes of ``grid`` inside the box (at least 4 x 4)."""
    i0 = int(np.searchsorted(grid.x, xmin, side="left"))
    i1 = int(np.searchsorted(grid.x, xmax, side="right")) - 1
    j0 = int(np.searchsorted(grid.y, ymin, side="left"))
    j1 = int(np.searchsorted(grid.y, ymax, side="right")) - 1
    i0, i1 = _at_least_four(max(i0, 0), min(i1, grid.x.size - 1), grid.x.size)
    j0, j1 = _at_least_four(max(j0, 0), min(j1, grid.y.size - 1), grid.y.size)
    return Grid(grid.x[i0 : i1 + 1], grid.y[j0 : j1 + 1], grid.z[j0 : j1 + 1, i0 : i1 + 1])


# --------------------------------------------------------------------------- #
# the entry point
# --------------------------------------------------------------------------- #
def footprint_radius(mission: Mission) -> float:
    """Vehicle radius for the clearance surface [m]: ``footprint.radius_m`` or the airframe's."""
    fp = mission.terrain.footprint
    if not fp.enabled:
        return 0.0
    return (
        float(fp.radius_m) if fp.radius_m is not None else float(mission.vehicle_params().airframe.radius_m)
    )


def load_terrain(mission: Mission) -> Terrain:
    """Load the mission's terrain: the one entry point for planner, mission and report.

    Steps: read the DEM (any GDAL raster; reprojected to UTM when not in
    metres) or build the synthetic terrain; convert the waypoints to the
    local frame (origin at the DEM centre) and refuse any outside the DEM;
    crop to the waypoints' box plus ``terrain.crop_margin_m``; fill small
    nodata holes and refuse a corridor across a large one; resample to
    ``terrain.resolution_m`` if given; build the footprint clearance nodes
    (disk maximum over radius + margin, before the fit); fit both B-splines.

    Parameters
    ----------
    mission : Mission
        The validated mission.

    Returns
    -------
    Terrain
        With ``waypoints_local`` (K, 2) set.

    Raises
    ------
    InputError
        Missing or unreadable DEM, unknown CRS, unsupported vertical unit, a
        waypoint outside the DEM (named), a waypoint segment across a large
        nodata area (named).
    """
    cfg = mission.terrain
    radius = footprint_radius(mission)
    margin = cfg.footprint.margin_m if cfg.footprint.enabled else 0.0
    pts = np.asarray(mission.waypoints.points, dtype=float)
    crs = mission.waypoints.crs
    if cfg.synthetic is not None:
        return _load_synthetic(cfg, cfg.synthetic, pts, crs, radius, margin)
    tic = time.perf_counter()
    path = mission.dem_path()
    assert path is not None
    reader = _DemReader(path, cfg.resolution_m)
    try:
        reader.check_inside(reader.dem_points(pts, crs), pts, crs)
        local = reader.work_points(pts, crs) - np.asarray(reader.origin)
        pad = cfg.crop_margin_m + radius + margin
        dx = abs(reader.src.transform.a)
        dy = abs(reader.src.transform.e)
        lo = local.min(axis=0) - pad - CROP_PAD_CELLS * np.array([dx, dy])
        hi = local.max(axis=0) + pad + CROP_PAD_CELLS * np.array([dx, dy])
        o = np.asarray(reader.origin)
        raw = reader.read_box(*(lo + o), *(hi + o))
        work_crs = _crs_string(reader.work_crs) if reader.work_crs is not None else None
        dem_crs = _crs_string(reader.dem_crs) if reader.dem_crs is not None else None
        origin_lonlat = None
        if reader.work_crs is not None:
            from pyproj import Transformer

            lon, lat = Transformer.from_crs(reader.work_crs, "EPSG:4326", always_xy=True).transform(
                *reader.origin
            )
            origin_lonlat = (float(lon), float(lat))
        notes = list(reader.notes)
        warped_at_resolution = reader.vrt is not None and cfg.resolution_m is not None
    finally:
        reader.close()
    t_read = time.perf_counter() - tic
    terrain = _prepare(
        raw,
        local,
        cfg,
        radius,
        margin,
        name=path.name,
        crs=work_crs,
        resample=not warped_at_resolution,
    )
    terrain.crs = work_crs
    terrain.dem_crs = dem_crs
    terrain.origin = (float(reader.origin[0]), float(reader.origin[1]))
    terrain.origin_lonlat = origin_lonlat
    terrain.source = str(path)
    terrain.notes = notes + terrain.notes
    terrain.timings = {"read_s": t_read, **terrain.timings, "total_s": time.perf_counter() - tic}
    return terrain


def _load_synthetic(
    cfg: TerrainConfig, spec: SyntheticTerrain, pts: np.ndarray, crs: str, radius: float, margin: float
) -> Terrain:
    if crs not in ("local", "dem"):
        raise InputError(f"waypoints.crs: {crs} needs a DEM; a synthetic terrain has only the local frame")
    tic = time.perf_counter()
    full = synthetic_grid(spec)
    x0, y0, x1, y1 = full.bounds
    for k, (px, py) in enumerate(pts):
        if not (x0 <= px <= x1 and y0 <= py <= y1):
            raise InputError(
                f"waypoints.points[{k}]: waypoint {k} ({px:g}, {py:g}) lies outside the synthetic terrain "
                f"(x {x0:g}..{x1:g}, y {y0:g}..{y1:g} m)"
            )
    pad = cfg.crop_margin_m + radius + margin + CROP_PAD_CELLS * spec.resolution_m
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    raw = _crop_grid(full, lo[0], lo[1], hi[0], hi[1])
    t_read = time.perf_counter() - tic
    terrain = _prepare(raw, pts, cfg, radius, margin, name=f"synthetic:{spec.kind}", crs=None, resample=True)
    terrain.source = f"synthetic:{spec.kind}"
    terrain.synthetic = spec
    terrain.timings = {"read_s": t_read, **terrain.timings, "total_s": time.perf_counter() - tic}
    return terrain


def _prepare(
    raw: Grid,
    local: np.ndarray,
    cfg: TerrainConfig,
    radius: float,
    margin: float,
    name: str,
    crs: str | None,
    resample: bool,
) -> Terrain:
    """Fill, resample, dilate and fit a cropped grid (shared by DEM and synthetic terrains)."""
    tic = time.perf_counter()
    halfwidth = cfg.corridor_halfwidth_m + radius + margin
    raw, notes = fill_nodata(raw, local, cfg.max_fill_cells, halfwidth, name=name)
    dx, dy = raw.resolution
    reach = radius + margin
    grid, base, fine = raw, None, None
    if resample and cfg.resolution_m is not None and not math.isclose(cfg.resolution_m, max(dx, dy)):
        grid = resample_grid(raw, cfg.resolution_m, "terrain", crs)
        if radius > 0 and cfg.resolution_m > max(dx, dy):  # keep the DEM's own peaks when coarsening
            fine = Grid(raw.x, raw.y, disk_max_filter(raw.z, dx, dy, reach))
            base = resample_grid(fine, cfg.resolution_m, "max", crs)
        notes.append(f"resampled from {max(dx, dy):g} m to {cfg.resolution_m:g} m (GDAL)")
    t_fit = time.perf_counter()
    surface = Surface(grid, smoothing=cfg.smoothing)
    t_clear = time.perf_counter()
    if radius > 0:
        clear, clear_grid, more = clearance_surface(surface, reach, base, fine)
        notes += more
    else:
        clear, clear_grid = surface, grid
    timings = {
        "fill_resample_s": t_fit - tic,
        "fit_s": t_clear - t_fit,
        "clearance_s": time.perf_counter() - t_clear,
    }
    return Terrain(
        grid=grid,
        surface=surface,
        clearance=clear,
        footprint_radius_m=radius,
        footprint_margin_m=margin,
        raw_grid=raw,
        waypoints_local=np.asarray(local, dtype=float).copy(),
        clearance_grid=clear_grid,
        notes=notes,
        timings=timings,
    )
