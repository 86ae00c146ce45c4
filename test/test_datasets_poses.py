"""TUM / KITTI pose files: exact round trips, evo compatibility, line-numbered errors."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointdifformer_ros.datasets import poses
from pointdifformer_ros.errors import UserError


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    out[:, :3, 3] = rng.normal(scale=100.0, size=(n, 3))
    return out


def test_kitti_round_trip_is_bit_exact_and_evo_reads_it(tmp_path):
    from evo.tools import file_interface

    expected = _random_poses(7)
    path = tmp_path / "poses.txt"
    poses.write_kitti_poses(path, expected)
    assert np.array_equal(poses.read_kitti_poses(path), expected)
    traj = file_interface.read_kitti_poses_file(str(path))
    np.testing.assert_allclose(np.stack(traj.poses_se3), expected, atol=1e-12)
    assert [p.name for p in tmp_path.iterdir()] == ["poses.txt"]  # no temp file left behind


def test_tum_round_trip_and_evo_reads_it(tmp_path):
    from evo.tools import file_interface

    expected = _random_poses(9, seed=1)
    stamps = 1628184886.518266 + 0.1 * np.arange(9)
    path = tmp_path / "traj.tum"
    poses.write_tum(path, stamps, expected)
    got_stamps, got = poses.read_tum(path)
    assert np.array_equal(got_stamps, stamps)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(traj.timestamps, stamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.stack(traj.poses_se3), expected, atol=1e-9)


def test_read_pose_file_tells_formats_apart(tmp_path):
    expected = _random_poses(3, seed=2)
    poses.write_kitti_poses(tmp_path / "a.txt", expected)
    poses.write_tum(tmp_path / "b.txt", np.arange(3.0), expected)
    stamps, got = poses.read_pose_file(tmp_path / "a.txt")
    assert stamps is None and np.array_equal(got, expected)
    stamps, got = poses.read_pose_file(tmp_path / "b.txt")
    assert np.array_equal(stamps, np.arange(3.0)) and np.allclose(got, expected, atol=1e-12)


@pytest.mark.parametrize("bad, where", [
    ("1 0 0 0 0 1 0 0 0 0 1\n", ":2: expected 12 numbers"),
    ("1 0 0 0 0 1 0 0 0 0 1 x\n", ":2: not a number"),
    ("1 0 0 0 0 1 0 0 0 0 1 nan\n", ":2: non-finite"),
])
def test_malformed_kitti_line_names_file_and_line(tmp_path, bad, where):
    path = tmp_path / "bad.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" + bad)
    with pytest.raises(UserError, match="bad.txt" + where):
        poses.read_kitti_poses(path)


def test_malformed_tum_line_and_empty_file(tmp_path):
    path = tmp_path / "bad.tum"
    path.write_text("# stamp x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n\n0.1 0 0 0 0 0 1\n")
    with pytest.raises(UserError, match=r"bad.tum:4: expected 8 numbers"):
        poses.read_tum(path)
    path.write_text("0 0 0 0 0 0 0 0\n")
    with pytest.raises(UserError, match="zero quaternion"):
        poses.read_tum(path)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(UserError, match="no poses"):
        poses.read_kitti_poses(empty)
    with pytest.raises(UserError, match="cannot read"):
        poses.read_tum(tmp_path / "missing.tum")
