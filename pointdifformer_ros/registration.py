"""What a registrar is and returns: the contract between the model (or ICP) and the odometry."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pointdifformer_ros.geometry import make_pose, transform_points


@dataclass
class Registration:
    """Rigid transform mapping the current scan into the previous scan's frame."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)
    quality: float  # in [0, 1]; higher is better; used as a covariance proxy
    valid: bool  # False when the solver saw degenerate input


class Registrar(Protocol):
    """What the pipeline needs from a model: per-scan encoding and pairwise registration."""

    num_points: int | None  # points per preprocessed scan it was built for (a model's N); None: any

    def encode(self, points: np.ndarray) -> object:
        """Encode one preprocessed scan, (N, 3) float32, into cached features."""

    def register(self, previous: object, current: object) -> Registration:
        """Pose of the current scan in the previous scan's frame."""


def average_registrations(regs: list[Registration]) -> np.ndarray:
    """4x4 mean of rigid transforms: mean translation, rotation = the chordal mean (the rotation
    nearest the mean matrix, by SVD). Exact for one registration."""
    if len(regs) == 1:
        return make_pose(regs[0].rotation, regs[0].translation)
    u, _, vt = np.linalg.svd(np.mean([r.rotation for r in regs], axis=0))
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return make_pose(u @ flip @ vt, np.mean([r.translation for r in regs], axis=0))


def register_passes(registrar: Registrar, previous: object, current: object, points: np.ndarray,
                    passes: int = 1) -> Registration:
    """The registration of ``current`` (encoded from ``points``) against ``previous``, applied ``passes``
    times: each further pass registers the current scan moved by the estimate so far and composes the
    correction, since a learned registrar is most accurate on small motions. Stops at an invalid pass."""
    reg = registrar.register(previous, current)
    for _ in range(passes - 1):
        if not reg.valid:
            break
        pose = make_pose(reg.rotation, reg.translation)
        moved = transform_points(pose, np.asarray(points, dtype=np.float64)).astype(np.float32)
        step = registrar.register(previous, registrar.encode(moved))
        if not step.valid:
            break
        total = make_pose(step.rotation, step.translation) @ pose
        reg = Registration(total[:3, :3], total[:3, 3], step.quality, True)
    return reg
