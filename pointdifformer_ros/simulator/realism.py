"""Realism check: statistics of simulated HDL-64E scans side by side with the real KITTI scans.

``pointdifformer simulate --realism-report`` (or ``python -m pointdifformer_ros.simulator.realism``)
prints the table and writes a bird's-eye PNG of a real and a simulated scan.

Rings of the real scans: a KITTI .bin stores the 64 lasers one after another, each sweeping
from the forward direction round to it again, so a scan line ends where the azimuth crosses
from negative to positive next to 0. That segmentation finds exactly 64 lines in every scan
of the sample, with monotone elevations. Elevation angles alone cannot separate the lasers
there: one laser's elevation drifts by ~0.8 deg between 10 m and 50 m (the beams do not start
at the frame origin), more than the 1/3-1/2 deg between neighbouring lasers.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pointdifformer_ros.atomic import atomic_write, check_output_file
from pointdifformer_ros.datasets.kitti import read_bin
from pointdifformer_ros.errors import UserError

RANGE_BINS = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, np.inf)
DEFAULT_IMAGE = Path(__file__).resolve().parents[2] / "docs" / "images" / "realism_bev.png"


def kitti_scan_lines(points: np.ndarray) -> np.ndarray:
    """Laser index (N,) of each point of a KITTI-ordered scan, 0 = lowest laser (file order is top first)."""
    az = np.arctan2(points[:, 1], points[:, 0])
    start = (az[:-1] < 0) & (az[1:] >= 0) & (az[:-1] > -0.5) & (az[1:] < 0.5)
    line = np.concatenate([[0], np.cumsum(start)])
    return line.max() - line


def ground_mask(points: np.ndarray, cell: float = 2.0, tolerance: float = 0.25, below: float = -1.0) -> np.ndarray:
    """Points within ``tolerance`` of the lowest point of their xy cell, where that lowest point lies
    below ``below`` metres (the sensor is ~1.7 m up): the ground, found the same way in both data sets."""
    ij = np.floor(points[:, :2] / cell).astype(np.int64)
    key = (ij[:, 0] << 32) + (ij[:, 1] & 0xFFFFFFFF)
    _, inv = np.unique(key, return_inverse=True)
    low = np.full(inv.max() + 1, np.inf)
    np.minimum.at(low, inv, points[:, 2])
    return (points[:, 2] - low[inv] < tolerance) & (low[inv] < below)


@dataclass
class ScanStats:
    points: int
    range_fraction: np.ndarray  # per RANGE_BINS interval
    ring_counts: np.ndarray     # (64,)
    ground_fraction: float
    nn_median: float            # median nearest-neighbour distance, all points
    nn_near: float              # 5-10 m
    nn_far: float               # 20-40 m
    above_sensor: float         # fraction of points with z > 0
    intensity_median: float


def scan_stats(points: np.ndarray, rings: np.ndarray, intensity: np.ndarray, n_rings: int = 64) -> ScanStats:
    """Statistics of one scan in the sensor frame."""
    pts = np.asarray(points, dtype=np.float64)
    r = np.linalg.norm(pts, axis=1)
    hist = np.histogram(r, bins=RANGE_BINS)[0] / max(len(r), 1)
    dist, _ = cKDTree(pts).query(pts, k=2)
    nn = dist[:, 1]

    def band(lo: float, hi: float) -> float:
        sel = (r >= lo) & (r < hi)
        return float(np.median(nn[sel])) if sel.any() else float("nan")

    return ScanStats(points=len(pts), range_fraction=hist,
                     ring_counts=np.bincount(np.asarray(rings, dtype=np.int64), minlength=n_rings)[:n_rings],
                     ground_fraction=float(ground_mask(pts).mean()), nn_median=float(np.median(nn)),
                     nn_near=band(5, 10), nn_far=band(20, 40), above_sensor=float((pts[:, 2] > 0).mean()),
                     intensity_median=float(np.median(intensity)))


def _mean_std(values: list[float]) -> str:
    v = np.asarray(values, dtype=np.float64)
    return f"{v.mean():.4g} ± {v.std():.2g}"


def format_table(real: list[ScanStats], sim: list[ScanStats], sim_name: str) -> str:
    """Side-by-side text table (mean ± std over scans)."""
    rows: list[tuple[str, str, str]] = [("points per scan", _mean_std([s.points for s in real]),
                                          _mean_std([s.points for s in sim]))]
    edges = RANGE_BINS
    for i in range(len(edges) - 1):
        hi = "inf" if np.isinf(edges[i + 1]) else f"{edges[i + 1]:g}"
        rows.append((f"range {edges[i]:g}-{hi} m [fraction]", _mean_std([s.range_fraction[i] for s in real]),
                     _mean_std([s.range_fraction[i] for s in sim])))
    for name, attr in (("ground fraction", "ground_fraction"), ("points above sensor [fraction]", "above_sensor"),
                       ("NN spacing median [m]", "nn_median"), ("NN spacing 5-10 m [m]", "nn_near"),
                       ("NN spacing 20-40 m [m]", "nn_far"), ("intensity median", "intensity_median")):
        rows.append((name, _mean_std([getattr(s, attr) for s in real]), _mean_std([getattr(s, attr) for s in sim])))
    real_rings = np.mean([s.ring_counts for s in real], axis=0)
    sim_rings = np.mean([s.ring_counts for s in sim], axis=0)
    for lo in range(0, len(real_rings), 8):
        rows.append((f"points per ring, rings {lo}-{lo + 7} (mean)", f"{real_rings[lo:lo + 8].mean():.0f}",
                     f"{sim_rings[lo:lo + 8].mean():.0f}"))
    rows.append(("ring count min / max", f"{real_rings.min():.0f} / {real_rings.max():.0f}",
                 f"{sim_rings.min():.0f} / {sim_rings.max():.0f}"))
    head = ("metric", f"KITTI 00 real ({len(real)} scans)", f"{sim_name} ({len(sim)} scans)")
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(3)]
    line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"  # noqa: E731
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(head), sep] + [line(r) for r in rows])


def load_kitti(root: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    velodyne = root / "sequences" / "00" / "velodyne"
    bins = sorted(velodyne.glob("*.bin"))
    if not bins:
        raise UserError(f"no KITTI scans in {velodyne} (set --data-root or $POINTDIFFORMER_DATA)")
    out = []
    for path in bins:
        data = read_bin(path, 4)
        out.append((data[:, :3], kitti_scan_lines(data), data[:, 3]))
    return out


def bev_figure(real: np.ndarray, sim: np.ndarray, sim_name: str, path: Path, extent: float = 50.0) -> None:
    """Write a PNG of two scans from above, coloured by height (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(16, 8.4), constrained_layout=True)
    for ax, pts, title in zip(axes, (real, sim), ("real: KITTI 00", f"simulated: {sim_name}")):
        order = np.argsort(pts[:, 2])
        sc = ax.scatter(pts[order, 0], pts[order, 1], s=0.4, c=pts[order, 2], cmap="viridis", vmin=-2.2, vmax=2.5,
                        linewidths=0, rasterized=True)
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
        ax.set_aspect("equal")
        ax.set_title(f"{title} ({len(pts):,} points)")
        ax.set_xlabel("x forward [m]")
        ax.set_ylabel("y left [m]")
    fig.colorbar(sc, ax=axes, shrink=0.8, label="z [m] (sensor frame)")
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=90))
    finally:
        plt.close(fig)


