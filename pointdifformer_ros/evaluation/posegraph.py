"""Replay's odometry as a g2o pose graph for a SLAM back end (g2o, GTSAM's ``readG2o``, Ceres).

One ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` per kept scan and one ``EDGE_SE3:QUAT i j x y z qx qy qz qw``
plus the upper triangle of its 6x6 information matrix (row by row) per pair of consecutive scans of a
chain. The measurement is ``T_i^-1 T_j``; quaternions are unit, w >= 0.
"""
from __future__ import annotations

import io
import os
from typing import Sequence

import numpy as np

from pointdifformer_ros.atomic import atomic_write_text
from pointdifformer_ros.geometry import adjoint, invert, quaternion_xyzw

_UPPER = np.triu_indices(6)


def g2o_information(relatives: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """EDGE_SE3:QUAT information matrices (K, 6, 6) of relative poses Z (K, 4, 4) under the pipeline's covariances.

    The pipeline publishes the covariance S of a LEFT perturbation in the previous scan's frame, ordered
    (x, y, z, rx, ry, rz): ``T_true = exp(xi) Z`` with xi = (v, w) (``StepResult.covariance``;
    ``metrics.covariance_consistency``). g2o's EDGE_SE3:QUAT and GTSAM's ``BetweenFactor<Pose3>`` put the error
    on the RIGHT, in the current scan's frame: ``Z^-1 T_i^-1 T_j = exp(xi_r)``. As ``exp(xi) Z = Z exp(Ad(Z^-1) xi)``,
    the right covariance is ``Ad(Z)^-1 S Ad(Z)^-T`` and the information written is its inverse,
    ``Ad(Z)^T S^-1 Ad(Z)``, already in g2o's order (translation, then rotation). GTSAM's readG2o swaps the blocks
    into its Pose3 order (rotation first) and, like its writeG2o and Ceres' pose_graph_3d, takes the rotation
    block on the rotation vector (radians). g2o's own EdgeSE3 error is the quaternion's vector part, about half
    that angle: for g2o's optimiser multiply the rotation rows and columns by 2.
    """
    ad = adjoint(np.asarray(relatives, dtype=np.float64))
    covariances = np.asarray(covariances, dtype=np.float64)
    if len(covariances) and not (np.linalg.eigvalsh(covariances)[:, 0] > 0).all():
        raise ValueError("a pair's covariance is not positive definite; it has no information matrix")
    info = np.swapaxes(ad, -1, -2) @ np.linalg.inv(covariances) @ ad
    return 0.5 * (info + np.swapaxes(info, -1, -2))


def g2o_text(ids: np.ndarray, poses: np.ndarray, covariances: Sequence[np.ndarray | None]) -> str:
    """The g2o file of poses (M, 4, 4) with vertex ids (M,); ``covariances[k]`` is that of
    ``poses[k-1]^-1 poses[k]`` (see :func:`g2o_information`), None where scan k starts a new chain (the first
    scan, a reset): no edge joins it to the scan before, whose relative pose the chain does not know."""
    ids, poses = np.asarray(ids), np.asarray(poses, dtype=np.float64)
    if not len(ids) == len(poses) == len(covariances):
        raise ValueError(f"{len(ids)} ids, {len(poses)} poses and {len(covariances)} covariances")
    pairs = np.array([k for k in range(1, len(poses)) if covariances[k] is not None], dtype=int)
    relatives = invert(poses[pairs - 1]) @ poses[pairs]
    info = g2o_information(relatives, np.array([covariances[k] for k in pairs]).reshape(-1, 6, 6))
    vertices = np.column_stack([ids, poses[:, :3, 3], quaternion_xyzw(poses[:, :3, :3])])
    edges = np.column_stack([ids[pairs - 1], ids[pairs], relatives[:, :3, 3], quaternion_xyzw(relatives[:, :3, :3]),
                             info[:, _UPPER[0], _UPPER[1]]])
    buf = io.StringIO()
    np.savetxt(buf, vertices, fmt="VERTEX_SE3:QUAT %d" + " %.17g" * 7)
    np.savetxt(buf, edges.reshape(-1, 30), fmt="EDGE_SE3:QUAT %d %d" + " %.17g" * 28)
    return buf.getvalue()


def write_g2o(path: str | os.PathLike, ids: np.ndarray, poses: np.ndarray,
              covariances: Sequence[np.ndarray | None]) -> None:
    """Write :func:`g2o_text` to ``path`` atomically."""
    atomic_write_text(path, g2o_text(ids, poses, covariances))
