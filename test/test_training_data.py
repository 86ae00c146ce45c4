"""Training data: pair ground truth, single-scan pairs, seeded items, sampler sharding/resume, cache, augmentation."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointdifformer_ros.datasets.base import Frame
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import invert, make_pose, transform_points
from pointdifformer_ros.model.config import ModelConfig
from pointdifformer_ros.model.hks import heat_kernel_signature
from pointdifformer_ros.preprocess import PreprocessConfig, preprocess
from pointdifformer_ros.training import data as tdata
from pointdifformer_ros.training.augment import augment_scan, rain_clutter, random_crop_box
from pointdifformer_ros.training.config import (
    AugmentConfig,
    CropAug,
    MotionConfig,
    NoiseAug,
    RainAug,
    SingleScanConfig,
    SourceSpec,
)


# ---------------------------------------------------------------- a tiny synthetic world (shared with other tests)


def synthetic_world(seed: int = 0) -> np.ndarray:
    """Static structured points: ground, two facades with gaps, boxes, poles (world frame, metres)."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-40, 60, 8000), rng.uniform(-12, 12, 8000), np.full(8000, -1.7)]
    walls = []
    for y in (-11.0, 12.0):
        x = rng.uniform(-40, 60, 5000)
        x = x[(x % 17) > 3]  # gaps between buildings
        walls.append(np.c_[x, np.full(len(x), y), rng.uniform(-1.7, 6, len(x))])
    boxes = []
    for cx, cy in rng.uniform([-30, -8], [50, 8], (12, 2)):
        size = rng.uniform(1, 3, 3)
        p = rng.uniform(-0.5, 0.5, (300, 3))
        face = rng.integers(3, size=300)
        p[np.arange(300), face] = np.sign(p[np.arange(300), face]) * 0.5
        boxes.append(p * size + [cx, cy, -1.7 + size[2] / 2])
    poles = [np.c_[np.full(80, x), np.full(80, y), np.linspace(-1.7, 4, 80)]
             for x, y in rng.uniform([-30, -9], [50, 9], (10, 2))]
    world = np.concatenate([ground, *walls, *boxes, *poles])
    return (world + rng.normal(0, 0.01, world.shape)).astype(np.float64)


def synthetic_poses(frames: int, step: float = 0.8, yaw_rate_deg: float = 1.5) -> np.ndarray:
    poses = []
    for k in range(frames):
        r = Rotation.from_euler("z", yaw_rate_deg * k, degrees=True).as_matrix()
        poses.append(make_pose(r, [step * k, 0.05 * k, 0.01 * k]))
    return np.stack(poses)


def synthetic_frames(frames: int = 6, seed: int = 0, **pose_kw) -> list[Frame]:
    world = synthetic_world(seed)
    out = []
    for k, pose in enumerate(synthetic_poses(frames, **pose_kw)):
        local = transform_points(invert(pose), world)
        keep = np.linalg.norm(local, axis=1) < 45
        out.append(Frame(stamp=0.1 * k, points=local[keep].astype(np.float32), pose=pose))
    return out


def write_synthetic_kitti(root: Path, frames: int = 6, seed: int = 0, sequence: str = "00", **pose_kw) -> Path:
    from pointdifformer_ros.datasets.kitti import write_kitti_sequence

    write_kitti_sequence(root, synthetic_frames(frames, seed, **pose_kw), sequence=sequence)
    return root


SMALL = ModelConfig.small()


def _cached_from_points(points: np.ndarray, poses: np.ndarray, variants: int = 1) -> tdata.CachedSequence:
    """A cached sequence whose frames hold the same world points seen from each pose (exact correspondences)."""
    local = np.stack([transform_points(invert(p), points) for p in poses]).astype(np.float32)
    pts = np.repeat(local[:, None], variants, axis=1)
    hks = np.zeros(pts.shape[:3] + (4,), dtype=np.float32)
    return tdata.CachedSequence("syn", pts, hks, poses, np.arange(len(poses)) * 0.1)


# ---------------------------------------------------------------- pairs


