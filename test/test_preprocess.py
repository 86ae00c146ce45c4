"""Preprocessing: masks, voxel downsampling, sampling to N points, config validation."""
from __future__ import annotations

import numpy as np
import pytest

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.preprocess import (
    PreprocessConfig,
    preprocess,
    range_mask,
    sample_indices,
    valid_mask,
    voxel_downsample,
)


def reference_voxel(points: np.ndarray, voxel: float) -> np.ndarray:
    """Slow, obvious voxel downsampling: nearest to the centroid, lowest index on (float32) ties."""
    groups: dict[tuple[int, ...], list[int]] = {}
    for i, p in enumerate(points):
        groups.setdefault(tuple(np.floor(p / voxel).astype(np.int64)), []).append(i)
    picked = []
    for members in groups.values():
        centroid = points[members].mean(axis=0)
        dist = [np.float32(np.sum((points[i] - centroid) ** 2)) for i in members]
        picked.append(members[int(np.argmin(dist))])
    return np.array(sorted(picked))


def test_config_defaults_and_validation():
    cfg = PreprocessConfig()
    assert (cfg.min_range, cfg.max_range, cfg.voxel_size, cfg.num_points, cfg.min_points) == (2.0, 80.0, 0.3, 512, 100)
    assert PreprocessConfig(voxel_size=0).voxel_size == 0


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"min_range": -1.0}, "min_range"),
        ({"max_range": float("nan")}, "max_range"),
        ({"voxel_size": -0.1}, "voxel_size"),
        ({"voxel_size": "0.3"}, "voxel_size"),
        ({"min_range": 10.0, "max_range": 5.0}, "max_range"),
        ({"num_points": 0}, "num_points"),
        ({"num_points": 1024.0}, "num_points"),
        ({"min_points": True}, "min_points"),
    ],
)
def test_config_rejects_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(UserError, match=field) as info:
        PreprocessConfig(**kwargs)
    assert "\n" not in str(info.value)


def test_valid_mask_drops_nan_inf_and_zero_returns():
    pts = np.array(
        [[1, 2, 3], [np.nan, 0, 0], [0, np.inf, 1], [0, 0, 0], [0, 0, -1e-30], [-np.inf, 1, 1]],
        dtype=np.float32,
    )
    np.testing.assert_array_equal(valid_mask(pts), [True, False, False, False, True, False])


def test_range_mask_is_inclusive_and_ignores_extra_columns():
    pts = np.array([[1, 0, 0, 9], [0, 2, 0, 9], [0, 0, 5, 9], [3, 4, 0, 9], [0, 0, 5.01, 9]], dtype=np.float32)
    np.testing.assert_array_equal(range_mask(pts, 2.0, 5.0), [False, True, True, True, False])


def test_voxel_downsample_hand_made():
    pts = np.array(
        [
            [0.125, 0.125, 0.125],  # voxel (0,0,0) with the next two; centroid (0.25, 0.25, 0.25)
            [0.375, 0.375, 0.375],
            [0.25, 0.25, 0.25],  # exactly at the centroid -> the representative
            [-0.25, 0.5, 0.5],  # voxel (-1,0,0): negative coordinates are their own voxel
            [2.5, 2.5, 2.5],  # voxel (5,5,5), alone
            [1.125, 0.25, 0.25],  # voxel (2,0,0): two points tied around the centroid ...
            [1.375, 0.25, 0.25],  # ... the lower index wins
        ]
    )
    np.testing.assert_array_equal(voxel_downsample(pts, 0.5), [2, 3, 4, 5])
    np.testing.assert_array_equal(voxel_downsample(pts[[6, 5]], 0.5), [0])  # tie -> lowest index again
    assert voxel_downsample(np.zeros((0, 3)), 0.5).shape == (0,)
    with pytest.raises(ValueError):
        voxel_downsample(pts, 0.0)


def test_voxel_downsample_matches_reference_one_point_per_voxel():
    rng = np.random.default_rng(7)
    pts = rng.uniform(-3, 3, size=(400, 3))
    got = voxel_downsample(pts, 0.75)
    np.testing.assert_array_equal(got, reference_voxel(pts, 0.75))
    cells = np.floor(pts / 0.75).astype(np.int64)
    assert len(np.unique(cells[got], axis=0)) == len(got) == len(np.unique(cells, axis=0))
    perm = rng.permutation(len(pts))
    np.testing.assert_array_equal(voxel_downsample(pts[perm], 0.75), reference_voxel(pts[perm], 0.75))


