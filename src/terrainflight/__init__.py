"""terrainflight: terrain-following trajectory optimization, NMPC tracking and
closed-loop simulation for multirotor UAVs."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("terrainflight")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = ["__version__"]
