"""Terrain: DEM loading, coordinates, nodata, B-spline surfaces, footprint clearance, synthetic shapes.

Every real DEM beside the repository (``../shared/data/dem``) is loaded through
``load_terrain`` and checked against what rasterio reads; small rasters with
holes, other formats and unit declarations are written into ``tmp_path``.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import rasterio
import rasterio.shutil
from affine import Affine
from pyproj import Transformer
from rasterio.vrt import WarpedVRT
from rasterio.warp import Resampling
from scipy import ndimage

from conftest import DEM_DIR, dem_files
from terrainflight import terrain as T
from terrainflight.config import SyntheticTerrain, TerrainConfig, mission_from_dict
from terrainflight.data import demo_dem_path
from terrainflight.errors import InputError
from terrainflight.planning.mission import flight_terrain

RNG_SEED = 7
DEMS = dem_files()
#: Waypoints as fractions (column, row) of each raster: a short corridor in its middle.
FRACTIONS = ((0.42, 0.46), (0.50, 0.52), (0.58, 0.49))


def _mission(terrain: dict, points, crs: str = "local", **extra):
    return mission_from_dict({"terrain": terrain, "waypoints": {"crs": crs, "points": points}, **extra})


def _waypoints_lonlat(path: Path) -> list[tuple[float, float]]:
    """Pixel centres at FRACTIONS of the raster, as (lon, lat) by an independent pyproj transformer."""
    with rasterio.open(path) as ds:
        xy = [ds.xy(int(fr * ds.height), int(fc * ds.width)) for fc, fr in FRACTIONS]
        tr = Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True)
    return [tuple(map(float, tr.transform(x, y))) for x, y in xy]


@pytest.fixture(scope="module", params=DEMS, ids=[p.name for p in DEMS])
def loaded(request):
    """(path, Terrain) for each real DEM, loaded once per module."""
    path: Path = request.param
    mission = _mission({"dem": str(path), "crop_margin_m": 15.0}, _waypoints_lonlat(path), crs="EPSG:4326")
    return path, flight_terrain(mission)


def _warped(ds) -> bool:
    return not (ds.crs.is_projected and ds.crs.linear_units in ("metre", "meter"))


def _nodes_in_source(terrain: T.Terrain, ds):
    """Fractional (rows, cols) of the raw grid's nodes in the source raster, shape (ny, nx)."""
    g = terrain.raw_grid
    xx, yy = np.meshgrid(g.x + terrain.origin[0], g.y + terrain.origin[1])
    if _warped(ds):
        xx, yy = Transformer.from_crs(terrain.crs, ds.crs, always_xy=True).transform(xx, yy)
    inv = ~ds.transform
    cols, rows = inv @ (xx, yy)
    return rows - 0.5, cols - 0.5


# --------------------------------------------------------------------------- #
# real DEMs
# --------------------------------------------------------------------------- #
def test_real_dems_are_present():
    if not DEM_DIR.is_dir():
        pytest.skip("real DEMs absent")
    assert len(DEMS) >= 6


def test_loaded_grid_equals_rasterio_at_the_nodes(loaded):
    path, terrain = loaded
    with rasterio.open(path) as ds:
        rows, cols = _nodes_in_source(terrain, ds)
        if not _warped(ds):
            # nodes are pixel centres: integer positions, values read unchanged
            assert np.allclose(rows, np.round(rows), atol=1e-6) and np.allclose(
                cols, np.round(cols), atol=1e-6
            )
            r, c = np.round(rows).astype(int), np.round(cols).astype(int)
            data = ds.read(1, masked=True)
            valid = ~np.ma.getmaskarray(data)[r, c]
            assert valid.mean() > 0.99
            np.testing.assert_array_equal(terrain.raw_grid.z[valid], data.data[r, c][valid].astype(float))
        else:
            # reprojected: what GDAL's warper gives on exactly these nodes ...
            g = terrain.raw_grid
            dx, dy = g.resolution
            tr = Affine(
                dx, 0, g.x[0] + terrain.origin[0] - dx / 2, 0, -dy, g.y[-1] + terrain.origin[1] + dy / 2
            )
            with WarpedVRT(
                ds,
                crs=terrain.crs,
                transform=tr,
                width=g.x.size,
                height=g.y.size,
                resampling=Resampling.bilinear,
                nodata=np.nan,
                dtype="float64",
                tolerance=1e-6,
            ) as vrt:
                expect = vrt.read(1)[::-1]
            np.testing.assert_allclose(terrain.raw_grid.z, expect, atol=1e-4)
            # ... and a bilinear interpolation of the source cells at the nodes' lon/lat
            src = ds.read(1).astype(float)
            direct = ndimage.map_coordinates(src, [rows, cols], order=1, mode="nearest")
            assert np.max(np.abs(direct - terrain.raw_grid.z)) < 0.01


