"""Terrain: DEM reading (any GDAL raster, any CRS), B-spline surfaces, footprint clearance, synthetic terrains."""

from terrainflight.terrain.dem import (
    CROP_PAD_CELLS,
    NODATA_ABS_LIMIT,
    fill_nodata,
    footprint_radius,
    load_terrain,
    resample_grid,
)
from terrainflight.terrain.model import Terrain
from terrainflight.terrain.surface import (
    CLEARANCE_EPS_M,
    CLEARANCE_OVERSHOOT,
    CLEARANCE_ROUNDS,
    CLEARANCE_TOL_M,
    CLEARANCE_VERTICAL_M,
    Grid,
    Surface,
    clearance_surface,
    disk_max_filter,
)
from terrainflight.terrain.synthetic import synthetic_grid, synthetic_height

__all__ = [
    "CLEARANCE_EPS_M",
    "CLEARANCE_OVERSHOOT",
    "CLEARANCE_ROUNDS",
    "CLEARANCE_TOL_M",
    "CLEARANCE_VERTICAL_M",
    "CROP_PAD_CELLS",
    "NODATA_ABS_LIMIT",
    "Grid",
    "Surface",
    "Terrain",
    "clearance_surface",
    "disk_max_filter",
    "fill_nodata",
    "footprint_radius",
    "load_terrain",
    "resample_grid",
    "synthetic_grid",
    "synthetic_height",
]
