"""Scan synthesis: cast every beam from the sensor pose at its own firing time, then apply the sensor model.

Per scan: beams of column c fire at ``stamp + t_c`` (see :mod:`sensors`), from the interpolated
trajectory pose at that time (motion distortion; off: all from the stamp pose). Static geometry
is hit through one Embree scene; moving cars are posed per azimuth block (8 per sweep) and
cast against separately, the nearer hit wins. Returns then pass the radiometric model:
received power ~ reflectivity * cos(incidence)^0.5 / range^2 sets a smooth detection
probability, each ring has its own dropout and gain, Gaussian range noise is added along the
beam, and (rain) drops add near returns and losses. Points are reported in the sensor frame at
their firing time, exactly what a spinning LiDAR outputs, in firing order.

Ground truth: ``Frame.pose`` is the exact LiDAR pose at the stamp (mid-sweep). Same config,
same seed: byte-identical scans (every random stream is seeded from (seed, purpose, index)).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from pointdifformer_ros.atomic import check_output_dir
from pointdifformer_ros.datasets.base import Frame
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.simulator.meshes import Mesh
from pointdifformer_ros.simulator.presets import Preset, get_preset
from pointdifformer_ros.simulator.raycast import RayCaster
from pointdifformer_ros.simulator.road import Road
from pointdifformer_ros.simulator.scene import Scene, build_scene
from pointdifformer_ros.simulator.sensors import SensorModel, get_sensor
from pointdifformer_ros.simulator.trajectory import Trajectory, file_trajectory, parse_trajectory_spec, \
    random_trajectory

FORMATS = ("kitti", "bag")
RAIN_LABEL = 255  # label of spurious rain returns (other labels: meshes.LABELS)
_DYNAMIC_BLOCKS = 8
_SCENE_EXTEND = 130.0  # metres of road beyond the first and last scan

# Random-stream purposes, so adding a stream never shifts another.
_TRAJ, _SCENE, _SCAN = 1, 2, 3


@dataclass
class SimConfig:
    """What to simulate. ``noise_sigma`` None = the sensor's default (2 cm for the HDL-64E)."""

    preset: str = "urban"
    sensor: str = "hdl64"
    frames: int = 100
    seed: int = 0
    trajectory: str = "random"
    noise_sigma: float | None = None
    distortion: bool = True
    columns: int | None = None
    traffic: bool = True
    data_root: str | os.PathLike | None = None

    def validate(self) -> None:
        if self.frames < 1:
            raise UserError(f"--frames must be >= 1, got {self.frames}")
        if self.noise_sigma is not None and not (0.0 <= self.noise_sigma < 1.0):
            raise UserError(f"--noise-sigma must be in [0, 1) metres, got {self.noise_sigma}")
        if self.seed < 0:
            raise UserError(f"--seed must be >= 0, got {self.seed}")
        get_preset(self.preset)
        get_sensor(self.sensor, self.columns)
        parse_trajectory_spec(self.trajectory)


@dataclass
class SimScan:
    """One simulated scan with everything the sensor does not report (for tests and statistics).

    column and label per point (an index into ``meshes.LABELS``, or ``RAIN_LABEL``); ``dynamic``
    marks returns from moving cars; ``range_true`` is the noiseless range along the beam (rain
    returns: the drop's range).
    """

    stamp: float
    pose: np.ndarray
    points: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    time: np.ndarray
    column: np.ndarray
    label: np.ndarray
    dynamic: np.ndarray
    range_true: np.ndarray

    def frame(self) -> Frame:
        return Frame(stamp=self.stamp, points=self.points, pose=self.pose, intensity=self.intensity,
                     ring=self.ring, time=self.time)


