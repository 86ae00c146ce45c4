"""Replay's pose graph (pose_graph.g2o) read back by GTSAM: the poses are the written trajectory, each factor
measures T_i^-1 T_j, and its noise is the published covariance as GTSAM's BetweenFactor<Pose3> means it.

The expected noise covariance comes from GTSAM itself, not from the writer's formula: the Jacobian of the
factor's own error with respect to the pipeline's perturbation (left, previous frame, x y z rx ry rz),
by central differences, maps the published covariance S to J S J^T.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointdifformer_ros import cli
from pointdifformer_ros.datasets.kitti import write_kitti_sequence
from pointdifformer_ros.evaluation import replay as replay_module
from pointdifformer_ros.evaluation.posegraph import write_g2o
from pointdifformer_ros.geometry import invert, make_pose, se3_exp
from test_replay_world import make_frames

gtsam = pytest.importorskip("gtsam")


def read_graph(path: Path) -> tuple[dict[int, np.ndarray], list[object]]:
    """Poses by id and the BetweenFactorPose3s of a g2o file, as GTSAM reads them."""
    graph, initial = gtsam.readG2o(str(path), True)
    poses = {int(k): initial.atPose3(k).matrix() for k in initial.keys()}
    return poses, [graph.at(i) for i in range(graph.size())]


def gtsam_covariance(factor: object, pose_i: np.ndarray, relative: np.ndarray, covariance: np.ndarray,
                     h: float = 1e-6) -> np.ndarray:
    """J S J^T, J the derivative of the factor's error at T_j = T_i exp(xi) Z along the pipeline's xi."""
    key_i, key_j = factor.keys()

    def error(xi: np.ndarray) -> np.ndarray:
        values = gtsam.Values()
        values.insert(key_i, gtsam.Pose3(pose_i))
        values.insert(key_j, gtsam.Pose3(pose_i @ se3_exp(xi) @ relative))
        return factor.unwhitenedError(values)

    jac = np.column_stack([(error(h * e) - error(-h * e)) / (2 * h) for e in np.eye(6)])
    return jac @ covariance @ jac.T


def check_graph(path: Path, ids: np.ndarray, poses: np.ndarray, covariances: list[np.ndarray | None]) -> None:
    """The g2o file holds these poses and one factor per linked pair, with the published covariance."""
    read, factors = read_graph(path)
    linked = [k for k in range(1, len(poses)) if covariances[k] is not None]
    assert sorted(read) == sorted(ids.tolist()) and len(factors) == len(linked)
    for i, pose in zip(ids, poses):
        np.testing.assert_allclose(read[int(i)], pose, atol=1e-9)
    for factor, k in zip(factors, linked):
        assert list(factor.keys()) == [ids[k - 1], ids[k]]
        relative = invert(poses[k - 1]) @ poses[k]
        np.testing.assert_allclose(factor.measured().matrix(), relative, atol=1e-9)
        expected = gtsam_covariance(factor, poses[k - 1], relative, covariances[k])
        np.testing.assert_allclose(factor.noiseModel().covariance(), expected, rtol=1e-5,
                                   atol=1e-7 * np.abs(expected).max())


def random_covariance(rng: np.random.Generator) -> np.ndarray:
    """Anisotropic, strongly correlated, translation and rotation coupled."""
    a = rng.normal(size=(6, 6)) * np.array([0.3, 0.05, 0.01, 0.02, 0.004, 0.001])[:, None]
    return a @ a.T + np.diag([1e-4, 4e-4, 9e-4, 1e-6, 4e-6, 9e-6])


def test_writer_converts_the_published_covariance(tmp_path):
    rng = np.random.default_rng(7)
    steps = [make_pose(Rotation.from_rotvec(rng.normal(size=3) * 0.6).as_matrix(), rng.normal(size=3) * 2.0)
             for _ in range(5)]
    poses = np.stack([make_pose(Rotation.from_rotvec([0.1, -0.2, 1.0]).as_matrix(), [5.0, -3.0, 1.0])])
    for step in steps:
        poses = np.concatenate([poses, (poses[-1] @ step)[None]])
    covariances: list[np.ndarray | None] = [None, *(random_covariance(rng) for _ in steps)]
    covariances[3] = None  # scan 3 starts a new chain: no factor 2 -> 3
    ids = np.array([10, 11, 12, 14, 15, 16])  # frame numbers, 13 skipped
    path = tmp_path / "pose_graph.g2o"
    write_g2o(path, ids, poses, covariances)
    check_graph(path, ids, poses, covariances)

    # the check has teeth: the published covariance merely reordered (left perturbation kept), or converted
    # to the right perturbation but left in ROS order, is far from what GTSAM's factor means
    _, factors = read_graph(path)
    swap = np.r_[3:6, 0:3]
    for factor, k in zip(factors, [1, 2, 4, 5]):
        cov = factor.noiseModel().covariance()
        relative = invert(poses[k - 1]) @ poses[k]
        right = gtsam_covariance(factor, poses[k - 1], relative, covariances[k])[np.ix_(swap, swap)]
        for wrong in (covariances[k][np.ix_(swap, swap)], right):
            assert np.abs(cov - wrong).max() > 0.1 * np.abs(cov).max()


def test_writer_rejects_a_covariance_without_information(tmp_path):
    poses = np.stack([np.eye(4), make_pose(np.eye(3), [1.0, 0, 0])])
    with pytest.raises(ValueError, match="not positive definite"):
        write_g2o(tmp_path / "g.g2o", np.arange(2), poses, [None, np.diag([1.0, 1, 1, 1, 1, 0])])
    assert not list(tmp_path.iterdir())


def test_a_reset_starts_a_new_chain():
    from pointdifformer_ros.evaluation.baselines import SmallGicpRegistrar, icp_pipeline_config
    from pointdifformer_ros.evaluation.runner import PipelineMethod, run_method

    frames = [dataclasses.replace(f, stamp=f.stamp + (5.0 if i >= 2 else 0.0)) for i, f in enumerate(make_frames(5))]
    config = dataclasses.replace(icp_pipeline_config(), max_time_gap=1.0)
    method = PipelineMethod("icp", SmallGicpRegistrar(), config)
    run, _ = run_method(method, frames, progress=False)
    method.pipeline.close()
    assert run.indices == [0, 1, 3, 4] and "odometry reset" in run.skipped[0][1]
    assert [c is None for c in method.covariances] == [True, False, True, False]


def replay_capturing_runs(args: list[str], monkeypatch) -> dict:
    """Run ``pointdifformer replay`` and return its runs (with the published covariances)."""
    captured = {}

    def spy(*a, **k):
        captured["runs"], gt, stats = real(*a, **k)
        return captured["runs"], gt, stats

    real = replay_module.run_all
    monkeypatch.setattr(replay_module, "run_all", spy)
    assert cli.main(["replay", *map(str, args), "--no-progress"]) == 0
    return captured["runs"]


def check_replay_graph(out: Path, runs: dict, name: str, prefix: str = "") -> int:
    run = runs[name]
    path = out / f"{prefix}pose_graph.g2o"
    trajectory = np.loadtxt(out / f"{prefix}trajectory_tum.txt")
    np.testing.assert_allclose(trajectory[:, 0], run.stamps)
    check_graph(path, np.asarray(run.indices), np.stack(run.poses), run.covariances)
    read, factors = read_graph(path)
    written = np.stack([read[i] for i in sorted(read)])
    np.testing.assert_allclose(written[:, :3, 3], trajectory[:, 1:4], atol=1e-9)
    quats = Rotation.from_matrix(written[:, :3, :3]).as_quat()
    assert np.abs(np.abs(np.einsum("ij,ij->i", quats, trajectory[:, 4:8])) - 1).max() < 1e-9
    return len(factors)


def test_replay_writes_the_pose_graph(tmp_path, monkeypatch):
    """The map refinement without a model (its GICP covariances) and the ICP baseline (quality-based)."""
    root = tmp_path / "kitti"
    write_kitti_sequence(root, make_frames(8), sequence="07")
    out = tmp_path / "run"
    runs = replay_capturing_runs([root, "--sequence", "07", "--initial-guess", "velocity", "--baseline", "icp",
                                  "--baseline", "kiss-icp", "--out", out], monkeypatch)
    assert check_replay_graph(out, runs, "pointdifformer") == 7
    assert check_replay_graph(out, runs, "icp", "icp_") == 7
    assert not (out / "kiss-icp_pose_graph.g2o").exists()  # no published covariance


def test_replay_kitti_pose_graph(kitti_root, tmp_path, monkeypatch):
    """The shipped model with the map refinement on the 16 real KITTI scans."""
    out = tmp_path / "run"
    runs = replay_capturing_runs([kitti_root, "--sequence", "00", "--out", out], monkeypatch)
    read, factors = read_graph(out / "pose_graph.g2o")
    assert len(read) == 16 and len(factors) == 15
    assert check_replay_graph(out, runs, "pointdifformer") == 15