def realism_report(kitti_root: Path, preset: str = "urban", seed: int = 0, frames: int = 10,
                   image: Path | None = DEFAULT_IMAGE, real_index: int = 12, sim_index: int | None = None) -> str:
    """Compute the table (returned) and, when ``image``, write the bird's-eye PNG (its path checked first)."""
    from pointdifformer_ros.simulator.simulate import SimConfig, Simulator

    if image is not None:
        check_output_file(image, ".png")
    real = load_kitti(kitti_root)
    sim = Simulator(SimConfig(preset=preset, sensor="hdl64", frames=frames, seed=seed))
    sim_scans = [sim.scan(i) for i in range(len(sim))]
    real_stats = [scan_stats(p, r, i) for p, r, i in real]
    sim_stats = [scan_stats(s.points, s.ring, s.intensity) for s in sim_scans]
    name = f"simulated {preset} hdl64 seed {seed}"
    if image is not None:
        pick = sim_scans[len(sim_scans) // 2 if sim_index is None else sim_index]
        bev_figure(real[min(real_index, len(real) - 1)][0], pick.points, f"{preset}, hdl64, seed {seed}", image)
    return format_table(real_stats, sim_stats, name)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data-root", help="folder with kitti_odometry/ (default: $POINTDIFFORMER_DATA or ../shared/data)")
    parser.add_argument("--preset", default="urban")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=10, help="simulated scans to compare (default 10)")
    parser.add_argument("--image", default=str(DEFAULT_IMAGE), help="bird's-eye PNG to write ('' for none)")


def run(args: argparse.Namespace) -> int:
    from pointdifformer_ros.simulator.trajectory import data_root

    root = data_root(args.data_root) / "kitti_odometry"
    print(realism_report(root, args.preset, args.seed, args.frames, Path(args.image) if args.image else None))
    if args.image:
        print(f"bird's-eye view: {args.image}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pointdifformer_ros.simulator.realism", description=__doc__.split("\n")[0])
    add_arguments(parser)
    try:
        return run(parser.parse_args(argv))
    except UserError as exc:
        print(f"realism: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
