"""Scan-to-map refinement: the model proposes, the map refines.

Built from kiss-icp's own components (voxel hash map, ``align_points_to_map``, adaptive threshold,
deskew, voxel grids) and small_gicp (a wide-basin scan-to-scan GICP step, its Hessian, a k-d tree).
Per scan:

1. ``prepare``: deskew with the current velocity over the scan's time span (to the header stamp's
   time), KISS-ICP's two voxel grids; ``index``: a small_gicp cloud and k-d tree (the fit score's
   target for the next scan);
2. ``fine``: KISS-ICP's scan-to-map alignment from an initial guess, behind its adaptive 3-sigma
   gate, then the fit check; ``linearise``: the GICP normal equations at its result, summed over the
   fit score's probe points (a fifth of the cloud, scaled to its size: the covariance's source);
3. ``coarse`` (when the guesses disagree or fit poorly): from one initial guess, scan-to-scan GICP
   against the last accepted scan with a wide gate (``coarse_gates``): the first step must admit
   the model's error; ``fine`` follows from the best. Only this step needs every point's covariance
   (``complete``, built when first needed);
4. ``accept``: the scan goes into the map at its pose (a wrong pose would corrupt the map for
   every later scan, so only a checked one does).

Fit score (:meth:`MapRefiner.fit`): the fraction of the scan's points whose nearest neighbour in the
last accepted scan lies within ``fit_distance`` after alignment. The gate is tight on purpose: a
wrong local minimum still finds many partners within a metre (walls slide along walls), few within
a quarter of one.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.geometry import (adjoint, invert, nearest_rotation, se3_exp, se3_log, skew, smallest_eigenvectors,
                                         transform_points)
from pointdifformer_ros.optional import require


MAX_THREADS = 256  # of num_threads and covariance_threads


@dataclass(frozen=True)
class RefinementConfig:
    """Refinement settings (metres, seconds). The map side is KISS-ICP's defaults."""

    max_range: float = 100.0
    min_range: float = 0.0
    deskew: bool = True  # when the scan carries per-point times
    max_points_per_voxel: int = 20
    initial_threshold: float = 2.0  # KISS-ICP's adaptive threshold before any motion is seen
    min_motion_threshold: float = 0.1
    coarse_voxel_size: float = 0.5  # small_gicp cloud (also KISS-ICP's frame_downsample grid)
    # GICP gates of the coarse steps (m). One 1.5 m step: (3.0, 1.0) failed 1 pair of the held-out
    # drive with --drop-frames 10 and 1 with --knocks 22.5,2.5,0.5 --drop-frames 5, where (1.5,) failed none
    coarse_gates: tuple[float, ...] = (1.5,)
    coarse_iterations: int = 30
    num_neighbors: int = 20  # for the GICP covariances (10 saved 11 ms a scan but failed 2 more held-out pairs)
    # the covariance's GICP normal equations are summed over about this many of the fit score's probe points
    # and scaled to the cloud
    linearise_points: int = 500
    fit_distance: float = 0.25  # tight inlier gate of the fit score
    min_fit: float = 0.3  # below it no candidate fits (right alignments score 0.35-0.7 by overlap, wrong ones 0.2-0.3)
    same_basin_m: float = 0.4  # two poses closer than this and same_basin_deg lie in one basin
    same_basin_deg: float = 3.0
    # the model confirms KISS-ICP's step when its guess lies within the refinement's basin of it
    # (1 m, 5 deg: GICP from the guess would land there too); otherwise every guess is refined
    confirm_m: float = 1.0
    confirm_deg: float = 5.0
    ambiguity: float = 0.05  # candidates within this fit of the best inflate the covariance
    tie: float = 0.02  # candidates within this fit of the best tie: the velocity guess wins
    # ICP's Hessian is overconfident: scaled so that its standard deviations match the errors
    # measured on simulated drives (x100 in variance, x10 in std), plus a floor
    hessian_scale: float = 100.0
    variance_floor_m: float = 0.02
    variance_floor_rad: float = 0.002
    # threads of KISS-ICP's registration and of small_gicp's trees, searches and coarse steps. 1 (the
    # default) leaves the other core to the model process and gives the same poses on every run; more
    # are faster where cores are free (initial_guess velocity, a model on a GPU, a many-core computer),
    # but their reductions move the poses in the last bits between runs. KISS-ICP's limit is per process:
    # the first registration made sets it for every later one (a replay's KISS-ICP baseline included)
    num_threads: int = 1
    # threads of small_gicp's covariance estimation for the coarse step, which runs once the model has
    # finished (its core is free): each point's covariance is computed alone, so the result is the same
    # on any count (tested)
    covariance_threads: int = 2

    def same_basin(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether two relative poses are close enough for one refinement to serve both."""
        return agree(a, b, self.same_basin_m, self.same_basin_deg)

    def confirms(self, guess: np.ndarray, refined: np.ndarray) -> bool:
        """Whether a guess lies within the refinement's basin of a refined pose."""
        return agree(guess, refined, self.confirm_m, self.confirm_deg)

    def __post_init__(self) -> None:
        if not 0 <= self.min_range < self.max_range:
            raise UserError(f"refinement: need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")
        for name in ("coarse_voxel_size", "fit_distance", "same_basin_m", "same_basin_deg", "confirm_m", "confirm_deg"):
            if not getattr(self, name) > 0:
                raise UserError(f"refinement.{name} must be > 0, got {getattr(self, name)}")
        for name in ("num_threads", "covariance_threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_THREADS:
                raise UserError(f"refinement.{name} must be an integer in [1, {MAX_THREADS}], got {value!r}")
        if not self.coarse_gates or not all(g > 0 for g in self.coarse_gates):
            raise UserError(f"refinement.coarse_gates must be positive distances, got {self.coarse_gates}")
        if not 0 <= self.min_fit <= 1:
            raise UserError(f"refinement.min_fit must be in [0, 1], got {self.min_fit}")


@dataclass
class PreparedScan:
    """One scan ready for refinement (all float64, LiDAR frame)."""

    frame: np.ndarray  # deskewed, range-cropped
    map_points: np.ndarray  # KISS-ICP frame_downsample: what goes into the map
    source: np.ndarray  # KISS-ICP source grid: what is aligned to the map
    cloud_points: np.ndarray  # the GICP cloud's points
    probe: np.ndarray  # subset of cloud points for the fit score
    deskewed: bool = False  # motion-corrected with a nonzero velocity
    cloud: object = None  # small_gicp.PointCloud over cloud_points (MapRefiner.index)
    tree: object = None  # small_gicp.KdTree over cloud
    covariances: bool = False  # cloud carries every point's covariance (MapRefiner.complete)
    sparse: object = None  # small_gicp.PointCloud over a coarser grid, with covariances (MapRefiner.sparse)
    probe_covariances: np.ndarray | None = None  # (len(probe), 3, 3), for the linearisation


@dataclass
class Alignment:
    """A relative pose (current scan in the previous scan's frame), how well it fits, and the GICP
    normal equations at it (for the covariance)."""

    relative: np.ndarray
    fit: float
    candidate: str
    hessian: np.ndarray | None = None  # GICP H, right perturbation, order (rx, ry, rz, x, y, z)
    error: float = 0.0
    inliers: int = 0


def require_libraries() -> None:
    """Fail early, with the install command, when kiss-icp or small_gicp is missing."""
    for module in ("kiss_icp", "small_gicp"):
        require(module, "the map refinement (refinement: map; refinement: none runs the model alone)")


def sweep_times(times: np.ndarray | None, keep: np.ndarray) -> np.ndarray:
    """Per-point times for kiss-icp's deskew (which normalises them to their span), or an empty
    array (no deskew) when there are none or they span nothing or more than a second. A point
    without a time is taken at mid-sweep."""
    if times is None:
        return np.zeros(0)
    stamps = np.array(times, dtype=np.float64)[keep]
    known = np.isfinite(stamps)
    if not known.any():
        return np.zeros(0)
    stamps[~known] = np.median(stamps[known])
    return stamps if 0 < np.ptp(stamps) < 1.0 else np.zeros(0)


# small_gicp's covariance of a point: its neighbourhood's principal axes, with the variance of a plane
# (1e-3) along the normal and 1 along the other two
PLANE_NORMAL_VARIANCE = 1e-3


def plane_covariances(points: np.ndarray, tree: object, queries: np.ndarray, k: int,
                      threads: int = 1) -> np.ndarray:
    """small_gicp's point covariances (``estimate_covariances``) at ``queries`` (m, 3) -> (m, 3, 3), from
    each query's ``k`` nearest ``points`` (``tree`` over them; a query that is one of the points is among
    its own neighbours, as there). The search runs on ``threads`` (the same result on any count)."""
    index, _ = tree.batch_knn_search(queries, k, num_threads=threads)
    neighbours = points[np.asarray(index, dtype=np.int64)]
    centred = neighbours - neighbours.mean(axis=1, keepdims=True)
    normal = smallest_eigenvectors(np.matmul(centred.transpose(0, 2, 1), centred))
    return np.eye(3) - (1.0 - PLANE_NORMAL_VARIANCE) * normal[:, :, None] * normal[:, None, :]


def gicp_normal_equations(source: np.ndarray, source_covariances: np.ndarray, target: np.ndarray,
                          target_tree: object, pose: np.ndarray, gate: float,
                          k: int, threads: int = 1) -> tuple[np.ndarray, float, int]:
    """small_gicp's GICP linearisation at ``pose`` (target <- source): the Hessian H (right perturbation,
    order rx, ry, rz, x, y, z), the error sum(r^T W r) / 2 and the inlier count, over the source points whose
    nearest target point lies within ``gate``; W = (C_target + R C_source R^T)^-1, the target's covariances
    from its ``k`` nearest neighbours; the searches run on ``threads``."""
    rotation = pose[:3, :3]
    moved = transform_points(pose, source)
    index, sq = target_tree.batch_nearest_neighbor_search(moved, num_threads=threads)
    inlier = np.asarray(sq) < gate * gate
    points, partners = source[inlier], target[np.asarray(index, dtype=np.int64)[inlier]]
    m = len(points)
    if m == 0:
        return np.zeros((6, 6)), 0.0, 0
    combined = plane_covariances(target, target_tree, partners, k, threads) + rotation @ source_covariances[inlier] @ rotation.T
    weight = np.linalg.inv(combined)
    residual = partners - moved[inlier]
    jacobian = np.empty((m, 3, 6))
    jacobian[:, :, :3] = rotation @ skew(points)  # d(R p + t) / d(rotation), right perturbation
    jacobian[:, :, 3:] = -rotation
    weighted = np.matmul(jacobian.transpose(0, 2, 1), weight)  # (m, 6, 3)
    hessian = weighted.transpose(1, 0, 2).reshape(6, 3 * m) @ jacobian.reshape(3 * m, 6)
    error = 0.5 * float(np.einsum("ma,mab,mb->", residual, weight, residual))
    return 0.5 * (hessian + hessian.T), error, m


def agree(a: np.ndarray, b: np.ndarray, metres: float, degrees: float) -> bool:
    """True when two poses differ by less than ``metres`` and ``degrees``."""
    d = invert(a) @ b
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1.0, 1.0)))
    return bool(np.linalg.norm(d[:3, 3]) < metres and angle < degrees)


