"""The pointdifformer path of replay: model artifact -> shared OdometryPipeline -> metrics.

Uses the shipped model when it exists; otherwise a seeded random-weight small model exported
through the model helper's export API. That one tests plumbing only: its accuracy is meaningless.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pointdifformer_ros import cli
from pointdifformer_ros.evaluation import metrics
from pointdifformer_ros.datasets import open_sequence
from pointdifformer_ros.datasets.kitti import write_kitti_sequence
from pointdifformer_ros.model.runtime import load_registrar, shipped_model_path
from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig
from pointdifformer_ros.preprocess import PreprocessConfig
from test_replay_world import make_frames


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    if shipped_model_path().is_file():
        return shipped_model_path()
    import torch

    from pointdifformer_ros.model.config import ModelConfig
    from pointdifformer_ros.model.export import export_model
    from pointdifformer_ros.model.pointdifformer import PointDifformer

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "random_small_plumbing_only.pt2"
    export_model(PointDifformer(ModelConfig.small()).eval(), path, weights="random")
    return path


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    write_kitti_sequence(root, make_frames(6))
    return root


def run_replay(args: list[object]) -> int:
    return cli.main(["replay", *map(str, args), "--no-progress"])


def test_model_row_files_and_model_info(model_path, kitti_root, tmp_path):
    """The model's own row comes with the model on every pair (every_scan); on demand it is left out, as
    the model sees only the pairs where the velocity step is in doubt."""
    out, on_demand = tmp_path / "out", tmp_path / "on_demand"
    assert run_replay([kitti_root, "--model", model_path, "--baseline", "icp", "--out", out,
                       "--model-schedule", "every_scan"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert list(doc["methods"]) == ["pointdifformer", "pointdifformer-model", "icp"]
    assert (out / "pointdifformer-model_trajectory_kitti.txt").is_file()
    assert doc["pipeline"]["model_schedule"] == "every_scan"
    assert run_replay([kitti_root, "--model", model_path, "--out", on_demand]) == 0
    assert list(json.loads((on_demand / "metrics.json").read_text())["methods"]) == ["pointdifformer"]
    m = doc["methods"]["pointdifformer"]
    assert set(metrics.METRIC_KEYS) <= set(m) and m["frames"] + m["skipped"] == 6
    reg = load_registrar(model_path, load=False)
    assert doc["model"]["path"] == str(reg.path) and doc["model"]["device"] == "cpu"
    assert doc["model"]["precision"] == reg.precision
    assert doc["model"]["preprocess"]["num_points"] == reg.num_points
    assert doc["model"]["metadata"]["num_points"] == reg.num_points
    assert (out / "trajectory_tum.txt").is_file() and (out / "trajectory_kitti.txt").is_file()
    assert doc["pipeline"]["initial_guess"] == "auto" and doc["pipeline"]["refinement_threads"] == 1
    consistency = m["pipeline"]["covariance"]  # the published covariances against the true errors
    assert consistency["pairs"] == m["frames"] - 1 and consistency["nees_mean"] > 0
    assert 0 <= consistency["nees_within_95"] <= 1


def test_replay_runs_exactly_the_shared_pipeline(model_path, kitti_root, tmp_path):
    """The trajectory replay writes is the one OdometryPipeline gives with the model's preprocessing."""
    out = tmp_path / "out"
    assert run_replay([kitti_root, "--model", model_path, "--seed", 0, "--out", out]) == 0
    written = np.loadtxt(out / "trajectory_kitti.txt").reshape(-1, 3, 4)
    reg = load_registrar(model_path, load=False)
    # spelled out, not replay's helpers: the default preprocessing at the model's N (these models'
    # metadata names no other), sampling seed 0, one sampling, and no chain resets offline
    assert "preprocess" not in reg.metadata and "preprocess" not in (reg.metadata.get("training") or {})
    config = PipelineConfig(preprocess=PreprocessConfig(num_points=reg.num_points), seed=0, samplings=1,
                            max_time_gap=0.0, reset_on_backwards=False)
    pipe = OdometryPipeline(reg, config)
    frames = list(open_sequence(kitti_root))
    try:
        direct = np.stack([frames[0].pose @ pipe.process(f.stamp, f.points).pose for f in frames])
    finally:
        pipe.close()
    np.testing.assert_allclose(written, direct[:, :3, :], atol=1e-9)


def test_model_replay_is_deterministic(model_path, kitti_root, tmp_path):
    docs = []
    for name in ("a", "b"):
        out = tmp_path / name
        assert run_replay([kitti_root, "--model", model_path, "--noise-sigma", "0.05", "--out", out]) == 0
        doc = json.loads((out / "metrics.json").read_text())
        for method in doc["methods"].values():
            for key in metrics.TIMING_KEYS:
                method.pop(key, None)
        docs.append(doc)
    assert docs[0] == docs[1]


def test_missing_model_is_a_one_line_error(kitti_root, tmp_path, capsys):
    assert run_replay([kitti_root, "--model", tmp_path / "nope.pt2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pointdifformer replay: error:") and "nope.pt2" in err[0]
