"""scripts/shift_search.py: pairs started metres off their true motion, refined coarse, then from the
recovery's shifted starts; counted against ground truth, seeded."""
from __future__ import annotations


from pointdifformer_ros.datasets.kitti import write_kitti_sequence
from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

from script_helpers import load_script


def test_shifted_starts_mend_pairs_started_out_of_reach(tmp_path):
    module = load_script("shift_search")
    write_kitti_sequence(tmp_path, simulate_sequence(SimConfig(preset="urban", sensor="hdl64", frames=6, seed=4245,
                                                               traffic=False)))
    rows = module.run(tmp_path, pairs=12, max_gap=2, shifts=[0.0, 2.0], low=4.0, high=6.0, yaw_deg=3.0, seed=1,
                      recovery_fit=0.4)
    assert rows == module.run(tmp_path, pairs=12, max_gap=2, shifts=[0.0, 2.0], low=4.0, high=6.0, yaw_deg=3.0,
                              seed=1, recovery_fit=0.4)  # seeded: the same pairs and starts
    assert all(4.0 <= r["start"][0] <= 6.1 and 1 <= r["frames"][1] - r["frames"][0] <= 2 for r in rows)
    off_before = sum(r["coarse"][3] for r in rows)
    off_after = sum(r["shifted"]["2"][3] for r in rows)
    assert off_before >= 2 and off_after < off_before  # some starts are out of one gate's reach; shifts mend them
    # the best of the coarse result and its shifted starts never fits worse than the coarse result alone
    assert all(r["shifted"][k][0] >= r["coarse"][0] for r in rows for k in ("0", "2"))
    lines = module.summary(rows, 0.3)
    assert len(lines) == 3 and lines[0].startswith("12 pairs")
