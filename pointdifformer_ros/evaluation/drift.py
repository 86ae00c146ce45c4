"""Do simulated scans register like real ones? KISS-ICP over a sequence, KITTI-devkit drift vs ground truth.

``python -m pointdifformer_ros.evaluation.drift DIR`` reads a written sequence (KITTI layout or
bag) through the dataset readers; ``--simulate`` runs the simulator in memory instead. The
devkit segment lengths are 100..800 m; lengths longer than the sequence's path are dropped,
and when the path is shorter than 100 m the lengths become 25 / 50 / 75 m (printed).

KISS-ICP deskews each scan to the time of its *last* point, so with per-point times (bags) its
pose k is the sensor pose half a sweep after stamp k; it is then compared with the ground truth
interpolated half-way to the next frame (the frames are one sweep apart), not with the
mid-sweep pose. Without times (KITTI layout) nothing is deskewed and the stamps compare as is.
"""
from __future__ import annotations

import argparse
import sys
from typing import Iterable

import numpy as np
from scipy.spatial.transform import Rotation

from pointdifformer_ros.datasets.base import Frame
from pointdifformer_ros.errors import UserError


def halfway(poses: np.ndarray) -> np.ndarray:
    """(N-1, 4, 4) poses half-way between consecutive poses (SLERP + linear)."""
    rot = Rotation.from_matrix(poses[:, :3, :3])
    mid = rot[:-1] * Rotation.from_rotvec(0.5 * (rot[:-1].inv() * rot[1:]).as_rotvec())
    out = np.tile(np.eye(4), (len(poses) - 1, 1, 1))
    out[:, :3, :3] = mid.as_matrix()
    out[:, :3, 3] = 0.5 * (poses[:-1, :3, 3] + poses[1:, :3, 3])
    return out


def kiss_icp_poses(frames: Iterable[Frame], deskew: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run KISS-ICP on frames -> (estimated poses, ground-truth poses at the same instants), (M, 4, 4) each.

    ``deskew`` None: deskew exactly when the frames carry per-point times; when deskewing, the
    ground truth is moved half a sweep on (see the module docstring) and the last frame dropped.
    The estimate is anchored at the first frame's ground truth, so both share the world frame.
    """
    from pointdifformer_ros.evaluation.baselines import KissConfig, ScanToMapOdometry

    odo = ScanToMapOdometry("kiss-icp", KissConfig(deskew=deskew))
    est, gt, timed = [], [], []
    for frame in frames:
        if frame.pose is None:
            raise UserError(f"frame at stamp {frame.stamp} has no ground-truth pose")
        step = odo.step(frame.points, frame.time)  # identity for the first scan
        est.append(step if not est else est[-1] @ step)
        gt.append(np.asarray(frame.pose, dtype=np.float64))
        timed.append(frame.time is not None)
    if len(est) < 3:
        raise UserError("need at least 3 frames")
    est_arr, gt_arr = np.stack(est), np.stack(gt)
    if (all(timed) if deskew is None else deskew):
        gt_arr, est_arr = halfway(gt_arr), est_arr[:-1]
    return gt_arr[0] @ est_arr, gt_arr


def segment_lengths(gt: np.ndarray) -> tuple[float, ...]:
    """Devkit lengths that fit the path; 25/50/75 m when the path is shorter than 100 m."""
    from pointdifformer_ros.evaluation.metrics import KITTI_LENGTHS, trajectory_distances

    path = float(trajectory_distances(gt)[-1])
    fitting = tuple(length for length in KITTI_LENGTHS if length < path)
    return fitting or tuple(length for length in (25.0, 50.0, 75.0) if length < path)


def drift(est: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """t_rel [%] and r_rel [deg/100 m] over devkit segments (see :func:`segment_lengths`)."""
    from pointdifformer_ros.evaluation.metrics import kitti_devkit_errors, trajectory_distances

    lengths = segment_lengths(gt)
    if not lengths:
        raise UserError("the ground-truth path is shorter than 25 m; simulate more frames")
    rows = kitti_devkit_errors(gt, est, lengths=lengths, step=1 if len(gt) < 100 else 10)
    return {"path_m": float(trajectory_distances(gt)[-1]), "segments": len(rows),
            "lengths_m": ",".join(f"{x:g}" for x in lengths),
            "t_rel_pct": float(rows[:, 3].mean() * 100), "r_rel_deg_per_100m": float(np.degrees(rows[:, 2].mean()) * 100)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pointdifformer_ros.evaluation.drift", description=__doc__.split("\n")[0])
    parser.add_argument("input", nargs="?", help="written sequence (KITTI root or bag); omit with --simulate")
    parser.add_argument("--simulate", action="store_true", help="simulate in memory instead of reading INPUT")
    parser.add_argument("--preset", default="urban")
    parser.add_argument("--sensor", default="hdl64")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--trajectory", default="random")
    parser.add_argument("--no-deskew", action="store_true", help="do not let KISS-ICP deskew with per-point times")
    args = parser.parse_args(argv)
    try:
        if args.simulate == (args.input is not None):
            raise UserError("give either INPUT or --simulate")
        if args.simulate:
            from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

            frames = simulate_sequence(SimConfig(preset=args.preset, sensor=args.sensor, frames=args.frames,
                                                 seed=args.seed, trajectory=args.trajectory))
        else:
            from pointdifformer_ros.datasets import open_sequence

            frames = iter(open_sequence(args.input))
        est, gt = kiss_icp_poses(frames, deskew=False if args.no_deskew else None)
        result = drift(est, gt)
    except UserError as exc:
        print(f"drift: error: {exc}", file=sys.stderr)
        return 2
    print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in result.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
