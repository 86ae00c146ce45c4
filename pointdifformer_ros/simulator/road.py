"""The road the vehicle drives on: a centreline polyline derived from the trajectory, and projection onto it.

Everything in a scene is laid out in road coordinates (arc length ``s`` along the centreline,
signed lateral offset ``d``, positive to the left), which works for any trajectory shape,
including real ones with loops: a point belongs to the nearest stretch of road.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from pointdifformer_ros.simulator.trajectory import Trajectory


@dataclass
class Projection:
    """Road coordinates of query points: arc length s, lateral offset d (left +), centreline height z."""

    s: np.ndarray
    d: np.ndarray
    z: np.ndarray


class Road:
    """A centreline sampled every ``spacing`` metres: xy (K, 2), z (K,), arc length s (K,)."""

    def __init__(self, xy: np.ndarray, z: np.ndarray, spacing: float):
        self.xy = np.asarray(xy, dtype=np.float64)
        self.z = np.asarray(z, dtype=np.float64)
        seg = np.diff(self.xy, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg_len)])
        self.spacing = spacing
        tangent = np.gradient(self.xy, axis=0)
        self.heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
        self._seg_dir = seg / np.maximum(seg_len, 1e-9)[:, None]
        self._seg_len = seg_len
        self._tree = cKDTree(self.xy)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @classmethod
    def from_trajectory(cls, traj: Trajectory, t0: float, t1: float, mount_height: float, lane_offset: float,
                        crown: float, extend: float, spacing: float = 1.0) -> "Road":
        """Centreline ``lane_offset`` m left of the ground track of the LiDAR between t0 and t1.

        The ground track is the LiDAR position moved ``mount_height`` down its up axis, resampled by
        arc length (so standing still adds nothing) and smoothed; it is continued straight for
        ``extend`` metres at both ends so the scene reaches past the first and last scans. The
        centreline is ``crown * lane_offset`` higher than the ground under the wheels (road camber).
        """
        times = np.arange(t0, t1 + 0.05, 0.05)
        poses = traj.poses(times)
        ground = poses[:, :3, 3] - mount_height * poses[:, :3, 2]
        step = np.linalg.norm(np.diff(ground[:, :2], axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(step)])
        if arc[-1] < 2 * spacing:
            # (Nearly) standing still: a straight road along the LiDAR's forward axis.
            fwd = poses[0, :2, 0] / max(np.linalg.norm(poses[0, :2, 0]), 1e-9)
            centre = ground[0, :2]
            line = np.linspace(-extend, extend, int(2 * extend / spacing) + 1)[:, None]
            xy = centre + line * fwd
            z = np.full(len(xy), ground[0, 2])
        else:
            keep = np.concatenate([[True], np.diff(arc) > 1e-6])
            arc, ground = arc[keep], ground[keep]
            samples = np.arange(0.0, arc[-1] + 1e-9, spacing)
            track = np.column_stack([np.interp(samples, arc, ground[:, i]) for i in range(3)])
            if len(track) > 4:
                sigma = min(3.0 / spacing, len(track) / 4)
                track = gaussian_filter1d(track, sigma, axis=0, mode="nearest")
            xy, z = track[:, :2], track[:, 2]
            xy, z = _extend(xy, z, extend, spacing)
        tangent = np.gradient(xy, axis=0)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1), 1e-9)[:, None]
        left = np.column_stack([-tangent[:, 1], tangent[:, 0]])
        return cls(xy + lane_offset * left, z + crown * abs(lane_offset), spacing)

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """Distance (N,) from (N, 2) points to the nearest centreline sample (coarse, for culling)."""
        return self._tree.query(np.asarray(xy, dtype=np.float64).reshape(-1, 2))[0]

    def project(self, xy: np.ndarray) -> Projection:
        """Road coordinates of (N, 2) points, by projection onto the nearest centreline segment."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        _, idx = self._tree.query(xy)
        best_dist = np.full(len(xy), np.inf)
        best_s = np.zeros(len(xy))
        best_d = np.zeros(len(xy))
        for seg in (np.clip(idx - 1, 0, len(self._seg_len) - 1), np.clip(idx, 0, len(self._seg_len) - 1)):
            rel = xy - self.xy[seg]
            along = np.clip(np.einsum("ij,ij->i", rel, self._seg_dir[seg]), 0.0, self._seg_len[seg])
            foot = self.xy[seg] + along[:, None] * self._seg_dir[seg]
            off = xy - foot
            dist = np.linalg.norm(off, axis=1)
            better = dist < best_dist
            cross = self._seg_dir[seg, 0] * off[:, 1] - self._seg_dir[seg, 1] * off[:, 0]
            best_dist = np.where(better, dist, best_dist)
            best_s = np.where(better, self.s[seg] + along, best_s)
            best_d = np.where(better, np.where(cross >= 0, dist, -dist), best_d)
        return Projection(best_s, best_d, np.interp(best_s, self.s, self.z))

    def frame_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline point (…, 2), heading (…,) and height (…,) at arc lengths ``s``."""
        s = np.asarray(s, dtype=np.float64)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        return np.stack([x, y], axis=-1), np.interp(s, self.s, self.heading), np.interp(s, self.s, self.z)

    def to_world(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(…, 2) world xy of road coordinates (s, d)."""
        xy, heading, _ = self.frame_at(s)
        left = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
        return xy + np.asarray(d)[..., None] * left


def _extend(xy: np.ndarray, z: np.ndarray, extend: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Continue a polyline straight (and level) by ``extend`` metres at both ends."""
    n = int(np.ceil(extend / spacing))
    steps = (np.arange(1, n + 1) * spacing)[:, None]

    def direction(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        v = b - a
        return v / max(np.linalg.norm(v), 1e-9)

    k = min(len(xy) - 1, 3)
    head = xy[0] + steps[::-1] * direction(xy[k], xy[0])
    tail = xy[-1] + steps * direction(xy[-1 - k], xy[-1])
    return (np.concatenate([head, xy, tail]),
            np.concatenate([np.full(n, z[0]), z, np.full(n, z[-1])]))
