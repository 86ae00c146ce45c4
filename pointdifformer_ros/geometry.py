"""SE(3) helpers on 4x4 homogeneous matrices (float64). REP-103: metres, radians, right-handed."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 pose from a 3x3 rotation and a 3-vector translation."""
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return pose


def invert(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack of them, shape (..., 4, 4))."""
    pose = np.asarray(pose, dtype=np.float64)
    inv = np.zeros_like(pose)
    rt = np.swapaxes(pose[..., :3, :3], -1, -2)
    inv[..., :3, :3] = rt
    inv[..., :3, 3] = -(rt @ pose[..., :3, 3, None])[..., 0]
    inv[..., 3, 3] = 1.0
    return inv


def relative(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """Pose of b expressed in the frame of a: inv(a) @ b."""
    return invert(pose_a) @ pose_b


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to (N, 3) points."""
    pose = np.asarray(pose)
    return points @ pose[:3, :3].T.astype(points.dtype) + pose[:3, 3].astype(points.dtype)


def rotation_angle(rotation: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) of rotation matrices, shape (..., 3, 3) -> (...)."""
    trace = np.trace(np.asarray(rotation), axis1=-2, axis2=-1)
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


def quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, w >= 0."""
    q = Rotation.from_matrix(rotation).as_quat()
    return q if q[3] >= 0 else -q


def rotation_from_quaternion(xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix from a quaternion (x, y, z, w); normalised first."""
    return Rotation.from_quat(np.asarray(xyzw, dtype=np.float64)).as_matrix()


def is_rigid(pose: np.ndarray, tol: float = 1e-6) -> bool:
    """True when pose is a finite 4x4 rigid transform (orthonormal, det +1)."""
    pose = np.asarray(pose)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return False
    r = pose[:3, :3]
    return bool(np.allclose(r @ r.T, np.eye(3), atol=tol) and abs(np.linalg.det(r) - 1) < tol
                and np.allclose(pose[3], [0, 0, 0, 1], atol=tol))
