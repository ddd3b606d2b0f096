"""Shared test fixtures: paths to the real data beside the repository."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DEM_DIR = SHARED / "data" / "dem"
ULOG_DIR = SHARED / "data" / "ulog"

# CasADi values are converted explicitly in our code; keep numpy on DM silent and typed.
try:
    ca.GlobalOptions.setNumpyMode(-1)
except AttributeError:  # pragma: no cover - older casadi
    pass


def dem_files() -> list[Path]:
    """All real DEMs shipped beside the repository (empty when absent)."""
    if not DEM_DIR.is_dir():
        return []
    return sorted(
        p for p in DEM_DIR.iterdir() if p.suffix.lower() in {".tif", ".dem", ".img", ".hgt", ".asc"}
    )


@pytest.fixture
def dem_dir() -> Path:
    """Folder of the real DEMs; skips the test when it is absent."""
    if not DEM_DIR.is_dir():
        pytest.skip(f"real DEMs not found at {DEM_DIR}")
    return DEM_DIR


@pytest.fixture
def ulog_dir() -> Path:
    """Folder of the real PX4 logs; skips the test when it is absent."""
    if not ULOG_DIR.is_dir():
        pytest.skip(f"PX4 logs not found at {ULOG_DIR}")
    return ULOG_DIR