class MapRefiner:
    """Scan-to-map refinement state: the local map, the last accepted scan, pose and velocity."""

    def __init__(self, config: RefinementConfig | None = None):
        require_libraries()
        import small_gicp
        from kiss_icp.config import load_config
        from kiss_icp.mapping import get_voxel_hash_map
        from kiss_icp.preprocess import get_preprocessor
        from kiss_icp.registration import get_registration
        from kiss_icp.threshold import get_threshold_estimator
        from kiss_icp.voxelization import voxel_down_sample

        self.config = c = config or RefinementConfig()
        kiss = load_config(None)
        kiss.data.max_range, kiss.data.min_range, kiss.data.deskew = c.max_range, c.min_range, c.deskew
        kiss.mapping.voxel_size = c.max_range / 100.0
        kiss.mapping.max_points_per_voxel = c.max_points_per_voxel
        kiss.adaptive_threshold.initial_threshold = c.initial_threshold
        kiss.adaptive_threshold.min_motion_th = c.min_motion_threshold
        kiss.registration.max_num_threads = c.num_threads
        self._kiss = kiss
        self._sg = small_gicp
        self._voxel_down_sample = voxel_down_sample
        self._preprocessor = get_preprocessor(kiss)
        self._registration = get_registration(kiss)
        self._new_map = lambda: get_voxel_hash_map(kiss)
        self._new_threshold = lambda: get_threshold_estimator(kiss)
        self.reset()

    def reset(self) -> None:
        """Empty map, pose at identity, no velocity."""
        self.map = self._new_map()
        self.threshold = self._new_threshold()
        self.pose = np.eye(4)
        self.velocity = np.zeros(6)  # body twist (v, w) per second, from the last accepted pair
        self.deskew_velocity = np.zeros(6)  # the velocity, when that pair moved smoothly
        self.previous: PreparedScan | None = None

    # ---------------------------------------------------------------- per scan

    def prepare(self, points: np.ndarray, times: np.ndarray | None, velocity: np.ndarray,
                index: bool = True) -> PreparedScan:
        """Deskew (with ``velocity``, a body twist per second) and voxelise one raw scan (N, 3), and
        unless ``index`` is False build its GICP cloud and k-d tree (:meth:`index`). Changes no state."""
        c = self.config
        points = np.asarray(points, dtype=np.float64)[:, :3]
        finite = np.isfinite(points).all(axis=1)
        points = points[finite]
        stamps = sweep_times(times, finite) if c.deskew else np.zeros(0)
        motion = se3_exp(velocity * float(np.ptp(stamps))) if stamps.size else np.eye(4)
        frame = self._preprocessor.preprocess(points, stamps, motion)
        if stamps.size and np.any(velocity):
            # kiss-icp deskews to the sweep's last point; the times are relative to the header stamp,
            # so this moves the scan to the stamp's frame: the pose published with a stamp is the
            # pose at that stamp, whether the driver stamps the sweep's start, middle or end
            frame = transform_points(se3_exp(velocity * float(stamps.max())), frame)
        voxel = self._kiss.mapping.voxel_size
        map_points = self._voxel_down_sample(frame, voxel * 0.5)
        source = self._voxel_down_sample(map_points, voxel * 1.5)
        # KISS-ICP's frame_downsample grid (voxel / 2) doubles as the GICP cloud at the default sizes
        same = abs(voxel * 0.5 - c.coarse_voxel_size) < 1e-9
        cloud_points = map_points if same else self._voxel_down_sample(frame, c.coarse_voxel_size)
        if len(cloud_points) < 3 * c.num_neighbors or len(source) < 10:
            raise ScanError(f"scan has {len(cloud_points)} points after {c.coarse_voxel_size} m voxels "
                            f"in [{c.min_range}, {c.max_range}] m; too few to refine")
        probe = cloud_points[:: max(1, len(cloud_points) // 2000)]
        scan = PreparedScan(frame, map_points, source, cloud_points, probe, bool(stamps.size and np.any(velocity)))
        return self.index(scan) if index else scan

    def index(self, scan: PreparedScan) -> PreparedScan:
        """Build ``scan``'s small_gicp cloud and k-d tree (once). Returns ``scan``."""
        if scan.cloud is None:
            scan.cloud = self._sg.PointCloud(scan.cloud_points)
            scan.tree = self._sg.KdTree(scan.cloud, num_threads=self.config.num_threads)
        return scan

    def complete(self, scan: PreparedScan, threads: int | None = None) -> PreparedScan:
        """Index ``scan`` and give its cloud every point's covariance, for the coarse step (once; on
        ``threads``, default ``covariance_threads``: the same result on any count). Returns ``scan``."""
        self.index(scan)
        if not scan.covariances:
            c = self.config
            self._sg.estimate_covariances(scan.cloud, scan.tree, num_neighbors=c.num_neighbors,
                                          num_threads=threads or c.covariance_threads)
            scan.covariances = True
        return scan

    def predict(self, dt: float) -> np.ndarray:
        """Constant-velocity prediction of the relative motion over ``dt`` seconds."""
        return se3_exp(self.velocity * dt)

    def coarse(self, scan: PreparedScan, guess: np.ndarray, candidate: str,
               gates: tuple[float, ...] | None = None, sparse: bool = False) -> Alignment:
        """Wide-gate scan-to-scan GICP from ``guess`` (relative to the last accepted scan), through
        ``gates`` (default ``coarse_gates``), of the scan's cloud or, ``sparse``, of that cloud on a grid twice
        as coarse (:meth:`sparse`: for the recovery's many guesses), its normal equations scaled to the cloud."""
        c = self.config
        assert self.previous is not None
        self.complete(self.previous)
        source = self.sparse(scan) if sparse else self.complete(scan).cloud
        start = nearest_rotation(guess)
        for gate in gates or c.coarse_gates:  # coarse to fine: the first gate admits the guess's error
            result = self._sg.align(self.previous.cloud, source, self.previous.tree, init_T_target_source=start,
                                    registration_type="GICP", max_correspondence_distance=gate,
                                    max_iterations=c.coarse_iterations, num_threads=c.num_threads)
            start = np.asarray(result.T_target_source, dtype=np.float64)
        relative = start
        if not np.isfinite(relative).all():
            return Alignment(nearest_rotation(guess), 0.0, candidate)
        ratio = len(scan.cloud_points) / source.size()
        return Alignment(relative, self.fit(scan, relative), candidate, np.asarray(result.H, dtype=np.float64) * ratio,
                         float(result.error) * ratio, int(round(result.num_inliers * ratio)))

    def sparse(self, scan: PreparedScan) -> object:
        """``scan``'s cloud on a grid twice as coarse, with its covariances (built once): the source of the
        coarse steps, a third to a quarter of the points, as many times faster."""
        if scan.sparse is None:
            c = self.config
            scan.sparse = self._sg.PointCloud(self._voxel_down_sample(scan.cloud_points, 2 * c.coarse_voxel_size))
            tree = self._sg.KdTree(scan.sparse, num_threads=c.num_threads)
            self._sg.estimate_covariances(scan.sparse, tree, num_neighbors=c.num_neighbors,
                                          num_threads=c.covariance_threads)
        return scan.sparse

    def shifted(self, scan: PreparedScan, around: Alignment, shift_m: float, candidate: str) -> list[Alignment]:
        """Sparse coarse from ``around`` moved ``shift_m`` along +-x and +-y of the previous scan's frame: a wrong
        local minimum (walls sliding along walls) can hold a coarse result a metre from the truth, out of
        reach of one gate; one of these starts lies within it."""
        alignments = []
        for axis, sign in ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)):
            start = around.relative.copy()
            start[axis, 3] += sign * shift_m
            alignments.append(self.coarse(scan, start, candidate, sparse=True))
        return alignments

    def linearise(self, scan: PreparedScan, alignment: Alignment) -> Alignment:
        """``alignment`` with the GICP normal equations at its pose (the pose stays) against the last
        accepted scan, behind the last coarse gate: summed over the probe points and scaled to the
        cloud's size (the probe is every n-th cloud point; every point's covariance and small_gicp's
        linearisation cost ~27-31 ms a scan, this ~18)."""
        c = self.config
        previous = self.previous
        assert previous is not None
        self.index(scan)
        points = scan.probe[:: max(1, len(scan.probe) // c.linearise_points)]
        if scan.probe_covariances is None:
            scan.probe_covariances = plane_covariances(scan.cloud_points, scan.tree, points, c.num_neighbors,
                                                       c.num_threads)
        hessian, error, inliers = gicp_normal_equations(points, scan.probe_covariances, previous.cloud_points,
                                                        previous.tree, nearest_rotation(alignment.relative),
                                                        c.coarse_gates[-1], c.num_neighbors, c.num_threads)
        ratio = len(scan.cloud_points) / len(points)
        return dataclasses.replace(alignment, hessian=hessian * ratio, error=error * ratio,
                                   inliers=int(round(inliers * ratio)))

    def fit(self, scan: PreparedScan, relative: np.ndarray, stride: int = 1) -> float:
        """Fit score of ``relative`` (see the module docstring), on every ``stride``-th probe point."""
        assert self.previous is not None
        moved = transform_points(relative, scan.probe[::stride])
        _, sq = self.previous.tree.batch_nearest_neighbor_search(moved, num_threads=self.config.num_threads)
        sq = np.asarray(sq, dtype=np.float64)
        return float(np.mean(sq < self.config.fit_distance ** 2))

    def fine(self, scan: PreparedScan, coarse: Alignment) -> Alignment:
        """KISS-ICP's scan-to-map alignment from a coarse result (keeps the coarse normal equations)."""
        guess = self.pose @ coarse.relative
        sigma = self.threshold.get_threshold()
        pose = self._registration.align_points_to_map(points=scan.source, voxel_map=self.map,
                                                      initial_guess=nearest_rotation(guess),
                                                      max_correspondance_distance=3 * sigma, kernel=sigma)
        relative = invert(self.pose) @ np.asarray(pose, dtype=np.float64)
        if not np.isfinite(relative).all():
            return coarse
        return Alignment(relative, self.fit(scan, relative), coarse.candidate, coarse.hessian, coarse.error,
                         coarse.inliers)

    def covariance(self, chosen: Alignment, others: list[Alignment]) -> tuple[np.ndarray, float]:
        """6x6 covariance (x, y, z, rx, ry, rz) of the chosen relative pose in the previous scan's
        frame, and the condition number of its translation part (how unevenly the geometry
        constrains the three directions: replay medians 9 in streets, 94 on a highway, 166 in a corridor).

        The GICP Hessian (at the coarse estimate, centimetres away), scaled by the reduced
        chi-square of its residuals and by ``hessian_scale``, plus a floor, plus the spread of the
        candidates that fit about as well as the chosen one (the data cannot tell them apart).
        """
        c = self.config
        right = np.eye(6) * 1e6  # no usable normal equations: unknown
        if chosen.hessian is not None and chosen.inliers >= 6:
            order = [3, 4, 5, 0, 1, 2]
            h = chosen.hessian[np.ix_(order, order)]
            scale = max(2.0 * chosen.error / max(3 * chosen.inliers - 6, 1), 1e-12) * c.hessian_scale
            inverse = np.linalg.pinv(h, rcond=1e-12, hermitian=True) * scale
            if np.isfinite(inverse).all():
                right = inverse
        eig = np.linalg.eigvalsh(right[:3, :3])
        condition = float(eig[-1] / max(eig[0], 1e-300))
        ad = adjoint(chosen.relative)  # right perturbation in the current frame -> left in the previous
        cov = ad @ right @ ad.T
        cov += np.diag([c.variance_floor_m ** 2] * 3 + [c.variance_floor_rad ** 2] * 3)
        for other in others:
            if other.fit >= chosen.fit - c.ambiguity:
                d = se3_log(other.relative @ invert(chosen.relative))
                cov += np.outer(d, d)
        return 0.5 * (cov + cov.T), condition

    def accept(self, scan: PreparedScan, relative: np.ndarray, dt: float | None, prediction: np.ndarray,
               smooth: bool = True) -> None:
        """Commit a checked scan: pose, velocity, adaptive threshold, map, previous scan. ``smooth``:
        the motion agreed with the constant-velocity prediction; only such a motion deskews the next
        scan (an abrupt one, a knock, would smear it by metres)."""
        new_pose = self.pose @ relative
        if self.previous is not None:
            # KISS-ICP's model deviation: the estimate against the constant-velocity prediction
            self.threshold.update_model_deviation(invert(self.pose @ prediction) @ new_pose)
            if dt is not None and dt > 0:
                self.velocity = se3_log(relative) / dt
                self.deskew_velocity = self.velocity if smooth else np.zeros(6)
        self.pose = nearest_rotation(new_pose)
        self.map.update(scan.map_points, self.pose)
        self.previous = self.index(scan)

    def restart_map(self, scan: PreparedScan, relative: np.ndarray) -> None:
        """No candidate fit: keep the pose continuous (REP-105) but rebuild the map from this scan."""
        self.pose = nearest_rotation(self.pose @ relative)
        self.map = self._new_map()
        self.threshold = self._new_threshold()
        self.velocity = np.zeros(6)
        self.deskew_velocity = np.zeros(6)
        self.map.update(scan.map_points, self.pose)
        self.previous = self.index(scan)
