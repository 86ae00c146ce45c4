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
    """A combination of the paper's perturbations, applied as crop -> dropout -> noise."""

    noise_sigma: float = 0.0
    crop_box: tuple[float, float, float, float] | None = None
    drop_rate: float = 0.0

    @property
    def active(self) -> bool:
        return self.noise_sigma > 0 or self.crop_box is not None or self.drop_rate > 0

    def describe(self) -> dict[str, object]:
        return {"noise_sigma": self.noise_sigma, "crop_box": list(self.crop_box) if self.crop_box else None,
                "drop_rate": self.drop_rate}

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
