"""Training data: scan sources -> a precomputed cache of sampled points + HKS -> pairs.

The heat kernel signature needs an eigendecomposition per scan, far too slow to redo for
every pair, so each scan is processed once into ``variants`` samplings (variant v: seeded
augmentation of the raw scan, then ``preprocess(seed=v)``, then HKS) and cached on disk.
Variant 0 is always clean and sampled with seed 0, exactly as the odometry pipeline samples,
so validation sees what replay sees. A pair picks a variant for each side at random per epoch.

Pairs: consecutive scans ``(i, i + gap)`` with src = the later scan, ref = the earlier one and
ground truth ``T_ref_src = inv(pose_ref) @ pose_src`` (ref ≈ R src + t, the pipeline's
convention), and the paper's single-scan pairs: two samplings of one scan, one moved by a
random rigid transform. The HKS is invariant under rigid motion, so that costs nothing extra.

Per-item randomness comes from ``np.random.default_rng((seed, epoch, index))``: the data a
step sees depends on the seed, the epoch and the index only — not on the number of workers,
the process rank or whether the run was resumed.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch.utils.data import Dataset, Sampler

from pointdifformer_ros.atomic import atomic_write
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import invert
from pointdifformer_ros.training.augment import augment_scan
from pointdifformer_ros.training.config import AugmentConfig, MotionConfig, SingleScanConfig, SourceSpec

CACHE_FORMAT = 2


# ---------------------------------------------------------------- sources


def open_source_reader(spec: SourceSpec) -> Any:
    """The SequenceReader of a reader-input source."""
    from pointdifformer_ros.datasets import SOURCE_OPTIONS, open_sequence

    if not Path(spec.path).exists():
        raise UserError(f"data source {spec.name}: {spec.path} does not exist")
    options = {option.name: getattr(spec, option.name) for option in SOURCE_OPTIONS}  # the config's source keys
    return open_sequence(spec.path, start=spec.start, limit=spec.limit, **options)


_SIMULATOR: dict[str, Any] = {}  # one per process: the source being built (scene construction takes ~2 s)


def simulated_frame(spec: SourceSpec, index: int) -> Any:
    """Frame ``index`` of a simulated source (the simulator gives random access, deterministically)."""
    from pointdifformer_ros.simulator.simulate import SimConfig, Simulator

    key = json.dumps(spec.sim, sort_keys=True)
    if key not in _SIMULATOR:
        _SIMULATOR.clear()
        _SIMULATOR[key] = Simulator(SimConfig(**spec.sim))
    return _SIMULATOR[key].scan(index).frame()


# ---------------------------------------------------------------- cache


@dataclass
class CachedSequence:
    """One source, processed: arrays may be read-only memory maps."""

    name: str
    points: np.ndarray  # (F, V, N, 3) float32
    hks: np.ndarray  # (F, V, N, S) float32
    poses: np.ndarray  # (F, 4, 4) float64
    stamps: np.ndarray  # (F,) float64

    def __len__(self) -> int:
        return len(self.poses)


@dataclass(frozen=True)
class ScanProcessor:
    """Turns one raw scan into its cached variants. Picklable, for the cache-building pool."""

    preprocess: Any  # PreprocessConfig
    hks: Any  # the model config's HKS settings, passed to heat_kernel_signature
    augment: AugmentConfig
    variants: int
    seed: int

    def __call__(self, points: np.ndarray, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        from pointdifformer_ros.model.hks import heat_kernel_signature
        from pointdifformer_ros.preprocess import preprocess

        pts, sigs = [], []
        for v in range(self.variants):
            raw = points
            if v > 0 and self.augment.active:
                raw = augment_scan(points, self.augment, np.random.default_rng((self.seed, frame_index, v)))
            sampled = preprocess(raw, self.preprocess, seed=v)
            pts.append(sampled)
            sigs.append(np.asarray(heat_kernel_signature(sampled, self.hks), dtype=np.float32))
        return np.stack(pts).astype(np.float32), np.stack(sigs)


def cache_key(spec: SourceSpec, processor: ScanProcessor) -> str:
    """Hash of everything that determines a source's cached arrays."""
    payload = {
        "format": CACHE_FORMAT,
        "source": spec.key(),
        "preprocess": _as_plain(processor.preprocess),
        "hks": _as_plain(processor.hks),
        "augment": dataclasses.asdict(processor.augment) if processor.variants > 1 else None,
        "variants": processor.variants,
        "seed": processor.seed,
    }
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _as_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    return obj


