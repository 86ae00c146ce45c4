"""A small static synthetic world and exact scans of it from known poses, for the replay and
baseline tests (no simulator needed), with a self-check of the fixture."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pointdifformer_ros.datasets.base import Frame
from pointdifformer_ros.geometry import make_pose


def make_world(seed: int = 0) -> np.ndarray:
    """~15k random points on a ground plane, two facades with recesses, boxes and poles (random,
    not gridded, so no registration locks onto a lattice)."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack([rng.uniform(-35, 45, 5000), rng.uniform(-14, 14, 5000), np.full(5000, -1.7)])
    facades = []
    for side in (-1, 1):
        x = rng.uniform(-35, 45, 3000)
        depth = side * (12.0 + 1.5 * (np.floor(x / 7.0 + side * 0.3) % 2))  # recesses constrain x
        facades.append(np.column_stack([x, depth, rng.uniform(-1.7, 6.0, 3000)]))
    objects = []
    for _ in range(20):
        centre = np.array([rng.uniform(-30, 40), rng.uniform(-9, 9), -1.7])
        size = rng.uniform(0.8, 2.5, 3)
        surf = rng.uniform(-0.5, 0.5, (200, 3))
        axis = rng.integers(0, 3, 200)
        surf[np.arange(200), axis] = np.sign(surf[np.arange(200), axis]) * 0.5  # on the box faces
        objects.append(centre + (surf + [0, 0, 0.5]) * size)
    for _ in range(12):
        base = np.array([rng.uniform(-30, 40), rng.choice([-10.0, 10.0]) + rng.uniform(-0.5, 0.5)])
        ang = rng.uniform(0, 2 * np.pi, 50)
        objects.append(np.column_stack([base[0] + 0.15 * np.cos(ang), base[1] + 0.15 * np.sin(ang),
                                        rng.uniform(-1.7, 4.0, 50)]))
    return np.concatenate([ground, *facades, *objects]).astype(np.float64)


def vehicle_pose(k: float | np.ndarray) -> np.ndarray:
    """World pose(s) of the LiDAR at (fractional) frame k: ~1 m/frame with a slow turn, starting at
    a non-identity pose (so anchoring the estimate at the first ground-truth pose matters)."""
    k = np.asarray(k, dtype=np.float64)
    flat = k.reshape(-1)
    start = make_pose(Rotation.from_euler("z", 0.2).as_matrix(), [-20.0, 1.0, 0.3])
    motion = np.tile(np.eye(4), (len(flat), 1, 1))
    motion[:, :3, :3] = Rotation.from_euler("zy", np.column_stack([0.012 * flat, 0.002 * np.sin(flat)])).as_matrix()
    motion[:, :3, 3] = np.column_stack([1.05 * flat, 0.1 * np.sin(0.5 * flat), 0.02 * flat])
    return (start @ motion).reshape(k.shape + (4, 4))


def make_frames(n: int = 8, *, with_pose: bool = True, with_time: bool = False, distort: bool = False,
                seed: int = 0) -> list[Frame]:
    """Scans of the world. with_time adds per-point sweep times (0..0.1 s by azimuth, as a
    spinning LiDAR); distort also observes each point from the pose at its own time."""
    world = make_world(seed)
    frames = []
    for i in range(n):
        pose = vehicle_pose(float(i))
        local = (world - pose[:3, 3]) @ pose[:3, :3]
        visible = np.linalg.norm(local, axis=1) < 40.0
        local, seen = local[visible], world[visible]
        times = None
        if with_time:
            times = (np.arctan2(local[:, 1], local[:, 0]) + np.pi) / (2 * np.pi) * 0.0999
            if distort:  # each point seen from the sensor pose at its own time (one frame = 0.1 s)
                at = vehicle_pose(i + times / 0.1)
                local = np.einsum("nji,nj->ni", at[:, :3, :3], seen - at[:, :3, 3])
            times = times.astype(np.float32)
        local = local.astype(np.float32)
        frames.append(Frame(stamp=100.0 + 0.1 * i, points=local, pose=pose if with_pose else None, time=times,
                            intensity=np.full(len(local), 0.5, dtype=np.float32)))
    return frames


def test_world_scans_are_exact_views():
    """The fixture itself: scans mapped through their ground truth land on the world points; a
    distorted scan lands there only through the pose at each point's own time."""
    tree = cKDTree(make_world())
    for f in make_frames(3):
        mapped = f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]
        assert tree.query(mapped)[0].max() < 1e-4
    f = make_frames(3, with_time=True, distort=True)[2]
    at = vehicle_pose(2 + f.time.astype(np.float64) / 0.1)
    exact = np.einsum("nij,nj->ni", at[:, :3, :3], f.points.astype(np.float64)) + at[:, :3, 3]
    assert tree.query(exact)[0].max() < 1e-4
    naive = f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]
    assert tree.query(naive)[0].max() > 0.5  # ~1 m of motion during the sweep
