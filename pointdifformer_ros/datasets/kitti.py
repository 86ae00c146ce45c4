"""KITTI odometry sequences: ``ROOT/sequences/XX/{velodyne/*.bin,times.txt,calib.txt}`` + ``ROOT/poses/XX.txt``.

The ground truth in ``poses/XX.txt`` is the pose of cam0; the LiDAR pose is ``Tr⁻¹ · P · Tr``
with ``Tr`` (velodyne → cam0) from ``calib.txt``. Each result is projected onto the nearest
rotation (the official file prints ~7 digits, so its rotations are orthonormal only to ~2e-7),
which makes the yielded poses exactly rigid and lets them survive a quaternion round trip.
"""
from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from pointdifformer_ros.datasets.base import Frame, warn_once
from pointdifformer_ros.atomic import atomic_write_text, check_output_dir, staged_directory
from pointdifformer_ros.datasets.poses import kitti_poses_text, read_kitti_poses
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import nearest_rotation


def read_calib_tr(calib_path: str | os.PathLike) -> np.ndarray:
    """The 4x4 velodyne → cam0 transform ``Tr`` from a KITTI calib.txt."""
    path = Path(calib_path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read calibration {path}: {exc.__class__.__name__}") from None
    for lineno, line in enumerate(lines, start=1):
        key, sep, rest = line.partition(":")
        if sep and key.strip() in ("Tr", "Tr_velo_to_cam"):
            try:
                values = np.array([float(v) for v in rest.split()], dtype=np.float64)
            except ValueError:
                raise UserError(f"{path}:{lineno}: Tr is not numeric") from None
            if values.size != 12 or not np.all(np.isfinite(values)):
                raise UserError(f"{path}:{lineno}: Tr must have 12 finite numbers, found {values.size}")
            tr = np.eye(4)
            tr[:3, :] = values.reshape(3, 4)
            if abs(np.linalg.det(tr[:3, :3]) - 1.0) > 1e-3:
                raise UserError(f"{path}:{lineno}: Tr is not a rigid transform")
            return tr
    raise UserError(f"{path}: no 'Tr:' line (velodyne to cam0 calibration)")


def read_lidar_poses(poses_txt: str | os.PathLike, calib_or_tr: str | os.PathLike | np.ndarray) -> np.ndarray:
    """LiDAR poses (M, 4, 4) from a KITTI cam0 pose file: ``Tr⁻¹ · P · Tr``, rotations made orthonormal.

    ``calib_or_tr`` is a calib.txt path or a 4x4 / 3x4 ``Tr`` array.
    """
    if isinstance(calib_or_tr, (str, os.PathLike)):
        tr = read_calib_tr(calib_or_tr)
    else:
        arr = np.asarray(calib_or_tr, dtype=np.float64)
        tr = np.eye(4)
        tr[: arr.shape[0], :] = arr
    cam_poses = read_kitti_poses(poses_txt)
    return nearest_rotation(np.linalg.inv(tr) @ cam_poses @ tr)


def _read_times(path: Path) -> np.ndarray:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read {path}: {exc.__class__.__name__}") from None
    stamps = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            stamps.append(float(line.split()[0]))
        except ValueError:
            raise UserError(f"{path}:{lineno}: not a timestamp: {line.strip()[:40]!r}") from None
    return np.asarray(stamps, dtype=np.float64)


class KittiSequence:
    """Frames of one KITTI odometry sequence, with LiDAR ground-truth poses when poses/XX.txt exists.

    Scans pair with times.txt and the poses by frame number (the file name): a frame without a scan
    is skipped with a warning, a scan past the end of either file is an error. calib.txt is needed
    only to convert the poses; it is validated whenever it exists. Every .bin's size is checked on
    open, so a truncated file or a broken link fails before any frame is used.
    """

    def __init__(self, root: str | os.PathLike, sequence: str = "00", start: int = 0, limit: int | None = None):
        self.root = Path(root)
        self.sequence = str(sequence)
        self.name = f"kitti-{self.sequence}"
        seqdir = self.root / "sequences" / self.sequence
        velodyne = seqdir / "velodyne"
        if not velodyne.is_dir():
            raise UserError(f"{velodyne} is not a directory (expected KITTI ROOT/sequences/{self.sequence}/velodyne)")
        bins, numbers = _numbered_scans(velodyne)
        check_scan_sizes(bins, 4, "float32 x, y, z, reflectance")
        times_path = seqdir / "times.txt"
        if not times_path.is_file():
            raise UserError(f"{times_path} is missing")
        stamps = _read_times(times_path)
        _check_covers(times_path, len(stamps), "timestamps", bins, numbers)

        calib_path = seqdir / "calib.txt"
        poses_path = self.root / "poses" / f"{self.sequence}.txt"
        self.tr = read_calib_tr(calib_path) if calib_path.exists() else None
        poses = None
        if poses_path.exists():
            if self.tr is None:
                raise UserError(f"{calib_path} is missing (needed to convert {poses_path} to LiDAR poses)")
            poses = read_lidar_poses(poses_path, self.tr)
            _check_covers(poses_path, len(poses), "poses", bins, numbers)
        _warn_gaps(velodyne, numbers)

        self.first, self.count = slice_range(len(bins), start, limit, str(velodyne))
        sel = slice(self.first, self.first + self.count)
        self.bins = bins[sel]
        self.numbers = numbers[sel]
        self.stamps = stamps[self.numbers]
        self.poses = None if poses is None else poses[self.numbers]

    @property
    def has_ground_truth(self) -> bool:
        return self.poses is not None

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[Frame]:
        for i, path in enumerate(self.bins):
            data = read_bin(path, 4)
            yield Frame(stamp=float(self.stamps[i]), points=np.ascontiguousarray(data[:, :3]),
                        pose=None if self.poses is None else self.poses[i].copy(),
                        intensity=np.ascontiguousarray(data[:, 3]))


def _numbered_scans(velodyne: Path) -> tuple[list[Path], np.ndarray]:
    """The .bin scans of a velodyne/ folder in frame order and their frame numbers (the file names).

    A name that is not a number, or two files of one frame, is a UserError.
    """
    bins = list(velodyne.glob("*.bin"))
    if not bins:
        raise UserError(f"{velodyne} has no .bin scans")
    bad = next((p for p in bins if not (p.stem.isascii() and p.stem.isdigit())), None)
    if bad is not None:
        raise UserError(f"{bad}: KITTI scan names must be frame numbers (e.g. 000000.bin)")
    numbers = np.array([int(p.stem) for p in bins], dtype=np.int64)
    order = np.argsort(numbers, kind="stable")
    bins, numbers = [bins[i] for i in order], numbers[order]
    twice = np.flatnonzero(np.diff(numbers) == 0)
    if twice.size:
        k = int(twice[0])
        raise UserError(f"{bins[k]} and {bins[k + 1].name} are both frame {numbers[k]}")
    return bins, numbers


def _warn_gaps(velodyne: Path, numbers: np.ndarray) -> None:
    """Name the frames between the first and the last scan that have none (they are skipped)."""
    missing = np.setdiff1d(np.arange(numbers[0], numbers[-1] + 1), numbers)
    if missing.size:
        shown = ", ".join(f"{n:06d}.bin" for n in missing[:5]) + (" ..." if missing.size > 5 else "")
        warn_once(f"{velodyne}: {missing.size} frame(s) have no scan ({shown}); they are skipped, and every "
                  f"other scan keeps the timestamp and pose of its own frame number")


def _check_covers(path: Path, count: int, what: str, bins: list[Path], numbers: np.ndarray) -> None:
    """UserError unless ``path`` (``count`` lines of ``what``, one per frame) reaches the last scan's frame."""
    if numbers[-1] >= count:
        k = int(np.searchsorted(numbers, count))
        raise UserError(f"{path} has {count} {what} for {len(bins)} scans in {bins[0].parent}: scan {bins[k].name} "
                        f"(frame {numbers[k]}) is past its end")


def scan_size(path: Path) -> int:
    """Bytes of a scan file; UserError for a dangling or looping link, or anything but a regular file."""
    try:
        info = path.stat()
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise UserError(f"{path} is a symbolic link loop") from None
        if path.is_symlink() and exc.errno == errno.ENOENT:
            raise UserError(f"{path} is a dangling symbolic link (to {os.readlink(path)})") from None
        raise UserError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(info.st_mode):
        raise UserError(f"{path} is not a regular file")
    return info.st_size


def check_scan_sizes(paths: Iterable[Path], columns: int, layout: str) -> None:
    """Every scan file readable and a whole number of ``columns`` float32 points, before any is used."""
    for path in paths:
        size = scan_size(path)
        if size % (4 * columns):
            raise UserError(f"{path} is truncated: {size} bytes is not a multiple of {4 * columns} ({layout})")


def read_bin(path: Path, columns: int) -> np.ndarray:
    """A float32 point file as (N, columns); a size that does not divide is reported as truncated."""
    scan_size(path)
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as exc:
        raise UserError(f"cannot read {path}: {exc.strerror or exc.__class__.__name__}") from None
    if raw.size % columns:
        raise UserError(f"{path} is truncated: {raw.size * 4} bytes is not a multiple of {columns * 4}")
    return raw.reshape(-1, columns)


def slice_range(total: int, start: int, limit: int | None, what: str) -> tuple[int, int]:
    """Validate --start/--limit against ``total`` items -> (first index, count)."""
    if start < 0:
        raise UserError(f"start must be >= 0, got {start}")
    if limit is not None and limit < 1:
        raise UserError(f"limit must be >= 1, got {limit}")
    if start >= total:
        raise UserError(f"start {start} is past the end of {what} ({total} scans)")
    count = total - start if limit is None else min(limit, total - start)
    return start, count


_IDENTITY_TR = "Tr: 1.0 0.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0 0.0\n"


def check_kitti_output(root: str | os.PathLike, sequence: str, overwrite: bool = False) -> tuple[Path, Path]:
    """(sequence folder, poses file) of a KITTI output, checked before any work (see check_output_dir).

    A poses file is replaced only together with the tools' own sequence folder beside it.
    """
    root = Path(root)
    seq_out = check_output_dir(root / "sequences" / str(sequence), overwrite)
    poses_out = Path(os.path.abspath(root / "poses" / f"{sequence}.txt"))
    if (poses_out.exists() or poses_out.is_symlink()) and not seq_out.exists():
        raise UserError(f"{poses_out} exists without the sequence folder {seq_out}; remove it or choose another root")
    return seq_out, poses_out


def write_kitti_sequence(root: str | os.PathLike, frames: Iterable[Frame], sequence: str = "00",
                         overwrite: bool = False) -> int:
    """Write frames as KITTI ``ROOT/sequences/XX/{velodyne,times.txt,calib.txt}`` + ``ROOT/poses/XX.txt``.

    The frames' poses are LiDAR poses, so calib.txt holds an identity ``Tr`` (camera = LiDAR) and
    poses/XX.txt holds the LiDAR poses themselves; KittiSequence reads back exactly what was written.
    Frames without intensity get reflectance 0. No poses file is written when no frame has a pose.
    The sequence folder is staged and renamed into place (the poses file just before it); an
    existing output is replaced only with ``overwrite`` and only when the tools wrote it
    (:func:`check_kitti_output`). Returns the number of frames written.
    """
    sequence = str(sequence)
    seq_out, poses_out = check_kitti_output(root, sequence, overwrite)
    with staged_directory(seq_out, overwrite) as stage:
        velodyne = stage / "velodyne"
        velodyne.mkdir()
        stamps: list[float] = []
        poses: list[np.ndarray | None] = []
        for i, frame in enumerate(frames):
            pts = np.asarray(frame.points, dtype=np.float32).reshape(-1, 3)
            data = np.empty((len(pts), 4), dtype="<f4")
            data[:, :3] = pts
            data[:, 3] = 0.0 if frame.intensity is None else frame.intensity
            data.tofile(velodyne / f"{i:06d}.bin")
            stamps.append(float(frame.stamp))
            poses.append(frame.pose)
        if not stamps:
            raise UserError("no frames to write")
        with_pose = sum(p is not None for p in poses)
        if with_pose not in (0, len(poses)):
            raise UserError(f"only {with_pose} of {len(poses)} frames have a pose; KITTI needs all or none")
        (stage / "times.txt").write_text("".join(f"{repr(s)}\n" for s in stamps))
        (stage / "calib.txt").write_text(_IDENTITY_TR)
        if with_pose:
            atomic_write_text(poses_out, kitti_poses_text(np.stack(poses)))
        elif poses_out.exists():
            poses_out.unlink()  # a stale ground truth must not pair with the new scans
    return len(stamps)