def test_spline_reproduces_the_grid_at_the_nodes(loaded):
    _, terrain = loaded
    g = terrain.grid
    xx, yy = np.meshgrid(g.x, g.y)
    assert np.max(np.abs(terrain.height(xx, yy) - g.z)) < 0.01
    assert np.max(np.abs(terrain.surface.height_grid(g.x, g.y) - g.z)) < 0.01


def _random_points(terrain: T.Terrain, n: int, seed: int = RNG_SEED, inset: float = 2.0) -> np.ndarray:
    x0, y0, x1, y1 = terrain.grid.bounds
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(x0 + inset, x1 - inset, n), rng.uniform(y0 + inset, y1 - inset, n)])


@pytest.mark.parametrize("which", ["surface", "clearance"])
def test_gradient_equals_finite_differences_numpy_and_casadi(loaded, which):
    _, terrain = loaded
    surf: T.Surface = getattr(terrain, which)
    f = surf.casadi_function(which)
    xs, ys = ca.MX.sym("x"), ca.MX.sym("y")
    xy = ca.vertcat(xs, ys)
    h = f(xs, ys)
    jac = ca.Function("jac_h", [xs, ys], [ca.jacobian(h, xy)])
    hess = ca.Function("hess_h", [xs, ys], [ca.hessian(h, xy)[0]])
    step = 1e-4 * min(terrain.grid.resolution)
    for px, py in _random_points(terrain, 25):
        gx, gy = (float(v) for v in surf.gradient(px, py))
        fdx = (surf.height(px + step, py) - surf.height(px - step, py)) / (2 * step)
        fdy = (surf.height(px, py + step) - surf.height(px, py - step)) / (2 * step)
        scale = 1.0 + abs(gx) + abs(gy)
        assert abs(gx - fdx) < 1e-5 * scale and abs(gy - fdy) < 1e-5 * scale
        # CasADi: same value, exact jacobian = numpy gradient, hessian = differences of the gradient
        assert abs(float(np.asarray(f(px, py)).ravel()[0]) - float(surf.height(px, py))) < 1e-8
        j = np.asarray(jac(px, py)).ravel()
        np.testing.assert_allclose(j, [gx, gy], atol=1e-8 * scale)
        hs = np.asarray(hess(px, py))
        gxp, gyp = surf.gradient(px + step, py)
        gxm, gym = surf.gradient(px - step, py)
        fd_row = np.array([gxp - gxm, gyp - gym]).ravel() / (2 * step)
        assert np.allclose(hs[:, 0], fd_row, atol=1e-4 * (1 + np.abs(hs).max()))


def test_epsg4326_point_maps_to_the_right_cell(loaded):
    path, terrain = loaded
    with rasterio.open(path) as ds:
        row, col = int(0.5 * ds.height), int(0.5 * ds.width) + 3
        value = float(ds.read(1)[row, col])
        lon, lat = Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True).transform(*ds.xy(row, col))
        p = terrain.to_local([[lon, lat]], "EPSG:4326")[0]
        g = terrain.raw_grid
        if not _warped(ds):
            i, j = int(np.argmin(np.abs(g.x - p[0]))), int(np.argmin(np.abs(g.y - p[1])))
            assert abs(g.x[i] - p[0]) < 1e-3 and abs(g.y[j] - p[1]) < 1e-3
            assert g.z[j, i] == value
        else:  # reprojected: the value there lies within the cell's neighbourhood range
            block = ds.read(1)[row - 1 : row + 2, col - 1 : col + 2].astype(float)
            h = float(terrain.raw_height(p[0], p[1]))
            assert block.min() - 1e-6 <= h <= block.max() + 1e-6


def test_known_lonlat_lands_on_its_sagehen_cell():
    """lon -120.2915900, lat 39.4464575 (WGS 84) is the centre of cell (row 201, col 247), 2121.7166 m."""
    path = DEM_DIR / "sagehen_creek_ca_10m.tif"
    if not path.exists():
        pytest.skip("Sagehen DEM absent")
    pts = [[-120.29158999, 39.44645753], [-120.2902146, 39.4468568]]
    terrain = flight_terrain(_mission({"dem": str(path), "crop_margin_m": 10.0}, pts, crs="EPSG:4326"))
    p = terrain.waypoints_local[0]
    g = terrain.raw_grid
    i, j = int(np.argmin(np.abs(g.x - p[0]))), int(np.argmin(np.abs(g.y - p[1])))
    assert abs(g.x[i] - p[0]) < 0.01 and abs(g.y[j] - p[1]) < 0.01  # within 1 cm of the cell centre
    assert g.z[j, i] == pytest.approx(2121.7166, abs=1e-4)
    assert terrain.crs == "EPSG:26911"
    np.testing.assert_allclose(terrain.to_crs([p])[0], [216745.0, 4371495.0], atol=0.01)


