"""Classic LiDAR odometry baselines for ``pointdifformer replay --baseline``.

* ``icp``: scan-to-scan GICP (small_gicp) as a :class:`~pointdifformer_ros.odometry.pipeline.Registrar`, so
  it runs through the same :class:`~pointdifformer_ros.odometry.pipeline.OdometryPipeline` as the model;
  the pipeline's preprocessing does the range crop and a 0.5 m voxel grid (see
  :func:`icp_pipeline_config`), small_gicp estimates covariances on the result.
* ``kiss-icp``: KISS-ICP (pip ``kiss-icp``) is scan-to-map with its own preprocessing and motion
  model, so it runs as its own odometry loop on the raw scans (:class:`ScanToMapOdometry`);
  its per-pair relative poses are what replay evaluates.
* ``genz-icp``: GenZ-ICP (pip ``genz-icp``), KISS-ICP's degeneracy-aware fork (point-to-plane and
  point-to-point by planarity), the same loop with its own defaults: the anchor for corridors.
  Its C++ core picks its own thread count (no setting), so its runtime is not single-threaded.

Both run single-threaded by default: multithreaded reductions are not bit-reproducible, and
replay promises the same numbers for the same input.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointdifformer_ros.errors import ScanError
from pointdifformer_ros.geometry import invert
from pointdifformer_ros.odometry.config import PipelineConfig
from pointdifformer_ros.odometry.refinement import sweep_times
from pointdifformer_ros.registration import Registration
from pointdifformer_ros.preprocess import PreprocessConfig

BASELINES = ("icp", "kiss-icp", "genz-icp")


@dataclass(frozen=True)
class IcpConfig:
    """small_gicp scan-to-scan settings (metres). Chosen on the 16 real KITTI scans: 0.5 m voxels
    and a 1 m correspondence gate match 0.25 m voxels in accuracy at half the time."""

    registration_type: str = "GICP"  # or "PLANE_ICP" (point-to-plane), "ICP"
    voxel_size: float = 0.5
    max_correspondence_distance: float = 1.0
    num_neighbors: int = 20  # for covariance / normal estimation
    max_iterations: int = 20
    max_points: int = 20000  # cap after voxelisation (an HDL-64E scan has ~10k 0.5 m voxels)
    constant_velocity: bool = True  # start each alignment from the previous relative motion
    num_threads: int = 1


def icp_pipeline_config(config: IcpConfig = IcpConfig(), base: PreprocessConfig | None = None,
                        seed: int = 0) -> PipelineConfig:
    """Pipeline settings for the ICP baseline: the model's range crop, ICP's voxel grid.

    The pipeline samples exactly ``num_points``; when a scan has fewer voxels it repeats points,
    which small_gicp's voxel grid (the same grid) merges back, so nothing is double-counted.
    """
    base = base or PreprocessConfig()
    pre = PreprocessConfig(min_range=base.min_range, max_range=base.max_range, voxel_size=config.voxel_size,
                           num_points=config.max_points, min_points=base.min_points)
    return PipelineConfig(preprocess=pre, seed=seed, samplings=1, max_time_gap=0.0, reset_on_backwards=False,
                          refinement="none")


class SmallGicpRegistrar:
    """Scan-to-scan (G)ICP registrar. ``encode`` builds the small_gicp cloud + k-d tree once per
    scan; ``register`` aligns the current scan to the previous one."""

    name = "icp"
    num_points = None  # any count

    def __init__(self, config: IcpConfig = IcpConfig()):
        import small_gicp  # optional dependency: imported only when the baseline is chosen

        self._sg = small_gicp
        self.config = config
        self._guess = np.eye(4)

    def encode(self, points: np.ndarray) -> object:
        cloud, tree = self._sg.preprocess_points(
            np.asarray(points, dtype=np.float64), downsampling_resolution=self.config.voxel_size,
            num_neighbors=self.config.num_neighbors, num_threads=self.config.num_threads)
        return cloud, tree

    def register(self, previous: object, current: object) -> Registration:
        (target, tree), (source, _) = previous, current
        c = self.config
        result = self._sg.align(target, source, tree, init_T_target_source=self._guess,
                                registration_type=c.registration_type,
                                max_correspondence_distance=c.max_correspondence_distance,
                                num_threads=c.num_threads, max_iterations=c.max_iterations)
        pose = np.asarray(result.T_target_source, dtype=np.float64)
        valid = bool(np.all(np.isfinite(pose))) and result.num_inliers >= 3
        if valid and c.constant_velocity:
            self._guess = pose
        quality = float(result.num_inliers) / max(source.size(), 1)
        return Registration(pose[:3, :3], pose[:3, 3], min(quality, 1.0), valid)


@dataclass(frozen=True)
class KissConfig:
    """KISS-ICP settings; everything else is KISS-ICP's own default (``load_config(None)``:
    max range 100 m, voxel size max_range / 100)."""

    max_range: float = 100.0
    min_range: float = 0.0
    deskew: bool | None = None  # None: deskew exactly when the scans carry per-point times
    num_threads: int = 1


class ScanToMapOdometry:
    """A scan-to-map odometry package's own loop (KISS-ICP, or its degeneracy-aware fork GenZ-ICP
    with its own defaults): ``step(points, times)`` returns the current scan's pose in the previous
    scan's frame (identity for the first scan)."""

    def __init__(self, name: str = "kiss-icp", config: KissConfig = KissConfig()):
        if name not in ("kiss-icp", "genz-icp"):
            raise ValueError(f"unknown scan-to-map odometry {name!r}")
        self.name = name
        self.config = config
        self._odometry = None
        self._deskew: bool | None = None

    def reset(self) -> None:
        self._odometry = None
        self._deskew = None

    def _start(self, has_times: bool) -> None:
        self._deskew = has_times if self.config.deskew is None else bool(self.config.deskew)
        if self.name == "genz-icp":
            from genz_icp.config import load_config as load_genz
            from genz_icp.genz_icp import GenZICP

            genz = load_genz(None)
            genz.data.deskew = self._deskew
            self._odometry = GenZICP(config=genz)
            return
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP

        cfg = load_config(None)
        cfg.data.max_range = self.config.max_range
        cfg.data.min_range = self.config.min_range
        cfg.mapping.voxel_size = self.config.max_range / 100.0
        cfg.data.deskew = self._deskew
        cfg.registration.max_num_threads = self.config.num_threads
        self._odometry = KissICP(config=cfg)

    def step(self, points: np.ndarray, times: np.ndarray | None = None) -> np.ndarray:
        """Register one raw scan (N, 3); times are per-point seconds (any offset), or None."""
        points = np.asarray(points, dtype=np.float64)
        finite = np.isfinite(points).all(axis=1)
        if finite.sum() < 10:
            raise ScanError(f"scan has {int(finite.sum())} finite points; {self.name} needs more")
        if self._odometry is None:
            self._start(times is not None)
        odo = self._odometry
        stamps = sweep_times(times, finite) if self._deskew else np.zeros(0)
        before = odo.last_pose.copy()
        odo.register_frame(points[finite], stamps)  # the first scan aligns to an empty map: identity
        relative = invert(before) @ odo.last_pose
        if not np.all(np.isfinite(relative)):
            raise ScanError(f"{self.name} returned a non-finite pose")
        return relative