def test_voxel_downsample_sparse_extent_fallback():
    # Extent of ~1e18 voxels: too large to pack into one int64 key, takes the lexsort path.
    pts = np.array([[0.0, 0.0, 0.0], [1e15, 0.0, 0.0], [0.0004, 0.0, 0.0], [1e15, 1e15, 1e15], [0.0001, 0.0, 0.0]])
    np.testing.assert_array_equal(voxel_downsample(pts, 1e-3), reference_voxel(pts, 1e-3))


def test_sample_indices_enough_points():
    a = sample_indices(5000, 1024, seed=3)
    assert a.shape == (1024,) and len(np.unique(a)) == 1024 and a.min() >= 0 and a.max() < 5000
    np.testing.assert_array_equal(a, sample_indices(5000, 1024, seed=3))
    assert not np.array_equal(a, sample_indices(5000, 1024, seed=4))
    np.testing.assert_array_equal(sample_indices(10, 10, seed=0), np.arange(10))


def test_sample_indices_fewer_points_keeps_all_and_duplicates():
    a = sample_indices(300, 1024, seed=1)
    assert a.shape == (1024,)
    counts = np.bincount(a, minlength=300)
    assert counts.min() >= 1 and counts.sum() == 1024  # every point at least once
    np.testing.assert_array_equal(a, sample_indices(300, 1024, seed=1))
    with pytest.raises(ScanError):
        sample_indices(0, 10, seed=0)


def synthetic_scan(n: int = 20000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    pts = (direction * rng.uniform(0.5, 100.0, size=(n, 1))).astype(np.float32)
    pts[::97] = np.nan
    pts[1::89] = 0.0
    pts[2::83, 1] = np.inf
    return pts


def test_preprocess_shape_determinism_and_range():
    pts = synthetic_scan()
    cfg = PreprocessConfig(num_points=1024)
    out = preprocess(pts, cfg, seed=0)
    assert out.shape == (1024, 3) and out.dtype == np.float32 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, preprocess(pts, cfg, seed=0))
    assert not np.array_equal(out, preprocess(pts, cfg, seed=1))
    r = np.linalg.norm(out, axis=1)
    assert np.isfinite(out).all() and r.min() >= 2.0 - 1e-5 and r.max() <= 80.0 + 1e-4
    # Every output point is an input point; with enough voxels, none repeats.
    assert len(np.unique(out, axis=0)) == 1024
    assert set(map(tuple, out)).issubset(set(map(tuple, pts)))


def test_preprocess_equals_masks_without_voxels():
    pts = synthetic_scan(3000)
    expected = pts[valid_mask(pts) & range_mask(pts, 2.0, 80.0)]
    cfg = PreprocessConfig(voxel_size=0, num_points=len(expected), min_points=1)
    np.testing.assert_array_equal(preprocess(pts, cfg, seed=5), expected)


def test_preprocess_with_fewer_points_than_requested_duplicates():
    pts = synthetic_scan(400)
    cfg = PreprocessConfig(voxel_size=0.0, num_points=1024, min_points=50)
    out = preprocess(pts, cfg, seed=2)
    assert out.shape == (1024, 3)
    kept = pts[valid_mask(pts) & range_mask(pts, 2.0, 80.0)]
    assert len(np.unique(out, axis=0)) == len(kept)  # all kept points present, the rest duplicates


def test_preprocess_below_min_points_raises():
    pts = synthetic_scan(400)
    kept = int((valid_mask(pts) & range_mask(pts, 2.0, 80.0)).sum())
    cfg = PreprocessConfig(voxel_size=0.0, min_points=kept + 1)
    with pytest.raises(ScanError, match=f"scan has {kept} valid points after filtering, fewer than min_points={kept + 1}"):
        preprocess(pts, cfg, seed=0)
    with pytest.raises(ScanError, match="shape"):
        preprocess(np.zeros((10, 2), np.float32), PreprocessConfig(), seed=0)
    with pytest.raises(ScanError, match="scan has 0 valid points"):
        preprocess(np.zeros((500, 3), np.float32), PreprocessConfig(), seed=0)


def test_preprocess_real_kitti_scan(kitti_root):
    scan = np.fromfile(kitti_root / "sequences" / "00" / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    cfg = PreprocessConfig(num_points=1024)
    out = preprocess(scan, cfg, seed=0)  # (N, 4) input: intensity column ignored
    assert out.shape == (1024, 3)
    np.testing.assert_array_equal(out, preprocess(scan[:, :3].copy(), cfg, seed=0))
    xyz = scan[:, :3]
    voxels = voxel_downsample(xyz[valid_mask(xyz) & range_mask(xyz, 2.0, 80.0)], 0.3)
    assert 5000 < len(voxels) < len(scan) // 2  # downsampling did reduce a dense scan
    assert len(np.unique(out, axis=0)) == 1024
