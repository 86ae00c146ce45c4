"""Metrics against hand-computed values on tiny trajectories."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointdifformer_ros.evaluation import metrics
from pointdifformer_ros.geometry import make_pose


def chain(steps: list[np.ndarray]) -> np.ndarray:
    """Absolute poses from relative steps, starting at identity."""
    poses = [np.eye(4)]
    for s in steps:
        poses.append(poses[-1] @ s)
    return np.stack(poses)


def step(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw_rad: float = 0.0) -> np.ndarray:
    return make_pose(Rotation.from_euler("z", yaw_rad).as_matrix(), [x, y, z])


def wiggly_gt(n: int = 30) -> np.ndarray:
    rng = np.random.default_rng(3)
    return chain([make_pose(Rotation.from_rotvec(rng.normal(0, 0.02, 3)).as_matrix(),
                            [1.0 + rng.normal(0, 0.1), rng.normal(0, 0.1), rng.normal(0, 0.02)])
                  for _ in range(n - 1)])


def test_identity_estimate_gives_zero_errors_and_full_recall():
    gt = wiggly_gt()
    m = metrics.evaluate(gt, gt.copy())
    assert m["frames"] == 30 and m["pairs"] == 29
    for key in ("rte_mae_cm", "rte_rmse_cm", "rre_mae_deg", "rre_rmse_deg", "rte_norm_rmse_cm",
                "rre_geodesic_rmse_deg", "ate_rmse_m"):
        assert m[key] == pytest.approx(0.0, abs=1e-6), key
    assert m["rr_5deg_2m"] == 1.0 and m["rr_1deg_0p3m"] == 1.0
    assert m["kitti_t_rel_pct"] is None and m["kitti_r_rel_deg_per_100m"] is None  # < 100 m
    assert set(metrics.METRIC_KEYS) - set(m) == {"ms_per_scan_mean", "ms_per_scan_p95", "hz", "peak_mem_mb"}


def test_pure_translation_error_per_component_and_norm():
    gt = chain([step(x=1.0)] * 10)
    est = chain([step(x=1.1)] * 10)  # 10 cm too far on x every pair
    m = metrics.evaluate(gt, est)
    # per-component (authors' convention): errors (10, 0, 0) cm averaged over the 3 axes
    assert m["rte_mae_cm"] == pytest.approx(10.0 / 3.0)
    assert m["rte_rmse_cm"] == pytest.approx(math.sqrt(100.0 / 3.0))
    assert m["tx_mae_cm"] == pytest.approx(10.0) and m["ty_mae_cm"] == pytest.approx(0.0)
    assert m["rte_norm_mae_cm"] == pytest.approx(10.0) and m["rte_norm_rmse_cm"] == pytest.approx(10.0)
    assert m["rre_mae_deg"] == pytest.approx(0.0, abs=1e-9)
    assert m["rr_5deg_2m"] == 1.0 and m["rr_1deg_0p3m"] == 1.0


def test_known_rotation_drift_and_recall_thresholds():
    gt = chain([step(x=1.0)] * 8)
    est = chain([step(x=1.0, yaw_rad=math.radians(2.0))] * 8)  # 2 deg extra yaw every pair
    m = metrics.evaluate(gt, est)
    assert m["rre_mae_deg"] == pytest.approx(2.0 / 3.0)  # yaw 2, pitch 0, roll 0
    assert m["rre_rmse_deg"] == pytest.approx(2.0 / math.sqrt(3.0))
    assert m["yaw_mae_deg"] == pytest.approx(2.0)
    assert m["rre_geodesic_mae_deg"] == pytest.approx(2.0)
    assert m["rte_mae_cm"] == pytest.approx(0.0, abs=1e-9)  # the relative translations agree
    assert m["rr_5deg_2m"] == 1.0 and m["rr_1deg_0p3m"] == 0.0  # 2 deg: within 5, not within 1
    # translation beyond 2 m fails even the loose recall
    e = metrics.pair_metrics(metrics.pair_errors(step(x=3.5)[None], step(x=1.0)[None]))
    assert e["rr_5deg_2m"] == 0.0


def test_euler_differences_wrap_across_180_degrees():
    est = step(yaw_rad=math.radians(179.0))[None]
    gt = step(yaw_rad=math.radians(-179.0))[None]
    err = metrics.pair_errors(est, gt)
    assert abs(err.euler_deg[0, 0]) == pytest.approx(2.0)
    assert err.rre_deg[0] == pytest.approx(2.0)


def _devkit_reference(n_frames: int, per_frame_error) -> list[float]:
    """Hand-enumerated devkit segments on a 1 m/frame straight line: the last frame of a segment
    of length L starting at f is f + L + 1 (the first whose distance *exceeds* f + L)."""
    values = []
    for first in range(0, n_frames, 10):
        for length in metrics.KITTI_LENGTHS:
            last = first + int(length) + 1
            if last < n_frames:
                values.append(per_frame_error * (last - first) / length)
    return values


def test_kitti_devkit_translation_drift_constant_scale_error():
    n = 1000  # 999 m: every segment length 100..800 m occurs
    gt = chain([step(x=1.0)] * (n - 1))
    est = chain([step(x=1.01)] * (n - 1))  # 1 % scale error
    rows = metrics.kitti_devkit_errors(gt, est)
    expected = _devkit_reference(n, 0.01)
    assert len(rows) == len(expected)
    assert set(rows[:, 1]) == set(metrics.KITTI_LENGTHS)
    t_rel, r_rel = metrics.kitti_drift(gt, est)
    assert t_rel == pytest.approx(100.0 * np.mean(expected), rel=1e-9)
    assert t_rel > 1.0  # (L+1)/L > 1: the devkit's segments are one frame longer than L
    assert r_rel == pytest.approx(0.0, abs=1e-6)


def test_kitti_devkit_rotation_drift_in_degrees_per_100m():
    n = 900
    omega = 1e-3  # rad of extra yaw per frame
    gt = chain([step(x=1.0)] * (n - 1))
    est = chain([step(x=1.0, yaw_rad=omega)] * (n - 1))
    _, r_rel = metrics.kitti_drift(gt, est)
    expected_rad_per_m = np.mean(_devkit_reference(n, omega))
    assert r_rel == pytest.approx(expected_rad_per_m * 180.0 / math.pi * 100.0, rel=1e-9)


def test_kitti_devkit_needs_100m():
    gt = chain([step(x=1.0)] * 100)  # exactly 100 m: no frame exceeds first + 100
    assert metrics.kitti_drift(gt, gt) == (None, None)
    gt = chain([step(x=1.0)] * 101)
    assert len(metrics.kitti_devkit_errors(gt, gt)) == 1


def evo_errors(ref, est) -> tuple[float, float, float]:
    """evo's APE RMSE (m) after SE(3) alignment, and its RPE RMSE over consecutive frames: translation
    (cm) and rotation angle (deg)."""
    import copy

    from evo.core import metrics as evo_metrics

    aligned = copy.deepcopy(est)
    aligned.align(ref, correct_scale=False)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, aligned))
    rpe = {}
    for relation in (evo_metrics.PoseRelation.translation_part, evo_metrics.PoseRelation.rotation_angle_deg):
        metric = evo_metrics.RPE(relation, delta=1, delta_unit=evo_metrics.Unit.frames, all_pairs=False)
        metric.process_data((ref, est))
        rpe[relation] = metric.get_statistic(evo_metrics.StatisticsType.rmse)
    return (ape.get_statistic(evo_metrics.StatisticsType.rmse),
            100 * rpe[evo_metrics.PoseRelation.translation_part], rpe[evo_metrics.PoseRelation.rotation_angle_deg])


def _path(poses: np.ndarray):
    from evo.core.trajectory import PosePath3D

    return PosePath3D(poses_se3=list(poses))


def test_ate_and_pair_errors_agree_with_evo():
    """An independent implementation (evo's APE with SE(3) alignment and RPE over consecutive frames)."""
    gt = wiggly_gt(40)
    rng = np.random.default_rng(5)
    noisy = [make_pose(Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix(), rng.normal(0, 0.05, 3))
             for _ in range(39)]
    est = chain([s @ n for s, n in zip(metrics.relative_motions(gt), noisy)])
    m = metrics.evaluate(gt, est)
    ate, rte_cm, rre_deg = evo_errors(_path(gt), _path(est))
    assert m["ate_rmse_m"] > 0.05  # the drift is real
    assert m["ate_rmse_m"] == pytest.approx(ate, rel=1e-9)
    assert m["rte_norm_rmse_cm"] == pytest.approx(rte_cm, rel=1e-9)
    assert m["rre_geodesic_rmse_deg"] == pytest.approx(rre_deg, rel=1e-9)


def test_kitti_devkit_translation_drift_on_a_turning_trajectory():
    """1 % scale error on a 20 m circle, 1 m of arc per frame: a segment's error is 1 % of its
    chord 2R |sin(n / 2R)| (n frames apart), not of its length; by hand, segments of L = 100 m
    (n = 101) start at frames 0, 10, ..., 110 and of 200 m (n = 201) at 0 and 10 in 221 frames."""
    radius = 20.0
    angle = np.arange(221) / radius
    gt = np.stack([make_pose(Rotation.from_euler("z", a).as_matrix(), [radius * np.sin(a), radius * (1 - np.cos(a)), 0])
                   for a in angle])
    est = gt.copy()
    est[:, :3, 3] *= 1.01

    def chord(n: int) -> float:
        return 2 * radius * abs(math.sin(n / (2 * radius)))

    expected = [0.01 * chord(101) / 100] * 12 + [0.01 * chord(201) / 200] * 2
    rows = metrics.kitti_devkit_errors(gt, est)
    assert sorted(rows[:, 1].tolist()) == [100.0] * 12 + [200.0] * 2
    t_rel, r_rel = metrics.kitti_drift(gt, est)
    assert t_rel == pytest.approx(100 * np.mean(expected), rel=1e-9)
    assert t_rel == pytest.approx(0.2254, abs=1e-4)  # chords of 23.13 m and 38.05 m: far below a straight 1 %
    assert r_rel == pytest.approx(0.0, abs=1e-5)  # arccos of a trace within rounding of 3


def test_ate_removes_rigid_offset_but_not_zero_mean_noise():
    gt = wiggly_gt()
    offset = make_pose(Rotation.from_euler("xyz", [3, -2, 40], degrees=True).as_matrix(), [5, -7, 1])
    assert metrics.ate_rmse(gt, offset @ gt) == pytest.approx(0.0, abs=1e-9)
    # L-shaped ground truth, est displaced +-d along z with no correlation to x or y: ATE = d
    pts = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0]], dtype=float)
    d = 0.1
    gt = np.stack([make_pose(np.eye(3), p) for p in pts])
    est = np.stack([make_pose(np.eye(3), p + [0, 0, s * d]) for p, s in zip(pts, [1, -1, 1, -1])])
    assert metrics.ate_rmse(gt, est) == pytest.approx(d, rel=1e-9)


