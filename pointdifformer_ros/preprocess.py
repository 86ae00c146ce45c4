"""Scan preprocessing for the model: clean -> range crop -> voxel downsample -> sample N points.

All steps are vectorised and deterministic for a given seed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from pointdifformer_ros.errors import ScanError, UserError


@dataclass(frozen=True)
class PreprocessConfig:
    """Preprocessing parameters (metres, point counts). ``voxel_size=0`` disables downsampling."""

    min_range: float = 2.0
    max_range: float = 80.0
    voxel_size: float = 0.3
    num_points: int = 512  # the shipped model's N (models/MODEL_CARD.md)
    min_points: int = 100

    def __post_init__(self) -> None:
        for name in ("min_range", "max_range", "voxel_size"):
            value = getattr(self, name)
            numeric = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
            if not numeric or not math.isfinite(value) or value < 0:
                raise UserError(f"preprocess.{name} must be a finite number >= 0, got {value!r}")
        if self.max_range <= self.min_range:
            raise UserError(
                f"preprocess.max_range ({self.max_range}) must be greater than min_range ({self.min_range})"
            )
        for name in ("num_points", "min_points"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise UserError(f"preprocess.{name} must be an integer >= 1, got {value!r}")


def _xyz(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ScanError(f"scan points must have shape (N, 3), got {points.shape}")
    return points[:, :3]


# Internally points are kept as (3, N) C-contiguous rows: numpy reduces, compresses and gathers
# contiguous rows several times faster than the (N, 3) strided columns of a scan.
def _rows(points: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(_xyz(points).T)


def _squared_range(rows: np.ndarray) -> np.ndarray:
    # float64 so that squaring a finite float32 never overflows or underflows to zero.
    return np.einsum("ij,ij->j", rows, rows, dtype=np.float64)


def valid_mask(points: np.ndarray) -> np.ndarray:
    """True for points with finite x, y, z that are not the (0, 0, 0) "no return" marker."""
    xyz = _xyz(points)
    return np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)


def range_mask(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """True for points whose distance from the sensor lies in [min_range, max_range]."""
    squared = _squared_range(_rows(points))
    return (squared >= float(min_range) ** 2) & (squared <= float(max_range) ** 2)


def _voxel_columns(rows: np.ndarray, voxel_size: float) -> np.ndarray:
    """voxel_downsample on (3, N) rows."""
    n = rows.shape[1]
    if n == 0:
        return np.zeros(0, dtype=np.intp)
    cells = np.floor(rows / voxel_size).astype(np.int64)
    cells -= cells.min(axis=1, keepdims=True)
    extent = cells.max(axis=1) + 1
    index_bits = max(n - 1, 1).bit_length()
    if float(extent[0]) * float(extent[1]) * float(extent[2]) * 2.0**index_bits < 2.0**63:
        # Voxel key and point index packed in one int64: a plain (SIMD) sort groups the voxels
        # and keeps each voxel's points in index order, several times faster than argsort.
        key = (cells[0] * extent[1] + cells[1]) * extent[2] + cells[2]
        packed = (key << index_bits) | np.arange(n)
        packed.sort()
        order = packed & ((1 << index_bits) - 1)
        sorted_key = packed >> index_bits
        new_voxel = sorted_key[1:] != sorted_key[:-1]
    else:  # an extent too sparse for one key (points scattered over ~1e6 km)
        order = np.lexsort(cells[::-1])  # stable: each voxel's points stay in index order
        sorted_cells = cells[:, order]
        new_voxel = (sorted_cells[:, 1:] != sorted_cells[:, :-1]).any(axis=0)
    starts = np.flatnonzero(np.r_[True, new_voxel])
    counts = np.diff(np.r_[starts, n])
    members = np.take(rows, order, axis=1)
    centroids = np.add.reduceat(members, starts, axis=1, dtype=np.float64) / counts
    offset = members - np.repeat(centroids.astype(members.dtype), counts, axis=1)
    dist2 = np.einsum("ij,ij->j", offset, offset).astype(np.float32)
    # Bits of a non-negative float32 order like its value, so (distance bits, index) packed in an
    # int64 lets one minimum per voxel pick the nearest point, the lowest index on ties.
    ranked = (dist2.view(np.int32).astype(np.int64) << 32) | order
    return np.sort(np.minimum.reduceat(ranked, starts) & 0xFFFFFFFF)


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices (ascending) of one point per occupied voxel: the one nearest the voxel's centroid.

    Voxels are cells of ``floor(p / voxel_size)``. Distances are compared in float32 and ties
    (a two-point voxel is always one) go to the lowest index, so the result is deterministic.
    Points must be finite.
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    return _voxel_columns(_rows(points), voxel_size)


def sample_indices(n_available: int, n: int, seed: int) -> np.ndarray:
    """Exactly ``n`` indices into ``n_available`` points, ascending, deterministic for ``seed``.

    Without replacement when there are enough points; otherwise every point once plus
    ``n - n_available`` duplicates drawn with replacement.
    """
    if n_available < 1:
        raise ScanError("cannot sample from a scan with no points")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    if n_available >= n:
        chosen = rng.choice(n_available, size=n, replace=False)
    else:
        extra = rng.choice(n_available, size=n - n_available, replace=True)
        chosen = np.concatenate([np.arange(n_available), extra])
    return np.sort(chosen)


def preprocess(points: np.ndarray, config: PreprocessConfig, seed: int) -> np.ndarray:
    """Clean, crop, voxel-downsample and sample a scan to (num_points, 3) float32.

    points: (N, 3) or (N, C >= 3) array; only x, y, z are used. Equivalent to keeping
    ``valid_mask & range_mask``, then ``voxel_downsample``, then ``sample_indices``.
    Raises ScanError when fewer than ``config.min_points`` points survive filtering.
    """
    return preprocess_samplings(points, config, (seed,))[0]


def preprocess_samplings(points: np.ndarray, config: PreprocessConfig, seeds: Sequence[int]) -> list[np.ndarray]:
    """``[preprocess(points, config, s) for s in seeds]``, filtering and downsampling the scan once."""
    kept = _filtered(points, config)
    count = kept.shape[1]
    return [np.ascontiguousarray(np.take(kept, sample_indices(count, config.num_points, s), axis=1).T,
                                 dtype=np.float32) for s in seeds]


def _filtered(points: np.ndarray, config: PreprocessConfig) -> np.ndarray:
    """Valid, in-range, voxel-downsampled points as (3, M) rows; ScanError below min_points."""
    rows = _rows(points)
    squared = _squared_range(rows)
    # One pass: a NaN fails every comparison, an Inf fails isfinite, (0, 0, 0) has squared range 0.
    keep = np.isfinite(squared) & (squared > 0)
    keep &= (squared >= config.min_range**2) & (squared <= config.max_range**2)
    kept = np.compress(keep, rows, axis=1)
    if config.voxel_size > 0:
        kept = np.take(kept, _voxel_columns(kept, config.voxel_size), axis=1)
    count = kept.shape[1]
    if count < config.min_points:
        raise ScanError(f"scan has {count} valid points after filtering, fewer than min_points={config.min_points}")
    return kept
