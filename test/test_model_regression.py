"""Regression bars of a model on independently sampled scans: the signed forward bias and the response
to a known large motion.

Each pair is two different simulated scans (their own viewpoint, occlusions, noise and sampling) of
one held-out sequence (urban, hdl64, random trajectory, seed 9600: used by no training config), at the
ground-truth motion between them, registered by the model alone (K = 1, float32).

Point the tests at another model, and at the issue-12 targets instead of the shipped model's bars:
    POINTDIFFORMER_TEST_MODEL=global.pt2 POINTDIFFORMER_TEST_BARS=target pytest -q test/test_model_regression.py
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from pointdifformer_ros.geometry import invert
from pointdifformer_ros.model.runtime import load_registrar, shipped_model_path
from pointdifformer_ros.preprocess import PreprocessConfig, preprocess
from pointdifformer_ros.simulator.simulate import SimConfig, Simulator

MODEL = os.environ.get("POINTDIFFORMER_TEST_MODEL") or str(shipped_model_path())
# (|forward bias| max cm on consecutive pairs, forward response min on ~3 m pairs). "shipped": the bars
# the shipped model passes with a margin (measured, `pytest -q -s` prints them: bias -29.4 cm at 1.06 m per
# pair; it answers 0.62 of a 3.4 m motion; the previous release -25.3 cm and 0.57; a zero-motion guess answers 0). "target": issue 12's |tx_bias_cm| <= 10 and a response
# that keeps 3 m pairs inside the refinement's 1 m basin.
BARS = {"shipped": (35.0, 0.45), "target": (10.0, 0.8)}
BIAS_MAX_CM, RESPONSE_MIN = BARS[os.environ.get("POINTDIFFORMER_TEST_BARS", "shipped")]
LARGE_MOTION_M = 3.0

pytestmark = pytest.mark.skipif(not os.path.isfile(MODEL), reason=f"no model at {MODEL}")


@pytest.fixture(scope="module")
def pairs():
    """(ground-truth translations, estimated translations) of consecutive pairs and of ~3 m pairs."""
    registrar = load_registrar(MODEL, precision="float32")
    sim = Simulator(SimConfig(preset="urban", sensor="hdl64", frames=24, seed=9600))
    frames = [sim.scan(i).frame() for i in range(len(sim))]
    poses = np.stack([f.pose for f in frames])
    config = PreprocessConfig(num_points=registrar.num_points)
    encoded = [registrar.encode(preprocess(f.points, config, seed=0)) for f in frames]
    dist = np.linalg.norm(poses[None, :, :3, 3] - poses[:, None, :3, 3], axis=-1)
    far = [(i, int(np.argmax(dist[i, i:] >= LARGE_MOTION_M)) + i) for i in range(len(frames))
           if (dist[i, i:] >= LARGE_MOTION_M).any()]
    out = {}
    for name, index in (("consecutive", [(i, i + 1) for i in range(len(frames) - 1)]), ("large", far)):
        gt = np.stack([(invert(poses[i]) @ poses[j])[:3, 3] for i, j in index])
        est = np.stack([registrar.register(encoded[i], encoded[j]).translation for i, j in index])
        out[name] = (gt, est)
    return out


def test_forward_motion_is_not_shrunk_towards_zero(pairs):
    gt, est = pairs["consecutive"]
    assert gt[:, 0].mean() > 0.8  # the vehicle drives forward about 1 m per scan
    bias_cm = 100.0 * np.mean(est[:, 0] - gt[:, 0])
    print(f"forward bias {bias_cm:.1f} cm per pair at {gt[:, 0].mean():.2f} m per pair")
    assert abs(bias_cm) <= BIAS_MAX_CM, f"forward bias {bias_cm:.1f} cm per pair"


def test_it_answers_a_known_large_motion(pairs):
    gt, est = pairs["large"]
    assert len(gt) >= 15 and np.all(gt[:, 0] >= 0.9 * LARGE_MOTION_M)  # independently sampled scans ~3 m apart
    response = float(np.mean(est[:, 0] / gt[:, 0]))
    print(f"answers {response:.2f} of a {gt[:, 0].mean():.1f} m forward motion (least {est[:, 0].min():.2f} m)")
    assert response >= RESPONSE_MIN, f"answers {response:.2f} of a {gt[:, 0].mean():.1f} m forward motion"
    assert np.all(est[:, 0] > 0.5), "a 3 m forward motion answered as standing still or backwards"
