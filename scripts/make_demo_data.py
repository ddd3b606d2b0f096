"""Make the bundled demo data: a small crop of the USGS Sagehen 10 m DEM and its mission.

The crop is a 640 m x 640 m window (64 x 64 cells) on the north-west flank of
a ridge in the Sagehen Creek area near Truckee, California. Its flat north-west
part (2117.8 m everywhere) is the surface of a lake (Independence Lake, by its
elevation and position), so the waypoints stay on land: the first is on the
shore, the path climbs the flank (slopes up to about 24 degrees over 10 m
cells, 18 on average) and turns onto a bench below the ridge.

The crop keeps the source's CRS (EPSG:26911, NAD83 / UTM zone 11N), its 10 m
grid, its cell values (float32, no resampling) and its nodata value, and is
written as a DEFLATE-compressed GeoTIFF. The waypoints are chosen as cells of
the source raster (row, column) and written in EPSG:4326 (lon, lat) at the
cell centres.

Usage::

    python scripts/make_demo_data.py [SOURCE.tif] [--out src/terrainflight/data]

SOURCE defaults to ``../shared/data/dem/sagehen_creek_ca_10m.tif`` beside the
repository (see SOURCES.md there).
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np
import rasterio
from pyproj import Transformer
from rasterio.windows import Window

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SOURCE = REPO.parent / "shared" / "data" / "dem" / "sagehen_creek_ca_10m.tif"
DEFAULT_OUT = REPO / "src" / "terrainflight" / "data"
SOURCE_SHA256 = "27a9fae85af093a4782064f2a0383488bd891655d350ce731d4a546f7d6553a9"

#: Crop window in the source raster: first row, first column, rows, columns [cells].
WINDOW = (164, 230, 64, 64)
#: Waypoints as source raster cells (row, column): lake shore, mid-slope, bench below the ridge.
WAYPOINT_CELLS = ((201, 247), (210, 256), (205, 270))

DEM_NAME = "sagehen_demo_10m.tif"
MISSION_NAME = "demo_mission.yaml"

MISSION_TEMPLATE = """\
# terrainflight demo mission on the bundled USGS Sagehen Creek crop (see README.md here).
# Made by scripts/make_demo_data.py; waypoints are cell centres of the source DEM.
name: sagehen-demo
terrain:
  dem: {dem}
waypoints:
  crs: EPSG:4326            # lon, lat [deg]
  points:
{points}
altitude: {{desired_m: 3.0, min_m: 2.5, max_m: 3.5}}   # above terrain [m]
planner:
  waypoint_tolerance_m: 0.5
vehicle: friends-hexacopter
wind: {{mean_mps: [4.0, 0.0, 0.0], turbulence: light, seed: 1}}
"""


def sha256(path: Path) -> str:
    """Hex SHA-256 of a file."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def make(source: Path, out: Path) -> tuple[Path, Path]:
    """Write the DEM crop and the mission into ``out``; return both paths."""
    if sha256(source) != SOURCE_SHA256:
        raise SystemExit(f"{source}: not the expected Sagehen file (SHA-256 differs, see SOURCES.md)")
    row0, col0, nrows, ncols = WINDOW
    window = Window(col0, row0, ncols, nrows)
    with rasterio.open(source) as src:
        z = src.read(1, window=window)
        nodata = src.nodata
        if nodata is not None and np.any(z == nodata):
            raise SystemExit("the crop window contains nodata cells; choose another window")
        profile = src.profile.copy()
        profile.update(
            width=ncols,
            height=nrows,
            transform=src.window_transform(window),
            compress="deflate",
            predictor=3,
            zlevel=9,
            tiled=False,
            blockxsize=None,
            blockysize=None,
        )
        profile = {k: v for k, v in profile.items() if v is not None}
        crs = src.crs
        centres = [src.xy(r, c) for r, c in WAYPOINT_CELLS]
    for r, c in WAYPOINT_CELLS:
        if not (row0 <= r < row0 + nrows and col0 <= c < col0 + ncols):
            raise SystemExit(f"waypoint cell {(r, c)} lies outside the crop window")

    out.mkdir(parents=True, exist_ok=True)
    dem_path = out / DEM_NAME
    tmp = dem_path.with_suffix(".tmp.tif")
    with rasterio.open(tmp, "w", **profile) as dst:
        dst.write(z, 1)
        dst.update_tags(
            SOURCE="USGS Sagehen Creek 10 m DEM (public domain), via modflowpy/flopy "
            "examples/data/options/dem/dem.img",
            CROP=f"rows {row0}..{row0 + nrows - 1}, columns {col0}..{col0 + ncols - 1} of the source",
        )
    tmp.replace(dem_path)

    to_lonlat = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    lines = []
    for x, y in centres:
        lon, lat = to_lonlat.transform(x, y)
        lines.append(f"    - [{lon:.7f}, {lat:.7f}]")
    mission_path = out / MISSION_NAME
    tmp_m = mission_path.with_suffix(".tmp")
    tmp_m.write_text(MISSION_TEMPLATE.format(dem=DEM_NAME, points="\n".join(lines)))
    tmp_m.replace(mission_path)
    return dem_path, mission_path


def main() -> None:
    """Command-line entry."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", nargs="?", type=Path, default=DEFAULT_SOURCE, help="Sagehen 10 m GeoTIFF")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder")
    args = ap.parse_args()
    dem, mission = make(args.source, args.out)
    print(f"wrote {dem} ({dem.stat().st_size} bytes, SHA-256 {sha256(dem)})")
    print(f"wrote {mission}")


if __name__ == "__main__":
    main()