def test_coordinates_round_trip_and_metadata(loaded):
    path, terrain = loaded
    assert terrain.crs is not None and terrain.crs.startswith("EPSG:")
    lon0, lat0 = terrain.origin_lonlat
    np.testing.assert_allclose(terrain.to_local([[lon0, lat0]], "EPSG:4326"), [[0.0, 0.0]], atol=1e-6)
    pts = _random_points(terrain, 50)
    np.testing.assert_allclose(terrain.to_local(terrain.to_lonlat(pts), "EPSG:4326"), pts, atol=1e-6)
    np.testing.assert_allclose(terrain.to_crs(pts), pts + np.asarray(terrain.origin), rtol=0, atol=1e-9)
    np.testing.assert_allclose(terrain.to_local(terrain.to_crs(pts), terrain.crs), pts, atol=1e-6)
    # the waypoints were converted the same way
    lonlat = _waypoints_lonlat(path)
    np.testing.assert_allclose(terrain.waypoints_local, terrain.to_local(lonlat, "EPSG:4326"), atol=1e-6)
    # 'dem' = the file's own CRS; 'local' = metres from the DEM centre
    with rasterio.open(path) as ds:
        dem_xy = np.column_stack(
            Transformer.from_crs("EPSG:4326", ds.crs, always_xy=True).transform(*zip(*lonlat, strict=True))
        )
        b = ds.bounds
    # (a 2-D datum shift such as CH1903 -> WGS 84 is invertible only to about a millimetre)
    np.testing.assert_allclose(terrain.to_local(dem_xy, "dem"), terrain.waypoints_local, atol=5e-3)
    centre = terrain.to_crs([[0.0, 0.0]])[0]
    if terrain.crs == terrain.dem_crs:
        np.testing.assert_allclose(centre, [(b.left + b.right) / 2, (b.bottom + b.top) / 2], atol=1e-6)


def test_clearance_never_below_terrain_within_the_radius(loaded):
    _, terrain = loaded
    r = terrain.footprint_radius_m
    assert r == pytest.approx(0.45)  # the friends-hexacopter's radius
    pts = _random_points(terrain, 3000)
    clear = terrain.clearance_height(pts[:, 0], pts[:, 1])
    top = terrain.max_height_within(pts[:, 0], pts[:, 1], radius_m=r)
    assert np.all(clear >= top), f"worst {np.min(clear - top):.4f} m"
    assert np.all(terrain.clearance_grid.z >= terrain.surface.grid.z)  # on the grid the spline interpolates


@pytest.mark.parametrize("radius", [0.45, 3.0, 25.0])
def test_slope_bounds_hold_anywhere_within_the_radius(loaded, radius):
    """The dense check's pruning rests on these bounds: no slope inside the disk exceeds them.

    Spline: the analytic gradient (Surface.derivatives) at random points of each disk. Bilinear
    raw DEM: central differences of 1 mm, which are exact inside a cell. Radii below, near
    and above the grid spacing (the 25 m disk spans cells of every DEM).
    """
    _, terrain = loaded
    rng = np.random.default_rng(RNG_SEED)
    c = _random_points(terrain, 1500)
    raw = terrain.raw_grid
    bound_s = terrain.surface.slope_bound(c[:, 0], c[:, 1], radius)
    bound_r = raw.slope_bound(c[:, 0], c[:, 1], radius)
    worst_s = worst_r = 0.0
    met = np.zeros(len(c))  # steepest spline slope met in each disk
    h = 1e-3
    for _ in range(20):
        a = rng.uniform(0.0, 2.0 * math.pi, len(c))
        d = radius * np.sqrt(rng.uniform(0.0, 1.0, len(c)))
        qx, qy = c[:, 0] + d * np.cos(a), c[:, 1] + d * np.sin(a)
        der = terrain.surface.derivatives(qx, qy)
        slope = np.hypot(der[:, 1], der[:, 2])
        met = np.maximum(met, slope)
        worst_s = max(worst_s, float(np.max(slope - bound_s)))
        gx = (raw.bilinear(qx + h, qy) - raw.bilinear(qx - h, qy)) / (2 * h)
        gy = (raw.bilinear(qx, qy + h) - raw.bilinear(qx, qy - h)) / (2 * h)
        worst_r = max(worst_r, float(np.max(np.hypot(gx, gy) - bound_r)))
    assert worst_s <= 1e-9, worst_s
    assert worst_r <= 1e-6, worst_r  # the central difference's rounding
    # and not vacuous: typically within a few times the steepest slope the samples met (up to
    # 4.8x on the 1 m lidar, whose coefficients oscillate; 20 samples do not find the steepest
    # point of a 25 m disk, so there the ratio is not checked)
    if radius <= 3.0:
        ratio = float(np.median(bound_s / np.maximum(met, 0.01)))
        assert ratio < 6.0, ratio


