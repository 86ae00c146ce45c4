"""scripts/repeatability.py: every preprocessing option it measures gives the model's 512 points, deterministically."""
from __future__ import annotations


import numpy as np

from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

from script_helpers import load_script


def test_every_option_samples_512_points_the_same_way_twice():
    module = load_script("repeatability")
    scan = next(iter(simulate_sequence(SimConfig(preset="urban", sensor="vlp16", frames=1, seed=5, traffic=False))))
    for name, option in module.OPTIONS.items():
        a, b = module.sample(scan.points, option, seed=1), module.sample(scan.points, option, seed=1)
        assert a.shape == (512, 3) and np.isfinite(a).all(), name
        np.testing.assert_array_equal(a, b)
    line = np.array([[0.0, 0, 0], [0.1, 0, 0], [10.0, 0, 0], [5.0, 0, 0]])
    for seed in range(4):  # whatever the start, farthest-point sampling never keeps both close points
        fps = module.farthest_point_sample(line, 3, seed=seed)
        gaps = np.linalg.norm(fps[:, None] - fps[None], axis=-1)[np.triu_indices(3, 1)]
        assert gaps.min() >= 4.9
