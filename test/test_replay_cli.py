"""`pointdifformer replay` end to end on tiny inputs of every kind, written into tmp_path.

The scans are exact views of a small static synthetic world (test_replay_world.py) from known
poses, so the registration baselines must recover the motion almost exactly.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointdifformer_ros import cli
from pointdifformer_ros.evaluation import metrics
from pointdifformer_ros.datasets.base import Frame
from pointdifformer_ros.datasets.kitti import write_kitti_sequence
from pointdifformer_ros.datasets.poses import write_tum
from pointdifformer_ros.datasets.writers import write_bag
from test_metrics import evo_errors
from test_replay_world import make_frames

BOREAS_HEADER = ("GPSTime,easting,northing,altitude,vel_east,vel_north,vel_up,roll,pitch,heading,"
                 "angvel_z,angvel_y,angvel_x")


def replay(args: list[str]) -> int:
    return cli.main(["replay", *map(str, args), "--no-progress"])


def read_metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    write_kitti_sequence(root, make_frames(8), sequence="07")
    return root


def test_schema_outputs_and_accuracy_on_kitti_layout(kitti_root, tmp_path, capsys):
    out = tmp_path / "run"
    assert replay([kitti_root, "--sequence", "07", "--no-model", "--baseline", "icp", "--baseline", "kiss-icp",
                   "--out", out]) == 0
    printed = capsys.readouterr().out
    assert "icp" in printed and "kiss-icp" in printed and "x time" in printed
    doc = read_metrics(out)
    assert set(doc) == {"methods", "input", "model", "pipeline"} and doc["model"] is None and doc["pipeline"] is None
    assert list(doc["methods"]) == ["icp", "kiss-icp"]
    assert doc["input"]["kind"] == "kitti" and doc["input"]["frames"] == 8
    for name, m in doc["methods"].items():
        assert set(metrics.METRIC_KEYS) <= set(m), name
        assert m["frames"] == 8 and m["skipped"] == 0
        assert m["rr_5deg_2m"] == 1.0
        assert m["rte_norm_mae_cm"] < 3.0 and m["rre_geodesic_mae_deg"] < 0.1, (name, m)
        assert m["kitti_t_rel_pct"] is None  # 7 m of trajectory: no 100 m segment
        assert m["ms_per_scan_mean"] > 0 and m["hz"] > 0 and m["peak_mem_mb"] > 0
    names = {p.name for p in out.iterdir()}
    assert {"metrics.json", "trajectory.png", "error_distribution.png", "errors_over_time.png",
            "icp_trajectory_tum.txt", "icp_trajectory_kitti.txt", "kiss-icp_trajectory_tum.txt",
            "gt_trajectory_tum.txt", "gt_trajectory_kitti.txt"} <= names
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp dirs left


def test_trajectories_read_back_by_evo(kitti_root, tmp_path):
    from evo.tools import file_interface

    out = tmp_path / "run"
    assert replay([kitti_root, "--no-model", "--baseline", "icp", "--out", out]) == 0
    frames = make_frames(8)
    gt_tum = file_interface.read_tum_trajectory_file(str(out / "gt_trajectory_tum.txt"))
    np.testing.assert_allclose(gt_tum.timestamps, [f.stamp for f in frames], atol=1e-9)
    np.testing.assert_allclose(np.stack(gt_tum.poses_se3), np.stack([f.pose for f in frames]), atol=1e-6)
    gt_kitti = file_interface.read_kitti_poses_file(str(out / "gt_trajectory_kitti.txt"))
    np.testing.assert_allclose(np.stack(gt_kitti.poses_se3), np.stack([f.pose for f in frames]), atol=1e-6)
    est_tum = file_interface.read_tum_trajectory_file(str(out / "icp_trajectory_tum.txt"))
    est_kitti = file_interface.read_kitti_poses_file(str(out / "icp_trajectory_kitti.txt"))
    np.testing.assert_allclose(np.stack(est_tum.poses_se3), np.stack(est_kitti.poses_se3), atol=1e-6)
    np.testing.assert_allclose(est_tum.poses_se3[0], frames[0].pose, atol=1e-9)  # anchored at GT
    # evo, from the written files alone, reproduces the reported ATE and per-pair errors
    m = read_metrics(out)["methods"]["icp"]
    ate, rte_cm, rre_deg = evo_errors(gt_tum, est_tum)
    assert m["ate_rmse_m"] > 1e-4  # not trivially zero
    assert ate == pytest.approx(m["ate_rmse_m"], rel=1e-6, abs=1e-9)
    assert rte_cm == pytest.approx(m["rte_norm_rmse_cm"], rel=1e-6)
    assert rre_deg == pytest.approx(m["rre_geodesic_rmse_deg"], rel=1e-6)



def test_replay_is_deterministic(kitti_root, tmp_path):
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        assert replay([kitti_root, "--no-model", "--baseline", "icp", "--baseline", "kiss-icp",
                       "--noise-sigma", "0.05", "--drop-rate", "0.2", "--out", out]) == 0
    a, b = (read_metrics(o) for o in outs)
    for doc in (a, b):
        for m in doc["methods"].values():
            for key in metrics.TIMING_KEYS:
                m.pop(key, None)
    assert a == b
    assert (outs[0] / "icp_trajectory_tum.txt").read_text() == (outs[1] / "icp_trajectory_tum.txt").read_text()


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_input(tmp_path, storage):
    bag = tmp_path / f"seq_{storage}"
    write_bag(bag, make_frames(6, with_time=True), storage=storage, progress=False)
    out = tmp_path / "out"
    assert replay([bag, "--no-model", "--baseline", "icp", "--out", out]) == 0
    doc = read_metrics(out)
    assert doc["input"]["kind"] == "bag" and doc["methods"]["icp"]["frames"] == 6
    assert doc["methods"]["icp"]["rte_norm_mae_cm"] < 3.0


def test_bag_with_gt_file_and_start_limit(tmp_path):
    frames = make_frames(8)
    bag = tmp_path / "nogt.mcap"
    write_bag(bag, make_frames(8, with_pose=False), progress=False)
    gt = tmp_path / "gt.txt"
    write_tum(gt, np.array([f.stamp for f in frames]), np.stack([f.pose for f in frames]))
    out = tmp_path / "out"
    assert replay([bag, "--gt-file", gt, "--start", 2, "--limit", 5, "--no-model", "--baseline", "icp",
                   "--out", out]) == 0
    doc = read_metrics(out)
    assert doc["input"]["start"] == 2 and doc["methods"]["icp"]["frames"] == 5
    stamps = np.loadtxt(out / "icp_trajectory_tum.txt")[:, 0]
    np.testing.assert_allclose(stamps, [f.stamp for f in frames[2:7]])


def write_boreas(root: Path, frames: list[Frame]) -> None:
    """A Boreas folder: lidar/<us>.bin (x, y, z, intensity, ring, time) + applanix/lidar_poses.csv."""
    for sub in ("lidar", "applanix", "calib"):
        (root / sub).mkdir(parents=True)
    rows = []
    for f in frames:
        us = int(round(f.stamp * 1e6))
        n = len(f.points)
        data = np.column_stack([f.points, np.full(n, 0.5), np.zeros(n), f.time]).astype(np.float32)
        data.tofile(root / "lidar" / f"{us}.bin")
        # the devkit's rotation is (Rz(heading) Ry(pitch) Rx(roll))^T
        heading, pitch, roll = Rotation.from_matrix(f.pose[:3, :3].T).as_euler("ZYX")
        values = [float(v) for v in (*f.pose[:3, 3], 0, 0, 0, roll, pitch, heading, 0, 0, 0)]
        rows.append(",".join([str(us), *map(repr, values)]) + "\n")
    (root / "applanix" / "lidar_poses.csv").write_text(BOREAS_HEADER + "\n" + "".join(rows))
    np.savetxt(root / "calib" / "T_applanix_lidar.txt", np.eye(4))


def test_boreas_input_with_kiss_deskew_inputs(tmp_path):
    seq = tmp_path / "boreas-2021-01-01-00-00"
    write_boreas(seq, make_frames(6, with_time=True, distort=True))
    out = tmp_path / "out"
    assert replay([seq, "--no-model", "--baseline", "kiss-icp", "--baseline", "icp", "--out", out]) == 0
    doc = read_metrics(out)
    assert doc["input"]["kind"] == "boreas"
    assert doc["methods"]["icp"]["rte_norm_mae_cm"] < 3.0
    assert doc["methods"]["kiss-icp"]["rr_5deg_2m"] == 1.0


def test_perturbations_raise_the_error_and_are_recorded(kitti_root, tmp_path):
    clean, noisy = tmp_path / "clean", tmp_path / "noisy"
    assert replay([kitti_root, "--no-model", "--baseline", "icp", "--out", clean]) == 0
    assert replay([kitti_root, "--no-model", "--baseline", "icp", "--noise-sigma", "0.3", "--crop-region",
                   "--drop-rate", "0.3", "--out", noisy]) == 0
    c, n = read_metrics(clean), read_metrics(noisy)
    assert n["input"]["perturbation"] == {"noise_sigma": 0.3, "crop_box": [-30.0, -15.0, -5.0, 0.0],
                                          "drop_rate": 0.3, "knocks": None, "drop_frames": 0}
    assert n["methods"]["icp"]["rte_norm_mae_cm"] > 2 * c["methods"]["icp"]["rte_norm_mae_cm"]
    box = tmp_path / "box"
    assert replay([kitti_root, "--no-model", "--baseline", "icp", "--crop-box", "0,-20,40,20", "--out", box]) == 0
    assert read_metrics(box)["input"]["perturbation"]["crop_box"] == [0.0, -20.0, 40.0, 20.0]


def test_robustness_sweep(kitti_root, tmp_path, capsys):
    out = tmp_path / "rob"
    assert replay([kitti_root, "--no-model", "--baseline", "icp", "--limit", 5, "--robustness", "--out", out]) == 0
    table = capsys.readouterr().out
    assert "noise_sigma 0.75" in table and "drop_frames 10" in table and "knocks 22.5,2.5,0.5" in table
    doc = json.loads((out / "robustness.json").read_text())
    assert [lv.get("noise_sigma") for lv in doc["levels"]] == [0.25, 0.5, 0.75, 1.0, None, None]
    assert doc["levels"][4]["drop_frames"] == 10 and doc["levels"][5]["knocks"] == "22.5,2.5,0.5"
    errs = [lv["methods"]["icp"]["rte_mae_cm"] for lv in doc["levels"][:4]]
    assert errs[-1] > errs[0]


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("pointdifformer replay: error:")
    return err[0]


def test_error_no_ground_truth(tmp_path, capsys):
    write_kitti_sequence(tmp_path / "k", make_frames(3, with_pose=False))
    assert replay([tmp_path / "k", "--no-model", "--baseline", "icp"]) == 2
    assert "no ground truth" in _one_line_error(capsys)
    write_bag(tmp_path / "b.mcap", make_frames(3, with_pose=False), progress=False)
    assert replay([tmp_path / "b.mcap", "--no-model", "--baseline", "icp"]) == 2
    assert "--gt-file" in _one_line_error(capsys)


def test_error_mismatched_stamps(tmp_path, capsys):
    frames = make_frames(4)
    write_bag(tmp_path / "b.mcap", make_frames(4, with_pose=False), progress=False)
    write_tum(tmp_path / "gt.txt", np.array([f.stamp + 0.05 for f in frames]), np.stack([f.pose for f in frames]))
    out = tmp_path / "out"
    assert replay([tmp_path / "b.mcap", "--gt-file", tmp_path / "gt.txt", "--no-model", "--baseline", "icp",
                   "--out", out]) == 2
    assert "ground truth" in _one_line_error(capsys)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_error_unknown_topic(tmp_path, capsys):
    write_bag(tmp_path / "b.mcap", make_frames(3), progress=False)
    assert replay([tmp_path / "b.mcap", "--points-topic", "/nope", "--no-model", "--baseline", "icp"]) == 2
    assert "/nope" in _one_line_error(capsys)


def test_error_existing_output_and_bad_options(kitti_root, tmp_path, capsys):
    out = tmp_path / "out"
    assert replay([kitti_root, "--no-model", "--baseline", "icp", "--out", out]) == 0
    (out / "stale.txt").write_text("x")
    assert replay([kitti_root, "--no-model", "--baseline", "icp", "--out", out]) == 2
    assert "--overwrite" in _one_line_error(capsys)
    assert (out / "stale.txt").exists()
    assert replay([kitti_root, "--no-model", "--baseline", "icp", "--out", out, "--overwrite"]) == 0
    assert not (out / "stale.txt").exists() and (out / "metrics.json").exists()
    mine = tmp_path / "mine"  # a folder replay did not write is never replaced
    mine.mkdir()
    (mine / "keep.txt").write_text("x")
    assert replay([kitti_root, "--no-model", "--baseline", "icp", "--out", mine, "--overwrite"]) == 2
    assert "was not written by pointdifformer" in _one_line_error(capsys)
    assert [p.name for p in mine.iterdir()] == ["keep.txt"]
    assert replay([kitti_root, "--no-model"]) == 2
    assert "nothing to run" in _one_line_error(capsys)
    assert replay([tmp_path / "missing", "--no-model", "--baseline", "icp"]) == 2
    assert "does not exist" in _one_line_error(capsys)
    assert replay([kitti_root, "--no-model", "--baseline", "icp", "--robustness", "--noise-sigma", "0.1"]) == 2
    _one_line_error(capsys)


@pytest.mark.parametrize("flag, value, message", [
    ("--recovery-yaws", "30,200", "each yaw must be in [-180, 180] degrees"),
    ("--recovery-fit", "high", "expected a number in [0, 1]"),
    ("--recovery-shift", "20", "must be in [0, 10.0]"),
    ("--recovery-max-gap", "-1", "must be in [0, 60.0]"),
    ("--recovery-time-limit", "-1", "must be in [0, 60.0]"),
    ("--velocity-step-gap", "nan", "must be in [0, 60.0]"),
    ("--knocks", "22.5", "expected YAW_DEG,SHIFT_M[,PROB]"),
    ("--refinement-threads", "0", "must be in [1, 256]"),
    ("--refinement-threads", "two", "expected an integer number of threads"),
])
def test_bad_flag_values_name_the_flag(kitti_root, capsys, flag, value, message):
    with pytest.raises(SystemExit) as stop:
        replay([kitti_root, flag, value])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and f"argument {flag}: {message}" in err and "Traceback" not in err
