"""The terrain a mission flies over: surfaces in the local ENU frame plus its georeference."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from terrainflight._util.geo import Georeference
from terrainflight.config import SyntheticTerrain
from terrainflight.errors import InputError
from terrainflight.terrain.surface import Grid, Surface, _disk_stencil


# --------------------------------------------------------------------------- #
# the terrain object
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Terrain:
    """Terrain in the local frame with its georeference (immutable: everything is known when it is built).

    Parameters
    ----------
    grid : Grid
        The (filled, cropped, possibly resampled) planning grid [m].
    surface : Surface
        B-spline of ``grid``, or of its refined copy ``surface.grid`` where the spline of
        ``grid`` would depart too far from the raw DEM
        (:func:`~terrainflight.terrain.surface.fit_near_raw`).
    clearance : Surface
        Surface the planner keeps its height above: the footprint-dilated
        terrain, or ``surface`` itself for a point vehicle.
    crs : str or None
        Metric CRS of the local frame (e.g. ``"EPSG:32611"``); None for a
        synthetic terrain.
    origin : tuple of float
        CRS coordinates ``(x, y)`` of the local origin [m]: CRS = local + origin.
    footprint_radius_m : float
        Vehicle radius used for the clearance surface [m] (0 for a point vehicle).
    source : str
        Where the terrain came from (file name or ``synthetic:<kind>``).
    raw_grid : Grid or None
        The filled, cropped grid at the DEM's own resolution (equal to
        ``grid`` unless resampled) [m].
    waypoints_local : numpy.ndarray or None, shape (K, 2)
        The mission's waypoints in the local frame [m] (the corridor :func:`~terrainflight.terrain.dem.load_terrain` was given).
    dem_crs : str or None
        The DEM file's own CRS (what waypoint CRS ``'dem'`` means).
    footprint_margin_m : float
        Horizontal margin added to the radius in the clearance surface [m].
    clearance_grid : Grid or None
        Nodes of the clearance surface [m].
    raw_departure_m : float or None
        Largest distance between ``surface`` and the raw DEM (``raw_grid`` interpolated
        bilinearly, :meth:`raw_height`) within the corridor [m]; a DEM fitted as it is is
        refined until it is at most :data:`~terrainflight.terrain.surface.RAW_TOLERANCE_M`
        (:func:`~terrainflight.terrain.surface.fit_near_raw`). None when not measured.
    synthetic : SyntheticTerrain or None
        The specification of a synthetic terrain (its exact shape).
    notes : list of str
        What loading did (reprojection, filled holes, unit conversion, ...).
    timings : dict of str to float
        Wall-clock time of the loading steps [s] (``read_s``, ``fill_resample_s``,
        ``fit_s``, ``clearance_s``, ``total_s``).

    Attributes
    ----------
    geo : Georeference
        The georeference of the local frame (``crs`` and ``origin``): every
        coordinate conversion goes through it.
    """

    grid: Grid
    surface: Surface
    clearance: Surface
    crs: str | None = None
    origin: tuple[float, float] = (0.0, 0.0)
    footprint_radius_m: float = 0.0
    source: str = ""
    raw_grid: Grid | None = field(default=None, repr=False)
    waypoints_local: np.ndarray | None = field(default=None, repr=False)
    dem_crs: str | None = None
    footprint_margin_m: float = 0.0
    clearance_grid: Grid | None = field(default=None, repr=False)
    raw_departure_m: float | None = None
    synthetic: SyntheticTerrain | None = None
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    geo: Georeference = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "geo", Georeference(self.crs, self.origin))

    @property
    def origin_lonlat(self) -> tuple[float, float] | None:
        """WGS84 longitude, latitude of the origin [deg]; None without georeference."""
        if self.crs is None:
            return None
        lon, lat = self.geo.to_wgs84(0.0, 0.0)
        return float(lon), float(lat)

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
        return np.column_stack(self.geo.from_crs(key, pts[:, 0], pts[:, 1], where="waypoints."))

    def to_crs(self, xy: np.ndarray | list) -> np.ndarray:
        """Local ``(x, y)`` [m], shape (N, 2), to coordinates of :attr:`crs` [m]."""
        pts = np.atleast_2d(np.asarray(xy, dtype=float))
        return np.column_stack(self.geo.to_crs(pts[:, 0], pts[:, 1]))

    def to_lonlat(self, xy: np.ndarray | list) -> np.ndarray:
        """Local ``(x, y)`` [m], shape (N, 2), to WGS84 ``(lon, lat)`` [deg], shape (N, 2).

        Raises
        ------
        InputError
            For a terrain without georeference (synthetic).
        """
        if self.crs is None:
            raise InputError(f"{self.source}: terrain has no georeference; no longitude/latitude")
        pts = np.atleast_2d(np.asarray(xy, dtype=float))
        return np.column_stack(self.geo.to_wgs84(pts[:, 0], pts[:, 1]))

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
            "raw_departure_m": self.raw_departure_m,
            "notes": list(self.notes),
        }
