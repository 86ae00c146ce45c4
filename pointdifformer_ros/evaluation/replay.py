"""``pointdifformer replay``: run odometry on a recorded or simulated sequence and evaluate it.

Every method sees the same scans (and the same perturbed scans, seeded per frame). The model and
the ``icp`` baseline run through :class:`~pointdifformer_ros.odometry.pipeline.OdometryPipeline`, the
exact code the ROS node runs; ``kiss-icp`` runs its own scan-to-map loop on the raw scans.
Accuracy numbers are deterministic for a given input, model and seed; only the runtime keys
(:data:`~pointdifformer_ros.evaluation.metrics.TIMING_KEYS`) vary between runs.

With no input the embedded demo runs: a fixed-seed simulated urban HDL-64E sequence (cached
under the user cache directory), the shipped model and KISS-ICP beside it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Protocol

import numpy as np

from pointdifformer_ros.atomic import check_output_dir, staged_directory
from pointdifformer_ros.evaluation import metrics
from pointdifformer_ros.datasets.base import Frame, SequenceReader
from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.odometry.pipeline import (INITIAL_GUESSES, MAX_SAMPLINGS, REFINEMENTS, OdometryPipeline,
                                                  PipelineConfig)
from pointdifformer_ros.registration import Registrar
from pointdifformer_ros.optional import require
from pointdifformer_ros.preprocess import PreprocessConfig
from pointdifformer_ros.simulator import demo
from pointdifformer_ros.evaluation.robustness import (PAPER_CROP_BOX, PAPER_NOISE_SIGMAS, Knocks, Perturbation,
                                                      frame_rng, kept_frames)
from pointdifformer_ros.geometry import invert, transform_points

MODEL_METHOD = "pointdifformer"
MODEL_ONLY_METHOD = "pointdifformer-model"  # the model's own estimate from the same run, unrefined
BASELINE_CHOICES = ("icp", "kiss-icp", "genz-icp")
ROBUSTNESS_DROP_FRAMES = 10
ROBUSTNESS_KNOCKS = "22.5,2.5,0.5"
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

    def step(self, stamp: float, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        result = self.pipeline.process(stamp, points, times)
        if result.first and result.event is not None:  # replay disables resets; a reset would break the chain
            raise ScanError(f"odometry reset: {result.event}")
        self.model_relatives.append(np.eye(4) if result.first else result.model_relative)
        self.model_ms.append(sum(result.timings_ms.get(k, 0.0) for k in ("preprocess", "encode", "register")))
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

    def __init__(self, name: str) -> None:
        from pointdifformer_ros.evaluation.baselines import ScanToMapOdometry

        self.name = name
        self.odometry = ScanToMapOdometry(name)

    def step(self, stamp: float, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        return self.odometry.step(points, times)


def replay_pipeline_config(preprocess: PreprocessConfig | None = None, seed: int = 0,
                           samplings: int = PipelineConfig.samplings, refinement: str = PipelineConfig.refinement,
                           initial_guess: str = PipelineConfig.initial_guess) -> PipelineConfig:
    """Offline replay never resets the chain: scans come in order, a gap is not a reason to lose
    track (a skipped scan simply makes the next pair span two frames)."""
    return PipelineConfig(preprocess=preprocess or PreprocessConfig(), seed=seed, samplings=samplings,
                          max_time_gap=0.0, reset_on_backwards=False, refinement=refinement,
                          initial_guess=initial_guess)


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


def pair_errors_of(run: MethodRun, gt: list[np.ndarray]) -> metrics.PairErrors:
    gt_kept = np.stack([gt[i] for i in run.indices])
    return metrics.pair_errors(metrics.relative_motions(np.stack(run.poses)), metrics.relative_motions(gt_kept))


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------
def _crop_box(text: str) -> tuple[float, float, float, float]:
    try:
        box = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected XMIN,YMIN,XMAX,YMAX in metres, got {text!r}") from None
    if len(box) != 4 or not (box[0] < box[2] and box[1] < box[3]):
        raise argparse.ArgumentTypeError(f"expected XMIN,YMIN,XMAX,YMAX with XMIN<XMAX, YMIN<YMAX, got {text!r}")
    return box  # type: ignore[return-value]


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {text}")
    return value


def _non_negative(text: str) -> float:
    value = float(text)
    if not (value >= 0.0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def _max_gap(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer number of frames, got {text!r}") from None
    if not 0 <= value <= 1000:
        raise argparse.ArgumentTypeError(f"must be in [0, 1000], got {value}")
    return value


def _knocks(text: str) -> Knocks:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected YAW_DEG,SHIFT_M[,PROB], got {text!r}") from None
    if len(values) not in (2, 3) or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected YAW_DEG,SHIFT_M[,PROB] (finite numbers), got {text!r}")
    yaw, shift, prob = (*values, 1.0)[:3]
    if not (0 <= yaw <= 180 and 0 <= shift <= 1000 and 0 < prob <= 1):
        raise argparse.ArgumentTypeError(f"need 0 <= YAW_DEG <= 180, 0 <= SHIFT_M <= 1000, 0 < PROB <= 1, got {text!r}")
    return Knocks(yaw, shift, prob)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Run PointDifformer odometry (and baselines) on a bag, a KITTI or Boreas folder or a simulated "
        "sequence and evaluate it against ground truth. With no INPUT, runs the embedded demo.")
    parser.add_argument("input", nargs="?", help="bag (.bag/.mcap/.db3/rosbag2 folder), KITTI root or "
                        "sequence folder, Boreas sequence folder; omit for the embedded demo")
    src = parser.add_argument_group("input")
    src.add_argument("--sequence", help="KITTI sequence id (default: the only one present)")
    src.add_argument("--points-topic", help="PointCloud2 topic of a bag (default: the only one)")
    src.add_argument("--gt-topic", help="ground-truth pose topic of a bag (Odometry/PoseStamped/...)")
    src.add_argument("--gt-file", help="ground truth as a TUM or KITTI pose file (bags)")
    src.add_argument("--start", type=int, default=0, help="first scan to use (default 0)")
    src.add_argument("--limit", type=int, help="number of scans to use (default: all)")
    met = parser.add_argument_group("methods")
    met.add_argument("--model", help="model artifact (.pt2); default: the shipped model")
    met.add_argument("--no-model", action="store_true", help="run only the --baseline methods")
    met.add_argument("--device", default="cpu", help="torch device for the model: cpu (default), cuda or auto")
    met.add_argument("--baseline", action="append", choices=BASELINE_CHOICES, default=None,
                     help="also run this baseline on the same scans (repeatable)")
    met.add_argument("--refinement", choices=REFINEMENTS, default=PipelineConfig.refinement,
                     help="map: the model's estimate refined against a local map (default; adds the "
                          f"{MODEL_ONLY_METHOD} row, the model's own estimate); none: the model alone")
    met.add_argument("--initial-guess", choices=INITIAL_GUESSES, default=PipelineConfig.initial_guess,
                     help="initial guesses of the refinement: auto (model and constant velocity, best fit "
                          "wins; default), model or velocity (no model pass)")
    per = parser.add_argument_group("robustness (the paper's perturbations, applied to every method)")
    per.add_argument("--noise-sigma", type=_non_negative, default=0.0, metavar="S",
                     help="Gaussian noise N(0, S) in metres on every coordinate")
    per.add_argument("--crop-region", action="store_true",
                     help="the paper's 3D shape perturbation: remove the 25 m x 15 m lower-left region of "
                          "the 60 m x 30 m area (LiDAR x in [-30, -5), y in [-15, 0))")
    per.add_argument("--crop-box", type=_crop_box, metavar="XMIN,YMIN,XMAX,YMAX",
                     help="remove the points in this x/y box instead (metres, LiDAR frame)")
    per.add_argument("--drop-rate", type=_probability, default=0.0, metavar="P",
                     help="drop each point with probability P")
    per.add_argument("--drop-frames", type=_max_gap, default=0, metavar="MAXGAP",
                     help="keep frames with random gaps of 1..MAXGAP frames (seeded; true stamps kept)")
    per.add_argument("--knocks", type=_knocks, metavar="YAW_DEG,SHIFT_M[,PROB]",
                     help="with probability PROB (default 1) re-express a scan in a frame turned by a uniform "
                          "+-YAW_DEG and shifted by a uniform +-SHIFT_M in x and y (ground truth corrected)")
    per.add_argument("--robustness", action="store_true",
                     help=f"the paper's noise table: every method at sigma = "
                          f"{', '.join(str(s) for s in PAPER_NOISE_SIGMAS)} m, then with --drop-frames "
                          f"{ROBUSTNESS_DROP_FRAMES} and with --knocks {ROBUSTNESS_KNOCKS} (writes robustness.json)")
    out = parser.add_argument_group("output")
    out.add_argument("--out", help="output directory (trajectories, metrics.json, plots)")
    out.add_argument("--overwrite", action="store_true", help="replace an existing --out directory")
    out.add_argument("--seed", type=int, default=0, help="seed for point sampling and perturbations")
    out.add_argument("--samplings", type=int, default=PipelineConfig.samplings,
                     help="model: K samplings per scan, registrations averaged (default %(default)s; cost x K)")
    out.add_argument("--no-progress", action="store_true", help="no progress bars")


def _open_input(args: argparse.Namespace) -> tuple[Callable[[], SequenceReader], dict[str, object]]:
    from pointdifformer_ros.datasets import detect_kind, open_sequence

    if args.input is None:
        path = demo.demo_sequence(progress=not args.no_progress)
        kind = "demo"
        options: dict[str, object] = {}
    else:
        path = Path(args.input)
        kind = detect_kind(path)
        options = {"sequence": args.sequence, "points_topic": args.points_topic, "gt_topic": args.gt_topic,
                   "gt_file": args.gt_file}
    if args.start < 0:
        raise UserError(f"--start must be >= 0, got {args.start}")
    if args.limit is not None and args.limit < 2:
        raise UserError(f"--limit must be >= 2 (odometry needs pairs), got {args.limit}")

    def factory() -> SequenceReader:
        return open_sequence(path, start=args.start, limit=args.limit, **options)  # type: ignore[arg-type]

    reader = factory()
    if getattr(reader, "has_ground_truth", True) is False or getattr(reader, "poses", True) is None:
        hint = " (pass --gt-topic or --gt-file)" if kind == "bag" else ""
        raise UserError(f"{path} has no ground truth{hint}; replay evaluates against it")
    if len(reader) < 2:
        raise UserError(f"{path} has {len(reader)} scan(s) in the chosen range; replay needs at least 2")
    name = (f"demo {demo.DEMO_SIM['preset']} {demo.DEMO_SIM['sensor']} seed {demo.DEMO_SIM['seed']}" if kind == "demo"
            else getattr(reader, "name", path.name))
    info = {"path": str(path), "kind": kind, "name": name, "frames": len(reader),
            "start": args.start, "limit": args.limit,
            **{k: (None if v is None else str(v)) for k, v in options.items()}}
    return factory, info


def _method_names(args: argparse.Namespace) -> list[str]:
    baselines = list(dict.fromkeys(args.baseline or []))
    if args.input is None and args.baseline is None:
        baselines = ["kiss-icp"]  # the demo shows the model beside KISS-ICP
    names = ([] if args.no_model else [MODEL_METHOD]) + baselines
    if not names:
        raise UserError("nothing to run: --no-model without any --baseline")
    # optional dependencies fail here, before the model is loaded or anything runs
    for name, module in (("icp", "small_gicp"), ("kiss-icp", "kiss_icp"), ("genz-icp", "genz_icp")):
        if name in names:
            require(module, f"the {name} baseline")
    if MODEL_METHOD in names and args.refinement == "map":
        for module in ("kiss_icp", "small_gicp"):
            require(module, "the map refinement (--refinement map; --refinement none runs the model alone)")
    if args.out is not None:
        require("matplotlib", "--out (its plots)")
    return names


def model_preprocess(registrar: object) -> PreprocessConfig:
    """The preprocessing a model expects (its artifact's metadata), else the defaults."""
    return getattr(registrar, "preprocess", None) or PreprocessConfig()


def _load_model(args: argparse.Namespace, cpu_threads: int | None = None
                ) -> tuple[Registrar, PreprocessConfig, dict[str, object]]:
    from pointdifformer_ros.model.runtime import load_registrar

    registrar = load_registrar(args.model, args.device, cpu_threads=cpu_threads)
    preprocess = model_preprocess(registrar)
    info: dict[str, object] = {"path": str(getattr(registrar, "path", args.model or "shipped")),
                               "device": getattr(registrar, "device", args.device),
                               "preprocess": dataclasses.asdict(preprocess)}
    meta = getattr(registrar, "metadata", None)
    if isinstance(meta, dict):
        info["metadata"] = meta
    return registrar, preprocess, info


def _jsonable(value: object) -> object:
    """Plain-JSON copy: numpy scalars -> Python, NaN/Inf -> None, tuples -> lists."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if value is None or isinstance(value, (str, int, bool)):
        return value
    return str(value)


def _check_out(args: argparse.Namespace) -> Path | None:
    """The --out folder, checked before any work: writable, and replaceable when it exists."""
    return None if args.out is None else check_output_dir(args.out, args.overwrite)


def _run_all(names: list[str], make: Callable[[str], OdometryMethod], reader: SequenceReader,
             perturbation: Perturbation, args: argparse.Namespace) -> tuple[dict[str, MethodRun], list[np.ndarray],
                                                                              dict[str, object]]:
    """Every method over the one reader (read again per method, decoded once each time). Returns the
    runs (with the model's own row after the pipeline's), ground truth and the pipeline's statistics."""
    runs: dict[str, MethodRun] = {}
    gt: list[np.ndarray] = []
    stats: dict[str, object] = {}
    for name in names:
        method = make(name)
        run, gt = run_method(method, reader, len(reader), perturbation, args.seed, args.start, not args.no_progress)
        runs[name] = run
        if isinstance(method, PipelineMethod) and name == MODEL_METHOD:
            method.pipeline.close()
            stats = dataclasses.asdict(method.pipeline.stats)
            if method.conditions:  # how evenly the geometry constrains x, y, z (degenerate above 150)
                stats["condition_median"] = float(np.median(method.conditions))
                stats["condition_max"] = float(np.max(method.conditions))
            if method.pipeline.config.refinement == "map" and method.pipeline.config.uses_model and run.poses:
                runs[MODEL_ONLY_METHOD] = method.model_run(run)
    ordered = {n: runs[n] for n in [MODEL_METHOD, MODEL_ONLY_METHOD, *names] if n in runs}
    return ordered, gt, stats


def run(args: argparse.Namespace) -> int:
    if args.robustness and (args.noise_sigma > 0 or args.drop_frames > 1 or args.knocks):
        raise UserError("--robustness sweeps noise, dropped frames and knocks itself; drop --noise-sigma, "
                        "--drop-frames and --knocks")
    out = _check_out(args)
    names = _method_names(args)
    if not 1 <= args.samplings <= MAX_SAMPLINGS:
        raise UserError(f"--samplings must be in [1, {MAX_SAMPLINGS}], got {args.samplings}")
    config = replay_pipeline_config(None, args.seed, args.samplings, args.refinement, args.initial_guess)
    registrar, model_pre, model_info = (None, None, None)
    if MODEL_METHOD in names and config.uses_model:  # before the input: a missing model fails before a demo simulation
        registrar, model_pre, model_info = _load_model(args, cpu_threads=1 if config.refinement == "map" else None)
        model_info.update(samplings=args.samplings, refinement=args.refinement, initial_guess=args.initial_guess)
    factory, input_info = _open_input(args)
    reader = factory()
    cuda = str(getattr(registrar, "device", args.device)).startswith("cuda")

    def make(name: str) -> OdometryMethod:
        if name == MODEL_METHOD:
            return PipelineMethod(name, registrar, dataclasses.replace(config, preprocess=model_pre or config.preprocess),
                                  cuda=cuda)
        if name == "icp":
            from pointdifformer_ros.evaluation.baselines import SmallGicpRegistrar, icp_pipeline_config

            return PipelineMethod(name, SmallGicpRegistrar(), icp_pipeline_config(base=model_pre, seed=args.seed))
        return ScanToMapMethod(name)

    crop = args.crop_box or (PAPER_CROP_BOX if args.crop_region else None)
    base = Perturbation(noise_sigma=args.noise_sigma, crop_box=crop, drop_rate=args.drop_rate, knocks=args.knocks,
                        drop_frames=args.drop_frames)
    header = {"input": {**input_info, "perturbation": base.describe(), "seed": args.seed}, "model": model_info}

    if args.robustness:
        return _run_robustness(names, make, reader, base, header, out, args)

    runs, gt, stats = _run_all(names, make, reader, base, args)
    results = {name: evaluate_run(r, gt) for name, r in runs.items()}
    if stats:
        _add_pipeline_stats(results[MODEL_METHOD], stats)
    doc = {"methods": results, **header}
    print(format_table(results, title=_title(input_info, base)))
    if stats:
        print(format_pipeline_stats(stats))
    if out is not None:
        _write_outputs(out, doc, runs, gt, input_info)
        print(f"wrote {out}/ (metrics.json, trajectories, plots)")
    return 0


def _add_pipeline_stats(result: dict[str, object], stats: dict[str, object]) -> None:
    """metrics.json: the counts under ``pipeline``; the recovery's cost is a runtime key."""
    counts = {k: v for k, v in stats.items() if k != "recovery_ms"}
    recoveries = int(stats["recoveries"])  # type: ignore[arg-type]
    result["pipeline"] = counts
    result["recovery_ms_mean"] = float(stats["recovery_ms"]) / recoveries if recoveries else None  # type: ignore[arg-type]


def format_pipeline_stats(stats: dict[str, object]) -> str:
    """One line: which initial guess won how often, map restarts, recoveries, degenerate scans."""
    cands = ", ".join(f"{k} {v}" for k, v in stats["candidates"].items() if k != "first")  # type: ignore[union-attr]
    rec = int(stats["recoveries"])  # type: ignore[arg-type]
    rec_ms = float(stats["recovery_ms"]) / rec if rec else 0.0  # type: ignore[arg-type]
    return (f"{MODEL_METHOD}: winning initial guess: {cands or '-'}; map restarts {stats['map_restarts']}; "
            f"recoveries {rec} ({rec_ms:.0f} ms each); degenerate scans {stats['degenerate']}")


def _title(info: dict[str, object], perturbation: Perturbation) -> str:
    first = int(info["start"])  # type: ignore[arg-type]
    span = f"frames {first}-{first + int(info['frames']) - 1}"  # type: ignore[arg-type]
    extra = ", ".join(f"{k}={v}" for k, v in perturbation.describe().items() if v)
    return f"{info['name']} ({info['kind']}, {span}{', ' + extra if extra else ''})"


def _run_robustness(names: list[str], make: Callable[[str], OdometryMethod], reader: SequenceReader,
                    base: Perturbation, header: dict[str, object], out: Path | None,
                    args: argparse.Namespace) -> int:
    levels = []
    sweeps = [({"noise_sigma": sigma}, dataclasses.replace(base, noise_sigma=sigma)) for sigma in PAPER_NOISE_SIGMAS]
    sweeps.append(({"drop_frames": ROBUSTNESS_DROP_FRAMES}, dataclasses.replace(base, drop_frames=ROBUSTNESS_DROP_FRAMES)))
    sweeps.append(({"knocks": ROBUSTNESS_KNOCKS}, dataclasses.replace(base, knocks=_knocks(ROBUSTNESS_KNOCKS))))
    for label, perturbation in sweeps:
        runs, gt, _ = _run_all(names, make, reader, perturbation, args)
        levels.append({**label, "methods": {n: evaluate_run(r, gt) for n, r in runs.items()}})
    print(format_robustness_table(levels))
    if out is not None:
        doc = {"levels": levels, **header}
        _atomic_dir(out, lambda tmp: _write_json(tmp / "robustness.json", doc))
        print(f"wrote {out}/robustness.json")
    return 0


# ----------------------------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------------------------
def _fmt(value: object, digits: int = 2, scale: float = 1.0) -> str:
    if value is None:
        return "-"
    return f"{float(value) * scale:.{digits}f}"  # type: ignore[arg-type]


def format_table(results: dict[str, dict[str, object]], title: str = "") -> str:
    """Plain-text table: one row per method, with its runtime relative to the first method."""
    cols = [("method", None, 0, 1), ("frames", "frames", 0, 1), ("t MAE", "rte_mae_cm", 2, 1),
            ("t RMSE", "rte_rmse_cm", 2, 1), ("r MAE", "rre_mae_deg", 3, 1), ("r RMSE", "rre_rmse_deg", 3, 1),
            ("RTE", "rte_norm_mae_cm", 2, 1), ("RRE", "rre_geodesic_mae_deg", 3, 1),
            ("RR 5/2", "rr_5deg_2m", 1, 100), ("RR 1/.3", "rr_1deg_0p3m", 1, 100),
            ("t_rel", "kitti_t_rel_pct", 2, 1), ("r_rel", "kitti_r_rel_deg_per_100m", 3, 1),
            ("ATE", "ate_rmse_m", 3, 1), ("ms", "ms_per_scan_mean", 1, 1), ("p95", "ms_per_scan_p95", 1, 1),
            ("Hz", "hz", 1, 1), ("MB", "peak_mem_mb", 0, 1), ("x time", None, 2, 1)]
    ref = next(iter(results.values()), {}).get("ms_per_scan_mean")
    rows = []
    for name, m in results.items():
        row = []
        for label, key, digits, scale in cols:
            if label == "method":
                row.append(name)
            elif label == "x time":
                ms = m.get("ms_per_scan_mean")
                row.append(_fmt(ms / ref if ms and ref else None, digits))  # type: ignore[operator]
            else:
                row.append(_fmt(m.get(key), digits, scale) if key != "frames" else str(m.get(key)))
        rows.append(row)
    header = [c[0] for c in cols]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    name0 = next(iter(results), "")
    legend = ("t/r: relative translation (cm) / rotation (deg) error per pair, per component as in the paper; "
              "RTE/RRE: norms (cm / deg geodesic), MAE; RR: registration recall (%) at 5 deg & 2 m and 1 deg & 0.3 m; "
              "t_rel (%) / r_rel (deg/100 m): KITTI devkit, 100-800 m segments; ATE (m) after SE(3) alignment; "
              f"ms/p95/Hz: steady-state runtime per scan; MB: peak RSS; x time: runtime relative to {name0}")
    parts = ([title] if title else []) + [line(header), line(["-" * w for w in widths])] + [line(r) for r in rows]
    return "\n".join(parts + textwrap.wrap(legend, width=110))


def format_robustness_table(levels: list[dict[str, object]]) -> str:
    """The paper's noise table: per sigma and method, translation / rotation MAE and RMSE and RR."""
    header = ["perturbation", "method", "t MAE cm", "t RMSE cm", "r MAE deg", "r RMSE deg", "RR 5/2 %",
              "fail 2m/5", "fail .3m/1"]
    rows = []
    for level in levels:
        label = ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in level.items() if k != "methods")
        for name, m in level["methods"].items():  # type: ignore[union-attr]
            rows.append([label, name, _fmt(m["rte_mae_cm"]), _fmt(m["rte_rmse_cm"]),
                         _fmt(m["rre_mae_deg"], 3), _fmt(m["rre_rmse_deg"], 3), _fmt(m["rr_5deg_2m"], 1, 100),
                         str(m["failures_5deg_2m"]), str(m["failures_1deg_0p3m"])])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    fmt = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))
    return "\n".join([fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows])