def test_waypoint_outside_the_dem_is_refused_by_number(loaded):
    path, _ = loaded
    with rasterio.open(path) as ds:
        b = ds.bounds
        outside = (b.right + 3 * abs(ds.transform.a), (b.bottom + b.top) / 2)  # three cells east
        inside = ds.xy(ds.height // 2, ds.width // 2)
        inside2 = ds.xy(ds.height // 2 + 5, ds.width // 2 + 5)
    pts = [inside, inside2, outside]
    with pytest.raises(InputError, match=r"waypoint 2 .*outside the DEM"):
        flight_terrain(_mission({"dem": str(path)}, pts, crs="dem"))


# --------------------------------------------------------------------------- #
# small rasters written here
# --------------------------------------------------------------------------- #
PLANE = (300.0, 0.05, -0.02)  # z = a + b x + c y over the raster's own coordinates


def _write(
    path: Path,
    z: np.ndarray,
    *,
    res: float = 2.0,
    x0: float = 500000.0,
    y1: float = 4100000.0,
    crs: str = "EPSG:32611",
    nodata: float | None = -9999.0,
    driver: str = "GTiff",
    units: str | None = None,
) -> Path:
    profile = {
        "driver": driver,
        "width": z.shape[1],
        "height": z.shape[0],
        "count": 1,
        "dtype": str(z.dtype),
        "crs": crs,
        "transform": Affine(res, 0, x0, 0, -res, y1),
    }
    if nodata is not None:
        profile["nodata"] = nodata
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(z, 1)
        if units is not None:
            ds.units = (units,)
    return path


def _plane(n: int = 100, res: float = 2.0) -> np.ndarray:
    a, b, c = PLANE
    rr, cc = np.mgrid[0:n, 0:n]
    return (a + b * (cc * res) - c * (rr * res)).astype("float32")


def _local_mission(path: Path, points, **terrain):
    return _mission({"dem": str(path), "crop_margin_m": 20.0, **terrain}, points)


def test_small_hole_on_the_path_is_filled_from_its_rim(tmp_path):
    z = _plane()
    z[48:51, 48:51] = -9999.0  # 9 cells <= max_fill_cells (16), right under the path
    path = _write(tmp_path / "hole.tif", z)
    terrain = flight_terrain(_local_mission(path, [[-40.0, 0.0], [40.0, 0.0]]))
    # a harmonic fill reproduces a plane exactly
    with rasterio.open(path) as ds:
        rows, cols = _nodes_in_source(terrain, ds)
    a, b, c = PLANE
    expect = a + b * (cols * 2.0) - c * (rows * 2.0)
    np.testing.assert_allclose(terrain.raw_grid.z, expect, atol=1e-3)
    assert any("small nodata" in n for n in terrain.notes)


def test_large_hole_across_a_segment_is_refused_naming_it(tmp_path):
    z = _plane()
    z[20:32, 70:82] = np.float32(-9999.0)  # 144 cells: larger than max_fill_cells
    path = _write(tmp_path / "bighole.tif", z)
    # local frame: centre of the 200 m raster; the hole is at x = +41..+64 m, y = +36..+60 m
    pts = [[-60.0, -40.0], [0.0, 0.0], [52.0, 48.0]]
    with pytest.raises(InputError, match=r"segment 1-2 .*nodata area of 144 cells"):
        flight_terrain(_local_mission(path, pts))


def test_large_hole_away_from_the_corridor_is_filled(tmp_path):
    z = _plane()
    z[5:17, 5:17] = np.nan  # NaN holes too, far from the path (north-west corner)
    path = _write(tmp_path / "farhole.tif", z, nodata=None)
    terrain = flight_terrain(_local_mission(path, [[-60.0, -40.0], [60.0, -50.0]], crop_margin_m=130.0))
    assert np.all(np.isfinite(terrain.raw_grid.z))
    assert any("large nodata" in n for n in terrain.notes)


def test_max_fill_cells_is_honoured(tmp_path):
    z = _plane()
    z[48:51, 48:51] = -9999.0
    path = _write(tmp_path / "hole9.tif", z)
    with pytest.raises(InputError, match=r"segment 0-1"):
        flight_terrain(_local_mission(path, [[-40.0, 0.0], [40.0, 0.0]], max_fill_cells=8))


def test_waypoint_outside_a_small_dem_names_it(tmp_path):
    path = _write(tmp_path / "plane.tif", _plane())
    with pytest.raises(InputError, match=r"waypoints.points\[1\]: waypoint 1 "):
        flight_terrain(_local_mission(path, [[0.0, 0.0], [150.0, 0.0], [10.0, 10.0]]))


@pytest.mark.parametrize(("driver", "ext"), [("AAIGrid", "asc"), ("HFA", "img"), ("GTiff", "tif")])
def test_other_gdal_formats_load(tmp_path, driver, ext):
    z = _plane(60)
    path = _write(tmp_path / f"dem.{ext}", z, driver=driver)
    terrain = flight_terrain(_local_mission(path, [[-20.0, -10.0], [20.0, 15.0]]))
    with rasterio.open(path) as ds:
        rows, cols = _nodes_in_source(terrain, ds)
        src = ds.read(1).astype(float)
    r, c = np.round(rows).astype(int), np.round(cols).astype(int)
    np.testing.assert_array_equal(terrain.raw_grid.z, src[r, c])


def test_srtm_hgt_in_degrees_is_reprojected_to_utm(tmp_path):
    """An SRTM .hgt tile (1201 x 1201 int16, geographic): loaded through GDAL's warper into UTM."""
    n = 1201
    lat0, lon0 = 46.0, 7.0  # tile N46E007
    rr, cc = np.mgrid[0:n, 0:n]
    z = (1500 + 300 * np.sin(cc / 90.0) * np.cos(rr / 120.0)).astype("int16")
    src = tmp_path / "src.tif"
    _write(
        src, z, res=1 / 1200, x0=lon0 - 0.5 / 1200, y1=lat0 + 1 + 0.5 / 1200, crs="EPSG:4326", nodata=-32768
    )
    hgt = tmp_path / "N46E007.hgt"
    rasterio.shutil.copy(src, hgt, driver="SRTMHGT")
    lon, lat = 7.50, 46.50
    mission = _mission(
        {"dem": str(hgt), "crop_margin_m": 30.0}, [[lon, lat], [lon + 0.002, lat + 0.001]], "EPSG:4326"
    )
    terrain = flight_terrain(mission)
    assert terrain.crs == "EPSG:32632"  # WGS 84 / UTM zone 32N
    assert terrain.dem_crs == "EPSG:4326"
    assert any("reprojected" in n for n in terrain.notes)
    # the height at the waypoint is the source's cell value there (smooth field: bilinear within 1 m)
    with rasterio.open(hgt) as ds:
        r, c = ds.index(lon, lat)
        value = float(ds.read(1)[r, c])
    h = float(terrain.height(*terrain.waypoints_local[0]))
    assert abs(h - value) < 1.0


def test_vertical_units_in_feet_are_converted_with_a_warning(tmp_path):
    z = _plane(60)
    path = _write(tmp_path / "feet.tif", z, units="ft")
    with pytest.warns(UserWarning, match="converted to metres"):
        terrain = flight_terrain(_local_mission(path, [[-20.0, 0.0], [20.0, 0.0]]))
    with rasterio.open(path) as ds:
        rows, cols = _nodes_in_source(terrain, ds)
    r, c = np.round(rows).astype(int), np.round(cols).astype(int)
    np.testing.assert_allclose(terrain.raw_grid.z, z[r, c].astype(float) * 0.3048, rtol=1e-12)
    path2 = _write(tmp_path / "odd.tif", z, units="furlong")
    with pytest.raises(InputError, match="elevation unit 'furlong'"):
        flight_terrain(_local_mission(path2, [[-20.0, 0.0], [20.0, 0.0]]))


def test_metre_dem_has_no_warning(tmp_path):
    path = _write(tmp_path / "m.tif", _plane(60), units="m")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flight_terrain(_local_mission(path, [[-20.0, 0.0], [20.0, 0.0]]))


def test_missing_or_unreadable_dem_is_input_error(tmp_path):
    with pytest.raises(InputError, match="DEM file not found"):
        flight_terrain(_local_mission(tmp_path / "none.tif", [[0.0, 0.0], [1.0, 1.0]]))
    bad = tmp_path / "bad.tif"
    bad.write_text("not a raster")
    with pytest.raises(InputError, match="not a raster"):
        flight_terrain(_local_mission(bad, [[0.0, 0.0], [1.0, 1.0]]))


def test_unknown_crs_is_input_error(tmp_path):
    path = _write(tmp_path / "plane.tif", _plane(60))
    with pytest.raises(InputError, match="unknown CRS"):
        flight_terrain(_mission({"dem": str(path)}, [[0.0, 0.0], [1.0, 1.0]], crs="EPSG:999999"))


def test_crop_covers_the_corridor_plus_margin(tmp_path):
    path = _write(tmp_path / "plane.tif", _plane(200, 1.0), res=1.0)
    pts = [[-30.0, -10.0], [30.0, 20.0]]
    terrain = flight_terrain(_local_mission(path, pts, crop_margin_m=12.0))
    x0, y0, x1, y1 = terrain.grid.bounds
    assert x0 <= -42 and x1 >= 42 and y0 <= -22 and y1 >= 32  # margin (+ footprint) covered
    assert x1 - x0 < 100 and y1 - y0 < 70  # and cropped, not the whole 200 m raster


def test_resampling_to_a_planning_resolution(tmp_path):
    rng = np.random.default_rng(RNG_SEED)
    z = (_plane(200, 1.0) + rng.normal(0, 0.3, (200, 200))).astype("float32")
    path = _write(tmp_path / "rough.tif", z, res=1.0)
    terrain = flight_terrain(_local_mission(path, [[-30.0, 0.0], [30.0, 5.0]], resolution_m=2.5))
    assert terrain.grid.resolution == pytest.approx((2.5, 2.5))
    assert terrain.raw_grid.resolution == pytest.approx((1.0, 1.0))
    # the clearance still covers every raw DEM node within the footprint radius
    g = terrain.raw_grid
    inner = (np.abs(g.x) < 35)[None, :] & (np.abs(g.y) < 25)[:, None]
    xx, yy = np.meshgrid(g.x, g.y)
    assert np.all(terrain.clearance_height(xx[inner], yy[inner]) >= g.z[inner])


def test_refining_to_a_finer_planning_grid(tmp_path):
    rng = np.random.default_rng(RNG_SEED)
    z = (_plane(100) + rng.normal(0, 0.3, (100, 100))).astype("float32")
    path = _write(tmp_path / "coarse.tif", z)  # 2 m cells
    terrain = flight_terrain(_local_mission(path, [[-30.0, 0.0], [30.0, 5.0]], resolution_m=0.5))
    assert terrain.grid.resolution == pytest.approx((0.5, 0.5))
    # bilinear refinement: the planning grid passes through the DEM's nodes
    g, raw = terrain.grid, terrain.raw_grid
    xx, yy = np.meshgrid(raw.x[2:-2], raw.y[2:-2])
    np.testing.assert_allclose(terrain.height(xx, yy), raw.z[2:-2, 2:-2], atol=1e-4)
    pts = _random_points(terrain, 2000)
    assert np.all(terrain.clearance_height(*pts.T) >= terrain.max_height_within(*pts.T))
    assert g.z.size > raw.z.size


def test_point_vehicle_has_no_clearance_offset(tmp_path):
    path = _write(tmp_path / "plane.tif", _plane(60))
    terrain = flight_terrain(_local_mission(path, [[-20.0, 0.0], [20.0, 0.0]], footprint={"enabled": False}))
    assert terrain.clearance is terrain.surface
    assert terrain.footprint_radius_m == 0.0


def test_a_dem_loads_without_a_mission_as_the_mission_loads_it():
    path = demo_dem_path()
    pts = _waypoints_lonlat(path)
    mission = _mission({"dem": str(path), "crop_margin_m": 15.0}, pts, crs="EPSG:4326")
    radius = mission.vehicle_params().airframe.radius_m
    alone = T.load_terrain(
        TerrainConfig(dem=path, crop_margin_m=15.0), pts, "EPSG:4326", vehicle_radius_m=radius
    )
    ours = flight_terrain(mission)
    assert alone.source == ours.source and alone.crs == ours.crs and alone.origin == ours.origin
    assert alone.footprint_radius_m == ours.footprint_radius_m == radius
    np.testing.assert_array_equal(alone.waypoints_local, ours.waypoints_local)
    np.testing.assert_array_equal(alone.grid.z, ours.grid.z)
    np.testing.assert_array_equal(alone.clearance_grid.z, ours.clearance_grid.z)


# --------------------------------------------------------------------------- #
# synthetic terrains
# --------------------------------------------------------------------------- #
def test_synthetic_shapes():
    flat = T.synthetic_grid(SyntheticTerrain(kind="flat", base_m=12.0))
    assert np.all(flat.z == 12.0)
    slope = T.synthetic_grid(SyntheticTerrain(kind="slope", slope_deg=15.0, size_m=(100, 60)))
    np.testing.assert_allclose(slope.z, np.tan(np.radians(15.0)) * slope.x[None, :] + 0 * slope.y[:, None])
    spec = SyntheticTerrain(kind="hills", hills=3, height_m=20.0, hill_sigma_m=15.0, seed=3)
    hills = T.synthetic_grid(spec)
    rng = np.random.default_rng(3)
    centres = [(rng.uniform(-100, 100), rng.uniform(-100, 100)) for _ in range(3)]
    xx, yy = np.meshgrid(hills.x, hills.y)
    expect = sum(20.0 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 15.0**2)) for cx, cy in centres)
    np.testing.assert_allclose(hills.z, expect, atol=1e-9)
    assert hills.z.max() > 19.0


