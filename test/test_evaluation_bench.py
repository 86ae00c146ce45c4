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
