"""Realism check: its statistics on real KITTI scans, and simulated urban scans against them."""
from __future__ import annotations

import numpy as np
import pytest

from pointdifformer_ros import cli
from pointdifformer_ros.simulator.realism import format_table, ground_mask, load_kitti, scan_stats
from pointdifformer_ros.simulator.simulate import SimConfig, Simulator


def test_kitti_scan_lines_are_the_64_lasers_in_elevation_order(kitti_root):
    for points, lines, _ in load_kitti(kitti_root)[::5]:
        assert lines.min() == 0 and lines.max() == 63
        assert np.all(np.diff(lines) <= 0)  # the file stores the lasers top first
        far = np.linalg.norm(points[:, :2], axis=1) > 15
        elev = np.array([np.median(np.arcsin(points[m, 2] / np.linalg.norm(points[m], axis=1)))
                         for m in ((lines == k) & far for k in range(34, 64))])
        assert np.all(np.diff(elev) > 0)


def test_ground_mask_on_a_synthetic_street():
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-20, 20, (5000, 2)), rng.normal(-1.73, 0.02, 5000)])
    wall = np.column_stack([rng.uniform(-20, 20, 2000), np.full(2000, 8.0), rng.uniform(-1.5, 3.0, 2000)])
    mask = ground_mask(np.concatenate([ground, wall]))
    assert mask[:5000].mean() > 0.98 and mask[5000:].mean() < 0.1


@pytest.fixture(scope="module")
def sim_stats():
    sim = Simulator(SimConfig(preset="urban", sensor="hdl64", frames=3, seed=0))
    return [scan_stats(s.points, s.ring, s.intensity) for s in (sim.scan(i) for i in range(3))]


def test_simulated_urban_scans_resemble_kitti(kitti_root, sim_stats):
    real = [scan_stats(p, r, i) for p, r, i in load_kitti(kitti_root)[::4]]

    def mean(stats, attr):
        return float(np.mean([getattr(s, attr) for s in stats]))

    assert mean(sim_stats, "points") == pytest.approx(mean(real, "points"), rel=0.15)
    assert mean(sim_stats, "ground_fraction") == pytest.approx(mean(real, "ground_fraction"), abs=0.15)
    assert mean(sim_stats, "nn_median") == pytest.approx(mean(real, "nn_median"), rel=0.3)
    assert mean(sim_stats, "intensity_median") == pytest.approx(mean(real, "intensity_median"), abs=0.1)
    sim_rings = np.mean([s.ring_counts for s in sim_stats], axis=0)
    real_rings = np.mean([s.ring_counts for s in real], axis=0)
    assert np.all(sim_rings > 0.4 * real_rings)  # every laser returns, as on the real sensor
    table = format_table(real, sim_stats, "sim")
    assert "ground fraction" in table and table.count("\n") > 20


def test_realism_report_command(kitti_root, tmp_path, capsys):
    image = tmp_path / "bev.png"
    args = ["simulate", "--realism-report", "--frames", "2", "--image", str(image),
            "--data-root", str(kitti_root.parent)]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "KITTI 00 real (16 scans)" in out and "points per ring" in out
    assert image.stat().st_size > 10_000 and image.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