def test_synthetic_wall_is_the_papers_box_with_smooth_flanks():
    spec = SyntheticTerrain(kind="wall", position_m=5.0)  # defaults: 7 m x 0.9 m, 1 m flanks, 0.25 m grid
    assert spec.resolution_m == 0.25 and spec.height_m == 7.0 and spec.width_m == 0.9
    x = np.linspace(-10, 20, 30001)
    z = T.synthetic_height(spec, x, 0.0)
    box = np.abs(x - 5.0) <= 0.45
    assert np.all(z[box] == 7.0)  # never lower than the 7 m x 0.9 m box
    assert np.all(z[np.abs(x - 5.0) >= 0.45 + 1.0] == 0.0)
    flank = (x > 5.45) & (x < 6.45)
    assert np.all(np.diff(z[flank]) <= 0)  # monotone flank
    assert np.max(np.abs(np.diff(z))) < 7.0 * 15 / 8 * (x[1] - x[0]) * 1.001  # slope bounded: C1
    g = T.synthetic_grid(spec)
    assert g.resolution == pytest.approx((0.25, 0.25))
    # a bare box on request
    bare = T.synthetic_height(SyntheticTerrain(kind="wall", edge_m=0.0), x, 0.0)
    assert set(np.unique(bare)) == {0.0, 7.0}


