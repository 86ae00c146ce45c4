"""Trajectories: interpolation, random vehicle motion, real KITTI / Boreas segments, the road built on them."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointdifformer_ros.datasets import kitti
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import invert
from pose_helpers import is_rigid, rotation_angle
from pointdifformer_ros.simulator.presets import PRESETS
from pointdifformer_ros.simulator.road import Road
from pointdifformer_ros.simulator.trajectory import Trajectory, file_trajectory, parse_trajectory_spec, \
    random_trajectory


def test_interpolation_is_slerp_and_linear_and_extrapolates_at_constant_velocity():
    rot = Rotation.from_euler("z", [[0.0], [0.4]])
    traj = Trajectory(np.array([0.0, 1.0]), rot, np.array([[0.0, 0, 0], [2.0, 0, 0]]))
    p = traj.poses(np.array([0.0, 0.25, 1.0, 1.5]))
    assert np.allclose(p[0], np.eye(4)) and np.allclose(p[2, :3, :3], rot[1].as_matrix())
    assert np.allclose(p[1, :3, 3], [0.5, 0, 0]) and np.isclose(rotation_angle(p[1, :3, :3]), 0.1)
    assert np.allclose(p[3, :3, 3], [3.0, 0, 0]) and np.isclose(rotation_angle(p[3, :3, :3]), 0.6)
    assert all(is_rigid(x) for x in p)


@pytest.mark.parametrize("preset", ["urban", "highway", "corridor"])
def test_random_motion_is_smooth_and_in_the_preset_speed_band(preset):
    motion = PRESETS[preset].motion
    traj = random_trajectory(np.random.default_rng(4), 30.0, motion, 1.73)
    t = np.arange(0.0, 30.0, 0.1)
    poses = traj.poses(t)
    speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) / 0.1
    assert speed.max() <= motion.speed_max * 1.05
    if motion.stop_spacing == 0:
        assert speed.min() >= motion.speed_min * 0.6
    accel = np.abs(np.diff(speed)) / 0.1
    assert accel.max() < 4.0
    yaw_rate = rotation_angle(np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])) / 0.1
    assert yaw_rate.max() < np.radians(35)  # city yaw rates
    # The sensor rides mount_height above the ground, level to within a few degrees.
    assert np.all(poses[:, 2, 2] > np.cos(np.radians(6)))


def test_urban_speed_is_kitti_like():
    speeds = []
    for seed in range(8):
        traj = random_trajectory(np.random.default_rng([seed, 1]), 20.0, PRESETS["urban"].motion, 1.73)
        p = traj.poses(np.array([0.0, 20.0]))
        speeds.append(np.linalg.norm(p[1, :3, 3] - p[0, :3, 3]) / 20.0)
    assert 5.0 < np.median(speeds) < 11.0


def test_spec_parsing():
    assert parse_trajectory_spec("random") == ("random", None, 0)
    assert parse_trajectory_spec("kitti:05") == ("kitti", "05", 0)
    assert parse_trajectory_spec("boreas:boreas-2021-08-05-13-34:120") == ("boreas", "boreas-2021-08-05-13-34", 120)
    for bad in ("kitti", "kitti:05:x", "carla:1", ""):
        with pytest.raises(UserError):
            parse_trajectory_spec(bad)


def test_kitti_segment_is_the_lidar_trajectory_recentred(trajectories_root):
    data = trajectories_root.parent
    traj, stamps = file_trajectory("kitti", "00", 200, 30, data)
    assert np.allclose(stamps, np.arange(30) * 0.1)
    lidar = kitti.read_lidar_poses(trajectories_root / "kitti" / "00.txt",
                                   data / "kitti_odometry" / "sequences" / "00" / "calib.txt")[200:230]
    got = traj.poses(stamps)
    assert np.allclose(got[0, :3, 3], 0.0)
    for k in (0, 7, 29):  # relative motion is the real one, exactly
        assert np.allclose(invert(got[0]) @ got[k], invert(lidar[0]) @ lidar[k], atol=1e-9)
    with pytest.raises(UserError, match="runs past its end"):
        file_trajectory("kitti", "04", 260, 30, data)


def test_boreas_segment_keeps_stamps_and_gravity(trajectories_root):
    traj, stamps = file_trajectory("boreas", "boreas-2021-08-05-13-34", 500, 20, trajectories_root.parent)
    assert stamps[0] == 0.0 and np.allclose(np.diff(stamps), 0.1, atol=0.01)
    poses = traj.poses(stamps)
    assert np.all(poses[:, 2, 2] > 0.99)  # ENU world, LiDAR z up
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert np.all(step < 3.0)


def test_road_follows_the_ground_track():
    traj = random_trajectory(np.random.default_rng(2), 20.0, PRESETS["urban"].motion, 1.73)
    road = Road.from_trajectory(traj, 0.0, 20.0, mount_height=1.73, lane_offset=1.0, crown=0.02, extend=50.0)
    poses = traj.poses(np.arange(0.0, 20.0, 0.5))
    proj = road.project(poses[:, :2, 3])
    assert np.allclose(proj.d, -1.0, atol=0.15)  # the ego keeps its lane, right of the centreline
    assert np.allclose(proj.z + 1.73 - 0.02, poses[:, 2, 3], atol=0.1)
    assert np.all(np.diff(proj.s) >= 0)
    assert road.length > np.sum(np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1)) + 90
