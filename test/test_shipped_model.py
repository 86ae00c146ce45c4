"""The shipped model really registers: simulated urban scans it never saw (random trajectory, unseen seed).

Guards the artifact in pointdifformer_ros/models/ against a regression to a network that guesses a
typical motion (the failure of the first release candidate, see MODEL_CARD.md): its errors must stay
well below the motion itself, it must respond to a known shift of the scan, and registering a pair
both ways must roughly close the loop. This sequence drives 1.17 m per scan, faster than the held-out
KITTI 07 segment of the model card. `pytest -q -s` prints what it measures.
"""
from __future__ import annotations

import numpy as np
import pytest

from pointdifformer_ros.evaluation import metrics
from pointdifformer_ros.model.artifact import cpu_has_bf16, read_metadata
from pointdifformer_ros.model.int8 import int8_supported
from pointdifformer_ros.model.runtime import load_registrar, shipped_model_path
from pointdifformer_ros.model.diagnostics import reversal_loop_cm, shift_response
from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig
from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

# Bars with a margin to what the shipped model measures in these tests (shift response 0.71, loop median
# 17 cm, RTE RMSE 0.45 of the motion, rotation RMSE 0.481 deg; the previous release 0.70, 43 cm, 0.297 deg). The first release candidate, which regressed "about 1 m forward",
# fails both diagnostics (on the model card's held-out sequence: 0.32 and 165 cm); a zero-motion guess has
# RTE 1.0 of the motion.
SHIFT_RESPONSE_MIN = 0.55
LOOP_MEDIAN_MAX_CM = 100.0
MOTION_FRACTION_MAX = 0.6

pytestmark = pytest.mark.skipif(not shipped_model_path().is_file(), reason="no shipped model in this checkout")


def _runnable() -> list[str]:
    """The shipped file's precisions this machine runs: each is held to the same bars."""
    if not shipped_model_path().is_file():
        return ["float32"]
    runs = {"float32": True, "bfloat16": cpu_has_bf16(), "int8": int8_supported()}
    return [p for p in read_metadata(shipped_model_path())["precisions"] if runs.get(p)]


@pytest.fixture(scope="module", params=_runnable())
def precision(request):
    return request.param


@pytest.fixture(scope="module")
def frames():
    return list(simulate_sequence(SimConfig(preset="urban", sensor="hdl64", frames=21, seed=9500)))


@pytest.fixture(scope="module")
def run(frames, precision):
    pipeline = OdometryPipeline(load_registrar(precision=precision), PipelineConfig(refinement="none"))  # the model alone
    est = np.stack([pipeline.process(f.stamp, f.points).pose for f in frames])
    gt = np.stack([f.pose for f in frames])
    return gt, est


def test_errors_are_a_small_fraction_of_the_motion(run, precision):
    gt, est = run
    result = metrics.evaluate(gt, est)
    motion_cm = 100 * np.sqrt(np.mean(np.sum(metrics.relative_motions(gt)[:, :3, 3] ** 2, axis=1)))
    assert motion_cm > 50  # the vehicle really moves
    print(f"{precision}: RTE RMSE {result['rte_norm_rmse_cm']:.1f} cm = {result['rte_norm_rmse_cm'] / motion_cm:.2f} of the motion, "
          f"rotation RMSE {result['rre_rmse_deg']:.3f} deg")
    assert result["rte_norm_rmse_cm"] < MOTION_FRACTION_MAX * motion_cm, (result["rte_norm_rmse_cm"], motion_cm)
    assert result["rre_rmse_deg"] < 0.5 and result["rr_5deg_2m"] == 1.0


def test_it_registers_rather_than_guessing(frames, precision):
    registrar = load_registrar(precision=precision)
    scans = [f.points for f in frames[:8]]
    response, loop_cm = shift_response(registrar, scans), float(np.median(reversal_loop_cm(registrar, scans)))
    print(f"{precision}: shift response {response:.2f}, reversal loop median {loop_cm:.0f} cm")
    assert response > SHIFT_RESPONSE_MIN
    assert loop_cm < LOOP_MEDIAN_MAX_CM