def _cache_dir_for(root: Path, spec: SourceSpec, key: str) -> Path:
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", spec.name).strip("_")[:60] or "source"
    return root / f"{safe}-{key}"


def load_cached(path: Path, name: str) -> CachedSequence | None:
    """A finished cache entry (memory-mapped), or None when absent or incomplete."""
    if not (path / "done.json").is_file():
        return None
    arrays = {k: np.load(path / f"{k}.npy", mmap_mode="r") for k in ("points", "hks", "poses", "stamps")}
    return CachedSequence(name=name, **arrays)


def _process(spec: SourceSpec, processor: ScanProcessor, index: int, frame: Any | None) -> dict[str, Any]:
    """One frame's cache record; a simulated frame (``frame`` None) is synthesised here, in the worker."""
    if frame is None:
        frame = simulated_frame(spec, index)
    if frame.pose is None:
        raise UserError(f"data source {spec.name}: frame {index} has no ground-truth pose")
    pts, sig = processor(np.ascontiguousarray(frame.points, dtype=np.float32), index)
    return {"points": pts, "hks": sig, "pose": np.asarray(frame.pose, dtype=np.float64),
            "stamp": np.float64(frame.stamp)}


def _frames(spec: SourceSpec) -> Iterator[tuple[int, Any | None]]:
    """(index, frame) of a reader source; (index, None) of a simulated one (simulated on demand)."""
    if spec.kind == "sim":
        yield from ((i, None) for i in range(int(spec.sim["frames"])))
    else:
        yield from enumerate(open_source_reader(spec))


def build_cache(spec: SourceSpec, processor: ScanProcessor, root: Path, *, workers: int = 1,
                progress: bool = True) -> CachedSequence:
    """Process one source into ``root`` (reusing a finished or partial entry) and load it.

    Frames are processed by ``workers`` processes (simulated ones simulated there too); each
    frame lands in its own file first, so an interrupted build resumes where it stopped.
    """
    key = cache_key(spec, processor)
    path = _cache_dir_for(root, spec, key)
    cached = load_cached(path, spec.name)
    if cached is not None:
        return cached
    parts = path / "frames"
    parts.mkdir(parents=True, exist_ok=True)

    def store(index: int, record: dict[str, Any]) -> None:
        atomic_write(parts / f"{index:06d}.npz", lambda f: np.savez(f, **record))

    pool = _make_pool(workers)
    pending: dict[cf.Future, int] = {}
    bar = _bar(progress, f"cache {spec.name}")
    count = 0
    try:
        for index, frame in _frames(spec):
            count += 1
            if (parts / f"{index:06d}.npz").is_file():
                bar.update(1)
                continue
            if pool is None:
                store(index, _process(spec, processor, index, frame))
                bar.update(1)
                continue
            pending[pool.submit(_process, spec, processor, index, frame)] = index
            while len(pending) >= 2 * workers:  # bounded: raw scans are large
                _drain(pending, store, bar, cf.FIRST_COMPLETED)
        while pending:
            _drain(pending, store, bar, cf.ALL_COMPLETED)
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    if count < 2:
        raise UserError(f"data source {spec.name}: needs at least 2 scans, got {count}")
    _consolidate(path, parts, count)
    cached = load_cached(path, spec.name)
    assert cached is not None
    return cached


def _drain(pending: dict, store: Callable, bar: Any, when: str) -> None:
    done, _ = cf.wait(list(pending), return_when=when)
    for fut in done:
        store(pending.pop(fut), fut.result())
        bar.update(1)


def _make_pool(workers: int) -> cf.ProcessPoolExecutor | None:
    if workers <= 1:
        return None
    # spawn, not fork: forking a process that has started OpenMP threads can deadlock the child
    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                  initializer=_pool_init)