def test_consecutive_pairs_follow_ref_equals_r_src_plus_t():
    world = np.random.default_rng(1).uniform(-20, 20, (64, 3))
    seq = _cached_from_points(world, synthetic_poses(5, step=1.3, yaw_rate_deg=4.0))
    ds = tdata.PairDataset([seq], gaps=(1, 3), train=False)
    assert len(ds) == 4 + 2
    for i in range(len(ds)):
        item = ds[i]
        r, t = item["rotation"].double().numpy(), item["translation"].double().numpy()
        pred = item["src_points"].double().numpy() @ r.T + t
        np.testing.assert_allclose(pred, item["ref_points"].double().numpy(), atol=2e-4)
    # src is the later scan: the vehicle drives +x, so the translation points forward
    assert ds[0]["translation"][0] > 1.0


def test_reversed_turned_and_offset_pairs_stay_consistent_and_remove_the_forward_prior():
    world = np.random.default_rng(4).uniform(-20, 20, (64, 3))
    seq = _cached_from_points(world, synthetic_poses(6, step=1.3, yaw_rate_deg=4.0))
    ds = tdata.PairDataset([seq], gaps=(1, 2), train=True, reverse_prob=0.5, pair_yaw_prob=0.5, pair_yaw_deg=180.0,
                           src_offset_prob=0.5, src_offset=(2.0, 2.0, 0.3), src_offset_yaw_deg=5.0)
    forward, headings = [], []
    for epoch in range(40):
        for i in range(len(ds)):
            item = ds[epoch * len(ds) + i]
            r, t = item["rotation"].double().numpy(), item["translation"].double().numpy()
            np.testing.assert_allclose(item["src_points"].double().numpy() @ r.T + t,
                                       item["ref_points"].double().numpy(), atol=5e-4)
            np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-6)
            forward.append(t[0])
            headings.append(np.degrees(np.arctan2(t[1], t[0])))
    forward, headings = np.array(forward), np.array(headings)
    assert 0.3 < np.mean(forward > 0) < 0.7  # as many backward as forward motions
    assert abs(np.mean(forward)) < 0.3  # plain pairs: +1.3 m or +2.6 m, always forward
    assert np.histogram(headings, bins=8, range=(-180, 180))[0].min() > 0  # every direction occurs
    plain = tdata.PairDataset([seq], gaps=(1, 2), train=True)
    assert all(plain[i]["translation"][0] > 1.0 for i in range(len(plain)))


def test_single_scan_pairs_use_paper_ranges_and_are_consistent():
    world = np.random.default_rng(2).uniform(-20, 20, (64, 3))
    seq = _cached_from_points(world, synthetic_poses(4), variants=1)
    cfg = SingleScanConfig(ratio=25.0)
    ds = tdata.PairDataset([seq], gaps=(1,), single_scan=cfg, seed=0, train=True)
    assert len(ds) == 3 + 100
    angles, trans = [], []
    for i in range(3, len(ds)):
        item = ds[i]
        r, t = item["rotation"].double().numpy(), item["translation"].double().numpy()
        np.testing.assert_allclose(item["src_points"].double().numpy() @ r.T + t,
                                   item["ref_points"].double().numpy(), atol=2e-4)
        angles.append(Rotation.from_matrix(r).as_euler("ZYX", degrees=True)[::-1])  # roll, pitch, yaw
        trans.append(t)
    angles, trans = np.array(angles), np.array(trans)
    assert np.all(np.abs(trans) <= [1.0, 2.0, 0.5]) and np.all(np.abs(trans).max(axis=0) > [0.7, 1.4, 0.35])
    assert np.all(angles >= -1e-6) and np.all(angles <= [5 + 1e-6, 5 + 1e-6, 30 + 1e-6])
    assert angles[:, 2].max() > 20


def test_single_scan_pairs_pair_two_different_samplings():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(2, 3, 32, 3)).astype(np.float32)  # 2 frames x 3 variants
    seq = tdata.CachedSequence("v", pts, np.zeros((2, 3, 32, 2), np.float32), synthetic_poses(2), np.zeros(2))
    ds = tdata.PairDataset([seq], single_scan=SingleScanConfig(ratio=10.0), train=True)
    for i in range(1, len(ds)):
        item = ds[i]
        ref = item["ref_points"].numpy()
        match = [np.allclose(ref, pts[f, v]) for f in range(2) for v in range(3)]
        assert sum(match) == 1
        r, t = item["rotation"].numpy(), item["translation"].numpy()
        back = item["src_points"].numpy() @ r.T + t
        assert not np.allclose(back, ref, atol=1e-3)  # another sampling of the same scan