class Simulator:
    """A configured sequence: trajectory, scene and sensor, scans synthesised on demand."""

    def __init__(self, config: SimConfig):
        config.validate()
        self.config = config
        self.preset: Preset = get_preset(config.preset)
        self.sensor: SensorModel = get_sensor(config.sensor, config.columns)
        self.noise_sigma = self.sensor.range_noise if config.noise_sigma is None else float(config.noise_sigma)
        self.trajectory, self.stamps = self._trajectory()
        half = 0.5 * self.sensor.period
        self.road = Road.from_trajectory(self.trajectory, self.stamps[0] - half, self.stamps[-1] + half,
                                         self.sensor.mount_height, self.preset.lane_offset, self.preset.crown,
                                         extend=_SCENE_EXTEND)
        ego_times = np.arange(self.stamps[0] - half, self.stamps[-1] + half + 0.05, 0.05)
        ego_xy = self.trajectory.poses(ego_times)[:, :2, 3]
        ego_s = self.road.project(ego_xy).s
        rng = np.random.default_rng([config.seed, _SCENE])
        self.scene: Scene = build_scene(self.road, self.preset, rng, ego_times, ego_s)
        if not config.traffic:
            self.scene.actors = []
        self.caster = RayCaster(self.scene.static)
        self._actor_radii = self.scene.actor_radii if self.scene.actors else np.zeros(0)
        self._fixed: tuple[np.ndarray, np.ndarray] | None = None
        if self.sensor.repeats:
            self._fixed = self._rays(0)
        self._col_times = self.sensor.column_times()

    def _trajectory(self) -> tuple[Trajectory, np.ndarray]:
        cfg = self.config
        kind, name, start = parse_trajectory_spec(cfg.trajectory)
        if kind == "random":
            rng = np.random.default_rng([cfg.seed, _TRAJ])
            duration = cfg.frames * self.sensor.period
            roll = np.arctan(self.preset.crown)  # the ego lane slopes down to the right
            traj = random_trajectory(rng, duration, self.preset.motion, self.sensor.mount_height, roll)
            return traj, np.arange(cfg.frames) * self.sensor.period
        return file_trajectory(kind, name, start, cfg.frames, cfg.data_root)

    def __len__(self) -> int:
        return len(self.stamps)

    def _rays(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Scan ``index``'s (C, R, 3) beam directions in the sensor frame and (C * R,) ego-body mask."""
        if self._fixed is not None:
            return self._fixed
        return self.sensor.ray_directions(index).astype(np.float32), self.sensor.body_mask(index).reshape(-1)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.scan(i).frame()

    def poses(self) -> np.ndarray:
        """(frames, 4, 4) ground-truth LiDAR poses at the scan stamps."""
        return self.trajectory.poses(self.stamps)

    def scan(self, index: int) -> SimScan:
        """Synthesise scan ``index`` (independent of any other scan: random access is deterministic)."""
        if not 0 <= index < len(self):
            raise IndexError(index)
        sensor, cfg = self.sensor, self.config
        stamp = float(self.stamps[index])
        rng = np.random.default_rng([cfg.seed, _SCAN, index])
        cols, rings = sensor.columns, sensor.rings
        times = stamp + self._col_times if cfg.distortion else np.full(cols, stamp)
        poses = self.trajectory.poses(times)  # (C, 4, 4): each column's sensor pose
        dirs, body = self._rays(index)
        dirs_world = np.matmul(dirs, poses[:, :3, :3].transpose(0, 2, 1).astype(np.float32)).reshape(-1, 3)
        origins = np.repeat(poses[:, :3, 3], rings, axis=0)

        dist, face = self.caster.cast_through(origins, dirs_world, rng)
        normals = np.zeros((len(dist), 3), np.float32)
        hit = face >= 0
        normals[hit] = self.caster.normals[face[hit]]
        refl = np.zeros(len(dist), np.float32)
        refl[hit] = self.caster.mesh.reflectivity[face[hit]]
        label = np.zeros(len(dist), np.uint8)
        label[hit] = self.caster.mesh.label[face[hit]]
        dynamic = np.zeros(len(dist), bool)
        if self.scene.actors:
            self._cast_dynamic(times, origins, dirs_world, dist, normals, refl, label, dynamic)

        ring = np.tile(np.arange(rings, dtype=np.uint16), cols)
        column = np.repeat(np.arange(cols, dtype=np.int32), rings)
        keep, rng_range, intensity = self._sensor_model(dist, dirs_world, normals, refl, ring, body, rng)
        rain = self.preset.rain
        if rain is not None:
            drop = rng.random(len(dist)) < rain.drop_probability
            drop_range = sensor.min_range + rng.exponential(rain.drop_range, len(dist))
            closer = drop & (drop_range < np.where(keep, rng_range, np.inf)) & (drop_range < sensor.max_range) & \
                ~body
            rng_range = np.where(closer, drop_range, rng_range)
            dist = np.where(closer, drop_range, dist)
            intensity = np.where(closer, rng.uniform(0.0, 0.06, len(dist)), intensity)
            label = np.where(closer, RAIN_LABEL, label)
            dynamic &= ~closer
            keep |= closer

        local = dirs.reshape(-1, 3)[keep] * rng_range[keep, None]
        return SimScan(
            stamp=stamp, pose=self.trajectory.poses(stamp),
            points=local.astype(np.float32), intensity=intensity[keep].astype(np.float32), ring=ring[keep],
            time=self._col_times[column[keep]].astype(np.float32), column=column[keep], label=label[keep],
            dynamic=dynamic[keep], range_true=dist[keep].astype(np.float32))

    def _cast_dynamic(self, times: np.ndarray, origins: np.ndarray, dirs: np.ndarray, dist: np.ndarray,
                      normals: np.ndarray, refl: np.ndarray, label: np.ndarray, dynamic: np.ndarray) -> None:
        """Cast each azimuth block against the moving cars posed at the block's mid time; keep nearer hits."""
        rings = self.sensor.rings
        radii = self._actor_radii
        bounds = np.linspace(0, len(times), _DYNAMIC_BLOCKS + 1).astype(int)
        for b0, b1 in zip(bounds[:-1], bounds[1:]):
            sl = slice(b0 * rings, b1 * rings)
            poses = self.scene.actor_poses(0.5 * (times[b0] + times[b1 - 1]))
            rel = poses[:, :2, 3] - origins[b0 * rings, :2]
            dist_xy = np.linalg.norm(rel, axis=1)
            which = np.flatnonzero(dist_xy <= self.sensor.max_range + radii)
            if len(which) == 0:
                continue
            # Only beams whose bearing falls within a car's angular extent need the second cast.
            half = np.where(dist_xy[which] > radii[which], np.arcsin(np.minimum(radii[which] / dist_xy[which], 1.0)),
                            np.pi) + 0.02
            bearing = np.arctan2(rel[which, 1], rel[which, 0])
            beam = np.arctan2(dirs[sl, 1], dirs[sl, 0])
            gap = np.abs(np.mod(beam[:, None] - bearing[None, :] + np.pi, 2 * np.pi) - np.pi)
            near = (gap <= half[None, :]).any(axis=1)
            if not near.any():
                continue
            mesh: Mesh = self.scene.posed_actors(poses, which)
            caster = RayCaster(mesh)
            d_dyn = np.full(b1 * rings - b0 * rings, np.inf, np.float32)
            f_dyn = np.full(len(d_dyn), -1, np.int32)
            d_dyn[near], f_dyn[near] = caster.cast(origins[sl][near], dirs[sl][near])
            nearer = np.flatnonzero(d_dyn < dist[sl])
            idx = nearer + b0 * rings
            dist[idx] = d_dyn[nearer]
            normals[idx] = caster.normals[f_dyn[nearer]]
            refl[idx] = mesh.reflectivity[f_dyn[nearer]]
            label[idx] = mesh.label[f_dyn[nearer]]
            dynamic[idx] = True

    def _sensor_model(self, dist: np.ndarray, dirs: np.ndarray, normals: np.ndarray, refl: np.ndarray,
                      ring: np.ndarray, body: np.ndarray,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Detection, dropout, range noise and intensity -> (kept mask, measured range, intensity)."""
        sensor = self.sensor
        in_range = (dist >= sensor.min_range) & (dist <= sensor.max_range)
        r = np.where(in_range, dist, 1.0).astype(np.float64)
        cos_inc = np.abs((normals * dirs).sum(axis=1)).clip(0.0, 1.0)
        power = refl * np.sqrt(cos_inc) / r ** 2
        if self.preset.rain is not None:
            power = power * np.exp(-2 * self.preset.rain.attenuation * r)
        threshold = 0.1 / sensor.detect_range_m ** 2
        p_detect = 1.0 - np.exp(-power / threshold)
        dropout = sensor.ring_dropout[ring]
        if self.preset.rain is not None:
            dropout = dropout + self.preset.rain.extra_dropout
        u = rng.random((2, len(dist)))
        keep = in_range & (u[0] < p_detect) & (u[1] >= dropout)
        measured = r + self.noise_sigma * rng.standard_normal(len(dist))
        keep &= measured >= sensor.min_range
        keep &= ~body
        fade = np.exp(-(r / sensor.intensity_falloff_m) ** 1.5)
        raw = refl * sensor.intensity_gain * (0.75 + 0.25 * cos_inc) * fade * sensor.ring_gain[ring] * \
            (1.0 + 0.08 * rng.standard_normal(len(dist)))
        intensity = np.round(np.clip(raw, 0.0, 1.0) * 100.0) / 100.0  # KITTI reflectance steps of 0.01
        return keep, measured, intensity


def simulate_sequence(config: SimConfig) -> Iterator[Frame]:
    """Frames of a simulated sequence, built lazily (the scene is made on the first ``next``)."""
    yield from Simulator(config)


def write_simulation(out: str | os.PathLike, config: SimConfig, fmt: str = "kitti", *, overwrite: bool = False,
                     storage: str = "mcap", progress: bool = True) -> int:
    """Simulate and write a sequence: KITTI layout ``out/sequences/00`` + ``out/poses/00.txt``, or a
    rosbag2 folder ``out`` (PointCloud2 with intensity/ring/time on /points, Odometry ground truth).
    Returns the number of frames written.
    """
    from tqdm import tqdm

    if fmt not in FORMATS:
        raise UserError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    # fail before the scene is built (the writers check again)
    if fmt == "kitti":
        from pointdifformer_ros.datasets.kitti import check_kitti_output

        check_kitti_output(out, "00", overwrite)
    else:
        check_output_dir(out, overwrite)
    sim = Simulator(config)
    frames = tqdm(sim, total=len(sim), unit="scan", desc="simulating", disable=not progress)
    if fmt == "kitti":
        from pointdifformer_ros.datasets.kitti import write_kitti_sequence

        return write_kitti_sequence(out, frames, sequence="00", overwrite=overwrite)
    from pointdifformer_ros.datasets.writers import write_bag

    return write_bag(out, frames, storage=storage, overwrite=overwrite, progress=False)
