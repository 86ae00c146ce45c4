"""Replay's method runners: one odometry step per scan, every method over the same (perturbed) scans,
and the metrics.json object of each run.

The model and the ``icp`` baseline run through :class:`~pointdifformer_ros.odometry.pipeline.OdometryPipeline`,
the exact code the ROS node runs; ``kiss-icp`` and ``genz-icp`` run their own scan-to-map loop.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Protocol

import numpy as np

from pointdifformer_ros.datasets.base import Frame, SequenceReader
from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.evaluation import metrics
from pointdifformer_ros.evaluation.robustness import Perturbation, frame_rng, kept_frames
from pointdifformer_ros.geometry import invert, transform_points
from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig
from pointdifformer_ros.preprocess import PreprocessConfig
from pointdifformer_ros.registration import Registrar

MODEL_METHOD = "pointdifformer"
MODEL_ONLY_METHOD = "pointdifformer-model"  # the model's own estimate from the same run, unrefined
# Scans excluded from runtime statistics: the first only encodes; the second is the first
# registration, which pays one-off costs (lazy initialisation, allocator warm-up).
WARMUP_SCANS = 2


# ----------------------------------------------------------------------------------------------
# Methods: one odometry step per scan, returning the scan's pose in the previous scan's frame.
# ----------------------------------------------------------------------------------------------
class OdometryMethod(Protocol):
    name: str
    cuda: bool

    def step(self, stamp: float, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        """Relative motion (4, 4) of this scan (identity for the first); ScanError skips it."""


class PipelineMethod:
    """A Registrar run through the shared OdometryPipeline. Keeps the model's own estimate of
    every kept scan (``model_relatives``), the ``pointdifformer-model`` row of the same run."""

    def __init__(self, name: str, registrar: Registrar | None, config: PipelineConfig, cuda: bool = False):
        self.name = name
        self.cuda = cuda
        self.pipeline = OdometryPipeline(registrar, config)
        self.model_relatives: list[np.ndarray | None] = []
        self.model_ms: list[float] = []
        self.conditions: list[float] = []  # of the translation covariance, per refined scan
        self.timings: list[tuple[str, dict[str, float]]] = []  # per kept scan: winning guess, stage times (ms)
        # of each kept scan's relative pose (previous kept scan's frame); None where it starts a chain
        self.covariances: list[np.ndarray | None] = []
        self._reset = False  # the pipeline restarted its chain on a scan the run dropped

    def step(self, stamp: float, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        result = self.pipeline.process(stamp, points, times)
        if result.first and result.event is not None:  # replay disables resets; a reset would break the chain
            self._reset = True
            raise ScanError(f"odometry reset: {result.event}")
        self.model_relatives.append(np.eye(4) if result.first else result.model_relative)
        self.covariances.append(None if result.first or self._reset else result.covariance)
        self._reset = False
        self.model_ms.append(sum(result.timings_ms.get(k, 0.0) for k in ("preprocess", "encode", "register")))
        self.timings.append((result.candidate, result.timings_ms))
        if result.condition is not None:
            self.conditions.append(result.condition)
        return np.eye(4) if result.first else result.relative

    def model_run(self, run: "MethodRun") -> "MethodRun":
        """The model's own estimates on the frames ``run`` kept (the pipeline's where it gave none)."""
        poses = [run.poses[0]]
        for k in range(1, len(run.poses)):
            rel = self.model_relatives[k]
            poses.append(poses[-1] @ (rel if rel is not None else invert(run.poses[k - 1]) @ run.poses[k]))
        return MethodRun(MODEL_ONLY_METHOD, list(run.indices), list(run.stamps), poses, list(self.model_ms),
                         list(run.skipped), run.peak_mem_mb, run.gpu_peak_mem_mb)


class ScanToMapMethod:
    """KISS-ICP's or GenZ-ICP's own loop (scan-to-map, own preprocessing)."""

    cuda = False

    def __init__(self, name: str, threads: int = 1) -> None:
        from pointdifformer_ros.evaluation.baselines import KissConfig, ScanToMapOdometry

        self.name = name
        self.odometry = ScanToMapOdometry(name, KissConfig(num_threads=threads))

    def step(self, stamp: float, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        return self.odometry.step(points, times)


def replay_pipeline_config(preprocess: PreprocessConfig | None = None, seed: int = 0,
                           **settings: Any) -> PipelineConfig:
    """Offline replay never resets the chain: scans come in order, a gap is not a reason to lose
    track (a skipped scan simply makes the next pair span two frames). ``settings``: other PipelineConfig fields."""
    return PipelineConfig(preprocess=preprocess or PreprocessConfig(), seed=seed, max_time_gap=0.0,
                          reset_on_backwards=False, **settings)


@dataclass
class MethodRun:
    """What one method produced on one sequence."""

    name: str
    indices: list[int] = field(default_factory=list)  # reader indices of the frames it kept
    stamps: list[float] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)  # world frame, anchored at the first GT pose
    ms: list[float] = field(default_factory=list)  # per kept scan, wall time of the method's step
    skipped: list[tuple[int, str]] = field(default_factory=list)
    peak_mem_mb: float | None = None
    gpu_peak_mem_mb: float | None = None
    # pipeline methods: per kept scan, the published covariance of its pose in the previous kept scan's frame
    # (6x6, x y z rx ry rz, left perturbation); None where no pair links them (the first scan, after a reset)
    covariances: list[np.ndarray | None] = field(default_factory=list)


def run_method(method: OdometryMethod, frames: Iterable[Frame], total: int | None = None,
               perturbation: Perturbation = Perturbation(), seed: int = 0, first_index: int = 0,
               progress: bool = True) -> tuple[MethodRun, list[np.ndarray]]:
    """Run one method over frames. Returns its run and the ground-truth pose of every frame.

    Frame i is perturbed with ``frame_rng(seed, first_index + i)``, so every method (and a run
    with ``--start``) sees the same perturbed scan; knocks and dropped frames are seeded the same
    way. Perturbation time is not counted.
    """
    from tqdm import tqdm

    run = MethodRun(method.name)
    gt: list[np.ndarray] = []
    kept = None if total is None or perturbation.drop_frames <= 1 else set(
        kept_frames(total, perturbation.drop_frames, seed).tolist())
    bar = tqdm(frames, total=total, desc=f"{method.name:>20}", unit="scan", disable=not progress,
               dynamic_ncols=True, leave=True, file=sys.stderr)
    with metrics.PeakMemory(cuda=method.cuda) as memory:
        for i, frame in enumerate(bar):
            if frame.pose is None:
                raise UserError(f"frame {first_index + i} (stamp {frame.stamp:.9f}) has no ground-truth pose")
            pose = np.asarray(frame.pose, dtype=np.float64)
            points, times = frame.points, frame.time
            knock = perturbation.knocks.transform(seed, first_index + i) if perturbation.knocks else None
            if knock is not None:  # the scan seen from the knocked frame; its ground truth follows
                pose = pose @ knock
                points = transform_points(invert(knock), np.asarray(points))
            gt.append(pose)
            if kept is not None and i not in kept:
                continue
            if perturbation.active:
                points, keep = perturbation.apply(points, frame_rng(seed, first_index + i))
                times = None if times is None else times[keep]
            t0 = time.perf_counter()
            try:
                relative = method.step(frame.stamp, points, times)
            except ScanError as exc:
                run.skipped.append((i, str(exc)))
                continue
            run.ms.append((time.perf_counter() - t0) * 1e3)
            pose = gt[i] if not run.poses else run.poses[-1] @ relative
            run.indices.append(i)
            run.stamps.append(float(frame.stamp))
            run.poses.append(pose)
    bar.close()
    run.peak_mem_mb, run.gpu_peak_mem_mb = memory.peak_mb, memory.gpu_peak_mb
    return run, gt


def evaluate_run(run: MethodRun, gt: list[np.ndarray]) -> dict[str, object]:
    """metrics.json object of one method: the issue's keys, then extras."""
    if len(run.poses) < 2:
        raise UserError(f"{run.name}: fewer than 2 usable scans ({len(run.skipped)} skipped: "
                        f"{run.skipped[0][1] if run.skipped else 'none'})")
    gt_kept = np.stack([gt[i] for i in run.indices])
    est = np.stack(run.poses)
    acc = metrics.evaluate(gt_kept, est)
    # steady state; a run too short for that keeps its last (registering) scan
    steady = np.asarray(run.ms[WARMUP_SCANS:] if len(run.ms) > WARMUP_SCANS else run.ms[-1:])
    out: dict[str, object] = {k: None for k in metrics.METRIC_KEYS}
    out.update(acc)
    out.update(metrics.runtime_stats(steady, run.peak_mem_mb))
    if run.gpu_peak_mem_mb is not None:
        out["gpu_peak_mem_mb"] = run.gpu_peak_mem_mb
    out["skipped"] = len(run.skipped)
    if run.skipped:
        out["skipped_frames"] = [{"frame": i, "reason": r} for i, r in run.skipped]
    return out


