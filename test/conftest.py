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


@pytest.fixture
def context():
    """A fresh rclpy context for one test (after test_node_support pinned the ROS domain)."""
    import test_node_support  # noqa: F401
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, args=[])
    yield ctx
    ctx.try_shutdown()
