"""Boreas sequences: ``lidar/<µs>.bin``, ``applanix/lidar_poses.csv``, ``calib/T_applanix_lidar.txt``.

``lidar_poses.csv`` already holds the post-processed pose of the *LiDAR* (not of the Applanix
unit) at each scan's timestamp, so the reader yields it as is: the LiDAR pose in the ENU world
frame (easting, northing, altitude in metres). The rotation follows the Boreas devkit,
``yawPitchRollToRot(heading, pitch, roll) = roll·pitch·yaw`` with passive elementary matrices,
i.e. ``(Rz(heading)·Ry(pitch)·Rx(roll))ᵀ``. Check: while driving, the ENU velocity expressed in
this frame points along one fixed LiDAR direction (the vehicle's forward axis), see the tests.
``T_applanix_lidar`` is therefore not needed for the poses; it is validated and exposed.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from pointdifformer_ros.datasets.base import Frame
from pointdifformer_ros.datasets.kitti import check_scan_sizes, read_bin, slice_range
from pointdifformer_ros.errors import UserError

_COLUMNS = ("GPSTime", "easting", "northing", "altitude", "vel_east", "vel_north", "vel_up",
            "roll", "pitch", "heading")
_POINT_COLUMNS = 6  # float32 x, y, z, intensity, ring, time (s relative to the file's stamp)


@dataclass
class BoreasPoses:
    """Parsed lidar_poses.csv: stamps_us (M,) int64, poses (M, 4, 4) LiDAR in ENU, velocity_enu (M, 3)."""

    stamps_us: np.ndarray
    poses: np.ndarray
    velocity_enu: np.ndarray


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def rotation_from_rpy(roll: np.ndarray, pitch: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Devkit pose rotation (…, 3, 3): ``(Rz(heading)·Ry(pitch)·Rx(roll))ᵀ``."""
    angles = np.stack(np.broadcast_arrays(heading, pitch, roll), axis=-1)
    active = Rotation.from_euler("ZYX", angles.reshape(-1, 3)).as_matrix()  # Rz·Ry·Rx
    return np.swapaxes(active, -1, -2).reshape(angles.shape[:-1] + (3, 3))


