"""The classic baselines: small_gicp scan-to-scan through the shared pipeline, and KISS-ICP's loop."""
from __future__ import annotations

import numpy as np
import pytest

from pointdifformer_ros.evaluation import metrics
from pointdifformer_ros.evaluation.baselines import IcpConfig, ScanToMapOdometry, SmallGicpRegistrar, icp_pipeline_config
from pointdifformer_ros.errors import ScanError
from pointdifformer_ros.geometry import make_pose
from pose_helpers import relative
from pointdifformer_ros.odometry.pipeline import OdometryPipeline
from pointdifformer_ros.preprocess import PreprocessConfig
from test_replay_world import make_frames


def test_gicp_registrar_recovers_a_known_motion():
    a, b = make_frames(3)[0], make_frames(3)[2]  # 2.1 m apart
    reg = SmallGicpRegistrar(IcpConfig(constant_velocity=False))
    result = reg.register(reg.encode(a.points), reg.encode(b.points))
    assert result.valid and 0.5 < result.quality <= 1.0
    truth = relative(a.pose, b.pose)  # the current scan in the previous scan's frame
    err = metrics.pair_errors(make_pose(result.rotation, result.translation)[None], truth[None])
    assert err.rte_m[0] < 0.02 and err.rre_deg[0] < 0.05


def test_point_to_plane_variant_and_degenerate_input():
    frames = make_frames(2)
    reg = SmallGicpRegistrar(IcpConfig(registration_type="PLANE_ICP"))
    r = reg.register(reg.encode(frames[0].points), reg.encode(frames[1].points))
    assert np.linalg.norm(r.translation - relative(frames[0].pose, frames[1].pose)[:3, 3]) < 0.03
    far = reg.encode(frames[0].points + np.float32(500.0))  # nothing within the correspondence gate
    assert not reg.register(reg.encode(frames[0].points), far).valid


def test_icp_through_the_shared_pipeline():
    frames = make_frames(8)
    pipe = OdometryPipeline(SmallGicpRegistrar(), icp_pipeline_config(base=PreprocessConfig(max_range=60.0)))
    assert pipe.config.preprocess.voxel_size == 0.5 and pipe.config.preprocess.max_range == 60.0
    assert pipe.config.max_time_gap == 0.0  # offline: never reset on gaps
    poses = [frames[0].pose @ pipe.process(f.stamp, f.points).pose for f in frames]
    m = metrics.evaluate(np.stack([f.pose for f in frames]), np.stack(poses))
    assert m["rte_norm_mae_cm"] < 2.0 and m["rre_geodesic_mae_deg"] < 0.05 and m["ate_rmse_m"] < 0.05


def test_kiss_icp_loop_tracks_and_deskews_only_with_times():
    frames = make_frames(8)
    kiss = ScanToMapOdometry("kiss-icp")
    rels = np.stack([kiss.step(f.points, f.time) for f in frames])
    assert kiss._deskew is False  # no per-point times -> deskew off
    np.testing.assert_allclose(rels[0], np.eye(4), atol=1e-9)
    gt = metrics.relative_motions(np.stack([f.pose for f in frames]))
    err = metrics.pair_errors(rels[1:], gt)
    assert err.rte_m.max() < 0.03 and err.rre_deg.max() < 0.1

    timed = make_frames(2, with_time=True, distort=True)
    on, off = ScanToMapOdometry("kiss-icp"), ScanToMapOdometry("kiss-icp")
    on.step(timed[0].points, timed[0].time)
    off.step(timed[0].points, None)
    assert on._deskew is True and off._deskew is False
    with pytest.raises(ScanError):
        ScanToMapOdometry("kiss-icp").step(np.full((50, 3), np.nan, dtype=np.float32))


def _deskewed_third_scan(times_of) -> np.ndarray:
    """The third scan as KISS-ICP deskewed it: scans 0 and 1 are exact views (so its velocity estimate
    is the true motion), scan 2 is distorted by the ~1 m the LiDAR moves during its sweep."""
    frames = make_frames(2, with_time=True) + make_frames(3, with_time=True, distort=True)[2:]
    kiss = ScanToMapOdometry("kiss-icp")
    kiss.step(frames[0].points, times_of(frames[0]))
    seen = []
    register = kiss._odometry.register_frame
    kiss._odometry.register_frame = lambda points, stamps: seen.append(register(points, stamps)) or seen[-1]
    for f in frames[1:]:
        assert np.all(np.isfinite(kiss.step(f.points, times_of(f))))
    return np.asarray(seen[-1][0])  # register_frame returns (deskewed frame, registration source)


def test_kiss_icp_deskews_in_the_direction_of_the_sweep():
    """Deskewed with the per-point times, the distorted scan lands on the world from the pose at the
    end of its sweep (KISS-ICP's reference); times of the wrong sign, or none, leave it smeared."""
    from scipy.spatial import cKDTree

    from test_replay_world import make_world, vehicle_pose

    tree = cKDTree(make_world())
    end = vehicle_pose(2 + 0.0999 / 0.1)

    def residual(times_of) -> float:
        scan = _deskewed_third_scan(times_of)
        return float(np.median(tree.query(scan @ end[:3, :3].T + end[:3, 3])[0]))

    right = residual(lambda f: f.time)
    reversed_sign = residual(lambda f: np.float32(0.0999) - f.time)
    with_nan = residual(lambda f: np.where(np.arange(len(f.time)) % 50 == 0, np.float32(np.nan), f.time))
    assert right < 0.08, right  # the velocity estimate is good to a few cm
    assert reversed_sign > 2 * right and residual(lambda f: None) > 3 * right, (right, reversed_sign)
    assert with_nan < 0.08, with_nan  # a point without a time is taken at mid-sweep, not a NaN pose


def test_kiss_icp_is_deterministic():
    frames = make_frames(5)
    runs = []
    for _ in range(2):
        kiss = ScanToMapOdometry("kiss-icp")
        runs.append(np.stack([kiss.step(f.points) for f in frames]))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_constant_velocity_guess_helps_a_large_motion():
    """A 4 m jump is beyond the 1 m correspondence gate from identity; seeded with the previous
    motion, it converges."""
    frames = make_frames(9)
    pick = [frames[0], frames[4], frames[8]]  # two jumps of ~4.2 m
    with_cv = SmallGicpRegistrar(IcpConfig(constant_velocity=True))
    enc = [with_cv.encode(f.points) for f in pick]
    with_cv._guess = relative(pick[0].pose, pick[1].pose)  # as if the previous pair was solved
    r = with_cv.register(enc[1], enc[2])
    truth = relative(pick[1].pose, pick[2].pose)
    assert np.linalg.norm(r.translation - truth[:3, 3]) < 0.03
    no_cv = SmallGicpRegistrar(IcpConfig(constant_velocity=False))
    r0 = no_cv.register(enc[1], enc[2])
    assert np.linalg.norm(r0.translation - truth[:3, 3]) > 0.5
