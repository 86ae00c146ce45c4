"""Ground truth is exact: static points mapped through the GT poses land on one surface across scans,
and motion distortion is exactly the sensor's motion during the sweep."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pointdifformer_ros.geometry import make_pose, transform_points
from pointdifformer_ros.simulator.meshes import VEGETATION
from pointdifformer_ros.simulator.simulate import SimConfig, Simulator

BASE = dict(sensor="hdl64", columns=512, frames=4, seed=21, noise_sigma=0.0, traffic=False)


def _world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return transform_points(pose, points.astype(np.float64))


def _select(scan, lo=4.0, hi=25.0):
    r = np.linalg.norm(scan.points, axis=1)
    return (r > lo) & (r < hi) & (scan.label != VEGETATION)  # foliage has no surface to agree on


def plane_residuals(reference: np.ndarray, query: np.ndarray, k: int = 16) -> np.ndarray:
    """Distance of each query point to the plane fitted to its k nearest reference points, where those
    lie within 0.4 m (surface seen by both scans) and are planar (not one ring's line, not an edge)."""
    dist, idx = cKDTree(reference).query(query, k=k)
    nb = reference[idx]
    centred = nb - nb.mean(axis=1, keepdims=True)
    evals, evecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    planar = (evals[:, 0] < 0.05 * evals[:, 1]) & (dist[:, -1] < 0.4)
    normal = evecs[:, :, 0]
    res = np.abs(np.einsum("ni,ni->n", query - nb.mean(axis=1), normal))
    return res[planar]


@pytest.fixture(scope="module")
def static_scans():
    sim = Simulator(SimConfig(distortion=False, **BASE))
    return sim, [sim.scan(i) for i in (0, 3)]


def test_frame_pose_is_the_trajectory_at_the_stamp(static_scans):
    sim, (a, b) = static_scans
    assert np.allclose(np.diff(sim.stamps), sim.sensor.period)
    assert np.allclose(b.pose, sim.trajectory.poses(b.stamp))
    frame = b.frame()
    assert frame.pose is b.pose and frame.points is b.points and frame.time is b.time


def test_static_points_coincide_through_gt_poses(static_scans):
    sim, (a, b) = static_scans
    assert np.linalg.norm(b.pose[:3, 3] - a.pose[:3, 3]) > 1.0  # the vehicle really moved
    ref = _world(a.points[_select(a)], a.pose)
    query = _world(b.points[_select(b)], b.pose)
    res = plane_residuals(ref, query)
    assert len(res) > 5000
    assert np.median(res) < 0.003 and np.mean(res < 0.02) > 0.97
    # The check has teeth: a pose off by 0.3 deg of yaw and 5 cm fails it.
    wrong = b.pose @ make_pose(np.array([[np.cos(0.005), -np.sin(0.005), 0], [np.sin(0.005), np.cos(0.005), 0],
                                         [0, 0, 1]]), [0.0, 0.05, 0.05])
    bad = plane_residuals(ref, _world(b.points[_select(b)], wrong))
    assert np.median(bad) > 0.02


def test_distortion_is_the_motion_during_the_sweep(static_scans):
    sim_off, (a, _) = static_scans
    sim_on = Simulator(SimConfig(distortion=True, **BASE))
    b = sim_on.scan(3)
    assert np.allclose(sim_on.trajectory.poses(sim_on.stamps), sim_off.trajectory.poses(sim_off.stamps))
    ref = _world(a.points[_select(a)], a.pose)
    sel = _select(b)
    # Each point through the GT pose at its own firing time: consistent with the undistorted scan.
    per_point = sim_on.trajectory.poses(b.stamp + b.time[sel].astype(np.float64))
    deskewed = np.einsum("nij,nj->ni", per_point[:, :3, :3], b.points[sel].astype(np.float64)) + per_point[:, :3, 3]
    good = plane_residuals(ref, deskewed)
    assert np.median(good) < 0.003 and np.mean(good < 0.02) > 0.97
    # Through the stamp pose alone the sweep's ends are off by the ~0.4 m driven in half a sweep.
    raw = plane_residuals(ref, _world(b.points[sel], b.pose))
    assert np.median(raw) > 0.003 and np.median(raw) > 4 * np.median(good)


def test_distortion_vanishes_at_the_stamp_and_grows_towards_the_sweep_ends(static_scans):
    sim_off, _ = static_scans
    sim_on = Simulator(SimConfig(distortion=True, **BASE))
    off, on = sim_off.scan(3), sim_on.scan(3)
    key = lambda s: s.column.astype(np.int64) * 64 + s.ring  # noqa: E731
    common, i_off, i_on = np.intersect1d(key(off), key(on), return_indices=True)
    col = off.column[i_off]
    delta = np.abs(off.range_true[i_off] - on.range_true[i_on])
    centre = np.abs(col - sim_on.sensor.columns // 2) <= 2
    ends = (col < 20) | (col > sim_on.sensor.columns - 20)
    assert np.median(delta[centre]) < 1e-3
    assert np.median(delta[ends]) > 0.05
