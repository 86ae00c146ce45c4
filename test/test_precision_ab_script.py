"""scripts/precision_ab.py: the model's chain with two precisions of one file, interleaved, and one-line errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pointdifformer_ros.model.int8 import int8_supported
from pointdifformer_ros.model.runtime import shipped_model_path
from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

from script_helpers import load_script

pytestmark = pytest.mark.skipif(not shipped_model_path().is_file() or not int8_supported(),
                                reason="needs the shipped model and the x86 int8 kernels")


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scans")
    for i, frame in enumerate(simulate_sequence(SimConfig(preset="urban", sensor="hdl64", frames=3, seed=4252,
                                                          traffic=False))):
        np.save(folder / f"{i:06d}.npy", frame.points.astype(np.float32))
    return folder


@pytest.fixture(autouse=True)
def keep_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_every_precision_times_every_scan_after_the_first(scans, capsys):
    script = load_script("precision_ab")
    times = script.chain_times(None, [np.load(f) for f in sorted(scans.glob("*.npy"))], ["float32", "int8"], 2)
    assert set(times) == {"float32", "int8"}
    assert all(len(t["wall_ms"]) == len(t["cpu_ms"]) == 4 and min(t["wall_ms"]) > 0 for t in times.values())
    assert script.main([str(scans), "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "float32: " in out and "int8: " in out and "medians of 2; 1 thread(s)" in out


def test_bad_input_is_one_line(scans, tmp_path, capsys):
    script = load_script("precision_ab")
    assert script.main([str(tmp_path), "--rounds", "1"]) == 2
    assert "two or more .bin/.npy scans" in capsys.readouterr().err
    assert script.main([str(scans), "--precisions", "float32,float16"]) == 2
    err = capsys.readouterr().err
    assert "float16" in err and len(err.strip().splitlines()) == 1
