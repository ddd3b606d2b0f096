"""terrainflight: terrain-following trajectory optimization, NMPC tracking and
closed-loop simulation for multirotor UAVs.

The names a user needs first (``load_mission``, ``flight_terrain``, ``plan_mission``,
``fly_mission``, ...) are importable from the package itself (``terrainflight.plan_mission``)
and load lazily: the command line starts without importing CasADi.

(``flight_terrain(mission)`` loads a mission's terrain; ``load_terrain`` loads one from a
``terrain:`` section and a corridor, without a mission.)

Each component is a subpackage with its own public names: :mod:`terrainflight.terrain`,
:mod:`terrainflight.planning`, :mod:`terrainflight.control`,
:mod:`terrainflight.vehicles`, :mod:`terrainflight.sim`, :mod:`terrainflight.io`,
:mod:`terrainflight.app` (see ``docs/architecture.md``).
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import Any

try:
    __version__ = version("terrainflight")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

_LAZY = {
    "Mission": "terrainflight.config",
    "load_mission": "terrainflight.config",
    "InputError": "terrainflight.errors",
    "MethodFailure": "terrainflight.errors",
    "Terrain": "terrainflight.terrain",
    "load_terrain": "terrainflight.terrain",
    "Plan": "terrainflight.planning",
    "TrajectoryPlanner": "terrainflight.planning",
    "plan_mission": "terrainflight.planning",
    "flight_terrain": "terrainflight.planning",
    "mission_terrain": "terrainflight.planning",
    "NMPC": "terrainflight.control",
    "DisturbanceEKF": "terrainflight.control",
    "Tracker": "terrainflight.control",
    "Measurement": "terrainflight.control",
    "Setpoint": "terrainflight.control",
    "VehicleParams": "terrainflight.vehicles",
    "resolve_vehicle": "terrainflight.vehicles",
    "FlightLog": "terrainflight.sim",
    "Simulator": "terrainflight.sim",
    "fly_mission": "terrainflight.flight",
    "load_results": "terrainflight.io",
}

__all__ = ["__version__", *sorted(_LAZY)]


def __getattr__(name: str) -> Any:
    """Import a public name from its subpackage on first use (PEP 562)."""
    try:
        module = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'terrainflight' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
