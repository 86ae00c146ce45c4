"""The scan -> pose pipeline shared by the ROS node and the replay tool.

preprocess -> encode (once per scan, cached) -> register against the previous scan -> accumulate.
Nothing here imports ROS, so offline replay and the live node run the exact same code.

With ``samplings`` K > 1 each scan is sampled K times (seeds seed .. seed + K - 1) and the K pairwise
registrations are averaged: most of a learned model's per-pair error comes from which N points the
random sampling happened to keep, and that part averages out (K times the model's cost).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
import numpy as np

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.geometry import make_pose
from pointdifformer_ros.preprocess import PreprocessConfig, preprocess_samplings
from pointdifformer_ros.registration import Registrar, Registration


MAX_SAMPLINGS = 16


@dataclass
class PipelineConfig:
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    seed: int = 0  # sampling seed, the same for every scan: same scan, same samples
    samplings: int = 1  # independent samplings per scan whose registrations are averaged
    max_time_gap: float = 1.0  # seconds; a larger forward jump resets the chain (<= 0 disables)
    reset_on_backwards: bool = True  # a stamp going backwards resets the chain (else the scan is skipped)

    def __post_init__(self) -> None:
        if not 1 <= self.samplings <= MAX_SAMPLINGS:
            raise UserError(f"samplings must be in [1, {MAX_SAMPLINGS}], got {self.samplings}")


@dataclass
class StepResult:
    stamp: float
    relative: np.ndarray  # (4, 4) current scan in previous scan's frame (identity on the first scan)
    pose: np.ndarray  # (4, 4) current scan in the odometry frame (first scan of the chain)
    quality: float
    first: bool  # first scan of a chain (after start or a reset)
    event: str | None = None  # why the chain was reset, if it was
    timings_ms: dict[str, float] = field(default_factory=dict)


class OdometryPipeline:
    """Stateful odometry over a stream of scans. Each scan is encoded exactly once."""

    def __init__(self, registrar: Registrar, config: PipelineConfig | None = None):
        self.registrar = registrar
        self.config = config or PipelineConfig()
        self.reset()

    def reset(self) -> None:
        """Forget the previous scan and restart the pose at identity."""
        self._previous: list[object] | None = None
        self._previous_stamp: float | None = None
        self._pose = np.eye(4)

    @property
    def pose(self) -> np.ndarray:
        return self._pose.copy()

    def process(self, stamp: float, points: np.ndarray) -> StepResult:
        """Run one scan. Raises ScanError (chain untouched) when the scan cannot be used."""
        event = self._check_stamp(stamp)
        t0 = time.perf_counter()
        seeds = range(self.config.seed, self.config.seed + self.config.samplings)
        sampled = preprocess_samplings(points, self.config.preprocess, seeds)
        t1 = time.perf_counter()
        encoded = [self.registrar.encode(s) for s in sampled]
        t2 = time.perf_counter()
        timings = {"preprocess": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3}
        if self._previous is None:
            self._accept(stamp, encoded)
            return StepResult(stamp, np.eye(4), self.pose, 1.0, True, event, timings)
        regs = [self.registrar.register(p, c) for p, c in zip(self._previous, encoded)]
        timings["register"] = (time.perf_counter() - t2) * 1e3
        good = [r for r in regs if r.valid and np.isfinite(r.rotation).all() and np.isfinite(r.translation).all()]
        if not good:
            raise ScanError("registration invalid (degenerate correspondences); scan skipped, chain kept")
        relative = average_registrations(good)
        quality = sum(float(r.quality) for r in good) / len(regs)  # an invalid sampling counts as quality 0
        self._pose = self._pose @ relative
        self._accept(stamp, encoded)
        return StepResult(stamp, relative, self.pose, quality, False, None, timings)

    def _accept(self, stamp: float, encoded: list[object]) -> None:
        self._previous = encoded
        self._previous_stamp = stamp

    def _check_stamp(self, stamp: float) -> str | None:
        if not np.isfinite(stamp):
            raise ScanError(f"stamp {stamp} is not finite")
        last = self._previous_stamp
        if last is None:
            return None
        if stamp == last:
            raise ScanError(f"duplicate stamp {stamp:.9f}; scan skipped")
        if stamp < last:
            if not self.config.reset_on_backwards:
                raise ScanError(f"stamp went backwards ({stamp:.9f} < {last:.9f}); scan skipped")
            self.reset()
            return f"stamp went backwards ({stamp:.9f} < {last:.9f}); odometry reset"
        gap = self.config.max_time_gap
        if gap > 0 and stamp - last > gap:
            self.reset()
            return f"time jump of {stamp - last:.3f} s > max_time_gap {gap} s; odometry reset"
        return None


def average_registrations(regs: list[Registration]) -> np.ndarray:
    """4x4 mean of rigid transforms: mean translation, rotation = the chordal mean (the rotation
    nearest the mean matrix, by SVD). Exact for one registration."""
    if len(regs) == 1:
        return make_pose(regs[0].rotation, regs[0].translation)
    u, _, vt = np.linalg.svd(np.mean([r.rotation for r in regs], axis=0))
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return make_pose(u @ flip @ vt, np.mean([r.translation for r in regs], axis=0))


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
