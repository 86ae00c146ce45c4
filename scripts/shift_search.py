"""How the recovery's shifted starts (``recovery_shift_m``, docs/design.md, Recovery) rescue coarse results that
landed in a wrong local minimum: the data behind the shift.

On a simulated drive with ground truth: pairs of frames 1..MAXGAP apart (seeded), each started from its
true motion moved by a random offset (OFFSET_MIN..OFFSET_MAX m in the ground plane, +-YAW deg), as a
model's guess a metre or two off. The coarse step runs from there, as in the pipeline; below
``recovery_fit`` it runs again from the shifted starts of every shift tried and the best fit is kept.
Prints, per shift, how many pairs end off (>= 0.3 m or 1 deg), how many of them fit at or above the
fit gate (accepted wrong: the dangerous case), and how many the shift mended or broke.

    .venv/bin/python scripts/shift_search.py DRIVE --pairs 300 --shifts 0.5,1,1.5 --out shifts.json
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pointdifformer_ros.atomic import atomic_write_json
from pointdifformer_ros.datasets import open_sequence
from pointdifformer_ros.evaluation.metrics import RECALL_THRESHOLDS, pair_errors
from pointdifformer_ros.geometry import invert
from pointdifformer_ros.odometry.choice import best_alignment
from pointdifformer_ros.odometry.config import DEFAULT_RECOVERY_FIT
from pointdifformer_ros.odometry.refinement import MapRefiner, RefinementConfig

RIGHT_DEG, RIGHT_M = RECALL_THRESHOLDS["rr_1deg_0p3m"]  # replay's strict failures: off at >= 0.3 m or 1 deg


def off(relative: np.ndarray, truth: np.ndarray) -> tuple[float, float, bool]:
    """Translation (m) and rotation (deg) error, and whether the pair counts as off."""
    e = pair_errors(relative, truth)
    t, r = float(e.rte_m[0]), float(e.rre_deg[0])
    return t, r, not (t < RIGHT_M and r < RIGHT_DEG)


def offset(rng: np.random.Generator, low: float, high: float, yaw_deg: float) -> np.ndarray:
    """A random ground-plane offset: |t| uniform in [low, high] m, yaw uniform in +-yaw_deg."""
    heading, length, yaw = rng.uniform(-np.pi, np.pi), rng.uniform(low, high), np.radians(rng.uniform(-yaw_deg, yaw_deg))
    t = np.eye(4)
    t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t[:2, 3] = length * np.cos(heading), length * np.sin(heading)
    return t


def run(sequence: Path, pairs: int, max_gap: int, shifts: list[float], low: float, high: float, yaw_deg: float,
        seed: int, recovery_fit: float) -> list[dict]:
    frames = list(open_sequence(sequence))
    refiner = MapRefiner(RefinementConfig())
    prepared: dict[int, object] = {}

    def scan(i: int):
        if i not in prepared:
            prepared[i] = refiner.prepare(frames[i].points, frames[i].time, np.zeros(6))
        return prepared[i]

    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(pairs):
        i = int(rng.integers(0, len(frames) - max_gap))
        j = i + int(rng.integers(1, max_gap + 1))
        truth = invert(frames[i].pose) @ frames[j].pose
        start = offset(rng, low, high, yaw_deg) @ truth
        refiner.previous = scan(i)
        coarse = refiner.coarse(scan(j), start, "model")
        row = {"frames": [i, j], "start": off(start, truth)[:2], "coarse": [coarse.fit, *off(coarse.relative, truth)],
               "shifted": {}}
        for shift in shifts:
            best = coarse
            if coarse.fit < recovery_fit:
                best = best_alignment([coarse, *refiner.shifted(scan(j), coarse, shift, "shift")], refiner.config)
            row["shifted"][f"{shift:g}"] = [best.fit, *off(best.relative, truth)]
        rows.append(row)
    return rows


def summary(rows: list[dict], min_fit: float) -> list[str]:
    lines = []
    wrong = [r for r in rows if r["coarse"][3]]
    lines.append(f"{len(rows)} pairs; coarse from the offset start: {len(wrong)} off, "
                 f"{sum(r['coarse'][0] >= min_fit for r in wrong)} of them fit >= {min_fit} (accepted wrong); "
                 f"right fits {_range([r['coarse'][0] for r in rows if not r['coarse'][3]])}, "
                 f"wrong {_range([r['coarse'][0] for r in wrong])}")
    for shift in rows[0]["shifted"] if rows else []:
        after = [r["shifted"][shift] for r in rows]
        mended = sum(r["coarse"][3] and not a[3] for r, a in zip(rows, after))
        broken = sum(not r["coarse"][3] and a[3] for r, a in zip(rows, after))
        lines.append(f"shift {shift} m: {sum(a[3] for a in after)} off, {sum(a[3] and a[0] >= min_fit for a in after)} "
                     f"accepted wrong; mended {mended}, broke {broken}")
    return lines


def _range(values: list[float]) -> str:
    return f"{min(values):.3f}-{max(values):.3f}" if values else "none"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sequence", type=Path, help="KITTI-layout sequence with ground truth (pointdifformer simulate)")
    parser.add_argument("--pairs", type=int, default=300)
    parser.add_argument("--max-gap", type=int, default=5, help="frames between the two scans of a pair: 1..MAX_GAP")
    parser.add_argument("--shifts", default="0.5,1,1.5", help="shifts to try (m), comma-separated")
    parser.add_argument("--offset", default="0.5,2.5", help="OFFSET_MIN,OFFSET_MAX (m) of the start from the truth")
    parser.add_argument("--yaw", type=float, default=3.0, help="start's yaw offset, uniform in +-YAW deg")
    parser.add_argument("--recovery-fit", type=float, default=DEFAULT_RECOVERY_FIT)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    low, high = (float(v) for v in args.offset.split(","))
    shifts = [float(v) for v in args.shifts.split(",")]
    rows = run(args.sequence, args.pairs, args.max_gap, shifts, low, high, args.yaw, args.seed, args.recovery_fit)
    lines = summary(rows, RefinementConfig().min_fit)
    print("\n".join(lines))
    atomic_write_json(args.out, {"sequence": str(args.sequence), "args": vars(args) | {"sequence": str(args.sequence),
                                 "out": str(args.out)}, "pairs": rows, "summary": lines})


if __name__ == "__main__":
    main()
