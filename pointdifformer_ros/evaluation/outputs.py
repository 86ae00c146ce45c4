"""Replay's --out folder: trajectory files (TUM and KITTI), the pipeline's pose graph (g2o), metrics.json or
robustness.json, plots; written into a staging folder and moved into place whole."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from pointdifformer_ros.atomic import atomic_write_json, staged_directory
from pointdifformer_ros.evaluation.posegraph import write_g2o
from pointdifformer_ros.evaluation.runner import MODEL_METHOD, MethodRun, pair_errors_of


def _atomic_dir(out: Path, fill: Callable[[Path], None]) -> None:
    """Fill a staging folder, then move it to ``out``; _check_out already refused an existing
    ``out`` without --overwrite, and the staging helper refuses to replace anything unmarked."""
    with staged_directory(out, overwrite=True) as tmp:
        fill(tmp)


def write_robustness(out: Path, doc: dict[str, object]) -> None:
    """``out``/robustness.json, the sweep of every level."""
    _atomic_dir(out, lambda tmp: atomic_write_json(tmp / "robustness.json", doc))


def trajectory_filenames(method: str) -> tuple[str, str]:
    """(TUM, KITTI) file names of a method's trajectory in --out."""
    prefix = "" if method == MODEL_METHOD else f"{method}_"
    return f"{prefix}trajectory_tum.txt", f"{prefix}trajectory_kitti.txt"


def pose_graph_filename(method: str) -> str:
    """g2o file name of a pipeline method's pose graph in --out."""
    prefix = "" if method == MODEL_METHOD else f"{method}_"
    return f"{prefix}pose_graph.g2o"


def write_outputs(out: Path, doc: dict[str, object], runs: dict[str, MethodRun], gt: list[np.ndarray],
                   input_info: dict[str, object]) -> None:
    from pointdifformer_ros.evaluation import plots
    from pointdifformer_ros.datasets.poses import write_kitti_poses, write_tum

    first = int(input_info["start"])  # type: ignore[arg-type]

    def fill(tmp: Path) -> None:
        for name, r in runs.items():
            tum, kitti = trajectory_filenames(name)
            write_tum(tmp / tum, np.asarray(r.stamps), np.stack(r.poses))
            write_kitti_poses(tmp / kitti, np.stack(r.poses))
            if r.covariances:  # vertex ids: the input's frame numbers
                write_g2o(tmp / pose_graph_filename(name), np.asarray(r.indices) + first, np.stack(r.poses),
                          r.covariances)
        # ground truth of every frame a method kept (all frames unless one was skipped everywhere)
        kept = sorted(set().union(*(r.indices for r in runs.values())))
        stamp_of = {i: s for r in runs.values() for i, s in zip(r.indices, r.stamps)}
        write_tum(tmp / "gt_trajectory_tum.txt", np.array([stamp_of[i] for i in kept]), np.stack([gt[i] for i in kept]))
        write_kitti_poses(tmp / "gt_trajectory_kitti.txt", np.stack([gt[i] for i in kept]))
        atomic_write_json(tmp / "metrics.json", doc)
        errors = {n: pair_errors_of(r, gt) for n, r in runs.items()}
        frames = {n: np.asarray(r.indices[1:]) + first for n, r in runs.items()}
        gt_all = np.stack(gt)
        plots.plot_trajectories(tmp / "trajectory.png", gt_all, {n: np.stack(r.poses) for n, r in runs.items()})
        plots.plot_error_distributions(tmp / "error_distribution.png", errors)
        plots.plot_errors_over_time(tmp / "errors_over_time.png", frames, errors)

    _atomic_dir(out, fill)
