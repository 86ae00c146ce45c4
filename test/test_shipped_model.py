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
from pointdifformer_ros.model.diagnostics import reversal_loop_cm, shift_response
from pointdifformer_ros.pipeline import OdometryPipeline
from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

# Bars for the shipped model, a margin below what it measures (MODEL_CARD.md). The step-3000 release
# candidate that regressed a typical motion measured shift response 0.30 and a loop error of 160 cm.
SHIFT_RESPONSE_MIN = 0.5
LOOP_MEDIAN_MAX_CM = 60.0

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


def test_it_registers_rather_than_guessing(frames):
    registrar = load_registrar()
    scans = [f.points for f in frames[:8]]
    assert shift_response(registrar, scans) > SHIFT_RESPONSE_MIN
    assert np.median(reversal_loop_cm(registrar, scans)) < LOOP_MEDIAN_MAX_CM
