"""Local frame <-> WGS84 for GLOBAL_POSITION_INT and HOME_POSITION.

A georeferenced terrain or plan has a metric CRS and the CRS coordinates of
its local origin (CRS = local + origin); WGS84 follows through pyproj. A
synthetic terrain has no CRS: both ends of the link then place the local
origin at latitude 0, longitude 0 on a local tangent plane (metres per degree
of the WGS84 equator), so the vehicle and the bridge still agree exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from terrainflight.errors import InputError

_M_PER_DEG = 6378137.0 * math.pi / 180.0


@dataclass(frozen=True)
class LocalGeo:
    """Map between local ENU ``(x, y)`` [m] and ``(lon, lat)`` [deg].

    Parameters
    ----------
    crs : str or None
        Metric CRS of the local frame; None for the tangent plane at (0, 0).
    origin : (float, float)
        CRS coordinates of the local origin [m].
    """

    crs: str | None
    origin: tuple[float, float] = (0.0, 0.0)
    _fwd: Any = field(init=False, repr=False, compare=False)
    _inv: Any = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        fwd = inv = None
        if self.crs is not None:
            try:
                src = CRS.from_user_input(self.crs)
            except CRSError:
                raise InputError(f"crs: unknown CRS {self.crs!r}") from None
            fwd = Transformer.from_crs(src, "EPSG:4326", always_xy=True)
            inv = Transformer.from_crs("EPSG:4326", src, always_xy=True)
        object.__setattr__(self, "_fwd", fwd)
        object.__setattr__(self, "_inv", inv)

    def to_lonlat(self, x: float, y: float) -> tuple[float, float]:
        """Longitude, latitude [deg] of local ``(x, y)`` [m]."""
        if self._fwd is None:
            return x / _M_PER_DEG, y / _M_PER_DEG
        lon, lat = self._fwd.transform(x + self.origin[0], y + self.origin[1])
        return float(lon), float(lat)

    def from_lonlat(self, lon: float, lat: float) -> tuple[float, float]:
        """Local ``(x, y)`` [m] of longitude, latitude [deg]."""
        if self._inv is None:
            return lon * _M_PER_DEG, lat * _M_PER_DEG
        ex, ny = self._inv.transform(lon, lat)
        return float(ex) - self.origin[0], float(ny) - self.origin[1]
