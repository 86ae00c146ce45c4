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


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to (N, 3) points."""
    pose = np.asarray(pose)
    return points @ pose[:3, :3].T.astype(points.dtype) + pose[:3, 3].astype(points.dtype)


def quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix (or a stack, (..., 3, 3) -> (..., 4)), w >= 0."""
    q = Rotation.from_matrix(rotation).as_quat()
    return np.where(q[..., 3:] < 0, -q, q)


def rotation_from_quaternion(xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix from a quaternion (x, y, z, w); normalised first."""
    return Rotation.from_quat(np.asarray(xyzw, dtype=np.float64)).as_matrix()


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices: (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def se3_log(pose: np.ndarray) -> np.ndarray:
    """Twist xi = (v, w) with pose = exp(xi): v = V(w)^-1 t with V the SO(3) left Jacobian."""
    rotvec = Rotation.from_matrix(pose[:3, :3]).as_rotvec()
    theta = float(np.linalg.norm(rotvec))
    w = skew(rotvec)
    if theta < 1e-6:  # series expansion of V^-1 near zero
        v_inv = np.eye(3) - 0.5 * w + (w @ w) / 12.0
    else:
        half = 0.5 * theta
        coef = (1.0 - half * np.cos(half) / np.sin(half)) / (theta * theta)
        v_inv = np.eye(3) - 0.5 * w + coef * (w @ w)
    return np.r_[v_inv @ pose[:3, 3], rotvec]


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 pose exp(xi) of a twist xi = (v, w)."""
    xi = np.asarray(xi, dtype=np.float64)
    theta = float(np.linalg.norm(xi[3:]))
    w = skew(xi[3:])
    if theta < 1e-6:
        v = np.eye(3) + 0.5 * w + (w @ w) / 6.0
    else:
        v = np.eye(3) + (1 - np.cos(theta)) / theta**2 * w + (theta - np.sin(theta)) / theta**3 * (w @ w)
    return make_pose(Rotation.from_rotvec(xi[3:]).as_matrix(), v @ xi[:3])


def nearest_rotation(poses: np.ndarray) -> np.ndarray:
    """Replace each (…, 4, 4) pose's rotation block by the nearest rotation matrix (SVD), in float64:
    what Sophus-based libraries (kiss-icp) accept from a float32 or averaged estimate."""
    poses = np.array(poses, dtype=np.float64)
    u, _, vt = np.linalg.svd(poses[..., :3, :3])
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    poses[..., :3, :3] = u @ vt
    poses[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return poses


def lidar_to_base(pose_lidar: np.ndarray, base_to_lidar: np.ndarray) -> np.ndarray:
    """Express a LiDAR-frame pose (odometry or relative motion) for the base frame: E T E^-1."""
    return base_to_lidar @ pose_lidar @ invert(base_to_lidar)


def adjoint(pose: np.ndarray) -> np.ndarray:
    """6x6 adjoint of a pose (or a stack, (..., 4, 4) -> (..., 6, 6)) for twists ordered (v, w) — ROS
    covariance order (x, y, z, rx, ry, rz).

    A right perturbation exp(xi) of T in frame a becomes exp(Ad_E xi) after E T E^-1.
    """
    r, t = pose[..., :3, :3], pose[..., :3, 3]
    ad = np.zeros(r.shape[:-2] + (6, 6))
    ad[..., :3, :3] = r
    ad[..., :3, 3:] = skew(t) @ r
    ad[..., 3:, 3:] = r
    return ad


def transform_covariance(covariance: np.ndarray, base_to_lidar: np.ndarray) -> np.ndarray:
    """A LiDAR-frame 6x6 pose covariance expressed for the base frame (Ad C Ad^T, symmetrised)."""
    ad = adjoint(base_to_lidar)
    out = ad @ covariance @ ad.T
    return 0.5 * (out + out.T)


def body_twist(relative: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(linear, angular) velocity in the current body frame from a relative pose over ``dt`` seconds.

    Exact for constant body velocity: ``relative = exp(dt * xi)`` with xi = (v, w), so this is the
    SE(3) logarithm divided by dt (v = V(w)^-1 t with V the SO(3) left Jacobian).
    """
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    xi = se3_log(relative) / dt
    return xi[:3], xi[3:]


def smallest_eigenvectors(matrices: np.ndarray) -> np.ndarray:
    """Unit eigenvectors of the smallest eigenvalue of symmetric 3x3 matrices (m, 3, 3) -> (m, 3), in
    closed form (a point cloud's normals; ~4x faster than ``np.linalg.eigh``); where that eigenvalue is
    (nearly) repeated and the closed form has no direction, ``eigh``'s."""
    a = np.asarray(matrices, dtype=np.float64)
    d0, d1, d2, a01, a02, a12 = a[:, 0, 0], a[:, 1, 1], a[:, 2, 2], a[:, 0, 1], a[:, 0, 2], a[:, 1, 2]
    mean = (d0 + d1 + d2) / 3
    b0, b1, b2 = d0 - mean, d1 - mean, d2 - mean
    spread = np.sqrt((b0 * b0 + b1 * b1 + b2 * b2 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    scale = np.where(spread > 0, spread, 1.0)
    det = (b0 * (b1 * b2 - a12 * a12) - a01 * (a01 * b2 - a12 * a02) + a02 * (a01 * a12 - b1 * a02)) / scale ** 3
    smallest = mean + 2 * spread * np.cos(np.arccos(np.clip(det / 2, -1.0, 1.0)) / 3 + 2 * np.pi / 3)
    shifted = a - smallest[:, None, None] * np.eye(3)
    # the eigenvector is orthogonal to every row of A - lambda I: the longest cross product of two rows
    crosses = np.stack([np.cross(shifted[:, 0], shifted[:, 1]), np.cross(shifted[:, 0], shifted[:, 2]),
                        np.cross(shifted[:, 1], shifted[:, 2])], axis=1)
    lengths = np.einsum("mki,mki->mk", crosses, crosses)
    rows = np.arange(len(a))
    best = lengths.argmax(axis=1)
    vectors = crosses[rows, best] / np.sqrt(np.maximum(lengths[rows, best], 1e-300))[:, None]
    unclear = ~(lengths[rows, best] > 1e-18 * scale ** 4)
    if unclear.any():
        vectors[unclear] = np.linalg.eigh(a[unclear])[1][:, :, 0]
    return vectors
