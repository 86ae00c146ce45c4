"""Boreas reader on a folder the test writes, and the devkit-convention self-check on a real trajectory."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pointdifformer_ros import cli
from pointdifformer_ros.datasets import boreas, open_sequence
from pointdifformer_ros.datasets.bag import BagSequence
from pointdifformer_ros.errors import UserError

HEADER = ("GPSTime,easting,northing,altitude,vel_east,vel_north,vel_up,roll,pitch,heading,"
          "angvel_z,angvel_y,angvel_x")


def _devkit_rotation(heading: float, pitch: float, roll: float) -> np.ndarray:
    """pyboreas yawPitchRollToRot: roll(r) @ pitch(p) @ yaw(y), passive elementary rotations."""
    c, s = np.cos, np.sin
    yaw = np.array([[c(heading), s(heading), 0], [-s(heading), c(heading), 0], [0, 0, 1]])
    pit = np.array([[c(pitch), 0, -s(pitch)], [0, 1, 0], [s(pitch), 0, c(pitch)]])
    rol = np.array([[1, 0, 0], [0, c(roll), s(roll)], [0, -s(roll), c(roll)]])
    return rol @ pit @ yaw


def write_boreas(root: Path, n: int = 4, *, poses_for: int | None = None, offset_us: int = 0) -> dict:
    """A small Boreas folder: n scans 0.1 s apart with poses at their stamps (+ offset_us)."""
    rng = np.random.default_rng(5)
    (root / "lidar").mkdir(parents=True)
    (root / "applanix").mkdir()
    (root / "calib").mkdir()
    stamps = 1628184886518266 + 103_700 * np.arange(n)
    clouds, rows = [], []
    for i, us in enumerate(stamps):
        m = 40 + i
        cloud = np.column_stack([rng.normal(scale=20, size=(m, 3)), rng.random(m), rng.integers(0, 128, m),
                                 np.linspace(-0.05, 0.05, m)]).astype(np.float32)
        cloud.tofile(root / "lidar" / f"{us}.bin")
        clouds.append(cloud)
        rpy = (0.01 * i - 0.02, -0.015 + 0.005 * i, 0.5 + 0.3 * i)
        rows.append([us + offset_us, 623425.54 + i, 4848821.0 + 2 * i, 153.85, 1.0, 2.0, 0.0, *rpy, 0.0, 0.0, 0.0])
    rows = rows[: n if poses_for is None else poses_for]
    (root / "applanix" / "lidar_poses.csv").write_text(
        HEADER + "\n" + "".join(",".join(repr(float(v)) if j else str(int(v)) for j, v in enumerate(r)) + "\n"
                                for r in rows))
    np.savetxt(root / "calib" / "T_applanix_lidar.txt", np.eye(4))
    return {"stamps": stamps, "clouds": clouds, "rows": rows}


def test_reader_on_written_folder(tmp_path):
    truth = write_boreas(tmp_path / "seq")
    seq = open_sequence(tmp_path / "seq")
    assert isinstance(seq, boreas.BoreasSequence) and len(seq) == 4
    for frame, us, cloud, row in zip(seq, truth["stamps"], truth["clouds"], truth["rows"]):
        assert frame.stamp == us / 1e6
        assert np.array_equal(frame.points, cloud[:, :3]) and np.array_equal(frame.intensity, cloud[:, 3])
        assert np.array_equal(frame.ring, cloud[:, 4].astype(np.uint16)) and frame.ring.dtype == np.uint16
        assert np.array_equal(frame.time, cloud[:, 5])
        np.testing.assert_allclose(frame.pose[:3, :3], _devkit_rotation(row[9], row[8], row[7]), atol=1e-12)
        assert np.array_equal(frame.pose[:3, 3], row[1:4])
    assert np.array_equal(seq.T_applanix_lidar, np.eye(4))


def test_only_selected_scans_need_poses(tmp_path):
    truth = write_boreas(tmp_path / "seq", poses_for=2)
    seq = boreas.BoreasSequence(tmp_path / "seq", limit=2)
    assert [f.stamp for f in seq] == (truth["stamps"][:2] / 1e6).tolist()
    with pytest.raises(UserError, match="past the end"):
        boreas.BoreasSequence(tmp_path / "seq", start=4)


def test_nearest_pose_within_tolerance_and_mismatch(tmp_path):
    write_boreas(tmp_path / "near", offset_us=400)
    assert len(list(boreas.BoreasSequence(tmp_path / "near"))) == 4
    write_boreas(tmp_path / "text", n=2)
    csv = tmp_path / "text" / "applanix" / "lidar_poses.csv"
    csv.write_text(csv.read_text().replace(",623425.54,", ",np.float64(623425.54),", 1))
    with pytest.raises(UserError, match=r"lidar_poses.csv:2: column easting is not a number: 'np.float64"):
        boreas.BoreasSequence(tmp_path / "text")
    write_boreas(tmp_path / "far", offset_us=5000)
    with pytest.raises(UserError, match=r"no pose within 1 ms of scan 1628184886518266\.bin"):
        boreas.BoreasSequence(tmp_path / "far")


def test_convert_boreas_round_trip(tmp_path, capsys):
    write_boreas(tmp_path / "seq")
    out = tmp_path / "b.mcap"
    assert cli.main(["convert", "boreas", str(tmp_path / "seq"), "--out", str(out), "--no-progress"]) == 0
    assert "wrote 4 scans and 4 ground-truth poses" in capsys.readouterr().out
    for a, b in zip(boreas.BoreasSequence(tmp_path / "seq"), BagSequence(out), strict=True):
        assert a.stamp == b.stamp
        assert np.array_equal(a.points, b.points) and np.array_equal(a.intensity, b.intensity)
        assert np.array_equal(a.ring, b.ring) and np.array_equal(a.time, b.time)
        np.testing.assert_allclose(b.pose, a.pose, rtol=0, atol=1e-9)


def test_bad_boreas_inputs_exit_2(tmp_path, capsys):
    write_boreas(tmp_path / "short", poses_for=2)
    bad = tmp_path / "trunc"
    truth = write_boreas(bad)
    scan = bad / "lidar" / f"{truth['stamps'][2]}.bin"
    scan.write_bytes(scan.read_bytes()[:-4])
    (tmp_path / "calib").mkdir()
    write_boreas(tmp_path / "calib" / "seq")
    (tmp_path / "calib" / "seq" / "calib" / "T_applanix_lidar.txt").write_text("1 0 0\n0 1 0\n")
    cases = [("short", "no pose within 1 ms of scan"), ("trunc", f"{scan.name} is truncated"),
             ("calib/seq", "T_applanix_lidar.txt must hold a finite 4x4 matrix")]
    for name, message in cases:
        out = tmp_path / f"{name.replace('/', '_')}.mcap"
        assert cli.main(["convert", "boreas", str(tmp_path / name), "--out", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
        assert not out.exists() and not list(tmp_path.glob(f".{out.name}*"))


def test_devkit_convention_on_real_trajectory(trajectories_root):
    """README self-check: ENU velocity seen from the LiDAR points along one fixed direction."""
    seqdir = trajectories_root / "boreas" / "boreas-2021-08-05-13-34"
    table = boreas.read_applanix(seqdir / "lidar_poses.csv")
    stamps, poses = boreas.read_timed_lidar_poses(seqdir / "lidar_poses.csv")
    assert len(stamps) == 10_790 and np.array_equal(poses, table.poses)
    assert np.all(np.diff(stamps) > 0.09) and np.all(np.diff(stamps) < 0.11)

    moving = np.linalg.norm(table.velocity_enu, axis=1) > 1.0
    assert moving.sum() > 5000

    def directions(rotations: np.ndarray) -> np.ndarray:
        v = np.einsum("nji,nj->ni", rotations, table.velocity_enu[moving])  # R^T v: ENU -> sensor
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    d = directions(poses[moving, :3, :3])
    np.testing.assert_allclose(d.mean(axis=0), [0.684, 0.729, 0.0], atol=0.01)
    assert np.all(d.std(axis=0) < 0.03)
    # the active Rz·Ry·Rx reading (the transpose) scatters: the check can tell them apart
    assert np.any(directions(np.swapaxes(poses[moving, :3, :3], 1, 2)).std(axis=0) > 0.3)
    # and the direction is the vehicle's forward (Applanix y) axis seen through T_applanix_lidar
    forward = boreas.read_extrinsic(seqdir / "T_applanix_lidar.txt")[:3, :3].T @ [0.0, 1.0, 0.0]
    assert np.degrees(np.arccos(np.clip(forward @ d.mean(axis=0) / np.linalg.norm(d.mean(axis=0)), -1, 1))) < 2.0