def test_items_are_a_function_of_seed_epoch_and_index():
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(6, 4, 16, 3)).astype(np.float32)
    seq = tdata.CachedSequence("v", pts, rng.normal(size=(6, 4, 16, 2)).astype(np.float32), synthetic_poses(6),
                               np.zeros(6))
    ds = tdata.PairDataset([seq], single_scan=SingleScanConfig(ratio=1.0), seed=7)
    n = len(ds)
    again = tdata.PairDataset([seq], single_scan=SingleScanConfig(ratio=1.0), seed=7)
    for key in (0, 4, n - 1, 3 * n + 2):
        a, b = ds[key], again[key]
        assert all(np.array_equal(a[k], b[k]) for k in a)
    # another epoch draws other variants / transforms for at least some items
    differs = [not np.array_equal(ds[i]["src_points"], ds[n + i]["src_points"]) for i in range(n)]
    assert any(differs)
    other_seed = tdata.PairDataset([seq], single_scan=SingleScanConfig(ratio=1.0), seed=8)
    assert any(not np.array_equal(ds[i]["src_points"], other_seed[i]["src_points"]) for i in range(n))


def test_validation_pairs_use_the_clean_variant_and_max_pairs():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(30, 3, 16, 3)).astype(np.float32)
    seq = tdata.CachedSequence("v", pts, np.zeros((30, 3, 16, 2), np.float32), synthetic_poses(30), np.zeros(30))
    ds = tdata.PairDataset([seq], gaps=(1,), train=False, max_pairs=10)
    assert len(ds) == 10
    assert ds.pairs[0, 1] == 0 and ds.pairs[-1, 2] == 29
    for i in range(len(ds)):
        _, ref_i, src_i = ds.pairs[i]
        np.testing.assert_array_equal(ds[i]["ref_points"].numpy(), pts[ref_i, 0])


# ---------------------------------------------------------------- the global registrar's pairs (train_global.yaml)


def test_gap_pairs_cover_gaps_1_to_15_and_drop_those_moving_too_far():
    world = np.random.default_rng(6).uniform(-20, 20, (64, 3))
    seq = _cached_from_points(world, synthetic_poses(30, step=0.8, yaw_rate_deg=0.0))
    ds = tdata.PairDataset([seq], gaps=range(1, 16), train=True, max_translation=10.0)
    gaps = ds.pairs[:, 2] - ds.pairs[:, 1]
    moved = np.linalg.norm(seq.poses[ds.pairs[:, 2], :3, 3] - seq.poses[ds.pairs[:, 1], :3, 3], axis=1)
    assert set(gaps) == set(range(1, 13))  # 0.8 m per frame: gaps 13-15 move more than 10 m
    assert moved.max() <= 10.0 and len(ds) == sum(30 - g for g in range(1, 13))
    assert all(ds[i]["translation"][0] > 0.7 for i in range(0, len(ds), 7))  # real pairs: forward, unreversed


def _motions(ds, epochs: int = 1, check: bool = True):
    """(items, 6) t and yaw, pitch, roll of the synthetic-motion items; ``check``: src maps onto ref."""
    first = len(ds.pairs) + ds.num_single
    out = []
    for epoch in range(epochs):
        for i in range(first, len(ds)):
            item = ds[epoch * len(ds) + i]
            r, t = item["rotation"].double().numpy(), item["translation"].double().numpy()
            if check:
                np.testing.assert_allclose(item["src_points"].double().numpy() @ r.T + t,
                                           item["ref_points"].double().numpy(), atol=1e-3)
            out.append(np.r_[t, Rotation.from_matrix(r).as_euler("ZYX", degrees=True)])  # yaw, pitch, roll
    return np.array(out)


