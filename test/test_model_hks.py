"""Heat kernel signature: contract, invariances, and accuracy of the fast route against a dense eigendecomposition."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointdifformer_ros.model.config import HKSConfig, ModelConfig
from pointdifformer_ros.model.hks import compare_methods, heat_kernel_signature, knn_laplacian


def _scene(n: int = 600, seed: int = 0) -> np.ndarray:
    """Points on a ground plane, two walls and a pole, like a small LiDAR scene."""
    rng = np.random.default_rng(seed)
    k = n // 4
    ground = np.c_[rng.uniform(-20, 20, (k, 2)), rng.normal(0, 0.02, k)]
    wall1 = np.c_[rng.uniform(-20, 20, k), np.full(k, 8.0) + rng.normal(0, 0.02, k), rng.uniform(0, 3, k)]
    wall2 = np.c_[np.full(k, -6.0) + rng.normal(0, 0.02, k), rng.uniform(-20, 20, k), rng.uniform(0, 3, k)]
    m = n - 3 * k
    theta = rng.uniform(0, 2 * np.pi, m)
    pole = np.c_[3 + 0.2 * np.cos(theta), 2 + 0.2 * np.sin(theta), rng.uniform(0, 4, m)]
    return np.concatenate([ground, wall1, wall2, pole]).astype(np.float32)


def test_contract_and_determinism():
    cfg = ModelConfig()
    pts = _scene()
    h = heat_kernel_signature(pts, cfg)
    assert h.shape == (600, cfg.hks.num_times) and h.dtype == np.float32
    assert np.isfinite(h).all() and (h >= 0).all()
    np.testing.assert_allclose(h.mean(axis=0), 1.0, rtol=1e-5)  # heat-trace normalisation
    assert np.array_equal(h, heat_kernel_signature(pts.copy(), cfg))
    assert h.std(axis=0).max() > 0.1  # it does tell points apart


def test_invariant_under_rigid_motion_and_equivariant_under_permutation():
    cfg = ModelConfig()
    pts = _scene()
    h = heat_kernel_signature(pts, cfg)
    rot = Rotation.from_euler("zyx", [73, -12, 25], degrees=True).as_matrix()
    moved = (pts @ rot.T + np.array([40.0, -7.0, 3.0])).astype(np.float32)
    np.testing.assert_allclose(heat_kernel_signature(moved, cfg), h, rtol=1e-3, atol=1e-4)
    perm = np.random.default_rng(1).permutation(len(pts))
    np.testing.assert_allclose(heat_kernel_signature(pts[perm], cfg), h[perm], rtol=1e-3, atol=1e-4)


def test_fast_route_matches_full_dense_eigendecomposition():
    cfg = HKSConfig()
    result = compare_methods(_scene(1024), cfg, repeats=1)
    # the error includes truncation to m = 16 pairs
    assert result["shift_invert"]["max_rel_err"] < 1e-3
    assert result["eigsh"]["max_rel_err"] < 1e-3
    assert abs(result["shift_invert"]["max_abs_err"] - result["eigsh"]["max_abs_err"]) < 1e-6


def test_real_kitti_scan_accuracy(kitti_root):
    from pointdifformer_ros.preprocess import PreprocessConfig, preprocess

    raw = np.fromfile(kitti_root / "sequences" / "00" / "velodyne" / "000012.bin", dtype=np.float32).reshape(-1, 4)
    pts = preprocess(raw[:, :3], PreprocessConfig(num_points=1024), seed=0)
    result = compare_methods(pts, HKSConfig(), repeats=1)
    assert result["shift_invert"]["max_rel_err"] < 1e-3


@pytest.mark.parametrize("case", ["duplicates", "tiny", "disconnected", "line"])
def test_degenerate_scans_stay_finite(case):
    rng = np.random.default_rng(0)
    if case == "duplicates":  # preprocess pads small scans with repeated points
        base = rng.normal(size=(100, 3)).astype(np.float32)
        pts = np.concatenate([base, base[rng.integers(0, 100, 400)]])
    elif case == "tiny":
        pts = rng.normal(size=(12, 3)).astype(np.float32)
    elif case == "disconnected":  # far-apart clusters: several zero eigenvalues
        pts = np.concatenate([rng.normal(size=(50, 3)) + 1000 * i for i in range(6)]).astype(np.float32)
    else:
        pts = (np.linspace(0, 10, 300)[:, None] * np.array([[1.0, 2.0, 0.5]])).astype(np.float32)
    h = heat_kernel_signature(pts, HKSConfig())
    assert h.shape == (len(pts), 16) and np.isfinite(h).all()


def test_laplacian_is_symmetric_psd():
    lap = knn_laplacian(_scene(300).astype(np.float64), 10).toarray()
    np.testing.assert_allclose(lap, lap.T, atol=1e-12)
    assert np.linalg.eigvalsh(lap).min() > -1e-9