def test_synthetic_wall_terrain_and_clearance():
    mission = _mission({"synthetic": {"kind": "wall"}}, [[-20.0, 0.0], [20.0, 0.0]])
    terrain = flight_terrain(mission)
    assert terrain.crs is None and terrain.source == "synthetic:wall"
    np.testing.assert_array_equal(terrain.waypoints_local, [[-20.0, 0.0], [20.0, 0.0]])
    x = np.linspace(-6, 6, 24001)
    exact = T.synthetic_height(terrain.synthetic, x, 0.0)
    # the interpolating cubic rings only a few centimetres next to the smooth flanks
    assert np.max(np.abs(terrain.height(x, 0.0) - exact)) < 0.06
    r = terrain.footprint_radius_m
    c = terrain.clearance_height(x, 0.0)
    top = ndimage.maximum_filter1d(exact, 2 * math.floor(r / (x[1] - x[0])) + 1)
    assert np.all(c >= top) and np.all(c >= terrain.height(x, 0.0))
    assert np.all(c[np.abs(x) <= 0.45 + r] >= 7.0)  # the whole footprint over the wall is cleared
    pts = _random_points(terrain, 2000)
    assert np.all(terrain.clearance_height(*pts.T) >= terrain.max_height_within(*pts.T))
    with pytest.raises(InputError, match="synthetic terrain has only the local frame"):
        flight_terrain(
            _mission({"synthetic": {"kind": "wall"}}, [[-20.0, 0.0], [20.0, 0.0]], crs="EPSG:4326")
        )
    with pytest.raises(InputError, match=r"waypoint 1 .*outside the synthetic terrain"):
        flight_terrain(_mission({"synthetic": {"kind": "flat"}}, [[0.0, 0.0], [500.0, 0.0]]))


