"""What the pipeline gives per scan (:class:`StepResult`) and counts over a run (:class:`PipelineStats`)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class StepResult:
    stamp: float
    relative: np.ndarray  # (4, 4) current scan in previous scan's frame (identity on the first scan)
    pose: np.ndarray  # (4, 4) current scan in the odometry frame (first scan of the chain)
    quality: float  # in [0, 1]: the fit score with refinement, the model's quality without
    first: bool  # first scan of a chain (after start or a reset)
    event: str | None = None  # why the chain was reset or the map rebuilt, if it was
    timings_ms: dict[str, float] = field(default_factory=dict)
    dt: float | None = None  # seconds since the previous accepted scan (None on a chain's first)
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))  # of relative, previous frame
    pose_covariance: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))  # of pose, odometry frame
    candidate: str = "first"  # which initial guess won: model, velocity, model+velocity, recovery, fallback
    model_relative: np.ndarray | None = None  # the model's own estimate of relative (None if not run)
    degenerate: bool = False  # the geometry leaves a translation direction poorly constrained
    condition: float | None = None  # condition number of the translation covariance (refinement only)


@dataclass
class PipelineStats:
    """Counters since construction (diagnostics, replay's metrics.json)."""

    candidates: dict[str, int] = field(default_factory=dict)
    resets: int = 0  # chain resets (time jumps, stamps going backwards)
    map_restarts: int = 0  # no candidate fitted: map rebuilt from the scan
    recoveries: int = 0  # yaw-hypothesis recovery runs
    recovery_ms: float = 0.0
    mirrors: int = 0  # recoveries refused: mirror solutions fitted alike (a symmetric scene)
    recoveries_cut: int = 0  # recoveries stopped short by recovery_time_limit
    model_restarts: int = 0  # the model process stopped and was started again
    model_pairs: int = 0  # pairs the model registered (model_schedule on_demand: when the velocity step failed)
    degenerate: int = 0


def covariance_from_quality(quality: float, mode: str = "quality", constant: float = 0.01,
                            base_translation: float = 0.01, base_rotation: float = 1e-4) -> np.ndarray:
    """6x6 pose covariance in ROS order (x, y, z, rx, ry, rz).

    mode "quality": variances grow as quality drops (quality 1 -> base values, 0.1 -> 100x).
    mode "constant": ``constant`` on the diagonal.
    """
    if mode == "constant":
        return np.eye(6) * constant
    q = float(np.clip(quality, 1e-3, 1.0))
    scale = 1.0 / (q * q)
    return np.diag([base_translation] * 3 + [base_rotation] * 3) * scale
