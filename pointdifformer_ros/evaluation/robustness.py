"""Scan perturbations from the paper's robustness study (pure numpy, seeded by a Generator).

Used by ``pointdifformer replay`` (``--noise-sigma``, ``--crop-region``, ``--drop-rate``,
``--robustness``) and by training as augmentation. Every function returns new arrays and never
mutates its input; masks are returned so per-point fields (intensity, ring, time) can follow.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The paper's noise table: N(0, sigma) per coordinate, sigma in metres.
PAPER_NOISE_SIGMAS = (0.25, 0.5, 0.75, 1.0)

# The paper's 3D shape perturbation: "remove a 25 m x 15 m region in the lower left corner of each
# point cloud frame measuring 60 m x 30 m". Read in the LiDAR frame with the 60 m side along x
# (forward) and the 30 m side along y, the frame spanning x in [-30, 30], y in [-15, 15]; "lower
# left" of a top-down plot with x to the right and y up is x in [-30, -5], y in [-15, 0].
PAPER_CROP_BOX = (-30.0, -15.0, -5.0, 0.0)  # (x_min, y_min, x_max, y_max), metres


def gaussian_noise(points: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Points plus independent N(0, sigma^2) noise on each coordinate (same dtype)."""
    if sigma < 0:
        raise ValueError(f"noise sigma must be >= 0, got {sigma}")
    points = np.asarray(points)
    if sigma == 0:
        return points.copy()
    return (points + rng.normal(0.0, sigma, size=points.shape)).astype(points.dtype, copy=False)


def crop_mask(points: np.ndarray, box: tuple[float, float, float, float] = PAPER_CROP_BOX) -> np.ndarray:
    """Boolean keep-mask: False for points whose (x, y) lies inside box = (x_min, y_min, x_max, y_max)."""
    x_min, y_min, x_max, y_max = box
    if not (x_min < x_max and y_min < y_max):
        raise ValueError(f"crop box must have x_min < x_max and y_min < y_max, got {box}")
    x, y = points[:, 0], points[:, 1]
    return ~((x >= x_min) & (x < x_max) & (y >= y_min) & (y < y_max))


def dropout_mask(count: int, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Boolean keep-mask dropping each of ``count`` points independently with probability ``rate``."""
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"drop rate must be in [0, 1), got {rate}")
    if rate == 0:
        return np.ones(count, dtype=bool)
    return rng.random(count) >= rate


@dataclass(frozen=True)
class Perturbation:
    """The paper's point perturbations (crop -> dropout -> noise) and the sequence ones (knocks,
    dropped frames), the same for every method."""

    noise_sigma: float = 0.0
    crop_box: tuple[float, float, float, float] | None = None
    drop_rate: float = 0.0
    knocks: "Knocks | None" = None  # abrupt motion of whole scans (see Knocks)
    drop_frames: int = 0  # keep frames with random gaps of 1..drop_frames (0 or 1: every frame)

    @property
    def active(self) -> bool:
        """Whether the points of a scan are perturbed (knocks and dropped frames act on scans)."""
        return self.noise_sigma > 0 or self.crop_box is not None or self.drop_rate > 0

    def describe(self) -> dict[str, object]:
        return {"noise_sigma": self.noise_sigma, "crop_box": list(self.crop_box) if self.crop_box else None,
                "drop_rate": self.drop_rate, "knocks": self.knocks.describe() if self.knocks else None,
                "drop_frames": self.drop_frames}

    def apply(self, points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Perturbed points and the keep-mask into the input rows (for per-point fields)."""
        keep = np.ones(len(points), dtype=bool)
        if self.crop_box is not None:
            keep &= crop_mask(points, self.crop_box)
        if self.drop_rate > 0:
            keep &= dropout_mask(len(points), self.drop_rate, rng)
        kept = points[keep]
        return gaussian_noise(kept, self.noise_sigma, rng), keep


def frame_rng(seed: int, frame_index: int) -> np.random.Generator:
    """The generator for one frame: the same (seed, frame) gives the same perturbation to every
    method, independent of which frames were read before."""
    return np.random.default_rng([int(seed), int(frame_index)])


@dataclass(frozen=True)
class Knocks:
    """Abrupt motion: with probability ``prob`` a scan is re-expressed in a frame turned by a
    uniform +-``yaw_deg`` and shifted by a uniform +-``shift_m`` in x and y (ground truth corrected)."""

    yaw_deg: float
    shift_m: float
    prob: float = 1.0

    def transform(self, seed: int, frame_index: int) -> np.ndarray | None:
        """The knock of one frame (pose of the knocked frame in the LiDAR frame), or None."""
        rng = np.random.default_rng([int(seed), int(frame_index), 1])  # a stream apart from frame_rng's
        hit, yaw, dx, dy = rng.random(), rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-1, 1)
        if hit >= self.prob:
            return None
        c, s = np.cos(np.radians(yaw * self.yaw_deg)), np.sin(np.radians(yaw * self.yaw_deg))
        knock = np.eye(4)
        knock[:2, :2] = [[c, -s], [s, c]]
        knock[:2, 3] = (dx * self.shift_m, dy * self.shift_m)
        return knock

    def describe(self) -> list[float]:
        return [self.yaw_deg, self.shift_m, self.prob]


def kept_frames(count: int, max_gap: int, seed: int) -> np.ndarray:
    """Dropped frames: indices of the kept frames, starting at 0, with gaps uniform in 1..max_gap."""
    if max_gap <= 1:
        return np.arange(count)
    rng = np.random.default_rng([int(seed), 2])
    gaps = rng.integers(1, max_gap + 1, size=count)
    kept = np.cumsum(np.r_[0, gaps])
    kept = kept[kept < count]
    if len(kept) == 1 and count > 1:  # a short sequence still gives one pair (its gap is < max_gap)
        kept = np.array([0, count - 1])
    return kept