def test_terrain_of_hills_crops_and_fits():
    mission = _mission({"synthetic": {"kind": "hills", "size_m": [300, 300]}}, [[-50.0, -40.0], [60.0, 30.0]])
    terrain = flight_terrain(mission)
    x0, _, x1, _ = terrain.grid.bounds
    assert x0 < -110 and x1 > 120 and x1 - x0 < 300
    pts = _random_points(terrain, 500)
    np.testing.assert_allclose(
        terrain.height(*pts.T), T.synthetic_height(terrain.synthetic, *pts.T), atol=0.01
    )  # smooth terrain: the spline is within 1 cm everywhere


# --------------------------------------------------------------------------- #
# building blocks
# --------------------------------------------------------------------------- #
def test_disk_max_filter_equals_brute_force():
    rng = np.random.default_rng(RNG_SEED)
    z = rng.normal(size=(23, 31))
    dx, dy, radius = 0.7, 1.1, 2.6
    out = T.disk_max_filter(z, dx, dy, radius)
    ny, nx = z.shape
    expect = np.empty_like(z)
    offsets = [
        (oj, oi) for oj in range(-3, 4) for oi in range(-4, 5) if math.hypot(oi * dx, oj * dy) <= radius
    ]
    for j in range(ny):
        for i in range(nx):  # edge values are replicated beyond the grid: clamp the indices
            expect[j, i] = max(
                z[min(max(j + oj, 0), ny - 1), min(max(i + oi, 0), nx - 1)] for oj, oi in offsets
            )
    np.testing.assert_array_equal(out, expect)


def test_surface_casadi_matches_numpy_on_a_known_function():
    x = np.linspace(0, 10, 41)
    y = np.linspace(-5, 5, 31)
    z = np.sin(x[None, :] / 3) * np.cos(y[:, None] / 4)
    s = T.Surface(T.Grid(x, y, z))
    f = s.casadi_function("known")
    for px, py in [(1.3, 0.2), (7.7, -3.1), (9.9, 4.9)]:
        assert float(np.asarray(f(px, py)).ravel()[0]) == pytest.approx(float(s.height(px, py)), abs=1e-12)
        assert float(s.height(px, py)) == pytest.approx(np.sin(px / 3) * np.cos(py / 4), abs=1e-4)
    # clamped outside the grid
    assert float(s.height(-5.0, 0.0)) == pytest.approx(float(s.height(0.0, 0.0)))


