"""Bundled demo data: a USGS DEM crop of Sagehen Creek and the default mission.

See ``README.md`` in this folder for the source and licence of the elevation
data (U.S. Geological Survey, public domain).
"""

from __future__ import annotations

import functools
import shutil
import tempfile
from importlib import resources
from pathlib import Path

DEMO_MISSION = "demo_mission.yaml"
DEMO_DEM = "sagehen_demo_10m.tif"
_FILES = (DEMO_MISSION, DEMO_DEM, "README.md")


@functools.cache
def _data_dir() -> Path:
    """A real folder holding the bundled files (copied out of a zipped install if needed)."""
    root = resources.files(__name__)
    if isinstance(root, Path) and (root / DEMO_MISSION).is_file():
        return root
    out = Path(tempfile.mkdtemp(prefix="terrainflight-data-"))
    for name in _FILES:
        with resources.as_file(root / name) as src:
            shutil.copyfile(src, out / name)
    return out


def demo_mission_path() -> Path:
    """Path of the bundled default mission ``demo_mission.yaml``.

    Its DEM is referenced relative to the mission file, so
    ``config.load_mission(demo_mission_path())`` finds it.
    """
    return _data_dir() / DEMO_MISSION


def demo_dem_path() -> Path:
    """Path of the bundled DEM crop ``sagehen_demo_10m.tif``."""
    return _data_dir() / DEMO_DEM