def _pool_init() -> None:
    torch.set_num_threads(1)


def _consolidate(path: Path, parts: Path, count: int) -> None:
    """Per-frame files -> one .npy per array (memory-mappable), then the done marker, then cleanup."""
    with np.load(parts / f"{0:06d}.npz") as first:
        shapes = {k: first[k].shape for k in ("points", "hks")}
    poses, stamps = np.zeros((count, 4, 4)), np.zeros(count)
    outs = {k: np.lib.format.open_memmap(path / f".{k}.npy.tmp", mode="w+", dtype=np.float32,
                                         shape=(count, *shape)) for k, shape in shapes.items()}
    for i in range(count):
        with np.load(parts / f"{i:06d}.npz") as z:
            for k, out in outs.items():
                out[i] = z[k]
            poses[i], stamps[i] = z["pose"], z["stamp"]
    for out in outs.values():
        out.flush()
    names = list(outs)
    outs.clear()  # unmap before renaming
    for k in names:
        os.replace(path / f".{k}.npy.tmp", path / f"{k}.npy")
    atomic_write(path / "poses.npy", lambda f: np.save(f, poses))
    atomic_write(path / "stamps.npy", lambda f: np.save(f, stamps))
    atomic_write(path / "done.json", lambda f: f.write(json.dumps({"frames": count}).encode()))
    shutil.rmtree(parts)


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(enabled: bool, desc: str) -> Any:
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(desc=desc, unit="scan", dynamic_ncols=True, leave=False)


# ---------------------------------------------------------------- pairs


def random_transform(rng: np.random.Generator, cfg: SingleScanConfig) -> tuple[np.ndarray, np.ndarray]:
    """The paper's random transform: per-axis uniform translation, roll/pitch/yaw in the given ranges."""
    t = rng.uniform(-1.0, 1.0, 3) * np.asarray(cfg.translation)
    angles = [rng.uniform(*cfg.roll_deg), rng.uniform(*cfg.pitch_deg), rng.uniform(*cfg.yaw_deg)]
    r = Rotation.from_euler("ZYX", angles[::-1], degrees=True).as_matrix()  # Rz(yaw) Ry(pitch) Rx(roll)
    return r, t


def synthetic_motion(rng: np.random.Generator, cfg: MotionConfig) -> tuple[np.ndarray, np.ndarray]:
    """A relative motion (R, t) of a global registrar's training distribution (see MotionConfig)."""
    length = rng.uniform(0.0, cfg.max_translation)
    forward = rng.random() < cfg.forward_prob
    cone = cfg.forward_cone_deg if forward else 180.0
    heading = np.deg2rad(rng.uniform(-cone, cone))
    t = np.array([length * np.cos(heading), length * np.sin(heading), rng.uniform(-cfg.z, cfg.z)])
    yaw = rng.uniform(-cfg.yaw_deg, cfg.yaw_deg)
    pitch, roll = rng.uniform(-cfg.roll_pitch_deg, cfg.roll_pitch_deg, 2)
    return Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix(), t


