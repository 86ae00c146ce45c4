"""How repeatable are the model's input points? A measurement for choosing its preprocessing.

For held-out simulated pairs (the validation segments of config/train_global.yaml, never trained on;
no real scan is used), each scan is preprocessed on its own (independent samplings, as in use), the
source's sampled points are moved by the true relative pose, and the distance to the nearest sampled
target point is measured: the closer, the better a point's true partner is represented in the other
scan. Run: .venv/bin/python scripts/repeatability.py [--pairs 12]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import cKDTree

from pointdifformer_ros.geometry import invert
from pointdifformer_ros.preprocess import PreprocessConfig, preprocess, range_mask, valid_mask, voxel_downsample
from pointdifformer_ros.simulator.simulate import SimConfig, Simulator

SEQUENCES = (  # config/train_global.yaml data.val
    dict(preset="urban", sensor="hdl64", trajectory="kitti:07:0", seed=9000),
    dict(preset="urban", sensor="avia", trajectory="kitti:07:400", seed=9010),
    dict(preset="highway", sensor="mid360", trajectory="boreas:boreas-2021-09-02-11-42:2000", seed=9100),
    dict(preset="corridor", sensor="vlp16", trajectory="random", seed=9200),
)
GAPS = (1, 5, 10)


def farthest_point_sample(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """n points by farthest-point sampling from a seeded random start."""
    rng = np.random.default_rng(seed)
    chosen = np.empty(n, dtype=np.intp)
    chosen[0] = rng.integers(len(points))
    dist = np.full(len(points), np.inf)
    for i in range(1, n):
        dist = np.minimum(dist, np.einsum("ij,ij->i", points - points[chosen[i - 1]], points - points[chosen[i - 1]]))
        chosen[i] = int(np.argmax(dist))
    return points[chosen]


def sample(points: np.ndarray, option: dict, seed: int) -> np.ndarray:
    voxel, how = option["voxel"], option["sampling"]
    if how == "random":
        return preprocess(points, PreprocessConfig(voxel_size=voxel), seed)
    xyz = np.asarray(points)[:, :3]
    xyz = xyz[valid_mask(xyz) & range_mask(xyz, PreprocessConfig.min_range, PreprocessConfig.max_range)]
    dense = xyz[voxel_downsample(xyz, voxel)].astype(np.float64)  # every voxel once
    if how == "fps":
        return farthest_point_sample(dense, 512, seed).astype(np.float32)
    # "ground<=X": at most that share of the points from the lowest 0.5 m (the ground), the rest above
    share = float(how.split("<=")[1])
    ground = dense[:, 2] < np.percentile(dense[:, 2], 5) + 0.5
    rng = np.random.default_rng(seed)
    n_ground = min(int(share * 512), int(ground.sum()))
    above = dense[~ground]
    pick_g = rng.choice(int(ground.sum()), n_ground, replace=False)
    pick_a = rng.choice(len(above), 512 - n_ground, replace=len(above) < 512 - n_ground)
    return np.concatenate([dense[ground][pick_g], above[pick_a]]).astype(np.float32)


OPTIONS = {
    "voxel 0.3, random (shipped)": dict(voxel=0.3, sampling="random"),
    "voxel 0.6, random": dict(voxel=0.6, sampling="random"),
    "voxel 1.0, random": dict(voxel=1.0, sampling="random"),
    "voxel 1.5, random": dict(voxel=1.5, sampling="random"),
    "voxel 2.0, random": dict(voxel=2.0, sampling="random"),
    "voxel 0.3, farthest-point": dict(voxel=0.3, sampling="fps"),
    "voxel 1.0, farthest-point": dict(voxel=1.0, sampling="fps"),
    "voxel 1.0, ground <= 20 %": dict(voxel=1.0, sampling="ground<=0.2"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=12, help="pairs per sequence and gap")
    args = parser.parse_args()
    frames_needed = args.pairs + max(GAPS)
    results: dict[str, dict[str, list[float]]] = {name: {} for name in OPTIONS}
    for spec in SEQUENCES:
        sim = Simulator(SimConfig(frames=frames_needed, **spec))
        frames = [sim.scan(i).frame() for i in range(frames_needed)]
        for name, option in OPTIONS.items():
            t0 = time.perf_counter()
            sampled = [sample(f.points, option, seed=0) for f in frames]
            ms = (time.perf_counter() - t0) * 1e3 / len(frames)
            results[name].setdefault("ms", []).append(ms)
            for gap in GAPS:
                for k in range(args.pairs):
                    ref, src = frames[k], frames[k + gap]
                    rel = invert(ref.pose) @ src.pose
                    moved = sampled[k + gap] @ rel[:3, :3].T + rel[:3, 3]
                    d, _ = cKDTree(sampled[k]).query(moved)
                    key = f"{spec['sensor']}"
                    results[name].setdefault(key, []).extend(d.tolist())
                    results[name].setdefault(f"gap{gap}", []).extend(d.tolist())
                    results[name].setdefault("all", []).extend(d.tolist())
    sensors = [s["sensor"] for s in SEQUENCES]
    print("median distance (m) from a sampled source point, moved by the true pose, to the nearest sampled "
          "target point; share within 0.5 m; preprocessing ms per scan")
    print(f"{'option':30s} {'all':>5s} {'<0.5m':>6s} " + " ".join(f"{s:>6s}" for s in sensors)
          + " " + " ".join(f"{'gap' + str(g):>6s}" for g in GAPS) + f" {'ms':>6s}")
    for name, r in results.items():
        a = np.array(r["all"])
        print(f"{name:30s} {np.median(a):5.2f} {100 * np.mean(a < 0.5):5.1f}% "
              + " ".join(f"{np.median(r[s]):6.2f}" for s in sensors) + " "
              + " ".join(f"{np.median(r[f'gap{g}']):6.2f}" for g in GAPS) + f" {np.mean(r['ms']):6.1f}")


if __name__ == "__main__":
    main()