def _write_json(path: Path, doc: dict[str, object]) -> None:
    path.write_text(json.dumps(_jsonable(doc), indent=2, allow_nan=False) + "\n")


def _atomic_dir(out: Path, fill: Callable[[Path], None]) -> None:
    """Fill a staging folder, then move it to ``out``; _check_out already refused an existing
    ``out`` without --overwrite, and the staging helper refuses to replace anything unmarked."""
    with staged_directory(out, overwrite=True) as tmp:
        fill(tmp)


def trajectory_filenames(method: str) -> tuple[str, str]:
    """(TUM, KITTI) file names of a method's trajectory in --out."""
    prefix = "" if method == MODEL_METHOD else f"{method}_"
    return f"{prefix}trajectory_tum.txt", f"{prefix}trajectory_kitti.txt"


def _write_outputs(out: Path, doc: dict[str, object], runs: dict[str, MethodRun], gt: list[np.ndarray],
                   input_info: dict[str, object]) -> None:
    from pointdifformer_ros.evaluation import plots
    from pointdifformer_ros.datasets.poses import write_kitti_poses, write_tum

    first = int(input_info["start"])  # type: ignore[arg-type]

    def fill(tmp: Path) -> None:
        for name, r in runs.items():
            tum, kitti = trajectory_filenames(name)
            write_tum(tmp / tum, np.asarray(r.stamps), np.stack(r.poses))
            write_kitti_poses(tmp / kitti, np.stack(r.poses))
        # ground truth of every frame a method kept (all frames unless one was skipped everywhere)
        kept = sorted(set().union(*(r.indices for r in runs.values())))
        stamp_of = {i: s for r in runs.values() for i, s in zip(r.indices, r.stamps)}
        write_tum(tmp / "gt_trajectory_tum.txt", np.array([stamp_of[i] for i in kept]), np.stack([gt[i] for i in kept]))
        write_kitti_poses(tmp / "gt_trajectory_kitti.txt", np.stack([gt[i] for i in kept]))
        _write_json(tmp / "metrics.json", doc)
        errors = {n: pair_errors_of(r, gt) for n, r in runs.items()}
        frames = {n: np.asarray(r.indices[1:]) + first for n, r in runs.items()}
        gt_all = np.stack(gt)
        plots.plot_trajectories(tmp / "trajectory.png", gt_all, {n: np.stack(r.poses) for n, r in runs.items()})
        plots.plot_error_distributions(tmp / "error_distribution.png", errors)
        plots.plot_errors_over_time(tmp / "errors_over_time.png", frames, errors)

    _atomic_dir(out, fill)