class PairDataset(Dataset):
    """Scan pairs from cached sequences. Item ``k`` of the sampler encodes (epoch, index).

    Items: scan pairs over ``gaps`` (without those moving more than ``max_translation`` metres), then
    ``single_scan.ratio`` paper single-scan pairs per scan, then ``motion.ratio`` synthetic-motion pairs
    per scan (:func:`synthetic_motion`); both single-scan kinds pair two different samplings of a scan.
    ``train=False`` gives fixed validation pairs: clean variant 0 (single-scan ones: variants 0 and 1),
    no single-scan paper pairs, motions drawn with epoch 0.
    ``reverse_prob``, ``pair_yaw_*`` and ``src_offset*``: see DataConfig (training pairs only); an
    augmentation with probability 0 draws no random numbers, so adding one leaves older runs' data as it was.
    """

    def __init__(self, sequences: list[CachedSequence], *, gaps: Iterable[int] = (1,),
                 single_scan: SingleScanConfig | None = None, seed: int = 0, train: bool = True,
                 max_pairs: int | None = None, reverse_prob: float = 0.0, pair_yaw_prob: float = 0.0,
                 pair_yaw_deg: float = 180.0, src_offset_prob: float = 0.0,
                 src_offset: tuple[float, float, float] = (2.0, 2.0, 0.3), src_offset_yaw_deg: float = 5.0,
                 motion: MotionConfig | None = None, max_translation: float | None = None):
        self.sequences = sequences
        self.seed = seed
        self.train = train
        self.reverse_prob, self.pair_yaw_prob, self.pair_yaw_deg = reverse_prob, pair_yaw_prob, pair_yaw_deg
        self.src_offset_prob, self.src_offset_yaw_deg = src_offset_prob, src_offset_yaw_deg
        self.src_offset = np.asarray(src_offset, dtype=np.float64)
        self.single_scan = single_scan or SingleScanConfig()
        self.motion = motion or MotionConfig()
        offsets = np.cumsum([0] + [len(s) for s in sequences])
        self._offsets = offsets
        pairs = []
        for si, seq in enumerate(sequences):
            for gap in sorted(set(gaps)):
                ref = np.arange(len(seq) - gap)
                if max_translation is not None:
                    moved = np.linalg.norm(seq.poses[ref + gap, :3, 3] - seq.poses[ref, :3, 3], axis=1)
                    ref = ref[moved <= max_translation]
                pairs.append(np.stack([np.full_like(ref, si), ref, ref + gap], axis=1))
        self.pairs = np.concatenate(pairs) if pairs else np.zeros((0, 3), dtype=np.int64)
        if max_pairs is not None and len(self.pairs) > max_pairs:
            keep = np.linspace(0, len(self.pairs) - 1, max_pairs).round().astype(int)
            self.pairs = self.pairs[keep]
        frames = int(offsets[-1])
        self.num_single = int(round(self.single_scan.ratio * frames)) if train else 0
        self.num_motion = int(round(self.motion.ratio * frames))
        self.variants = sequences[0].points.shape[1] if sequences else 1

    def __len__(self) -> int:
        return len(self.pairs) + self.num_single + self.num_motion

    def _single_scan_frame(self, rng: np.random.Generator) -> tuple[int, int]:
        """(sequence, frame) of a single-scan pair: the item's first random draw."""
        frame = int(rng.integers(self._offsets[-1]))
        si = int(np.searchsorted(self._offsets, frame, side="right") - 1)
        return si, frame - int(self._offsets[si])

    def source_of_items(self, epoch: int = 0) -> np.ndarray:
        """(len,) the sequence index of every item of ``epoch``."""
        single = [self._single_scan_frame(np.random.default_rng((self.seed, epoch, i)))[0]
                  for i in range(len(self.pairs), len(self))]
        return np.concatenate([self.pairs[:, 0], np.asarray(single, dtype=self.pairs.dtype)])

    def decode(self, key: int) -> tuple[int, int]:
        """(epoch, index) from a sampler key; plain indices are epoch 0."""
        return divmod(int(key), len(self))

    def __getitem__(self, key: int) -> dict[str, torch.Tensor]:
        epoch, index = self.decode(key)
        rng = np.random.default_rng((self.seed, epoch, index))
        if index < len(self.pairs):
            si, ref_i, src_i = (int(x) for x in self.pairs[index])
            seq = self.sequences[si]
            v_ref, v_src = (rng.integers(self.variants, size=2) if self.train else (0, 0))
            if self.train and self.reverse_prob > 0 and rng.random() < self.reverse_prob:
                ref_i, src_i = src_i, ref_i
            rel = invert(seq.poses[ref_i]) @ seq.poses[src_i]
            rotation, translation = rel[:3, :3], rel[:3, 3]
            src_pts = seq.points[src_i, v_src]
            src_hks = seq.hks[src_i, v_src]
        else:
            si, ref_i = self._single_scan_frame(rng)
            seq = self.sequences[si]
            # two different samplings where there are several, so correspondences are not exact
            v_ref = int(rng.integers(self.variants)) if self.train else 0
            v_src = (v_ref + 1 + int(rng.integers(self.variants - 1))) % self.variants if self.variants > 1 else 0
            if index < len(self.pairs) + self.num_single:
                rotation, translation = random_transform(rng, self.single_scan)
            else:
                rotation, translation = synthetic_motion(rng, self.motion)
            # ref = R src + t  <=>  src = R^T (ref - t)
            src_pts = (np.asarray(seq.points[ref_i, v_src], dtype=np.float64) - translation) @ rotation
            src_hks = seq.hks[ref_i, v_src]
        ref_pts = seq.points[ref_i, v_ref]
        if self.train and self.src_offset_prob > 0 and rng.random() < self.src_offset_prob:
            # src' = D src, D = (Q, d): ref = R src + t = (R Q^T) src' + (t - R Q^T d)
            q = Rotation.from_euler("z", rng.uniform(-self.src_offset_yaw_deg, self.src_offset_yaw_deg),
                                    degrees=True).as_matrix()
            d = rng.uniform(-1.0, 1.0, 3) * self.src_offset
            src_pts = np.asarray(src_pts, dtype=np.float64) @ q.T + d
            rotation = rotation @ q.T
            translation = translation - rotation @ d
        if self.train and self.pair_yaw_prob > 0 and rng.random() < self.pair_yaw_prob:
            # both scans turned by Q about the sensor's z axis: Q ref = (Q R Q^T) (Q src) + Q t; the HKS
            # is invariant under rigid motion
            q = Rotation.from_euler("z", rng.uniform(-self.pair_yaw_deg, self.pair_yaw_deg), degrees=True).as_matrix()
            src_pts = np.asarray(src_pts, dtype=np.float64) @ q.T
            ref_pts = np.asarray(ref_pts, dtype=np.float64) @ q.T
            rotation, translation = q @ rotation @ q.T, q @ translation
        return {
            "src_points": torch.as_tensor(np.array(src_pts, dtype=np.float32)),  # copies: the cache is read-only
            "src_hks": torch.as_tensor(np.array(src_hks, dtype=np.float32)),
            "ref_points": torch.as_tensor(np.array(ref_pts, dtype=np.float32)),
            "ref_hks": torch.as_tensor(np.array(seq.hks[ref_i, v_ref], dtype=np.float32)),
            "rotation": torch.as_tensor(rotation, dtype=torch.float32),
            "translation": torch.as_tensor(translation, dtype=torch.float32),
        }


