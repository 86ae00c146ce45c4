"""The embedded demo (`pointdifformer replay` with no input): simulated once, then served from the cache."""
from __future__ import annotations

import argparse
import json

import pytest

from pointdifformer_ros import cli
from pointdifformer_ros.evaluation import replay
from pointdifformer_ros.simulator import demo

SMALL_DEMO = {**demo.DEMO_SIM, "frames": 4}  # the real demo has 200 scans; same code path


@pytest.fixture
def small_demo(tmp_path, monkeypatch):
    monkeypatch.setenv("POINTDIFFORMER_ROS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(demo, "DEMO_SIM", SMALL_DEMO)
    return tmp_path / "cache"


def test_demo_simulates_once_then_uses_the_cache(small_demo, tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["replay", "--no-model", "--baseline", "icp", "--no-progress", "--out", str(out)]) == 0
    first = capsys.readouterr()
    assert "simulating the demo sequence" in first.err
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["input"]["kind"] == "demo" and doc["methods"]["icp"]["frames"] == 4
    assert doc["methods"]["icp"]["rr_5deg_2m"] == 1.0
    cached = [p for p in small_demo.iterdir() if not p.name.startswith(".")]
    assert len(cached) == 1 and (cached[0] / "poses" / "00.txt").is_file()
    assert not [p for p in small_demo.iterdir() if p.name.startswith(".")]  # no partial leftovers

    assert cli.main(["replay", "--no-model", "--baseline", "icp", "--no-progress", "--out", str(out),
                     "--overwrite"]) == 0
    assert "simulating" not in capsys.readouterr().err
    again = json.loads((out / "metrics.json").read_text())
    for d in (doc, again):
        for key in ("ms_per_scan_mean", "ms_per_scan_p95", "hz", "peak_mem_mb"):
            d["methods"]["icp"].pop(key)
    assert again == doc


def test_demo_cache_key_follows_the_config():
    assert demo._demo_key(SMALL_DEMO) != demo._demo_key({**SMALL_DEMO, "seed": 1})
    assert demo._demo_key(SMALL_DEMO) == demo._demo_key(dict(SMALL_DEMO))


def test_demo_defaults_to_model_and_kiss():
    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    assert replay._method_names(parser.parse_args([])) == ["pointdifformer", "kiss-icp"]
    assert replay._method_names(parser.parse_args(["--baseline", "icp"])) == ["pointdifformer", "icp"]
    assert replay._method_names(parser.parse_args(["some.mcap"])) == ["pointdifformer"]
