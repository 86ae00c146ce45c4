"""PNG plots of a replay: trajectories, the paper's empirical error distributions, errors over time.

Uses matplotlib's object API with the Agg canvas (no pyplot, no global backend state), so it
works headless and inside other programs.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pointdifformer_ros.evaluation.metrics import PairErrors

_GT_STYLE = {"color": "black", "linewidth": 2.0, "label": "ground truth"}


def _figure(width: float, height: float, rows: int = 1, cols: int = 1) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(width, height), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    return fig, axes


def plot_trajectories(path: str | Path, gt_poses: np.ndarray, estimates: dict[str, np.ndarray]) -> None:
    """Top-down (x, y) view of the ground truth and each method's trajectory (world frame)."""
    fig, (ax,) = _figure(6.5, 6.0)
    ax.plot(gt_poses[:, 0, 3], gt_poses[:, 1, 3], **_GT_STYLE)
    ax.plot(gt_poses[0, 0, 3], gt_poses[0, 1, 3], "ko", markersize=5)
    for name, poses in estimates.items():
        ax.plot(poses[:, 0, 3], poses[:, 1, 3], linewidth=1.3, label=name)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("trajectory (top-down)")
    fig.savefig(path)


def plot_error_distributions(path: str | Path, errors: dict[str, PairErrors], bins: int = 40) -> None:
    """The paper's empirical probability (relative frequency per bin) of the absolute
    per-component relative translation (cm) and rotation (deg) errors, and empirical CDFs of the
    norms RTE (cm) and RRE (deg)."""
    fig, axes = _figure(11.0, 7.0, 2, 2)
    series = [
        ("|relative translation error| per axis [cm]", lambda e: np.abs(e.translation_m).ravel() * 100.0),
        ("|relative rotation error| per angle [deg]", lambda e: np.abs(e.euler_deg).ravel()),
        ("RTE [cm]", lambda e: e.rte_m * 100.0),
        ("RRE [deg]", lambda e: e.rre_deg),
    ]
    for k, (label, get) in enumerate(series):
        ax = axes[k]
        values = {name: get(e) for name, e in errors.items() if len(e)}
        if not values:
            continue
        top = max(float(np.percentile(v, 99)) for v in values.values()) or 1e-6
        for name, v in values.items():
            if k < 2:
                edges = np.linspace(0.0, top, bins + 1)
                counts, _ = np.histogram(np.clip(v, 0.0, top), bins=edges)
                ax.stairs(counts / len(v), edges, label=name, linewidth=1.4)
                ax.set_ylabel("empirical probability")
            else:
                x = np.concatenate([[0.0], np.sort(v)])
                ax.step(x, np.arange(len(x)) / len(v), where="post", label=name, linewidth=1.4)
                ax.set_ylabel("fraction of pairs <= error")
                ax.set_xlim(0.0, top)
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.savefig(path)


def plot_errors_over_time(path: str | Path, frames: dict[str, np.ndarray], errors: dict[str, PairErrors]) -> None:
    """RTE (cm) and RRE (deg) of each pair against the frame index of its later scan."""
    fig, (top, bottom) = _figure(10.0, 6.0, 2, 1)
    for name, e in errors.items():
        top.plot(frames[name], e.rte_m * 100.0, linewidth=1.1, label=name)
        bottom.plot(frames[name], e.rre_deg, linewidth=1.1, label=name)
    top.set_ylabel("RTE [cm]")
    bottom.set_ylabel("RRE [deg]")
    bottom.set_xlabel("frame")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.savefig(path)
