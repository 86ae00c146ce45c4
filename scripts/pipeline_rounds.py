"""The default pipeline's time per scan beside KISS-ICP's, over several rounds of the same scans.

Each round runs a fresh pipeline (model process, map) over the KITTI .bin scans of SCANS at 10 Hz stamps,
KISS-ICP's step on each scan right after the pipeline's, so both see the machine in the same state; the
first two scans of a round are not timed. Prints the medians (pipeline, KISS-ICP, ratio) and the
pipeline's stage medians; --out F.json keeps every scan's times. It imports whichever pointdifformer_ros
Python finds, so ``PYTHONPATH=CHECKOUT`` times another checkout with the same command (the A/B rounds of
the README's Speed section):

    .venv/bin/python scripts/pipeline_rounds.py ../shared/data/kitti_odometry/sequences/00/velodyne --rounds 3
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def run_rounds(scans: list[np.ndarray], model: str | None, rounds: int, register_threads: int | None,
               model_threads: int, initial_guess: str = "auto", refinement_threads: int = 1,
               model_schedule: str = "on_demand") -> dict:
    """Per-scan wall times (ms) of the default pipeline and of KISS-ICP (on ``refinement_threads`` too:
    KISS-ICP's thread limit is per process), and the pipeline's stages."""
    from pointdifformer_ros.evaluation.baselines import KissConfig, ScanToMapOdometry
    from pointdifformer_ros.model.runtime import load_registrar
    from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig
    from pointdifformer_ros.odometry.refinement import RefinementConfig

    registrar = load_registrar(model, load=False)
    options = {"model_threads": model_threads, "initial_guess": initial_guess, "model_schedule": model_schedule,
               "refine": RefinementConfig(num_threads=refinement_threads)}
    if register_threads is not None:  # left out: the checkout's default
        options["model_register_threads"] = register_threads
    pipeline_ms, kiss_ms, stages = [], [], []
    for _ in range(rounds):
        pipeline = OdometryPipeline(registrar, PipelineConfig(preprocess=registrar.preprocess, **options))
        kiss = ScanToMapOdometry("kiss-icp", KissConfig(num_threads=refinement_threads))
        try:
            for i, scan in enumerate(scans):
                t0 = time.perf_counter()
                step = pipeline.process(0.1 * i, scan)
                t1 = time.perf_counter()
                kiss.step(scan)
                if i > 1:
                    pipeline_ms.append((t1 - t0) * 1e3)
                    kiss_ms.append((time.perf_counter() - t1) * 1e3)
                    stages.append(step.timings_ms)
        finally:
            pipeline.close()
    keys = sorted({k for row in stages for k in row})
    return {"pipeline_ms": pipeline_ms, "kiss_icp_ms": kiss_ms,
            "pipeline_median_ms": statistics.median(pipeline_ms), "kiss_icp_median_ms": statistics.median(kiss_ms),
            "stages_median_ms": {k: statistics.median(row.get(k, 0.0) for row in stages) for k in keys}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scans", type=Path, help="directory of KITTI .bin scans (full scans: x, y, z, intensity)")
    parser.add_argument("--model", default=None, help="model artifact (default: the shipped one)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--register-threads", type=int, default=None,
                        help="model_register_threads (default: the checkout's default)")
    parser.add_argument("--model-threads", type=int, default=1)
    parser.add_argument("--initial-guess", choices=("auto", "model", "velocity"), default="auto",
                        help="velocity: the refinement alone (no model pass)")
    parser.add_argument("--model-schedule", choices=("on_demand", "every_scan"), default="on_demand",
                        help="when the model registers a pair (default on_demand)")
    parser.add_argument("--refinement-threads", type=int, default=1,
                        help="threads of the refinement, and of KISS-ICP beside it (default 1)")
    parser.add_argument("--out", type=Path, default=None, help="write every scan's times here (JSON)")
    args = parser.parse_args(argv)
    files = sorted(args.scans.glob("*.bin"))
    if len(files) < 3 or args.rounds < 1:
        parser.error(f"need >= 3 .bin scans in {args.scans} (found {len(files)}) and --rounds >= 1")
    from pointdifformer_ros.datasets.kitti import read_bin
    from pointdifformer_ros.errors import UserError

    try:
        scans = [read_bin(f, 4)[:, :3].copy() for f in files]
        result = run_rounds(scans, args.model, args.rounds, args.register_threads, args.model_threads,
                            args.initial_guess, args.refinement_threads, args.model_schedule)
    except UserError as exc:  # a bad model file or setting: one line, not a traceback
        print(f"error: {exc}", file=sys.stderr)
        return 1
    p, k = result["pipeline_median_ms"], result["kiss_icp_median_ms"]
    stages = "  ".join(f"{name} {ms:.1f}" for name, ms in result["stages_median_ms"].items())
    print(f"pipeline {p:.1f} ms, KISS-ICP {k:.1f} ms per scan (medians of {len(result['pipeline_ms'])}): "
          f"{p / k:.2f}x; stages (ms): {stages}")
    if args.out is not None:
        from pointdifformer_ros.atomic import atomic_write_json

        atomic_write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
