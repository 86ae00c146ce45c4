"""Which held-out pairs a model misses: ``pointdifformer train ... --validate-only``, then, per validation
source, every pair outside the refinement's basin (>= 1 m or >= 5 deg) with its true motion and the error.

    .venv/bin/python scripts/validation_misses.py train --config config/train_global.yaml --out val_misses \
        --init pointdifformer_ros/models/pointdifformer.pt2 --validate-only --val-passes 5
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from pointdifformer_ros.cli import main
from pointdifformer_ros.evaluation.metrics import pair_errors
from pointdifformer_ros.training import validation

_calls: list[tuple[np.ndarray, np.ndarray]] = []
_global_metrics = validation.global_metrics


def _recording_global_metrics(est: np.ndarray, gt: np.ndarray) -> dict:
    _calls.append((est, gt))
    return _global_metrics(est, gt)


def print_misses(est: np.ndarray, gt: np.ndarray, name: str) -> None:
    errors = pair_errors(est, gt)
    miss = np.flatnonzero((errors.rte_m >= 1.0) | (errors.rre_deg >= 5.0))
    print(f"{name}: {len(miss)} of {len(est)} pairs outside 1 m / 5 deg")
    for i in miss:
        yaw = np.degrees(np.arctan2(gt[i, 1, 0], gt[i, 0, 0]))
        print(f"  true motion {np.linalg.norm(gt[i, :2, 3]):5.2f} m, yaw {yaw:+6.1f} deg; error {errors.rte_m[i]:5.2f} m, "
              f"{errors.rre_deg[i]:5.2f} deg; estimate x, y {est[i, 0, 3]:+6.2f}, {est[i, 1, 3]:+6.2f} m, "
              f"true {gt[i, 0, 3]:+6.2f}, {gt[i, 1, 3]:+6.2f} m")


if __name__ == "__main__":
    if "--validate-only" not in sys.argv or "--out" not in sys.argv[:-1]:
        sys.exit("validation_misses.py: needs `train ... --out DIR --validate-only` (one validation, its results in DIR)")
    validation.global_metrics = _recording_global_metrics
    code = main(sys.argv[1:])
    if code:
        sys.exit(code)
    # validate() calls global_metrics once over all pairs, then once per source, in the order of the
    # per-source results it writes to OUT/val/step_*.json
    out = Path(sys.argv[sys.argv.index("--out") + 1])
    names = list(json.loads(sorted((out / "val").glob("step_*.json"))[-1].read_text())["per_source"])
    for (est, gt), name in zip(_calls[1:], names):
        print_misses(est, gt, name)
    sys.exit(code)