def relative_pairs(run: MethodRun, gt: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(estimated, true) relative motions between the run's consecutive kept frames."""
    gt_kept = np.stack([gt[i] for i in run.indices])
    return metrics.relative_motions(np.stack(run.poses)), metrics.relative_motions(gt_kept)


def pair_errors_of(run: MethodRun, gt: list[np.ndarray]) -> metrics.PairErrors:
    return metrics.pair_errors(*relative_pairs(run, gt))


def run_all(names: list[str], make: Callable[[str], OdometryMethod], reader: SequenceReader,
            perturbation: Perturbation, seed: int = 0, first_index: int = 0, progress: bool = True
            ) -> tuple[dict[str, MethodRun], list[np.ndarray], dict[str, object]]:
    """Every method over the one reader (read again per method, decoded once each time). Returns the
    runs (with the model's own row after the pipeline's), ground truth and the pipeline's statistics."""
    runs: dict[str, MethodRun] = {}
    gt: list[np.ndarray] = []
    stats: dict[str, object] = {}
    for name in names:
        method = make(name)
        try:
            run, gt = run_method(method, reader, len(reader), perturbation, seed, first_index, progress)
        finally:
            if isinstance(method, PipelineMethod):
                method.pipeline.close()  # its model process
        runs[name] = run
        if isinstance(method, PipelineMethod):
            run.covariances = method.covariances
        if isinstance(method, PipelineMethod) and name == MODEL_METHOD:
            stats = dataclasses.asdict(method.pipeline.stats)
            stats.update(stage_times(method.timings[WARMUP_SCANS:], run.ms[WARMUP_SCANS:]))
            if method.conditions:  # how evenly the geometry constrains x, y, z (degenerate above 150)
                stats["condition_median"] = float(np.median(method.conditions))
                stats["condition_max"] = float(np.max(method.conditions))
            if method.pipeline.config.refinement == "map" and len(run.poses) > 1:  # the published covariance
                linked = np.array([c is not None for c in run.covariances[1:]])
                est, true = relative_pairs(run, gt)
                covariances = np.array([c for c in run.covariances[1:] if c is not None]).reshape(-1, 6, 6)
                stats["covariance"] = metrics.covariance_consistency(est[linked], true[linked], covariances)
            config = method.pipeline.config  # the model's own row: only where it saw every pair
            if config.refinement == "map" and config.uses_model and config.model_schedule == "every_scan" and run.poses:
                runs[MODEL_ONLY_METHOD] = method.model_run(run)
    ordered = {n: runs[n] for n in [MODEL_METHOD, MODEL_ONLY_METHOD, *names] if n in runs}
    return ordered, gt, stats


def stage_times(timings: list[tuple[str, dict[str, float]]], ms: list[float]) -> dict[str, dict[str, float]]:
    """Where the time went (steady-state scans): each stage's mean ms a scan (0 where a scan skipped it),
    and the mean and largest ms a scan by winning initial guess."""
    stages = sorted({k for _, row in timings for k in row})
    by_guess: dict[str, list[float]] = {}
    for (candidate, _), total in zip(timings, ms):
        by_guess.setdefault(candidate, []).append(total)
    return {"stages_ms_mean": {k: float(np.mean([row.get(k, 0.0) for _, row in timings])) for k in stages},
            "ms_by_guess": {k: {"scans": len(v), "mean": float(np.mean(v)), "max": float(np.max(v))}
                            for k, v in sorted(by_guess.items())}}


def add_pipeline_stats(result: dict[str, object], stats: dict[str, object]) -> None:
    """metrics.json: the counts under ``pipeline``; the recovery's cost and the stage times are runtime keys
    (metrics.TIMING_KEYS) beside the method's other times."""
    timing = ("recovery_ms", "stages_ms_mean", "ms_by_guess")
    counts = {k: v for k, v in stats.items() if k not in timing}
    recoveries = int(stats["recoveries"])  # type: ignore[arg-type]
    result["pipeline"] = counts
    result.update({k: stats[k] for k in timing[1:] if k in stats})
    result["recovery_ms_mean"] = float(stats["recovery_ms"]) / recoveries if recoveries else None  # type: ignore[arg-type]
