"""Terrain: elevation grids in a local ENU frame and their B-spline surfaces.

The planner needs the terrain as a smooth surface with exact derivatives. A
:class:`Surface` is a tensor-product cubic B-spline fitted with scipy
(:class:`scipy.interpolate.RectBivariateSpline`) and evaluated both in NumPy
and in CasADi through ``casadi.Function.bspline`` with the same knots and
coefficients, so IPOPT gets exact first and second derivatives.

A :class:`Terrain` bundles the raw surface, the clearance surface the planner
constrains against (the footprint-dilated terrain, or the raw one for a point
vehicle) and the georeference of the local frame.

Local frame: x east, y north [m], origin given by :attr:`Terrain.origin` in
the metric CRS :attr:`Terrain.crs`; heights are in the DEM's vertical datum [m].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.interpolate import RectBivariateSpline

from terrainflight.config import SyntheticTerrain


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

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        """Whether ``(x, y)`` lies inside the grid shrunk by ``margin`` [m]."""
        x0, y0, x1, y1 = self.bounds
        return (x0 + margin <= x <= x1 - margin) and (y0 + margin <= y <= y1 - margin)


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
        self._casadi: ca.Function | None = None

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

    def gradient(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Partial derivatives ``(dh/dx, dh/dy)`` [m/m] at ``(x, y)`` [m]."""
        xb, yb = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        xc, yc = self._clip(xb.ravel(), yb.ravel())
        gx = self._spline.ev(xc, yc, dx=1).reshape(xb.shape)
        gy = self._spline.ev(xc, yc, dy=1).reshape(xb.shape)
        return gx, gy

    # -- symbolic ----------------------------------------------------------- #
    def casadi_function(self, name: str = "terrain") -> ca.Function:
        """CasADi function ``name(x, y) -> h`` with exact derivatives.

        Built once with ``casadi.Function.bspline`` from scipy's knots and
        coefficients; inputs are clamped to the grid so the solver never
        evaluates outside the fitted area.
        """
        if self._casadi is None:
            coeffs = self._coeffs.ravel(order="F")  # CasADi: first dimension fastest
            bs = ca.Function.bspline(
                f"{name}_bspline", [self._tx.tolist(), self._ty.tolist()], coeffs.tolist(), [3, 3], 1, {}
            )
            xs, ys = ca.MX.sym("x"), ca.MX.sym("y")
            x0, y0, x1, y1 = self.grid.bounds
            xy = ca.vertcat(ca.fmin(ca.fmax(xs, x0), x1), ca.fmin(ca.fmax(ys, y0), y1))
            self._casadi = ca.Function(name, [xs, ys], [bs(xy)], ["x", "y"], ["h"])
        return self._casadi


@dataclass
class Terrain:
    """Terrain in the local frame with its georeference.

    Parameters
    ----------
    grid : Grid
        The (filled, cropped) elevation grid [m].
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
        Radius used for the clearance surface [m] (0 for a point vehicle).
    source : str
        Where the terrain came from (file name or ``synthetic:<kind>``).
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

    def height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Raw terrain height [m] at local ``(x, y)`` [m]."""
        return self.surface.height(x, y)

    def clearance_height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Clearance-surface height [m] at local ``(x, y)`` [m]."""
        return self.clearance.height(x, y)


def synthetic_grid(spec: SyntheticTerrain) -> Grid:
    """Elevation grid of a synthetic terrain, centred on the local origin.

    Parameters
    ----------
    spec : SyntheticTerrain
        ``flat``, ``slope`` (rising toward +x at ``slope_deg``), ``hills``
        (``hills`` seeded Gaussian bumps of ``height_m`` and ``hill_sigma_m``) or
        ``wall`` (a box of ``height_m`` x ``width_m`` across the whole y extent,
        centred at x = ``position_m``; the paper's 7 m x 0.9 m wall).

    Returns
    -------
    Grid
    """
    sx, sy = spec.size_m
    res = spec.resolution_m
    x = np.arange(-sx / 2, sx / 2 + 1e-9, res)
    y = np.arange(-sy / 2, sy / 2 + 1e-9, res)
    xx, yy = np.meshgrid(x, y)
    z = np.full(xx.shape, spec.base_m, dtype=float)
    if spec.kind == "slope":
        z += np.tan(np.deg2rad(spec.slope_deg)) * xx
    elif spec.kind == "hills":
        rng = np.random.default_rng(spec.seed)
        for _ in range(spec.hills):
            cx = rng.uniform(-sx / 2, sx / 2)
            cy = rng.uniform(-sy / 2, sy / 2)
            z += spec.height_m * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * spec.hill_sigma_m**2))
    elif spec.kind == "wall":
        inside = np.abs(xx - spec.position_m) <= spec.width_m / 2 + 1e-9
        z[inside] += spec.height_m
    return Grid(x=x, y=y, z=z)