def read_applanix(csv_path: str | os.PathLike) -> BoreasPoses:
    """Parse a Boreas ``lidar_poses.csv`` (columns found by header name)."""
    path = Path(csv_path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read {path}: {exc.__class__.__name__}") from None
    if not lines:
        raise UserError(f"{path} is empty")
    header = [h.strip() for h in lines[0].split(",")]
    missing = [c for c in _COLUMNS if c not in header]
    if missing:
        raise UserError(f"{path}: header lacks column(s) {', '.join(missing)}")
    body = [(n, ln) for n, ln in enumerate(lines[1:], start=2) if ln.strip()]
    if not body:
        raise UserError(f"{path} has no poses")
    rows = np.empty((len(body), len(header)))
    for i, (lineno, line) in enumerate(body):
        parts = line.split(",")
        if len(parts) != len(header):
            raise UserError(f"{path}:{lineno}: expected {len(header)} columns, found {len(parts)}")
        try:
            rows[i] = [float(p) for p in parts]
        except ValueError:
            j = next(j for j, p in enumerate(parts) if not _is_float(p))
            raise UserError(f"{path}:{lineno}: column {header[j]} is not a number: {parts[j][:40]!r}") from None
    col = {name: rows[:, header.index(name)] for name in _COLUMNS}
    if not np.all(np.isfinite(rows[:, [header.index(c) for c in _COLUMNS]])):
        raise UserError(f"{path}: non-finite value in pose columns")
    stamps = col["GPSTime"]
    if np.any(stamps != np.round(stamps)) or np.any(np.diff(stamps) <= 0):
        raise UserError(f"{path}: GPSTime must be increasing integer microseconds")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = rotation_from_rpy(col["roll"], col["pitch"], col["heading"])
    poses[:, :3, 3] = np.column_stack([col["easting"], col["northing"], col["altitude"]])
    velocity = np.column_stack([col["vel_east"], col["vel_north"], col["vel_up"]])
    return BoreasPoses(stamps.astype(np.int64), poses, velocity)


def read_timed_lidar_poses(csv_path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR poses from a Boreas lidar_poses.csv -> (stamps in seconds (M,), poses (M, 4, 4) in ENU)."""
    table = read_applanix(csv_path)
    return table.stamps_us / 1e6, table.poses


def read_extrinsic(path: str | os.PathLike) -> np.ndarray:
    """A 4x4 rigid transform stored as 4 text rows (e.g. calib/T_applanix_lidar.txt)."""
    path = Path(path)
    try:
        mat = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise UserError(f"cannot read calibration {path}: {exc}") from None
    if mat.shape != (4, 4) or not np.all(np.isfinite(mat)):
        raise UserError(f"calibration {path} must hold a finite 4x4 matrix, found shape {mat.shape}")
    r = mat[:3, :3]
    if not (np.allclose(r @ r.T, np.eye(3), atol=1e-4) and np.allclose(mat[3], [0, 0, 0, 1])):
        raise UserError(f"calibration {path} is not a rigid transform")
    return mat


def match_stamps(scan_us: np.ndarray, pose_us: np.ndarray, tolerance_us: int) -> np.ndarray:
    """Index into pose_us (sorted) of the nearest stamp to each scan; -1 where farther than tolerance."""
    right = np.clip(np.searchsorted(pose_us, scan_us), 1, len(pose_us) - 1) if len(pose_us) > 1 else \
        np.zeros(len(scan_us), dtype=np.int64)
    left = np.maximum(right - 1, 0)
    pick = np.where(np.abs(pose_us[left] - scan_us) <= np.abs(pose_us[right] - scan_us), left, right)
    return np.where(np.abs(pose_us[pick] - scan_us) <= tolerance_us, pick, -1)


class BoreasSequence:
    """Frames of one Boreas sequence folder; each scan gets the pose whose GPSTime matches its file stamp.

    A selected scan without a pose within ``tolerance_s`` (default 1 ms; the devkit's poses are
    at the exact scan stamps) is an error. Without applanix/lidar_poses.csv the frames have no pose.
    """

    def __init__(self, seqdir: str | os.PathLike, start: int = 0, limit: int | None = None,
                 tolerance_s: float = 1e-3):
        self.seqdir = Path(seqdir)
        self.name = self.seqdir.resolve().name  # Boreas folders are named boreas-YYYY-MM-DD-HH-MM
        lidar = self.seqdir / "lidar"
        if not lidar.is_dir():
            raise UserError(f"{lidar} is not a directory (expected a Boreas sequence folder)")
        bins = list(lidar.glob("*.bin"))
        if not bins:
            raise UserError(f"{lidar} has no .bin scans")
        try:
            stamps_us = np.array([int(p.stem) for p in bins], dtype=np.int64)
        except ValueError:
            bad = next(p for p in bins if not p.stem.isdigit())
            raise UserError(f"{bad}: Boreas scan names must be integer microsecond timestamps") from None
        order = np.argsort(stamps_us)
        bins = [bins[i] for i in order]
        stamps_us = stamps_us[order]
        check_scan_sizes(bins, _POINT_COLUMNS, "float32 x, y, z, intensity, ring, time")

        calib = self.seqdir / "calib" / "T_applanix_lidar.txt"
        self.T_applanix_lidar = read_extrinsic(calib) if calib.exists() else None

        first, count = slice_range(len(bins), start, limit, str(lidar))
        self.bins = bins[first:first + count]
        self.stamps_us = stamps_us[first:first + count]

        csv = self.seqdir / "applanix" / "lidar_poses.csv"
        self.poses = None
        if csv.exists():
            table = read_applanix(csv)
            idx = match_stamps(self.stamps_us, table.stamps_us, int(round(tolerance_s * 1e6)))
            if np.any(idx < 0):
                k = int(np.argmax(idx < 0))
                raise UserError(f"{csv} has no pose within {tolerance_s * 1e3:g} ms of scan {self.bins[k].name} "
                                f"({len(table.stamps_us)} poses, {len(self.bins)} scans selected)")
            self.poses = table.poses[idx]

    @property
    def has_ground_truth(self) -> bool:
        return self.poses is not None

    def __len__(self) -> int:
        return len(self.bins)

    def __iter__(self) -> Iterator[Frame]:
        for i, path in enumerate(self.bins):
            data = read_bin(path, _POINT_COLUMNS)
            yield Frame(stamp=float(self.stamps_us[i]) / 1e6, points=np.ascontiguousarray(data[:, :3]),
                        pose=None if self.poses is None else self.poses[i].copy(),
                        intensity=np.ascontiguousarray(data[:, 3]),
                        ring=data[:, 4].astype(np.uint16),
                        time=np.ascontiguousarray(data[:, 5]))
