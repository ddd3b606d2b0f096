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
builds the footprint clearance surface and fits both surfaces. It takes the
``terrain:`` section and the corridor, not a whole mission
(:func:`terrainflight.planning.mission.flight_terrain` loads a mission's).

Local frame: x east, y north [m], origin given by :attr:`Terrain.origin` in
the metric CRS :attr:`Terrain.crs` (CRS = local + origin); heights are in the
DEM's vertical datum [m]. See ``docs/terrain.md``.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage, sparse
from scipy.sparse.linalg import spsolve

from terrainflight._util.geo import invert_transform, utm_crs_for
from terrainflight.config import FootprintConfig, SyntheticTerrain, TerrainConfig
from terrainflight.errors import InputError
from terrainflight.terrain.model import Terrain
from terrainflight.terrain.surface import (
    RAW_TOLERANCE_M,
    Grid,
    Surface,
    clearance_surface,
    disk_max_filter,
    fit_near_raw,
    raw_departure,
)
from terrainflight.terrain.synthetic import synthetic_grid

if TYPE_CHECKING:  # pragma: no cover
    from pyproj import CRS

#: Extra cells read around the corridor so the spline has support at its edge.
CROP_PAD_CELLS = 2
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


def corridor_cells(grid: Grid, waypoints: np.ndarray, halfwidth_m: float) -> np.ndarray:
    """The cells of ``grid`` that reach within ``halfwidth_m`` [m] of the waypoint polyline.

    Returns
    -------
    numpy.ndarray of bool, shape (ny - 1, nx - 1)
        Whether a part of the cell may lie within the corridor (its centre within
        ``halfwidth_m`` plus half its diagonal); every cell for a single waypoint's corridor
        of no length.
    """
    cx, cy = 0.5 * (grid.x[:-1] + grid.x[1:]), 0.5 * (grid.y[:-1] + grid.y[1:])
    px, py = np.meshgrid(cx, cy)
    reach = halfwidth_m + 0.5 * math.hypot(*grid.resolution)
    pts = np.asarray(waypoints, float)
    near = np.zeros(px.shape, bool)
    for k in range(pts.shape[0] - 1):
        near |= _segment_distance(px, py, pts[k], pts[k + 1]) <= reach
    return near if pts.shape[0] > 1 else np.ones(px.shape, bool)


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


def _crs_string(crs: CRS) -> str:
    auth = crs.to_authority(min_confidence=70)
    return f"{auth[0]}:{auth[1]}" if auth else crs.to_wkt()


def _is_metric(crs: CRS) -> bool:
    return crs.is_projected and all(
        (a.unit_name or "").lower() in ("metre", "meter") for a in crs.axis_info[:2]
    )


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
            self.work_crs = utm_crs_for(lon, lat, datum_of=self.dem_crs)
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
            return np.column_stack(invert_transform(tr, points[:, 0], points[:, 1]))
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
def footprint_radius(footprint: FootprintConfig, vehicle_radius_m: float) -> float:
    """Radius for the clearance surface [m]: ``footprint.radius_m``, else the vehicle's; 0 when disabled."""
    if not footprint.enabled:
        return 0.0
    return float(footprint.radius_m) if footprint.radius_m is not None else float(vehicle_radius_m)


def load_terrain(
    cfg: TerrainConfig,
    waypoints: ArrayLike,
    crs: str = "local",
    *,
    vehicle_radius_m: float = 0.0,
    area: tuple[ArrayLike, str] | None = None,
) -> Terrain:
    """Load a terrain around a corridor: the one entry point for planner, mission and report.

    Steps: read the DEM (any GDAL raster; reprojected to UTM when not in
    metres) or build the synthetic terrain; convert the waypoints to the
    local frame (origin at the DEM centre) and refuse any outside the DEM;
    crop to the waypoints' box plus ``cfg.crop_margin_m``; fill small
    nodata holes and refuse a corridor across a large one; resample to
    ``cfg.resolution_m`` if given; build the footprint clearance nodes
    (disk maximum over radius + margin, before the fit); fit both B-splines.

    Parameters
    ----------
    cfg : TerrainConfig
        Where the terrain comes from (``dem``, taken relative to the working
        directory, or ``synthetic``) and how it is prepared (crop margin,
        resolution, nodata filling, smoothing, corridor, footprint).
    waypoints : array_like, shape (K, 2)
        The corridor's waypoints in ``crs``.
    crs : str
        CRS of ``waypoints``: 'local', 'dem' or an EPSG code.
    vehicle_radius_m : float
        The airframe's radius, the footprint radius when ``cfg.footprint.radius_m`` is
        not given [m].
    area : (array_like of shape (M, 2), str), optional
        Vertices of a survey polygon's outer ring and their CRS; each must lie
        inside the terrain.

    Returns
    -------
    Terrain
        With ``waypoints_local`` (K, 2) set.

    Raises
    ------
    InputError
        Missing or unreadable DEM, unknown CRS, unsupported vertical unit, a
        waypoint or survey vertex outside the DEM (named), a waypoint segment
        across a large nodata area (named).
    """
    radius = footprint_radius(cfg.footprint, vehicle_radius_m)
    margin = cfg.footprint.margin_m if cfg.footprint.enabled else 0.0
    pts = np.asarray(waypoints, dtype=float)
    if cfg.synthetic is not None:
        if area is not None:
            spec = cfg.synthetic
            _check_area_inside(area, lambda v, c: _synthetic_inside(spec, v, c))
        return _load_synthetic(cfg, cfg.synthetic, pts, crs, radius, margin)
    tic = time.perf_counter()
    assert cfg.dem is not None
    path = Path(cfg.dem).expanduser()
    reader = _DemReader(path, cfg.resolution_m)
    try:
        if area is not None:
            _check_area_inside(area, lambda v, c: _dem_inside(reader, v, c), reader.name)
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
        notes = list(reader.notes)
        warped_at_resolution = reader.vrt is not None and cfg.resolution_m is not None
    finally:
        reader.close()
    return prepare_terrain(
        raw,
        local,
        cfg,
        radius,
        margin,
        name=path.name,
        crs=work_crs,
        resample=not warped_at_resolution,
        source=str(path),
        dem_crs=dem_crs,
        origin=(float(reader.origin[0]), float(reader.origin[1])),
        notes_before=notes,
        started=tic,
    )


def _dem_inside(reader: _DemReader, vertex: np.ndarray, crs: str) -> bool:
    try:
        reader.check_inside(reader.dem_points(vertex[None, :], crs), vertex[None, :], crs)
    except InputError:
        return False
    return True


def _synthetic_inside(spec: SyntheticTerrain, vertex: np.ndarray, crs: str) -> bool:
    x0, y0, x1, y1 = synthetic_grid(spec).bounds
    return crs in ("local", "dem") and x0 <= vertex[0] <= x1 and y0 <= vertex[1] <= y1


def _check_area_inside(
    area: tuple[ArrayLike, str], inside: Callable[[np.ndarray, str], bool], name: str = ""
) -> None:
    """Refuse a survey polygon with a vertex (of its outer ring) outside the terrain, naming the vertex."""
    vertices, crs = area
    for k, v in enumerate(np.asarray(vertices, dtype=float)):
        if not inside(v, crs):
            where = f"{name}: " if name else ""
            raise InputError(
                f"{where}survey.polygon: vertex {k} ({v[0]:.8g}, {v[1]:.8g} in {crs}) lies outside the "
                f"{'DEM' if name else 'synthetic terrain'}"
            )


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
    name = f"synthetic:{spec.kind}"
    return prepare_terrain(
        raw,
        pts,
        cfg,
        radius,
        margin,
        name=name,
        crs=None,
        resample=True,
        source=name,
        synthetic=spec,
        started=tic,
    )


def prepare_terrain(
    raw: Grid,
    local: np.ndarray,
    cfg: TerrainConfig,
    radius: float,
    margin: float,
    *,
    name: str,
    crs: str | None,
    resample: bool,
    source: str,
    dem_crs: str | None = None,
    origin: tuple[float, float] = (0.0, 0.0),
    synthetic: SyntheticTerrain | None = None,
    notes_before: Sequence[str] = (),
    notes_after: Sequence[str] = (),
    started: float | None = None,
) -> Terrain:
    """Fill, resample, dilate and fit a cropped grid into a :class:`Terrain` (DEM, synthetic, degraded copy).

    Parameters
    ----------
    raw : Grid
        The cropped grid in the local frame, NaN for nodata [m].
    local : numpy.ndarray, shape (K, 2)
        The corridor's waypoints in the local frame [m].
    cfg : TerrainConfig
        Nodata filling, corridor, resolution and smoothing settings.
    radius, margin : float
        Footprint radius and horizontal margin of the clearance surface [m].
    name : str
        What the grid is, for messages.
    crs : str or None
        Metric CRS of the local frame (handed to GDAL when resampling).
    resample : bool
        Resample to ``cfg.resolution_m`` (False when the reader already warped to it).
    source, dem_crs, origin, synthetic
        The terrain's provenance and georeference (see :class:`Terrain`).
    notes_before, notes_after : sequence of str
        Notes of the caller, put before and after those of the preparation.
    started : float, optional
        ``time.perf_counter()`` when reading began: adds ``read_s`` (until now) and
        ``total_s`` to the timings [s].
    """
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
    cells = corridor_cells(raw, local, halfwidth)
    if grid is raw and synthetic is None and cfg.smoothing == 0:
        # a DEM fitted as it is: refined where the spline would swing away from the raw DEM
        surface, factor, departure = fit_near_raw(raw, cells)
        if factor > 1:
            notes.append(
                f"fitted to the raw DEM refined {factor}x to {min(surface.grid.resolution):g} m: the surface departs "
                f"from the raw DEM by at most {departure:.2f} m within the corridor"
                + (
                    ""
                    if departure <= RAW_TOLERANCE_M
                    else f" (above the {RAW_TOLERANCE_M:g} m tolerance: refinement limit)"
                )
            )
    else:  # resampled, smoothed or synthetic: the surface asked for, its departure measured
        surface = Surface(grid, smoothing=cfg.smoothing)
        departure = raw_departure(surface, raw, cells)
    t_clear = time.perf_counter()
    if radius > 0:
        clear, clear_grid, more = clearance_surface(surface, reach, base, fine)
        notes += more
    else:
        clear, clear_grid = surface, surface.grid
    timings = {
        "fill_resample_s": t_fit - tic,
        "fit_s": t_clear - t_fit,
        "clearance_s": time.perf_counter() - t_clear,
    }
    if started is not None:
        timings = {"read_s": tic - started, **timings, "total_s": time.perf_counter() - started}
    return Terrain(
        grid=grid,
        surface=surface,
        clearance=clear,
        crs=crs,
        origin=origin,
        footprint_radius_m=radius,
        source=source,
        raw_grid=raw,
        waypoints_local=np.asarray(local, dtype=float).copy(),
        dem_crs=dem_crs,
        footprint_margin_m=margin,
        clearance_grid=clear_grid,
        raw_departure_m=departure,
        synthetic=synthetic,
        notes=[*notes_before, *notes, *notes_after],
        timings=timings,
    )
