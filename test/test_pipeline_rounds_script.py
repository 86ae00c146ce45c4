"""scripts/pipeline_rounds.py: times the default pipeline beside KISS-ICP, round by round, and says what is wrong."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

from script_helpers import load_script


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    folder = tmp_path_factory.mktemp("velodyne")
    frames = simulate_sequence(SimConfig(preset="urban", sensor="hdl64", frames=4, seed=4251, traffic=False))
    for i, frame in enumerate(frames):
        cloud = np.zeros((len(frame.points), 4), dtype=np.float32)
        cloud[:, :3] = frame.points
        cloud.tofile(folder / f"{i:06d}.bin")
    return folder


def test_rounds_time_every_scan_after_the_first_two(scans, tmp_path, capsys):
    out = tmp_path / "rounds.json"
    assert load_script("pipeline_rounds").main([str(scans), "--rounds", "2", "--register-threads", "1", "--out", str(out),
                                                 "--model-schedule", "every_scan"]) == 0
    result = json.loads(out.read_text())
    assert len(result["pipeline_ms"]) == len(result["kiss_icp_ms"]) == 4  # 2 rounds x (4 scans - 2)
    assert all(ms > 0 for ms in result["pipeline_ms"] + result["kiss_icp_ms"])
    assert {"prepare", "velocity", "gicp", "model_wait"} <= set(result["stages_median_ms"])
    assert "x; stages (ms): " in capsys.readouterr().out


def test_bad_input_is_one_line(scans, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        load_script("pipeline_rounds").main([str(tmp_path), "--rounds", "1"])
    assert exit_.value.code == 2 and "found 0" in capsys.readouterr().err
    assert load_script("pipeline_rounds").main([str(scans), "--rounds", "1", "--model", str(tmp_path / "missing.pt2")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1
