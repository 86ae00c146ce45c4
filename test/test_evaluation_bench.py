"""`pointdifformer bench`: JSON contract, both the --model and the random-weights paths."""
from __future__ import annotations

import json

import torch

from pointdifformer_ros.cli import main as cli_main
from pointdifformer_ros.evaluation.bench import synthetic_raw_scan
from pointdifformer_ros.model.config import ModelConfig
from pointdifformer_ros.model.export import export_model
from pointdifformer_ros.model.pointdifformer import PointDifformer


def test_bench_json(tmp_path, capsys):
    torch.manual_seed(0)
    model_path = export_model(PointDifformer(ModelConfig.small(num_points=64)), tmp_path / "small.pt2",
                              precisions=("float32",))
    code = cli_main(["bench", "--json", "--model", str(model_path), "--num-points", "64", "96",
                     "--repeats", "2", "--warmup", "1", "--threads", "1", "--device", "cpu"])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {"cpu"} and set(result["cpu"]) == {"64", "96"}
    trained, random = result["cpu"]["64"], result["cpu"]["96"]
    assert trained["weights"].startswith("trained") and random["weights"].startswith("random")
    for row in (trained, random):
        assert row["ms_per_scan"] > 0 and row["cpu_ms_per_scan"] > 0 and row["peak_rss_mb"] > 0
        assert set(row["stages_ms"]) == {"preprocess", "hks", "encode_network", "register"}
        assert {"backbone", "attention", "correspondence", "svd"} <= set(row["split_ms"])
        assert row["repeats"] == 2 and row["threads"] == 1 and row["precision"] in ("float32", "bfloat16", "int8")
    assert trained["precision"] == "float32"  # the only programs that file has


def test_synthetic_scan_is_kitti_like():
    scan = synthetic_raw_scan(0)
    assert scan.dtype.name == "float32" and scan.shape[1] == 3 and 80_000 < len(scan) < 120_000
    assert (abs(scan[:, 2] + 1.73) < 0.1).mean() > 0.3  # a ground plane under the sensor


def test_bench_pipeline_reports_the_steady_state_and_a_knocked_scan_beside_kiss_icp():
    """--pipeline's measurement: on ordinary scans the model registers only the chain's second pair (on
    demand, off the critical path); every knocked scan and the one after it are timed beside KISS-ICP's,
    and there the model is asked."""
    from pointdifformer_ros.evaluation.bench import KNOCK_EVERY, measure_pipeline
    from pointdifformer_ros.model.runtime import load_registrar
    from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

    raws = [f.points for f in simulate_sequence(SimConfig(preset="urban", sensor="hdl64", frames=10, seed=4244,
                                                          traffic=False))]
    result = measure_pipeline(load_registrar(load=False), raws, warmup=1)
    assert result["pipeline_schedule"] == "on_demand" and result["pipeline_model_pairs"] == 1
    assert result["pipeline_ms_per_scan"] > 0 and result["kiss_icp_ms_per_scan"] > 0
    assert result["pipeline_p95_ms"] >= result["pipeline_ms_per_scan"]
    assert {"prepare", "velocity", "gicp"} <= set(result["pipeline_stages_ms"])
    knocked = result["knocked"]
    assert knocked["pairs"] == 2 * len([i for i in range(2, 10) if i % KNOCK_EVERY == 0])  # the knocked and the next
    assert knocked["model_pairs"] > 1 and knocked["pipeline_ms_max"] >= knocked["pipeline_ms_median"] > 0
    assert knocked["kiss_icp_ms_median"] > 0
