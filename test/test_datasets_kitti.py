"""KITTI reader on the real frames, the KITTI writer, and KITTI bad input through the CLI."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from pointdifformer_ros import cli
from pointdifformer_ros.datasets import kitti, open_sequence
from pointdifformer_ros.datasets.base import Frame
from pointdifformer_ros.errors import UserError
from pose_helpers import is_rigid, relative


def test_reader_on_real_frames(kitti_root):
    seq = kitti.KittiSequence(kitti_root, "00")
    frames = list(seq)
    assert len(seq) == len(frames) == 16
    times = np.loadtxt(kitti_root / "sequences/00/times.txt")
    assert [f.stamp for f in frames] == times.tolist()
    for i, frame in enumerate(frames):
        raw = np.fromfile(kitti_root / f"sequences/00/velodyne/{i:06d}.bin", dtype=np.float32).reshape(-1, 4)
        assert frame.points.dtype == np.float32 and frame.points.flags.c_contiguous
        assert np.array_equal(frame.points, raw[:, :3]) and np.array_equal(frame.intensity, raw[:, 3])
        assert 120_295 <= len(frame.points) <= 124_668
        assert is_rigid(frame.pose, tol=1e-12)
    # LiDAR poses are Tr^-1 P Tr: mapping back gives the cam0 file (up to its ~1e-7 print precision)
    cam = np.loadtxt(kitti_root / "poses/00.txt").reshape(-1, 3, 4)
    tr = seq.tr
    back = np.stack([tr @ f.pose @ np.linalg.inv(tr) for f in frames])[:, :3, :]
    np.testing.assert_allclose(back, cam, atol=1e-6)
    # the car drives forward along the LiDAR x axis, ~0.86 m per frame
    step = relative(frames[0].pose, frames[1].pose)[:3, 3]
    assert 0.8 < step[0] < 0.9 and abs(step[1]) < 0.1 and abs(step[2]) < 0.1


def test_start_limit_and_open_sequence_forms(kitti_root):
    seq = open_sequence(kitti_root, start=10, limit=3)
    assert len(seq) == 3
    stamps = [f.stamp for f in seq]
    assert stamps == np.loadtxt(kitti_root / "sequences/00/times.txt")[10:13].tolist()
    by_folder = open_sequence(kitti_root / "sequences" / "00", limit=2)
    assert [f.stamp for f in by_folder] == np.loadtxt(kitti_root / "sequences/00/times.txt")[:2].tolist()
    assert len(open_sequence(kitti_root, start=14, limit=10)) == 2


def test_read_lidar_poses_accepts_calib_path_or_matrix(kitti_root):
    calib = kitti_root / "sequences/00/calib.txt"
    a = kitti.read_lidar_poses(kitti_root / "poses/00.txt", calib)
    b = kitti.read_lidar_poses(kitti_root / "poses/00.txt", kitti.read_calib_tr(calib)[:3])
    assert a.shape == (16, 4, 4) and np.array_equal(a, b)


def _frames(n: int, with_pose: bool = True) -> list[Frame]:
    rng = np.random.default_rng(3)
    out = []
    for i in range(n):
        pose = np.eye(4)
        pose[:3, 3] = (0.5 * i, 0.1 * i, 0.0)
        out.append(Frame(stamp=0.1 * i + 1e-7, points=rng.normal(size=(50 + i, 3)).astype(np.float32),
                         pose=pose if with_pose else None, intensity=rng.random(50 + i).astype(np.float32)))
    return out


def test_write_kitti_sequence_round_trip(tmp_path):
    frames = _frames(5)
    assert kitti.write_kitti_sequence(tmp_path / "out", frames, sequence="07") == 5
    got = list(kitti.KittiSequence(tmp_path / "out", "07"))
    assert len(got) == 5
    for a, b in zip(frames, got):
        assert a.stamp == b.stamp
        assert np.array_equal(a.points, b.points) and np.array_equal(a.intensity, b.intensity)
        assert np.array_equal(a.pose, b.pose)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["poses", "sequences"]
    with pytest.raises(Exception, match="exists"):
        kitti.write_kitti_sequence(tmp_path / "out", frames, sequence="07")
    kitti.write_kitti_sequence(tmp_path / "out", _frames(2, with_pose=False), sequence="07", overwrite=True)
    again = kitti.KittiSequence(tmp_path / "out", "07")
    assert len(again) == 2 and again.poses is None  # the stale poses file went with the old scans


def test_failed_write_leaves_nothing(tmp_path):
    def broken():
        yield _frames(1)[0]
        raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError):
        kitti.write_kitti_sequence(tmp_path / "out", broken())
    assert list(tmp_path.iterdir()) == []  # not even the root folder it made


@pytest.fixture
def kitti_copy(kitti_root, tmp_path) -> Path:
    """A 3-scan copy of the real sequence that a test may break."""
    root = tmp_path / "kitti"
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    for i in range(3):
        shutil.copy(kitti_root / f"sequences/00/velodyne/{i:06d}.bin", seq / "velodyne")
    shutil.copy(kitti_root / "sequences/00/calib.txt", seq)
    (seq / "times.txt").write_text("".join(kitti_root.joinpath("sequences/00/times.txt").read_text()
                                           .splitlines(keepends=True)[:3]))
    (root / "poses/00.txt").write_text("".join(kitti_root.joinpath("poses/00.txt").read_text()
                                               .splitlines(keepends=True)[:3]))
    return root


def _convert_fails(capsys, root: Path, out: Path, *extra: str) -> str:
    rc = cli.main(["convert", "kitti", str(root), "--out", str(out), "--no-progress", *extra])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("pointdifformer convert: error: ")
    assert not out.exists() and not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")]
    return err


def test_convert_copy_works_before_breaking_it(kitti_copy, tmp_path, capsys):
    assert cli.main(["convert", "kitti", str(kitti_copy), "--out", str(tmp_path / "ok.mcap"), "--no-progress"]) == 0
    assert "wrote 3 scans and 3 ground-truth poses" in capsys.readouterr().out


def test_truncated_bin(kitti_copy, tmp_path, capsys):
    path = kitti_copy / "sequences/00/velodyne/000001.bin"
    path.write_bytes(path.read_bytes()[:-6])
    err = _convert_fails(capsys, kitti_copy, tmp_path / "k.mcap")
    assert "000001.bin is truncated" in err


def test_pose_count_differs_from_scan_count(kitti_copy, tmp_path, capsys):
    poses = kitti_copy / "poses/00.txt"
    poses.write_text("".join(poses.read_text().splitlines(keepends=True)[:2]))
    err = _convert_fails(capsys, kitti_copy, tmp_path / "k.mcap")
    assert "00.txt has 2 poses for 3 scans" in err


def test_unreadable_or_missing_calib(kitti_copy, tmp_path, capsys):
    calib = kitti_copy / "sequences/00/calib.txt"
    calib.write_text("P0: 1 2 3\nTr: 1 0 0 oops\n")
    assert "calib.txt:2: Tr is not numeric" in _convert_fails(capsys, kitti_copy, tmp_path / "k.mcap")
    calib.write_text("P0: 1 2 3\n")
    assert "calib.txt: no 'Tr:' line" in _convert_fails(capsys, kitti_copy, tmp_path / "k.mcap")
    calib.unlink()
    assert "calib.txt is missing" in _convert_fails(capsys, kitti_copy, tmp_path / "k.mcap")


def test_times_count_and_start_past_end(kitti_copy, tmp_path, capsys):
    assert "start 3 is past the end" in _convert_fails(capsys, kitti_copy, tmp_path / "k.mcap", "--start", "3")
    (kitti_copy / "sequences/00/times.txt").write_text("0.0\n0.1\n")
    assert "has 2 timestamps for 3 scans" in _convert_fails(capsys, kitti_copy, tmp_path / "k.mcap")


def test_not_a_dataset(tmp_path, capsys):
    (tmp_path / "junk").mkdir()
    assert "is not a KITTI, Boreas or bag input" in _convert_fails(capsys, tmp_path / "junk", tmp_path / "k.mcap")


def test_open_sequence_rejects_options_of_other_kinds(kitti_root, tmp_path):
    with pytest.raises(UserError, match="points_topic only apply to bag inputs"):
        open_sequence(kitti_root, points_topic="/points")
    with pytest.raises(UserError, match="is KITTI sequence 00, not 01"):
        open_sequence(kitti_root / "sequences" / "00", sequence="01")
    two = tmp_path / "two"
    for name in ("00", "03"):
        kitti.write_kitti_sequence(two, [Frame(stamp=0.0, points=np.zeros((4, 3), np.float32))], sequence=name)
    with pytest.raises(UserError, match="has sequences 00, 03; choose one with --sequence"):
        open_sequence(two)
    assert len(open_sequence(two, sequence="03")) == 1