def test_synthetic_motions_cover_the_ranges_and_are_not_centred_on_zero():
    world = np.random.default_rng(7).uniform(-20, 20, (64, 3))
    seq = _cached_from_points(world, synthetic_poses(10), variants=1)
    cfg = MotionConfig(ratio=40.0)
    ds = tdata.PairDataset([seq], gaps=(1,), seed=3, train=True, motion=cfg)
    assert ds.num_motion == 400 and len(ds) == 9 + 400
    m = _motions(ds)
    ground = np.linalg.norm(m[:, :2], axis=1)
    assert ground.max() <= 10.0 and ground.max() > 9.5 and np.abs(m[:, 2]).max() <= 0.5
    assert np.abs(m[:, 3]).max() <= 45.0 + 1e-6 and np.abs(m[:, 3]).max() > 40.0
    assert np.abs(m[:, 4:]).max() <= 5.0 + 1e-6 and np.abs(m[:, 4:]).max() > 4.5
    # not centred on zero motion: mostly forward, spread in length (not concentrated at 0)
    assert np.mean(m[:, 0] > 0) > 0.8 and m[:, 0].mean() > 3.0
    assert np.histogram(ground, bins=5, range=(0, 10))[0].min() > 50
    assert np.mean(np.abs(m[:, 3]) > 20) > 0.4  # large turns are common, not a zero-yaw peak


def test_synthetic_motions_are_seeded_and_validation_is_fixed_and_two_samplings():
    rng = np.random.default_rng(8)
    pts = rng.normal(size=(4, 2, 32, 3)).astype(np.float32)
    seq = tdata.CachedSequence("v", pts, np.zeros((4, 2, 32, 2), np.float32), synthetic_poses(4), np.zeros(4))
    cfg = MotionConfig(ratio=5.0)
    a, b = (tdata.PairDataset([seq], seed=11, motion=cfg) for _ in range(2))
    other = tdata.PairDataset([seq], seed=12, motion=cfg)
    assert np.array_equal(_motions(a, 2, False), _motions(b, 2, False))
    assert not np.array_equal(_motions(a, 1, False), _motions(other, 1, False))
    val = tdata.PairDataset([seq], seed=11, motion=cfg, train=False)
    first = len(val.pairs)
    again = tdata.PairDataset([seq], seed=11, motion=cfg, train=False)
    assert len(val) == first + 20 and np.array_equal(_motions(val, 1, False), _motions(again, 1, False))
    source = val.source_of_items()
    for i in range(first, len(val)):
        ref = val[i]["ref_points"].numpy()
        frame = next(f for f in range(4) if np.allclose(ref, pts[f, 0]))  # validation: the clean variant 0
        assert source[i] == 0 and not np.allclose(val[i]["src_points"].numpy(), pts[frame, 0])


# ---------------------------------------------------------------- sampler


def test_sampler_shards_are_disjoint_equal_and_resumable():
    n, bs, world = 23, 3, 2
    shards = []
    for rank in range(world):
        s = tdata.EpochSampler(n, bs, seed=5, rank=rank, world_size=world)
        s.set_epoch(2)
        keys = list(s)
        assert len(keys) == s.batches_per_epoch * bs == 9
        assert all(2 * n <= k < 3 * n for k in keys)
        shards.append(keys)
        s.set_epoch(2, start_batch=2)
        assert list(s) == keys[2 * bs:]
    assert not set(shards[0]) & set(shards[1])
    s0 = tdata.EpochSampler(n, bs, seed=5)
    s0.set_epoch(0)
    s1 = tdata.EpochSampler(n, bs, seed=5)
    s1.set_epoch(1)
    assert list(s0) != [k - n for k in s1]  # a new order every epoch
    s0b = tdata.EpochSampler(n, bs, seed=5)
    s0b.set_epoch(0)
    assert list(s0) == list(s0b)


def test_validation_sampler_covers_everything_once():
    n = 11
    keys = []
    for rank in range(3):
        s = tdata.EpochSampler(n, 4, shuffle=False, rank=rank, world_size=3, drop_last=False)
        keys += list(s)
    assert sorted(keys) == list(range(n))


# ---------------------------------------------------------------- cache