def test_dem_without_crs_takes_metres_and_refuses_epsg(tmp_path):
    path = _write(tmp_path / "nocrs.asc", _plane(60), driver="AAIGrid", crs=None)
    with pytest.warns(UserWarning, match="no CRS"):
        terrain = flight_terrain(_local_mission(path, [[-20.0, 0.0], [20.0, 10.0]]))
    assert terrain.crs is None and terrain.origin_lonlat is None
    with pytest.raises(InputError, match="needs a georeferenced DEM"), pytest.warns(UserWarning):
        flight_terrain(_mission({"dem": str(path)}, [[0.0, 0.0], [1.0, 1.0]], crs="EPSG:4326"))


def test_smoothing_spline_keeps_the_clearance_above_it(tmp_path):
    rng = np.random.default_rng(RNG_SEED)
    z = (_plane(100) + rng.normal(0, 0.5, (100, 100))).astype("float32")
    path = _write(tmp_path / "noisy.tif", z)
    terrain = flight_terrain(_local_mission(path, [[-30.0, 0.0], [30.0, 5.0]], smoothing=2000.0))
    g = terrain.grid
    xx, yy = np.meshgrid(g.x, g.y)
    assert np.std(terrain.height(xx, yy) - g.z) > 0.1  # smoothed, no longer interpolating
    pts = _random_points(terrain, 2000)
    assert np.all(terrain.clearance_height(*pts.T) >= terrain.max_height_within(*pts.T))


def test_scalar_height_equals_the_vectorized_spline() -> None:
    """Surface.height_at (plain-Python de Boor, used in the simulation loop) gives the
    value of scipy's evaluation everywhere, inside the grid and clamped outside it."""
    from terrainflight.config import SyntheticTerrain
    from terrainflight.terrain.surface import Surface
    from terrainflight.terrain.synthetic import synthetic_grid

    grid = synthetic_grid(SyntheticTerrain(kind="hills", size_m=(60.0, 40.0), resolution_m=1.5, height_m=6.0))
    surface = Surface(grid)
    rng = np.random.default_rng(5)
    x = rng.uniform(grid.x[0] - 3, grid.x[-1] + 3, 3000)
    y = rng.uniform(grid.y[0] - 3, grid.y[-1] + 3, 3000)
    scalar = np.array([surface.height_at(a, b) for a, b in zip(x, y, strict=True)])
    np.testing.assert_allclose(scalar, surface.height(x, y), atol=1e-9)
    # exactly on knots and nodes too
    for a, b in ((grid.x[0], grid.y[0]), (grid.x[-1], grid.y[-1]), (grid.x[7], grid.y[3])):
        assert surface.height_at(float(a), float(b)) == pytest.approx(float(surface.height(a, b)), abs=1e-9)


def test_vectorized_derivatives_equal_scipys_spline(loaded) -> None:
    """Surface.derivatives (the planner's terrain chain rule) equals scipy's evaluation of the
    same spline: height, gradient and Hessian, inside the grid, on its nodes, and clamped
    outside it (where the derivatives across the edge are zero)."""
    _, terrain = loaded
    surface = terrain.clearance
    g = surface.grid
    x0, y0, x1, y1 = g.bounds
    rng = np.random.default_rng(RNG_SEED)
    x = np.r_[rng.uniform(x0, x1, 1500), g.x[:: max(1, g.x.size // 7)][:7], x0 - 4.0, x1 + 4.0, x0 + 1.0]
    y = np.r_[rng.uniform(y0, y1, 1500), g.y[:: max(1, g.y.size // 7)][:7], y0 + 1.0, y1 - 1.0, y1 + 4.0]
    got = surface.derivatives(x, y)
    xc, yc = np.clip(x, x0, x1), np.clip(y, y0, y1)
    sp = surface._spline
    orders = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))
    ref = np.column_stack([sp.ev(xc, yc, dx=a, dy=b) for a, b in orders])
    ref[np.ix_((x < x0) | (x > x1), [1, 3, 4])] = 0.0
    ref[np.ix_((y < y0) | (y > y1), [2, 4, 5])] = 0.0
    scale = np.maximum(np.abs(ref).max(axis=0), 1e-9)
    assert np.all(np.abs(got - ref).max(axis=0) <= 1e-9 * np.maximum(scale, 1.0))
    # the clamped points really are clamped: zero slope across the edge, not the edge's slope
    assert got[-3, 1] == 0.0 and got[-2, 1] == 0.0 and got[-1, 2] == 0.0
