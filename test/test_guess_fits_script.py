"""scripts/guess_fits.py: every refined guess is recorded with its fit and its true error, and the
pipeline is left as it was (the script patches two of its functions while it runs)."""
from __future__ import annotations


import numpy as np

from pointdifformer_ros.datasets.kitti import write_kitti_sequence
from pointdifformer_ros.evaluation.robustness import Knocks, Perturbation
from pointdifformer_ros.odometry import pipeline as odometry
from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

from script_helpers import load_script


def test_knocked_pairs_record_their_guesses_fits_and_errors(tmp_path):
    module = load_script("guess_fits")
    frames = simulate_sequence(SimConfig(preset="urban", sensor="hdl64", frames=5, seed=4244, traffic=False))
    write_kitti_sequence(tmp_path, frames)
    before = (odometry.OdometryPipeline.process, odometry.best_alignment)
    pairs, stats = module.record(tmp_path, None, Perturbation(knocks=Knocks(30.0, 2.0, 1.0)), seed=0)
    assert (odometry.OdometryPipeline.process, odometry.best_alignment) == before
    assert len(pairs) == 4 and sum(stats["candidates"].values()) == 5
    refined = [p for p in pairs if p["primary"]]
    assert refined  # knocked by up to 30 deg and 2 m: the guesses are refined coarse, not confirmed
    for pair in refined:
        names = [g[0] for g in pair["primary"]]
        assert "model" in names and "velocity" in names
        for _, fit, metres, degrees in pair["primary"] + pair["recovery"]:
            assert 0.0 <= fit <= 1.0 and np.isfinite(metres) and np.isfinite(degrees)
    assert all(np.isfinite(p["error"]).all() and p["motion_m"] > 0 for p in pairs)
