"""How well right and wrong initial guesses fit: the data behind ``recovery_fit`` (docs/design.md, Recovery).

Replays one sequence through the default pipeline with replay's perturbations and records every
guess the refinement refined coarse (the velocity prediction, the model's guess, the recovery's
hypotheses) with its fit score and its error against ground truth. Prints each refined pair, then
the fits of right (< 0.3 m and < 1 deg) and wrong primary guesses, and writes them all as JSON.

    .venv/bin/python scripts/guess_fits.py tune_a --knocks 22.5,2.5,0.5 --drop-frames 5 --out fits_a.json
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from pointdifformer_ros.atomic import atomic_write_json
from pointdifformer_ros.datasets import open_sequence
from pointdifformer_ros.evaluation import runner
from pointdifformer_ros.evaluation.metrics import RECALL_THRESHOLDS, pair_errors
from pointdifformer_ros.evaluation.replay import _knocks
from pointdifformer_ros.evaluation.robustness import Perturbation
from pointdifformer_ros.geometry import invert
from pointdifformer_ros.model.runtime import load_registrar
from pointdifformer_ros.odometry import pipeline as odometry

RIGHT_DEG, RIGHT_M = RECALL_THRESHOLDS["rr_1deg_0p3m"]  # replay's strict failures: off at >= 0.3 m or 1 deg


def errors(relative: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) error, as replay counts its failures."""
    e = pair_errors(relative, truth)
    return float(e.rte_m[0]), float(e.rre_deg[0])


def record(sequence: Path, model: str | None, perturbation: Perturbation, seed: int) -> tuple[list[dict], dict]:
    """Per refined pair: frames, true motion, the pipeline's error, every coarse guess (name, fit,
    error); and the pipeline's statistics."""
    calls: dict[float, list] = {}
    stamp = {"now": 0.0}
    process, best = odometry.OdometryPipeline.process, odometry.best_alignment

    def recording_process(self, now, points, times=None):
        stamp["now"] = float(now)
        return process(self, now, points, times)

    def recording_best(alignments, *args):  # called once on the primary guesses, once more after recovery
        calls.setdefault(stamp["now"], []).append([(a.candidate, a.fit, a.relative) for a in alignments])
        return best(alignments, *args)

    odometry.OdometryPipeline.process, odometry.best_alignment = recording_process, recording_best
    registrar = load_registrar(model, "cpu", load=False)
    config = runner.replay_pipeline_config(registrar.preprocess, seed)
    method = runner.PipelineMethod("pointdifformer", registrar, config)
    reader = open_sequence(sequence)
    try:
        run, gt = runner.run_method(method, reader, len(reader), perturbation, seed, 0, False)
    finally:
        method.pipeline.close()
        odometry.OdometryPipeline.process, odometry.best_alignment = process, best
    pairs = []
    for k in range(1, len(run.indices)):
        i, j = run.indices[k - 1], run.indices[k]
        truth = invert(gt[i]) @ gt[j]
        guesses = calls.get(run.stamps[k], [])
        pairs.append({
            "frames": [i, j], "motion_m": float(np.linalg.norm(truth[:3, 3])),
            "yaw_deg": float(np.degrees(np.arctan2(truth[1, 0], truth[0, 0]))),
            "error": errors(invert(run.poses[k - 1]) @ run.poses[k], truth),
            "primary": [(c, f, *errors(r, truth)) for c, f, r in guesses[0]] if guesses else [],
            "recovery": ([(c, f, *errors(r, truth)) for c, f, r in guesses[-1][len(guesses[0]):]]
                         if len(guesses) > 1 else []),
        })
    return pairs, dataclasses.asdict(method.pipeline.stats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sequence", type=Path, help="KITTI-layout sequence with ground truth (pointdifformer simulate)")
    parser.add_argument("--model", help="model artifact (default: the shipped model)")
    parser.add_argument("--knocks", type=_knocks, help="as replay's --knocks YAW_DEG,SHIFT_M[,PROB]")
    parser.add_argument("--drop-frames", type=int, default=0, help="as replay's --drop-frames MAXGAP")
    parser.add_argument("--seed", type=int, default=0, help="as replay's --seed")
    parser.add_argument("--out", type=Path, required=True, help="JSON with every pair and guess")
    args = parser.parse_args()
    pairs, stats = record(args.sequence, args.model, Perturbation(knocks=args.knocks, drop_frames=args.drop_frames),
                          args.seed)
    show = lambda guesses: " ".join(f"{c}:{f:.3f}({e:.2f} m, {a:.1f} deg)" for c, f, e, a in guesses)  # noqa: E731
    for pair in pairs:
        if pair["primary"]:
            print(f"frames {pair['frames']}: true {pair['motion_m']:.2f} m, {pair['yaw_deg']:.1f} deg; "
                  f"error {pair['error'][0]:.2f} m, {pair['error'][1]:.2f} deg | {show(pair['primary'])}"
                  + (f" | recovery {show(pair['recovery'])}" if pair["recovery"] else ""))
    right = [f for p in pairs for _, f, e, a in p["primary"] if e < RIGHT_M and a < RIGHT_DEG]
    wrong = [f for p in pairs for _, f, e, a in p["primary"] if not (e < RIGHT_M and a < RIGHT_DEG)]
    off = sum(p["error"][0] >= RIGHT_M or p["error"][1] >= RIGHT_DEG for p in pairs)
    print(f"{len(pairs)} pairs, {off} off >= {RIGHT_M} m or {RIGHT_DEG} deg; recoveries {stats['recoveries']}")
    if right and wrong:
        print(f"primary guesses refined coarse: {len(right)} right, fit {min(right):.3f}-{max(right):.3f}; "
              f"{len(wrong)} wrong, fit {min(wrong):.3f}-{max(wrong):.3f}")
    atomic_write_json(args.out, {"sequence": str(args.sequence), "model": args.model, "pairs": pairs, "stats": stats,
                                 "right_fits": right, "wrong_fits": wrong})


if __name__ == "__main__":
    main()
