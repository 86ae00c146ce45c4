"""``pointdifformer replay``: run odometry on a recorded or simulated sequence and evaluate it.

Every method sees the same scans (and the same perturbed scans, seeded per frame). The model and
the ``icp`` baseline run through :class:`~pointdifformer_ros.odometry.pipeline.OdometryPipeline`, the
exact code the ROS node runs; ``kiss-icp`` runs its own scan-to-map loop on the raw scans.
Accuracy numbers are deterministic for a given input, model and seed; only the runtime keys
(:data:`~pointdifformer_ros.evaluation.metrics.TIMING_KEYS`) vary between runs.

With no input the embedded demo runs: a fixed-seed simulated urban HDL-64E sequence (cached
under the user cache directory), the shipped model and KISS-ICP beside it.

This module is the command (its options and :func:`run`); the methods run in
:mod:`~pointdifformer_ros.evaluation.runner`, the tables come from
:mod:`~pointdifformer_ros.evaluation.report` and ``--out`` is written by
:mod:`~pointdifformer_ros.evaluation.outputs`.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from pointdifformer_ros.atomic import check_output_dir
from pointdifformer_ros.datasets import add_source_arguments, source_options
from pointdifformer_ros.datasets.base import SequenceReader
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.evaluation.outputs import trajectory_filenames, write_outputs, write_robustness
from pointdifformer_ros.evaluation.report import (format_pipeline_stats, format_robustness_table, format_skips,
                                                  format_table, title_of)
from pointdifformer_ros.evaluation.robustness import PAPER_CROP_BOX, PAPER_NOISE_SIGMAS, Knocks, Perturbation
from pointdifformer_ros.evaluation.runner import (MODEL_METHOD, MODEL_ONLY_METHOD, MethodRun, OdometryMethod,
                                                  PipelineMethod, ScanToMapMethod, add_pipeline_stats,
                                                  evaluate_run, replay_pipeline_config, run_all, run_method)
from pointdifformer_ros.odometry.config import (INITIAL_GUESSES, LIVE_RECOVERY_TIME_LIMIT, MAX_GAP, MAX_PASSES,
                                                MAX_RECOVERY_SHIFT_M, MAX_SAMPLINGS, MODEL_SCHEDULES, REFINEMENTS,
                                                PipelineConfig)
from pointdifformer_ros.odometry.refinement import MAX_THREADS, RefinementConfig
from pointdifformer_ros.optional import require
from pointdifformer_ros.preprocess import PreprocessConfig
from pointdifformer_ros.simulator import demo

if TYPE_CHECKING:  # torch is imported only when a model runs
    from pointdifformer_ros.model.runtime import ModelRegistrar

__all__ = ["MODEL_METHOD", "MODEL_ONLY_METHOD", "MethodRun", "PipelineMethod", "ScanToMapMethod", "add_arguments",
           "evaluate_run", "format_table", "format_robustness_table", "run", "run_method", "trajectory_filenames"]

BASELINE_CHOICES = ("icp", "kiss-icp", "genz-icp")
ROBUSTNESS_DROP_FRAMES = 10
ROBUSTNESS_KNOCKS = "22.5,2.5,0.5"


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


def _bounded(kind: Callable[[str], float], low: float, high: float, what: str) -> Callable[[str], float]:
    """An argparse type: ``kind(text)`` within [low, high] (NaN is outside)."""
    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be in [{low}, {high}], got {value}")
        return value
    return parse


_max_gap = _bounded(int, 0, 1000, "an integer number of frames")
_fraction = _bounded(float, 0, 1, "a number in [0, 1]")
_shift = _bounded(float, 0, MAX_RECOVERY_SHIFT_M, "a distance in metres")
_gap = _bounded(float, 0, MAX_GAP, "a time in seconds")
_threads = _bounded(int, 1, MAX_THREADS, "an integer number of threads")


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


def _yaws(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",")) if text.strip() else ()
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated degrees, e.g. 30,-30,180, got {text!r}") from None
    if not all(math.isfinite(v) and -180 <= v <= 180 for v in values):
        raise argparse.ArgumentTypeError(f"each yaw must be in [-180, 180] degrees, got {text!r}")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Run PointDifformer odometry (and baselines) on a bag, a KITTI or Boreas folder or a simulated "
        "sequence and evaluate it against ground truth. With no INPUT, runs the embedded demo.")
    parser.add_argument("input", nargs="?", help="bag (.bag/.mcap/.db3/rosbag2 folder), KITTI root or "
                        "sequence folder, Boreas sequence folder; omit for the embedded demo")
    src = parser.add_argument_group("input")
    add_source_arguments(src)
    src.add_argument("--start", type=int, default=0, help="first scan to use (default 0)")
    src.add_argument("--limit", type=int, help="number of scans to use (default: all)")
    met = parser.add_argument_group("methods")
    met.add_argument("--model", help="model artifact (.pt2); default: the shipped model")
    met.add_argument("--no-model", action="store_true", help="run only the --baseline methods")
    met.add_argument("--device", default="cpu", help="torch device for the model: cpu (default), cuda or auto")
    met.add_argument("--baseline", action="append", choices=BASELINE_CHOICES, default=None,
                     help="also run this baseline on the same scans (repeatable)")
    met.add_argument("--refinement", choices=REFINEMENTS, default=PipelineConfig.refinement,
                     help="map: the model's estimate refined against a local map (default; with --model-schedule "
                          f"every_scan adds the {MODEL_ONLY_METHOD} row, the model's own estimate); none: the model alone")
    met.add_argument("--initial-guess", choices=INITIAL_GUESSES, default=PipelineConfig.initial_guess,
                     help="initial guesses of the refinement: auto (model and constant velocity, best fit "
                          "wins; default), model or velocity (no model pass)")
    met.add_argument("--model-schedule", choices=MODEL_SCHEDULES, default=PipelineConfig.model_schedule,
                     help="on_demand (default): the model registers a pair only where KISS-ICP's velocity step "
                          f"fails its checks; every_scan: every pair (adds the {MODEL_ONLY_METHOD} row)")
    met.add_argument("--model-encode-ahead", action="store_true",
                     help="the model process encodes each new scan while idle (model_encode_ahead: true)")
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
    out.add_argument("--out", help="output directory (trajectories, pose graph, metrics.json, plots)")
    out.add_argument("--overwrite", action="store_true", help="replace an existing --out directory")
    out.add_argument("--seed", type=int, default=0, help="seed for point sampling and perturbations")
    out.add_argument("--samplings", type=int, default=PipelineConfig.samplings,
                     help="model: K samplings per scan, registrations averaged (default %(default)s; cost x K)")
    out.add_argument("--model-passes", type=int, default=PipelineConfig.model_passes,
                     help="model: passes per pair, each on the scan moved by the estimate so far "
                          "(default %(default)s; cost x passes)")
    out.add_argument("--velocity-step-gap", type=_gap, default=PipelineConfig.velocity_step_gap, metavar="S",
                     help="refinement: over a longer gap the velocity guess goes coarse to fine like the others, "
                          "not straight into KISS-ICP's step (default %(default)s s; 0: never)")
    out.add_argument("--velocity-step-fit", type=_fraction, default=PipelineConfig.velocity_step_fit,
                     help="refinement: a prediction that fits the last scan below this goes coarse to fine like the "
                          "others, not into KISS-ICP's step (default %(default)s; 0: never)")
    out.add_argument("--recovery-fit", type=_fraction, default=PipelineConfig.recovery_fit,
                     help="refinement: the yaw-hypothesis recovery runs when the best initial guess fits below "
                          "this and the velocity and model guesses, refined, disagree (default %(default)s; 0: never)")
    out.add_argument("--recovery-max-gap", type=_gap, default=PipelineConfig.recovery_max_gap, metavar="S",
                     help="refinement: the recovery runs only over a gap between scans up to this (default "
                          "%(default)s s; 0: any gap)")
    out.add_argument("--recovery-time-limit", type=_gap, default=PipelineConfig.recovery_time_limit,
                     metavar="S", help="refinement: no further recovery hypothesis once a scan has taken this long "
                                       "(wall time; the node's default is "
                                       f"{LIVE_RECOVERY_TIME_LIMIT:g} s; default %(default)s: no limit, the same poses on any host)")
    out.add_argument("--recovery-yaws", type=_yaws, default=PipelineConfig.recovery_yaws_deg, metavar="DEG,DEG,...",
                     help="refinement: the recovery's yaw hypotheses, one model pass each (default "
                          f"{','.join(f'{y:g}' for y in PipelineConfig.recovery_yaws_deg)}; '' for none)")
    out.add_argument("--recovery-shift", type=_shift, default=PipelineConfig.recovery_shift_m, metavar="M",
                     help="refinement: then, still below --recovery-fit, coarse again from the best moved this far "
                          "along +-x and +-y (default %(default)s m; 0: not)")
    out.add_argument("--refinement-threads", type=_threads, default=RefinementConfig.num_threads, metavar="N",
                     help="refinement: threads of KISS-ICP's registration and small_gicp (default %(default)s: "
                          "the same poses on every run); KISS-ICP's limit is per process, so the KISS-ICP baseline "
                          "runs on N too (GenZ-ICP on its own default, every core)")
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
        options = source_options(args)
    if args.start < 0:
        raise UserError(f"--start must be >= 0, got {args.start}")
    if args.limit is not None and args.limit < 2:
        raise UserError(f"--limit must be >= 2 (odometry needs pairs), got {args.limit}")

    def factory() -> SequenceReader:
        return open_sequence(path, start=args.start, limit=args.limit, **options)  # type: ignore[arg-type]

    reader = factory()
    if not reader.has_ground_truth:
        hint = " (pass --gt-topic or --gt-file)" if kind == "bag" else ""
        raise UserError(f"{path} has no ground truth{hint}; replay evaluates against it")
    if len(reader) < 2:
        raise UserError(f"{path} has {len(reader)} scan(s) in the chosen range; replay needs at least 2")
    name = (f"demo {demo.DEMO_SIM['preset']} {demo.DEMO_SIM['sensor']} seed {demo.DEMO_SIM['seed']}" if kind == "demo"
            else reader.name)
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


def _load_model(args: argparse.Namespace
                ) -> tuple[ModelRegistrar, PreprocessConfig, dict[str, object]]:
    """The model and the preprocessing it owns (its artifact's metadata), and metrics.json's ``model``."""
    from pointdifformer_ros.model.runtime import load_registrar

    registrar = load_registrar(args.model, args.device, load=False)  # the pipeline loads it where it runs
    info: dict[str, object] = {"path": str(registrar.path), "device": registrar.device,
                               "precision": registrar.precision,
                               "preprocess": dataclasses.asdict(registrar.preprocess),
                               "metadata": registrar.metadata}
    return registrar, registrar.preprocess, info


def _check_out(args: argparse.Namespace) -> Path | None:
    """The --out folder, checked before any work: writable, replaceable when it exists, apart from the inputs."""
    return None if args.out is None else check_output_dir(args.out, args.overwrite, (args.input, args.gt_file))


def run(args: argparse.Namespace) -> int:
    if args.robustness and (args.noise_sigma > 0 or args.drop_frames > 1 or args.knocks):
        raise UserError("--robustness sweeps noise, dropped frames and knocks itself; drop --noise-sigma, "
                        "--drop-frames and --knocks")
    out = _check_out(args)
    names = _method_names(args)
    if not 1 <= args.samplings <= MAX_SAMPLINGS:
        raise UserError(f"--samplings must be in [1, {MAX_SAMPLINGS}], got {args.samplings}")
    if not 1 <= args.model_passes <= MAX_PASSES:
        raise UserError(f"--model-passes must be in [1, {MAX_PASSES}], got {args.model_passes}")
    settings = dict(samplings=args.samplings, refinement=args.refinement, initial_guess=args.initial_guess,
                    model_schedule=args.model_schedule, model_encode_ahead=args.model_encode_ahead,
                    model_passes=args.model_passes, recovery_fit=args.recovery_fit,
                    recovery_yaws_deg=tuple(args.recovery_yaws), recovery_shift_m=args.recovery_shift,
                    recovery_max_gap=args.recovery_max_gap, recovery_time_limit=args.recovery_time_limit,
                    velocity_step_gap=args.velocity_step_gap, velocity_step_fit=args.velocity_step_fit)
    config = replay_pipeline_config(None, args.seed, refine=RefinementConfig(num_threads=args.refinement_threads),
                                    **settings)
    recorded = {**settings, "recovery_yaws_deg": list(args.recovery_yaws)}  # JSON: the settings as metrics.json keeps them
    registrar, model_pre, model_info = (None, None, None)
    if MODEL_METHOD in names and config.uses_model:  # before the input: a missing model fails before a demo simulation
        registrar, model_pre, model_info = _load_model(args)
        model_info.update(recorded)
    factory, input_info = _open_input(args)
    reader = factory()
    cuda = (args.device if registrar is None else registrar.device).startswith("cuda")

    def make(name: str) -> OdometryMethod:
        if name == MODEL_METHOD:
            return PipelineMethod(name, registrar, dataclasses.replace(config, preprocess=model_pre or config.preprocess),
                                  cuda=cuda)
        if name == "icp":
            from pointdifformer_ros.evaluation.baselines import SmallGicpRegistrar, icp_pipeline_config

            return PipelineMethod(name, SmallGicpRegistrar(), icp_pipeline_config(base=model_pre, seed=args.seed))
        return ScanToMapMethod(name, args.refinement_threads)

    crop = args.crop_box or (PAPER_CROP_BOX if args.crop_region else None)
    base = Perturbation(noise_sigma=args.noise_sigma, crop_box=crop, drop_rate=args.drop_rate, knocks=args.knocks,
                        drop_frames=args.drop_frames)
    pipeline = {**recorded, "refinement_threads": args.refinement_threads} if MODEL_METHOD in names else None
    header = {"input": {**input_info, "perturbation": base.describe(), "seed": args.seed}, "model": model_info,
              "pipeline": pipeline}

    if args.robustness:
        return _run_robustness(names, make, reader, base, header, out, args)

    runs, gt, stats = run_all(names, make, reader, base, args.seed, args.start, not args.no_progress)
    for line in format_skips(runs, len(gt)):
        print(line, file=sys.stderr)
    results = {name: evaluate_run(r, gt) for name, r in runs.items()}
    if stats:
        add_pipeline_stats(results[MODEL_METHOD], stats)
    doc = {"methods": results, **header}
    print(format_table(results, title=title_of(input_info, base)))
    if stats:
        print(format_pipeline_stats(stats))
    if out is not None:
        write_outputs(out, doc, runs, gt, input_info)
        print(f"wrote {out}/ (metrics.json, trajectories, pose graph, plots)")
    return 0


def _run_robustness(names: list[str], make: Callable[[str], OdometryMethod], reader: SequenceReader,
                    base: Perturbation, header: dict[str, object], out: Path | None,
                    args: argparse.Namespace) -> int:
    levels = []
    sweeps = [({"noise_sigma": sigma}, dataclasses.replace(base, noise_sigma=sigma)) for sigma in PAPER_NOISE_SIGMAS]
    sweeps.append(({"drop_frames": ROBUSTNESS_DROP_FRAMES}, dataclasses.replace(base, drop_frames=ROBUSTNESS_DROP_FRAMES)))
    sweeps.append(({"knocks": ROBUSTNESS_KNOCKS}, dataclasses.replace(base, knocks=_knocks(ROBUSTNESS_KNOCKS))))
    for label, perturbation in sweeps:
        runs, gt, _ = run_all(names, make, reader, perturbation, args.seed, args.start, not args.no_progress)
        for line in format_skips(runs, len(gt)):
            print(f"{line} ({', '.join(f'{k} {v}' for k, v in label.items())})", file=sys.stderr)
        levels.append({**label, "methods": {n: evaluate_run(r, gt) for n, r in runs.items()}})
    print(format_robustness_table(levels))
    if out is not None:
        doc = {"levels": levels, **header}
        write_robustness(out, doc)
        print(f"wrote {out}/robustness.json")
    return 0
