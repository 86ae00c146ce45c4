"""Scan perturbations of the paper's robustness study."""
from __future__ import annotations

import numpy as np
import pytest

from pointdifformer_ros.evaluation import robustness as rb


@pytest.fixture
def points() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.uniform(-40, 40, size=(20000, 3)).astype(np.float32)


def test_gaussian_noise_statistics_dtype_and_purity(points):
    before = points.copy()
    noisy = rb.gaussian_noise(points, 0.5, np.random.default_rng(1))
    np.testing.assert_array_equal(points, before)  # input untouched
    assert noisy.dtype == np.float32 and noisy.shape == points.shape
    delta = (noisy - points).astype(np.float64)
    assert abs(delta.mean()) < 0.01
    assert delta.std(axis=0) == pytest.approx([0.5] * 3, rel=0.03)  # per coordinate
    np.testing.assert_array_equal(noisy, rb.gaussian_noise(points, 0.5, np.random.default_rng(1)))
    with pytest.raises(ValueError):
        rb.gaussian_noise(points, -1.0, np.random.default_rng(1))


def test_crop_removes_exactly_the_paper_box(points):
    keep = rb.crop_mask(points)
    x, y = points[:, 0], points[:, 1]
    inside = (x >= -30) & (x < -5) & (y >= -15) & (y < 0)
    np.testing.assert_array_equal(keep, ~inside)
    assert inside.sum() > 0
    # 25 m x 15 m of an 80 m x 80 m uniform square
    assert inside.mean() == pytest.approx(25 * 15 / 80 / 80, rel=0.1)
    with pytest.raises(ValueError):
        rb.crop_mask(points, (0, 0, -1, 1))


def test_dropout_rate(points):
    keep = rb.dropout_mask(len(points), 0.3, np.random.default_rng(2))
    assert 1 - keep.mean() == pytest.approx(0.3, abs=0.015)
    assert rb.dropout_mask(5, 0.0, np.random.default_rng(2)).all()
    with pytest.raises(ValueError):
        rb.dropout_mask(5, 1.0, np.random.default_rng(2))


def test_perturbation_combines_and_returns_mask(points):
    p = rb.Perturbation(noise_sigma=0.1, crop_box=rb.PAPER_CROP_BOX, drop_rate=0.2)
    assert p.active and not rb.Perturbation().active
    out, keep = p.apply(points, rb.frame_rng(7, 3))
    assert len(out) == keep.sum()
    assert rb.crop_mask(points)[keep].all()  # nothing from the box survives
    assert 0.7 < keep.mean() < 0.8  # ~5 % cropped, then 20 % dropped
    assert np.abs(out - points[keep]).max() < 1.0  # 10 sigma
    again, keep2 = p.apply(points, rb.frame_rng(7, 3))
    np.testing.assert_array_equal(out, again)
    np.testing.assert_array_equal(keep, keep2)
    other, _ = p.apply(points, rb.frame_rng(7, 4))  # another frame draws other noise
    assert not np.array_equal(out[:100], other[:100])
    clean, keep3 = rb.Perturbation().apply(points, rb.frame_rng(0, 0))
    np.testing.assert_array_equal(clean, points)
    assert keep3.all()
