"""Pose checks the tests share (the package itself has no use for them)."""
from __future__ import annotations

import numpy as np

from pointdifformer_ros.geometry import invert


def relative(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """Pose of b expressed in the frame of a: inv(a) @ b."""
    return invert(pose_a) @ pose_b


def rotation_angle(rotation: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) of rotation matrices, shape (..., 3, 3) -> (...)."""
    trace = np.trace(np.asarray(rotation), axis1=-2, axis2=-1)
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


def is_rigid(pose: np.ndarray, tol: float = 1e-6) -> bool:
    """True when pose is a finite 4x4 rigid transform (orthonormal, det +1)."""
    pose = np.asarray(pose)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return False
    r = pose[:3, :3]
    return bool(np.allclose(r @ r.T, np.eye(3), atol=tol) and abs(np.linalg.det(r) - 1) < tol
                and np.allclose(pose[3], [0, 0, 0, 1], atol=tol))
