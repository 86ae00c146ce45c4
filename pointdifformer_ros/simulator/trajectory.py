"""Continuous-time sensor trajectories: random smooth vehicle motion or real KITTI / Boreas ground truth.

A :class:`Trajectory` holds timed key poses of the *LiDAR* and defines the pose at any time by
SLERP of the rotation and linear interpolation of the position (continued at constant velocity
past the ends). That interpolated curve *is* the simulation's ground truth, so every ray's pose
and every frame's pose come from the same exact function.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicHermiteSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from pointdifformer_ros.errors import UserError

# Default location of the shared data, relative to the repository; overridable by option or env.
DATA_ENV = "POINTDIFFORMER_DATA"
DEFAULT_DATA_ROOT = Path(__file__).resolve().parents[2].parent / "shared" / "data"
KITTI_RATE_HZ = 10.0


def data_root(explicit: str | os.PathLike | None = None) -> Path:
    """Root holding ``trajectories/`` and ``kitti_odometry/``: explicit > $POINTDIFFORMER_DATA > ../shared/data."""
    if explicit is not None:
        return Path(explicit)
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else DEFAULT_DATA_ROOT


class Trajectory:
    """LiDAR poses as a function of time from key poses (times ascending, >= 2 keys)."""

    def __init__(self, times: np.ndarray, rotations: Rotation, positions: np.ndarray):
        times = np.asarray(times, dtype=np.float64)
        if len(times) < 2 or np.any(np.diff(times) <= 0):
            raise ValueError("trajectory needs >= 2 key poses with increasing times")
        self.times = times
        self.rotations = rotations
        self.positions = np.asarray(positions, dtype=np.float64)
        # Relative rotation of each segment as a rotation vector, for SLERP and extrapolation.
        self._segment_rotvec = (rotations[:-1].inv() * rotations[1:]).as_rotvec()

    def _locate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        frac = (t - self.times[k]) / (self.times[k + 1] - self.times[k])
        return k, frac

    def poses(self, t: np.ndarray | float) -> np.ndarray:
        """(…, 4, 4) LiDAR poses in the world at times ``t`` (seconds)."""
        t = np.asarray(t, dtype=np.float64)
        k, frac = self._locate(t.reshape(-1))
        rot = self.rotations[k] * Rotation.from_rotvec(self._segment_rotvec[k] * frac[:, None])
        pos = self.positions[k] + frac[:, None] * (self.positions[k + 1] - self.positions[k])
        out = np.zeros((len(k), 4, 4))
        out[:, :3, :3] = rot.as_matrix()
        out[:, :3, 3] = pos
        out[:, 3, 3] = 1.0
        return out.reshape(t.shape + (4, 4))


@dataclass(frozen=True)
class MotionProfile:
    """Random vehicle motion: speed band, limits and road shape statistics (per preset)."""

    speed_min: float = 5.0
    speed_max: float = 12.0
    accel_max: float = 1.5          # m/s^2 speeding up
    decel_max: float = 2.5          # m/s^2 braking
    lateral_accel_max: float = 2.5  # m/s^2, limits speed in turns
    curvature_std: float = 0.004    # 1/m, gentle bends
    turn_spacing: float = 250.0     # m, mean distance between intersection turns (0: none)
    turn_radius: tuple[float, float] = (12.0, 25.0)
    turn_angle_deg: tuple[float, float] = (60.0, 95.0)
    grade_std: float = 0.02         # road slope (rise over run)
    stop_spacing: float = 0.0       # m, mean distance between full stops (0: never stop)
    stop_time: tuple[float, float] = (2.0, 8.0)  # s standing still at a stop


def smooth_noise(rng: np.random.Generator, n: int, correlation: float, std: float) -> np.ndarray:
    """(n,) zero-mean Gaussian noise low-passed over ``correlation`` samples, scaled to ``std``."""
    if std == 0 or n == 0:
        return np.zeros(n)
    raw = gaussian_filter1d(rng.standard_normal(n + int(6 * correlation)), correlation, mode="wrap")
    raw = raw[: n] - raw[:n].mean()
    return raw * (std / max(raw.std(), 1e-12))


def _turn_curvature(rng: np.random.Generator, s: np.ndarray, motion: MotionProfile) -> np.ndarray:
    """Curvature of intersection turns: plateaus of 1/R over the turn arc, with eased entry and exit."""
    kappa = np.zeros_like(s)
    if motion.turn_spacing <= 0:
        return kappa
    pos = 40.0 + rng.exponential(motion.turn_spacing)
    while pos < s[-1]:
        radius = rng.uniform(*motion.turn_radius)
        angle = np.deg2rad(rng.uniform(*motion.turn_angle_deg)) * rng.choice([-1.0, 1.0])
        arc = abs(angle) * radius
        ease = 0.25 * arc
        # A trapezoid in curvature whose integral is the turn angle: plateau length arc - ease.
        rise = np.clip((s - pos) / ease, 0, 1) * np.clip((pos + arc - s) / ease, 0, 1)
        kappa += np.sign(angle) / radius * rise * (arc / (arc - ease))
        pos += arc + 40.0 + rng.exponential(motion.turn_spacing)
    return kappa


def random_trajectory(rng: np.random.Generator, duration: float, motion: MotionProfile, mount_height: float,
                      roll_offset: float = 0.0) -> Trajectory:
    """Smooth random drive of ``duration`` seconds (plus a margin), sampled at 100 Hz.

    The path comes from random curvature (bends and intersection turns), the speed from a random
    profile limited by lateral and longitudinal acceleration, the height from a random road grade.
    Attitude: yaw along the path, pitch from grade and braking, roll from ``roll_offset`` (road
    camber) and lateral acceleration, plus a small body vibration. The LiDAR sits ``mount_height``
    above the ground point along the body's up axis.
    """
    margin = 0.5
    ds = 0.25
    length = motion.speed_max * (duration + 2 * margin) + 60.0
    n = int(np.ceil(length / ds)) + 1
    s = np.arange(n) * ds
    kappa = smooth_noise(rng, n, 80.0 / ds, motion.curvature_std) + _turn_curvature(rng, s, motion)
    kappa = gaussian_filter1d(kappa, 2.0 / ds)
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    xy = np.zeros((n, 2))
    xy[1:, 0] = np.cumsum(np.cos(0.5 * (heading[1:] + heading[:-1]))) * ds
    xy[1:, 1] = np.cumsum(np.sin(0.5 * (heading[1:] + heading[:-1]))) * ds
    grade = np.clip(smooth_noise(rng, n, 60.0 / ds, motion.grade_std), -0.08, 0.08)
    z = np.concatenate([[0.0], np.cumsum(0.5 * (grade[1:] + grade[:-1]) * ds)])

    band = motion.speed_max - motion.speed_min
    cruise = rng.uniform(motion.speed_min + 0.3 * band, motion.speed_max - 0.15 * band)
    v = np.clip(cruise + smooth_noise(rng, n, 50.0 / ds, 0.2 * band), motion.speed_min, motion.speed_max)
    v = np.minimum(v, np.sqrt(motion.lateral_accel_max / np.maximum(np.abs(kappa), 1e-6)))
    stops: list[tuple[int, float]] = []  # (sample index, seconds standing)
    if motion.stop_spacing > 0:
        pos = 30.0 + rng.exponential(motion.stop_spacing)
        while pos < s[-1]:
            stops.append((int(pos / ds), rng.uniform(*motion.stop_time)))
            pos += 30.0 + rng.exponential(motion.stop_spacing)
    for i, _ in stops:
        v[i] = 0.0
    for i in range(1, n):  # acceleration limit (sequential by nature; n ~ 1e4, once per sequence)
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * motion.accel_max * ds))
    for i in range(n - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * motion.decel_max * ds))
    # Trapezoidal time per step is exact for constant acceleration, so stops brake at decel_max.
    dt = 2 * ds / np.maximum(v[1:] + v[:-1], 1e-3)
    t_knots = np.concatenate([[0.0], np.cumsum(dt)]) - margin
    s_knots, v_knots = s, v
    for i, wait in sorted(stops, reverse=True):  # standing still: a second knot at the same s
        t_knots = np.concatenate([t_knots[: i + 1], t_knots[i:] + wait])
        s_knots = np.concatenate([s_knots[: i + 1], s_knots[i:]])
        v_knots = np.concatenate([v_knots[: i + 1], v_knots[i:]])
    # Hermite interpolation with the knot speeds reproduces constant-acceleration steps exactly
    # (piecewise-linear s(t) would jerk to a halt in the last step before a stop).
    s_of_t = CubicHermiteSpline(t_knots, s_knots, v_knots)
    times = np.arange(-margin, duration + margin, 0.01)
    sq = np.clip(s_of_t(times), 0.0, s[-1])
    speed = np.interp(sq, s, v)
    # The body pitches and rolls with acceleration through its suspension (~0.3 s response).
    a_long = gaussian_filter1d(np.gradient(speed, times), 30.0, mode="nearest")
    a_lat = gaussian_filter1d(speed ** 2 * np.interp(sq, s, kappa), 30.0, mode="nearest")
    vib = 0.0015 * np.sin(2 * np.pi * rng.uniform(1.0, 2.5) * times + rng.uniform(0, 2 * np.pi))
    yaw = np.interp(sq, s, heading)
    pitch = -np.arctan(np.interp(sq, s, grade)) - 0.004 * a_long + vib
    roll = roll_offset + 0.006 * a_lat + 0.7 * vib[::-1]
    rot = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))
    ground = np.column_stack([np.interp(sq, s, xy[:, 0]), np.interp(sq, s, xy[:, 1]), np.interp(sq, s, z)])
    positions = ground + rot.apply([0.0, 0.0, mount_height])
    return Trajectory(times, rot, positions)


_SPEC = re.compile(r"^(kitti|boreas):([^:]+)(?::(\d+))?$")


def parse_trajectory_spec(spec: str) -> tuple[str, str | None, int]:
    """``random`` | ``kitti:NN[:START]`` | ``boreas:SEQUENCE[:START]`` -> (kind, name, start)."""
    if spec == "random":
        return "random", None, 0
    m = _SPEC.match(spec)
    if not m:
        raise UserError(f"--trajectory {spec!r}: expected random, kitti:NN[:START] or boreas:SEQUENCE[:START]")
    return m.group(1), m.group(2), int(m.group(3) or 0)


def _segment(times: np.ndarray, poses: np.ndarray, start: int, frames: int, what: str) -> tuple[Trajectory, np.ndarray]:
    """Key poses around frames [start, start + frames), re-centred so the first frame is at the origin.

    Only the translation is removed: the world frame keeps its orientation (gravity-aligned for
    KITTI and Boreas), and float32 ray casting stays precise far from the map origin (UTM).
    """
    if start + frames > len(poses):
        raise UserError(f"{what} has {len(poses)} poses; start {start} + {frames} frames runs past its end")
    lo, hi = max(start - 1, 0), min(start + frames + 1, len(poses))
    key_t = times[lo:hi] - times[start]
    key = poses[lo:hi]
    positions = key[:, :3, 3] - poses[start, :3, 3]
    traj = Trajectory(key_t, Rotation.from_matrix(key[:, :3, :3]), positions)
    return traj, times[start:start + frames] - times[start]


def file_trajectory(kind: str, name: str, start: int, frames: int,
                    root: str | os.PathLike | None = None) -> tuple[Trajectory, np.ndarray]:
    """A real trajectory segment -> (trajectory, scan stamps (frames,) relative to the first scan).

    kitti:NN — ``trajectories/kitti/NN.txt`` (cam0 poses, 10 Hz) turned into LiDAR poses with the
    ``Tr`` of ``kitti_odometry/sequences/00/calib.txt`` (exact for 00-02, a close stand-in for the
    others). boreas:SEQ — ``trajectories/boreas/SEQ/lidar_poses.csv`` (LiDAR poses in ENU, devkit
    convention) with its GPS stamps.
    """
    from pointdifformer_ros.datasets import boreas, kitti

    base = data_root(root)
    if kind == "kitti":
        path = base / "trajectories" / "kitti" / f"{name}.txt"
        calib = base / "kitti_odometry" / "sequences" / "00" / "calib.txt"
        for needed in (path, calib):
            if not needed.is_file():
                raise UserError(f"{needed} not found (KITTI trajectory {name}; set --data-root or ${DATA_ENV})")
        poses = kitti.read_lidar_poses(path, calib)
        times = np.arange(len(poses)) / KITTI_RATE_HZ
    elif kind == "boreas":
        path = base / "trajectories" / "boreas" / name / "lidar_poses.csv"
        if not path.is_file():
            raise UserError(f"{path} not found (Boreas trajectory {name}; set --data-root or ${DATA_ENV})")
        times, poses = boreas.read_timed_lidar_poses(path)
    else:
        raise UserError(f"unknown trajectory kind {kind!r}")
    return _segment(times, poses, start, frames, f"{kind}:{name}")
