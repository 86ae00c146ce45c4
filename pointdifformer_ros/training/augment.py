"""Scan augmentations for training, applied to the raw scan before preprocessing.

Noise, the crop and dropout reuse the replay tool's perturbations (``pointdifformer_ros.evaluation.robustness``),
so training sees the very corruption the robustness evaluation applies. Rain-like clutter is
added here. Each augmentation fires with its own probability; the order is crop -> dropout ->
rain -> noise (as ``robustness.Perturbation``: removal first, noise last, clutter noised too).
"""
from __future__ import annotations

import numpy as np

from pointdifformer_ros.evaluation.robustness import PAPER_CROP_BOX, crop_mask, dropout_mask, gaussian_noise
from pointdifformer_ros.training.config import AugmentConfig, RainAug

# The paper's crop: a 25 m x 15 m region of the 60 m x 30 m area around the sensor.
CROP_AREA = (60.0, 30.0)
CROP_SIZE = (PAPER_CROP_BOX[2] - PAPER_CROP_BOX[0], PAPER_CROP_BOX[3] - PAPER_CROP_BOX[1])
# Elevation span of the clutter rays: HDL-64E's vertical field of view.
RAIN_ELEVATION_DEG = (-24.9, 2.0)


def random_crop_box(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A 25 m x 15 m box at a uniform position inside the 60 m x 30 m area centred on the sensor
    (the paper's fixed lower-left box is one of these positions)."""
    (aw, ah), (w, h) = CROP_AREA, CROP_SIZE
    x0 = rng.uniform(-aw / 2, aw / 2 - w)
    y0 = rng.uniform(-ah / 2, ah / 2 - h)
    return (float(x0), float(y0), float(x0 + w), float(y0 + h))


def rain_clutter(points: np.ndarray, cfg: RainAug, rng: np.random.Generator) -> np.ndarray:
    """Rain-like corruption: drop a fraction of returns and add spurious returns near the sensor.

    Spurious returns have uniform azimuth, elevation in the sensor's field of view and an
    exponential range (most within a few metres, as rain drops and spray are), clipped to
    ``cfg.max_range``.
    """
    keep = dropout_mask(len(points), float(rng.uniform(*cfg.dropout)), rng)
    kept = points[keep]
    count = int(round(rng.uniform(*cfg.clutter) * len(points)))
    if count == 0:
        return kept
    azimuth = rng.uniform(-np.pi, np.pi, count)
    elevation = np.radians(rng.uniform(*RAIN_ELEVATION_DEG, count))
    rng_m = np.minimum(0.5 + rng.exponential(cfg.max_range / 3.0, count), cfg.max_range)
    xyz = np.stack([rng_m * np.cos(elevation) * np.cos(azimuth), rng_m * np.cos(elevation) * np.sin(azimuth),
                    rng_m * np.sin(elevation)], axis=1)
    return np.concatenate([kept, xyz.astype(points.dtype)])


def augment_scan(points: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """One random augmentation of a raw (N, 3) scan; the input is not modified."""
    points = np.asarray(points)[:, :3]
    keep = np.ones(len(points), dtype=bool)
    if rng.random() < cfg.crop.prob:
        keep &= crop_mask(points, random_crop_box(rng))
    if rng.random() < cfg.dropout.prob:
        keep &= dropout_mask(len(points), float(rng.uniform(*cfg.dropout.rate)), rng)
    out = points[keep]
    if rng.random() < cfg.rain.prob:
        out = rain_clutter(out, cfg.rain, rng)
    if rng.random() < cfg.noise.prob:
        out = gaussian_noise(out, float(rng.uniform(*cfg.noise.sigma)), rng)
    return out
