"""Simulator output: byte-identical for a seed, readable by the dataset readers in both formats, CLI."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pointdifformer_ros import cli
from pointdifformer_ros.datasets import open_sequence
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.simulator.simulate import SimConfig, Simulator, simulate_sequence, write_simulation

TINY = dict(sensor="vlp16", columns=360, frames=3)


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        write_simulation(tmp_path / name, SimConfig(seed=seed, **TINY), "kitti", progress=False)
    a, b, c = (_tree_bytes(tmp_path / n) for n in "abc")
    assert a.keys() == b.keys() and a == b
    assert a["poses/00.txt"] != c["poses/00.txt"]
    assert a["sequences/00/velodyne/000001.bin"] != c["sequences/00/velodyne/000001.bin"]
    for name in ("a", "b"):  # bags embed their folder's name, so compare two folders named alike
        write_simulation(tmp_path / name / "bag", SimConfig(seed=7, **TINY), "bag", progress=False)
    assert _tree_bytes(tmp_path / "a" / "bag") == _tree_bytes(tmp_path / "b" / "bag")


def test_scans_are_random_access_deterministic():
    """Scan i does not depend on which scans were made before it (each has its own seeded stream)."""
    sim = Simulator(SimConfig(seed=3, **TINY))
    late = sim.scan(2)
    sim.scan(0)
    again = sim.scan(2)
    assert np.array_equal(late.points, again.points) and np.array_equal(late.intensity, again.intensity)


@pytest.fixture(scope="module")
def frames():
    return list(simulate_sequence(SimConfig(seed=11, **TINY)))


def test_kitti_layout_reads_back(tmp_path, frames):
    write_simulation(tmp_path, SimConfig(seed=11, **TINY), "kitti", progress=False)
    assert (tmp_path / "sequences" / "00" / "velodyne" / "000002.bin").is_file()
    assert (tmp_path / "poses" / "00.txt").is_file()
    back = list(open_sequence(tmp_path))
    assert len(back) == len(frames)
    for got, want in zip(back, frames):
        assert np.array_equal(got.points, want.points)
        assert np.allclose(got.intensity, want.intensity)
        assert np.allclose(got.pose, want.pose, atol=1e-9)
        assert got.stamp == pytest.approx(want.stamp)


def test_bag_reads_back_with_ring_and_time(tmp_path, frames):
    bag = tmp_path / "sim_bag"
    write_simulation(bag, SimConfig(seed=11, **TINY), "bag", progress=False)
    back = list(open_sequence(bag))
    assert len(back) == len(frames)
    for got, want in zip(back, frames):
        assert np.array_equal(got.points, want.points)
        assert np.array_equal(got.ring, want.ring) and np.allclose(got.time, want.time)
        assert np.allclose(got.intensity, want.intensity)
        assert np.allclose(got.pose, want.pose, atol=1e-9)
        assert got.stamp == pytest.approx(want.stamp, abs=1e-9)


def test_existing_output_is_refused_before_simulating(tmp_path):
    (tmp_path / "sequences" / "00").mkdir(parents=True)
    with pytest.raises(UserError, match="exists"):
        write_simulation(tmp_path, SimConfig(seed=1, **TINY), "kitti", progress=False)


def test_cli_writes_and_reports_bad_input(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["simulate", "--out", str(out), "--sensor", "vlp16", "--columns", "360", "--frames", "2"]) == 0
    assert len(list((out / "sequences" / "00" / "velodyne").glob("*.bin"))) == 2
    assert cli.main(["simulate", "--out", str(out), "--frames", "2"]) == 2
    assert "exists" in capsys.readouterr().err
    assert cli.main(["simulate", "--out", str(tmp_path / "x"), "--trajectory", "kitti"]) == 2
    assert "kitti:NN" in capsys.readouterr().err
    assert cli.main(["simulate", "--out", str(tmp_path / "y"), "--frames", "0"]) == 2
    assert cli.main(["simulate", "--sensor", "vlp16"]) == 2
    assert "--out is required" in capsys.readouterr().err


def test_missing_trajectory_data_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="not found"):
        Simulator(SimConfig(trajectory="kitti:00", data_root=tmp_path, **TINY))
    with pytest.raises(UserError, match="not found"):
        Simulator(SimConfig(trajectory="boreas:nope", data_root=tmp_path, **TINY))
