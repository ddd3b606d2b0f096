"""Synthetic terrains (walls, hills, slopes) sampled on a grid."""

from __future__ import annotations

import numpy as np

from terrainflight.config import SyntheticTerrain
from terrainflight.terrain.surface import Grid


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
