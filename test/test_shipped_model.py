"""The shipped model really registers: simulated urban scans it never saw (random trajectory, unseen seed).

Guards the artifact in pointdifformer_ros/models/ against a regression to a network that guesses a
typical motion (the failure of the first release candidate, see MODEL_CARD.md): errors must be a
small fraction of the motion, and the estimate must follow the true motion, not a constant.
"""
from __future__ import annotations

import numpy as np
import pytest

from pointdifformer_ros import metrics
from pointdifformer_ros.model.runtime import load_registrar, shipped_model_path
from pointdifformer_ros.geometry import make_pose
from pointdifformer_ros.pipeline import OdometryPipeline
from pointdifformer_ros.preprocess import PreprocessConfig, preprocess
from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

pytestmark = pytest.mark.skipif(not shipped_model_path().is_file(), reason="no shipped model in this checkout")


@pytest.fixture(scope="module")
def frames():
    return list(simulate_sequence(SimConfig(preset="urban", sensor="hdl64", frames=21, seed=9500)))


@pytest.fixture(scope="module")
def run(frames):
    pipeline = OdometryPipeline(load_registrar())
    est = np.stack([pipeline.process(f.stamp, f.points).pose for f in frames])
    gt = np.stack([f.pose for f in frames])
    return gt, est


def test_errors_are_a_small_fraction_of_the_motion(run):
    gt, est = run
    result = metrics.evaluate(gt, est)
    motion_cm = 100 * np.sqrt(np.mean(np.sum(metrics.relative_motions(gt)[:, :3, 3] ** 2, axis=1)))
    assert motion_cm > 50  # the vehicle really moves
    assert result["rte_norm_rmse_cm"] < 0.35 * motion_cm, (result["rte_norm_rmse_cm"], motion_cm)
    assert result["rre_rmse_deg"] < 0.6 and result["rr_5deg_2m"] == 1.0


def test_a_reversed_pair_gives_the_inverse_motion(frames):
    """A regressor of a typical forward motion answers "forward" both ways; registration inverts."""
    registrar = load_registrar()
    config = PreprocessConfig(num_points=registrar.num_points)
    encoded = [registrar.encode(preprocess(f.points, config, seed=0)) for f in frames[:8]]
    loops = []
    for a, b in zip(encoded[:-1], encoded[1:]):
        forward, backward = registrar.register(a, b), registrar.register(b, a)
        loops.append(make_pose(forward.rotation, forward.translation) @ make_pose(backward.rotation, backward.translation))
    loop_cm = 100 * np.linalg.norm(np.stack(loops)[:, :3, 3], axis=1)
    assert np.median(loop_cm) < 25, loop_cm