def _processor(variants: int = 2, augment: AugmentConfig | None = None, n: int = 128) -> tdata.ScanProcessor:
    return tdata.ScanProcessor(PreprocessConfig(num_points=n, voxel_size=0.3), SMALL.hks,
                               augment or AugmentConfig(noise=NoiseAug(prob=1.0, sigma=(0.05, 0.1))), variants, 0)


def test_cache_builds_once_and_variant_zero_is_the_pipeline_sampling(tmp_path, monkeypatch):
    root = write_synthetic_kitti(tmp_path / "kitti", frames=4)
    spec = SourceSpec(kind="path", name="syn", path=str(root), sequence="00")
    proc = _processor()
    seq = tdata.build_cache(spec, proc, tmp_path / "cache", progress=False)
    assert seq.points.shape == (4, 2, 128, 3) and seq.hks.shape == (4, 2, 128, SMALL.hks.num_times)
    frames = synthetic_frames(4)
    clean = preprocess(frames[2].points, proc.preprocess, seed=0)
    np.testing.assert_array_equal(seq.points[2, 0], clean)
    np.testing.assert_allclose(seq.hks[2, 0], heat_kernel_signature(clean, SMALL.hks), rtol=1e-5, atol=1e-6)
    assert not np.allclose(seq.points[2, 1], clean)  # the augmented variant
    np.testing.assert_allclose(seq.poses, np.stack([f.pose for f in frames]), atol=1e-9)
    entries = list((tmp_path / "cache").iterdir())
    assert len(entries) == 1 and not list(entries[0].glob("*.tmp")) and not (entries[0] / "frames").exists()

    # a finished entry is memory-mapped, never recomputed
    def boom(*a, **k):
        raise AssertionError("recomputed a cached scan")

    monkeypatch.setattr(tdata.ScanProcessor, "__call__", boom)
    again = tdata.build_cache(spec, proc, tmp_path / "cache", progress=False)
    np.testing.assert_array_equal(again.points, seq.points)
    # another preprocessing is another entry
    with pytest.raises(AssertionError, match="recomputed"):
        tdata.build_cache(spec, dataclasses.replace(proc, preprocess=PreprocessConfig(num_points=96)),
                          tmp_path / "cache", progress=False)


def test_cache_resumes_an_interrupted_build(tmp_path, monkeypatch):
    root = write_synthetic_kitti(tmp_path / "kitti", frames=5)
    spec = SourceSpec(kind="path", name="syn", path=str(root), sequence="00")
    proc = _processor(variants=1)
    real = tdata.ScanProcessor.__call__
    calls = []

    def flaky(self, points, index):
        calls.append(index)
        if index == 3 and len(calls) == 4:
            raise KeyboardInterrupt
        return real(self, points, index)

    monkeypatch.setattr(tdata.ScanProcessor, "__call__", flaky)
    with pytest.raises(KeyboardInterrupt):
        tdata.build_cache(spec, proc, tmp_path / "cache", progress=False)
    seq = tdata.build_cache(spec, proc, tmp_path / "cache", progress=False)
    assert calls == [0, 1, 2, 3, 3, 4]  # frames 0-2 came from the partial entry
    assert seq.points.shape[0] == 5


def test_cache_pool_matches_inline(tmp_path):
    root = write_synthetic_kitti(tmp_path / "kitti", frames=3)
    spec = SourceSpec(kind="path", name="syn", path=str(root), sequence="00")
    inline = tdata.build_cache(spec, _processor(), tmp_path / "a", workers=1, progress=False)
    pooled = tdata.build_cache(spec, _processor(), tmp_path / "b", workers=2, progress=False)
    np.testing.assert_array_equal(inline.points, pooled.points)
    np.testing.assert_array_equal(inline.hks, pooled.hks)