class EpochSampler(Sampler[int]):
    """Seeded shuffle per epoch, sharded across ranks, resumable mid-epoch.

    Yields ``epoch * n + index`` so the dataset knows the epoch even in persistent workers.
    Every rank gets the same number of full batches (the tail of the permutation is dropped).
    """

    def __init__(self, n: int, batch_size: int, *, seed: int = 0, shuffle: bool = True,
                 rank: int = 0, world_size: int = 1, drop_last: bool = True):
        self.n, self.batch_size, self.seed, self.shuffle = n, batch_size, seed, shuffle
        self.rank, self.world_size, self.drop_last = rank, world_size, drop_last
        self.epoch, self.start_batch = 0, 0

    @property
    def batches_per_epoch(self) -> int:
        per_rank = self.n // self.world_size if self.drop_last else -(-self.n // self.world_size)
        return per_rank // self.batch_size if self.drop_last else -(-per_rank // self.batch_size)

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        self.epoch, self.start_batch = epoch, start_batch

    def _indices(self) -> np.ndarray:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            order = torch.randperm(self.n, generator=g).numpy()
        else:
            order = np.arange(self.n)
        if self.drop_last:
            order = order[: self.batches_per_epoch * self.batch_size * self.world_size]
        mine = order[self.rank :: self.world_size]
        return mine[self.start_batch * self.batch_size :]

    def __iter__(self) -> Iterator[int]:
        base = self.epoch * self.n
        return iter((base + int(i)) for i in self._indices())

    def __len__(self) -> int:
        return len(self._indices())


def worker_init(worker_id: int) -> None:
    """DataLoader workers: one thread each (the cores belong to the model)."""
    torch.set_num_threads(1)
