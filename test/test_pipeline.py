"""The shared scan -> pose pipeline: averaging over several samplings per scan."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointdifformer_ros.errors import ScanError
from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig
from pointdifformer_ros.preprocess import PreprocessConfig
from pointdifformer_ros.registration import Registration, average_registrations


class CentroidRegistrar:
    """Translation = difference of the sampled centroids: depends on which points were sampled."""

    def __init__(self, invalid_every: int = 0):
        self.encoded = self.registered = 0
        self.invalid_every = invalid_every

    def encode(self, points):
        self.encoded += 1
        return np.asarray(points, dtype=np.float64)

    def register(self, previous, current):
        self.registered += 1
        if self.invalid_every and self.registered % self.invalid_every == 0:
            return Registration(np.eye(3), np.zeros(3), 0.0, False)
        return Registration(np.eye(3), previous.mean(axis=0) - current.mean(axis=0), 0.8, True)


def _scans():
    rng = np.random.default_rng(0)
    world = rng.uniform(-30, 30, (3000, 3))
    # each scan sees its own subset of the world, so which points a sampling keeps matters
    return [(world[rng.random(len(world)) < 0.7] - [0.9 * k, 0.0, 0.0]).astype(np.float32) for k in range(3)]


def _config(samplings: int, seed: int = 0) -> PipelineConfig:
    return PipelineConfig(preprocess=PreprocessConfig(num_points=64, voxel_size=0.0), seed=seed, samplings=samplings,
                          refinement="none")


def test_samplings_average_the_single_sampling_registrations():
    scans = _scans()
    registrar = CentroidRegistrar()
    pipeline = OdometryPipeline(registrar, _config(4))
    steps = [pipeline.process(0.1 * k, s) for k, s in enumerate(scans)]
    assert registrar.encoded == 4 * 3 and registrar.registered == 4 * 2
    singles = []
    for seed in range(4):
        single = OdometryPipeline(CentroidRegistrar(), _config(1, seed))
        singles.append([single.process(0.1 * k, s).relative for k, s in enumerate(scans)][1])
    np.testing.assert_allclose(steps[1].relative, np.mean(singles, axis=0), atol=1e-12)
    # averaging beats a typical single sampling here: the sampling noise partly cancels
    truth = np.array([0.9, 0.0, 0.0])
    single_err = np.mean([np.linalg.norm(s[:3, 3] - truth) for s in singles])
    assert np.linalg.norm(steps[1].relative[:3, 3] - truth) < single_err


def test_invalid_samplings_are_left_out_and_all_invalid_skips_the_scan():
    scans = _scans()
    pipeline = OdometryPipeline(CentroidRegistrar(invalid_every=2), _config(2))
    pipeline.process(0.0, scans[0])
    step = pipeline.process(0.1, scans[1])
    assert step.quality == pytest.approx(0.8 / 2)  # one of two samplings valid
    always_invalid = OdometryPipeline(CentroidRegistrar(invalid_every=1), _config(2))
    always_invalid.process(0.0, scans[0])
    with pytest.raises(ScanError, match="registration invalid"):
        always_invalid.process(0.1, scans[1])
    np.testing.assert_array_equal(always_invalid.pose, np.eye(4))


def test_average_of_rigid_transforms():
    a = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    b = Rotation.from_euler("z", -10, degrees=True).as_matrix()
    mean = average_registrations([Registration(a, np.array([1.0, 0, 0]), 1, True),
                                  Registration(b, np.array([3.0, 0, 0]), 1, True)])
    np.testing.assert_allclose(mean[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(mean[:3, 3], [2.0, 0, 0])
    one = average_registrations([Registration(a, np.array([1.0, 2, 3]), 1, True)])
    np.testing.assert_allclose(one[:3, :3], a)
    np.testing.assert_allclose(one[:3, 3], [1, 2, 3])


@pytest.mark.parametrize("samplings", [0, 17])
def test_samplings_out_of_range_is_a_user_error(samplings):
    from pointdifformer_ros.errors import UserError

    with pytest.raises(UserError, match=r"samplings must be in \[1, 16\]"):
        PipelineConfig(samplings=samplings)