def test_source_without_ground_truth_is_a_user_error(tmp_path):
    from pointdifformer_ros.datasets.kitti import write_kitti_sequence

    frames = [dataclasses.replace(f, pose=None) for f in synthetic_frames(3)]
    write_kitti_sequence(tmp_path / "k", frames)
    spec = SourceSpec(kind="path", name="nogt", path=str(tmp_path / "k"), sequence="00")
    with pytest.raises(UserError, match="no ground-truth pose"):
        tdata.build_cache(spec, _processor(), tmp_path / "cache", progress=False)
    with pytest.raises(UserError, match="does not exist"):
        tdata.build_cache(dataclasses.replace(spec, path=str(tmp_path / "missing")), _processor(),
                          tmp_path / "cache", progress=False)


# ---------------------------------------------------------------- augmentation


def test_crop_box_is_the_paper_size_inside_the_area():
    rng = np.random.default_rng(0)
    for _ in range(50):
        x0, y0, x1, y1 = random_crop_box(rng)
        assert x1 - x0 == pytest.approx(25.0) and y1 - y0 == pytest.approx(15.0)
        assert -30 <= x0 and x1 <= 30 and -15 <= y0 and y1 <= 15


def test_augment_scan_crop_removes_one_region_and_leaves_input_untouched():
    frames = synthetic_frames(1)
    pts = frames[0].points
    before = pts.copy()
    out = augment_scan(pts, AugmentConfig(crop=CropAug(prob=1.0)), np.random.default_rng(3))
    np.testing.assert_array_equal(pts, before)
    removed = len(pts) - len(out)
    # the crop fires after one uniform draw; recompute the box with the same stream to check it exactly
    rng = np.random.default_rng(3)
    rng.random()
    box = random_crop_box(rng)
    inside = ((pts[:, 0] >= box[0]) & (pts[:, 0] < box[2]) & (pts[:, 1] >= box[1]) & (pts[:, 1] < box[3]))
    assert removed == inside.sum() > 0
    assert not (((out[:, 0] >= box[0]) & (out[:, 0] < box[2]) & (out[:, 1] >= box[1]) & (out[:, 1] < box[3])).any())


def test_rain_clutter_adds_near_returns_and_drops_some():
    pts = synthetic_frames(1)[0].points
    cfg = RainAug(prob=1.0, clutter=(0.02, 0.02), max_range=6.0, dropout=(0.1, 0.1))
    out = rain_clutter(pts, cfg, np.random.default_rng(1))
    added = int(round(0.02 * len(pts)))
    assert len(out) == pytest.approx(0.9 * len(pts) + added, rel=0.02)
    near = out[-added:]
    assert np.all(np.linalg.norm(near, axis=1) <= 6.0 + 1e-5)
    assert np.degrees(np.arcsin(near[:, 2] / np.linalg.norm(near, axis=1))).min() >= -24.9 - 1e-4


def test_augment_scan_is_seeded_and_probability_zero_is_identity():
    pts = synthetic_frames(1)[0].points
    cfg = AugmentConfig(noise=NoiseAug(prob=1.0, sigma=(0.1, 0.2)), rain=RainAug(prob=0.5))
    a = augment_scan(pts, cfg, np.random.default_rng(9))
    b = augment_scan(pts, cfg, np.random.default_rng(9))
    np.testing.assert_array_equal(a, b)
    assert a.shape != pts.shape or not np.allclose(a, pts)
    np.testing.assert_array_equal(augment_scan(pts, AugmentConfig(), np.random.default_rng(9)), pts)


def test_simulated_source_is_cached_with_its_ground_truth(tmp_path):
    from pointdifformer_ros.simulator.simulate import SimConfig, Simulator

    sim = {"preset": "corridor", "sensor": "vlp16", "frames": 3, "seed": 2, "trajectory": "random"}
    spec = SourceSpec(kind="sim", name="sim-corridor", sim=sim)
    proc = _processor(variants=2)
    inline = tdata.build_cache(spec, proc, tmp_path / "a", workers=1, progress=False)
    pooled = tdata.build_cache(spec, proc, tmp_path / "b", workers=2, progress=False)  # simulated in the workers
    np.testing.assert_array_equal(inline.points, pooled.points)
    simulator = Simulator(SimConfig(**sim))
    np.testing.assert_allclose(inline.poses, simulator.poses(), atol=1e-12)
    np.testing.assert_array_equal(inline.points[1, 0], preprocess(simulator.scan(1).points, proc.preprocess, seed=0))
