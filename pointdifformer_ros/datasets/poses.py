"""Trajectory files: TUM (``stamp tx ty tz qx qy qz qw``) and KITTI (3x4 row-major per line).

Readers validate every line and raise :class:`UserError` naming the file and line number.
Writers use full float precision (``repr``), so a written file reads back bit-for-bit, and
write atomically (temporary file in the same directory, then ``os.replace``). Both formats
are the ones ``evo`` reads (``file_interface.read_tum_trajectory_file`` /
``read_kitti_poses_file``).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pointdifformer_ros.atomic import atomic_write_text
from pointdifformer_ros.errors import UserError


def _rows(path: Path, width: int, kind: str) -> tuple[np.ndarray, list[int]]:
    """Parse a whitespace-separated numeric file into (M, width) float64, skipping blank/# lines,
    and the line number of each row."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read {kind} file {path}: {exc.__class__.__name__}: {exc}") from None
    rows: list[list[float]] = []
    linenos: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        parts = stripped.split()
        if len(parts) != width:
            raise UserError(f"{path}:{lineno}: expected {width} numbers per {kind} line, found {len(parts)}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise UserError(f"{path}:{lineno}: not a number in {kind} line: {stripped[:60]!r}") from None
        if not all(np.isfinite(values)):
            raise UserError(f"{path}:{lineno}: non-finite value in {kind} line")
        rows.append(values)
        linenos.append(lineno)
    if not rows:
        raise UserError(f"{path}: no poses in {kind} file")
    return np.asarray(rows, dtype=np.float64), linenos


def _poses_from_rows(rows: np.ndarray) -> np.ndarray:
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    return poses


# How far from a rotation a KITTI pose's 3x3 block may be (the official files print ~7 digits).
ROTATION_TOLERANCE = 1e-3


def read_kitti_poses(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI pose file -> (M, 4, 4) float64, exactly as written (no re-orthonormalisation).

    A pose whose 3x3 block is not a rotation (to :data:`ROTATION_TOLERANCE`), such as an all-zero
    row, is a UserError naming the line.
    """
    path = Path(path)
    rows, linenos = _rows(path, 12, "KITTI pose")
    poses = _poses_from_rows(rows)
    rot = poses[:, :3, :3]
    off = np.abs(rot @ np.swapaxes(rot, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((off > ROTATION_TOLERANCE) | (np.abs(np.linalg.det(rot) - 1.0) > ROTATION_TOLERANCE))
    if bad.size:
        raise UserError(f"{path}:{linenos[bad[0]]}: pose {bad[0]} is not a rigid transform (its 3x3 block is "
                        f"not a rotation, e.g. all zeros)")
    return poses


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (stamps (M,) seconds, poses (M, 4, 4)); quaternions are normalised."""
    path = Path(path)
    rows, linenos = _rows(path, 8, "TUM")
    norms = np.linalg.norm(rows[:, 4:8], axis=1)
    if np.any(norms < 1e-9):
        bad = int(np.argmax(norms < 1e-9))
        raise UserError(f"{path}:{linenos[bad]}: zero quaternion in pose {bad}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0].copy(), poses


def read_pose_file(path: str | os.PathLike) -> tuple[np.ndarray | None, np.ndarray]:
    """Read a TUM or KITTI file, told apart by the column count -> (stamps or None for KITTI, poses)."""
    path = Path(path)
    try:
        with path.open() as fh:
            first = next((ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")), "")
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read pose file {path}: {exc.__class__.__name__}: {exc}") from None
    width = len(first.split())
    if width == 8:
        return read_tum(path)
    if width == 12:
        return None, read_kitti_poses(path)
    raise UserError(f"{path}: neither a TUM (8 columns) nor a KITTI (12 columns) pose file "
                    f"(first line has {width} columns)")


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (M, 4, 4), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses contain non-finite values")
    return poses


def kitti_poses_text(poses: np.ndarray) -> str:
    """KITTI pose-file text (3x4 row-major per line, shortest round-trip float repr)."""
    rows = _check_poses(poses)[:, :3, :].reshape(-1, 12)
    return "".join(" ".join(repr(v) for v in row.tolist()) + "\n" for row in rows)


def write_kitti_poses(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Write (M, 4, 4) poses as a KITTI pose file, atomically."""
    atomic_write_text(path, kitti_poses_text(poses))


def write_tum(path: str | os.PathLike, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write stamps (M,) seconds and (M, 4, 4) poses as a TUM trajectory, atomically.

    Rotations are stored as unit quaternions (x, y, z, w) with w >= 0.
    """
    poses = _check_poses(poses)
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    if len(stamps) != len(poses):
        raise ValueError(f"{len(stamps)} stamps for {len(poses)} poses")
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    quats[quats[:, 3] < 0] *= -1.0
    rows = np.column_stack([stamps, poses[:, :3, 3], quats])
    atomic_write_text(path, "".join(" ".join(repr(v) for v in row.tolist()) + "\n" for row in rows))