def test_umeyama_recovers_a_known_transform():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    truth = make_pose(Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix(), [1.0, 2.0, -3.0])
    dst = src @ truth[:3, :3].T + truth[:3, 3]
    np.testing.assert_allclose(metrics.umeyama_se3(src, dst), truth, atol=1e-12)


def test_runtime_stats():
    s = metrics.runtime_stats(np.array([10.0, 20.0, 30.0, 40.0]), 123.0)
    assert s["ms_per_scan_mean"] == 25.0
    assert s["ms_per_scan_p95"] == pytest.approx(38.5)  # linear interpolation at rank 2.85
    assert s["hz"] == pytest.approx(40.0)
    assert s["peak_mem_mb"] == 123.0
    assert metrics.runtime_stats(np.array([]))["hz"] is None


def test_peak_memory_sees_a_block_allocation():
    with metrics.PeakMemory() as big:
        block = np.ones(200 * 2**20 // 8)  # 200 MiB
        block[::4096] = 2.0
        del block
    assert big.peak_mb is not None and big.peak_mb > 200
    try:
        open("/proc/self/clear_refs", "w").close()
    except OSError:
        pytest.skip("no per-block peak reset on this system (lifetime peak only)")
    with metrics.PeakMemory() as small:
        np.ones(1000).sum()
    assert small.peak_mb < big.peak_mb - 150  # each block gets its own peak


def test_mismatched_lengths_are_rejected():
    gt = wiggly_gt(5)
    with pytest.raises(ValueError):
        metrics.evaluate(gt, gt[:4])


def test_motion_fit_exposes_a_model_that_predicts_a_typical_motion():
    speeds = np.linspace(0.0, 1.5, 30)  # stop-and-go: 0 to 1.5 m per scan
    gt = np.cumsum(np.r_[0.0, speeds])
    gt_poses = np.stack([make_pose(np.eye(3), [x, 0.0, 0.0]) for x in gt])
    exact = metrics.evaluate(gt_poses, gt_poses)
    assert exact["tx_bias_cm"] == pytest.approx(0.0, abs=1e-9) and exact["tx_corr"] == pytest.approx(1.0)
    # "1 m forward, whatever happened", with a little noise
    guess = np.cumsum(np.r_[0.0, 1.0 + 0.05 * np.sin(np.arange(30) * 2.1)])
    prior = metrics.evaluate(gt_poses, np.stack([make_pose(np.eye(3), [x, 0.0, 0.0]) for x in guess]))
    assert prior["tx_bias_cm"] == pytest.approx(100 * (1.0 - speeds.mean()), abs=2.0)
    assert abs(prior["tx_corr"]) < 0.3
    constant = np.stack([make_pose(np.eye(3), [0.8 * k, 0.0, 0.0]) for k in range(31)])
    assert metrics.evaluate(constant, constant)["tx_corr"] is None  # no spread in the true motion


def _perturbed_pairs(covariance: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Estimates and true motions whose errors log(T_gt T_est^-1) are drawn from N(0, covariance)."""
    from pointdifformer_ros.geometry import se3_exp

    rng = np.random.default_rng(seed)
    est = np.stack([make_pose(Rotation.from_rotvec([0, 0, rng.uniform(-0.2, 0.2)]).as_matrix(),
                              [rng.uniform(0.5, 1.5), rng.normal(0, 0.1), 0.0]) for _ in range(n)])
    errors = rng.multivariate_normal(np.zeros(6), covariance, size=n)
    return est, np.stack([se3_exp(e) @ t for e, t in zip(errors, est)])


def test_a_calibrated_covariance_gives_nees_6_and_an_overconfident_one_more():
    """Errors drawn from the covariance itself (a left perturbation, x y z rx ry rz, correlated) give the
    chi-square expectations; the same errors under a covariance 4x too small in translation do not."""
    a = np.random.default_rng(0).normal(size=(6, 6)) * 0.01
    covariance = a @ a.T + np.diag([1e-4] * 3 + [1e-6] * 3)
    est, gt = _perturbed_pairs(covariance, 4000, 1)
    c = metrics.covariance_consistency(est, gt, np.repeat(covariance[None], len(est), axis=0))
    assert abs(c["nees_mean"] - 6) < 0.25 and abs(c["nees_within_95"] - 0.95) < 0.015 and c["pairs"] == 4000
    assert abs(c["nees_translation_mean"] - 3) < 0.15 and abs(c["nees_rotation_mean"] - 3) < 0.15
    shrunk = covariance.copy()
    shrunk[:3, :] /= 2
    shrunk[:, :3] /= 2  # translation std halved
    o = metrics.covariance_consistency(est, gt, np.repeat(shrunk[None], len(est), axis=0))
    assert o["nees_translation_mean"] > 10 and o["nees_within_95"] < 0.8
    assert abs(o["nees_rotation_mean"] - c["nees_rotation_mean"]) < 1e-9
    assert metrics.covariance_consistency(est[:0], gt[:0], np.zeros((0, 6, 6)))["nees_mean"] is None
