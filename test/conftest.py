"""Shared fixtures. Tests that need ../shared skip cleanly when it is absent (a user's clone)."""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
KITTI_ROOT = SHARED / "data" / "kitti_odometry"
TRAJECTORIES = SHARED / "data" / "trajectories"


@pytest.fixture
def kitti_root() -> Path:
    if not (KITTI_ROOT / "sequences" / "00" / "velodyne").is_dir():
        pytest.skip("../shared/data/kitti_odometry not present")
    return KITTI_ROOT


@pytest.fixture
def trajectories_root() -> Path:
    if not TRAJECTORIES.is_dir():
        pytest.skip("../shared/data/trajectories not present")
    return TRAJECTORIES
