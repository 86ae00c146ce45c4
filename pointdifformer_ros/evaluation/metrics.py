"""Odometry accuracy and runtime metrics (pure numpy; no ROS, no torch at import).

Conventions (all poses are 4x4 LiDAR poses; a relative motion of pair k is inv(P[k-1]) @ P[k],
the pose of scan k in scan k-1's frame, as the pipeline's ``Registration``):

* Per-component errors, as in the authors' released code (the DCP / VCR-Net / HGNN lineage it
  builds on): translation error e_t = t_est - t_gt per axis, rotation error e_r = Euler angles
  (scipy ``as_euler("zyx", degrees=True)``, i.e. DCP's ``npmat2euler``) of the estimate minus
  those of the ground truth, per angle, wrapped to [-180, 180). MAE = mean(|e|) and
  RMSE = sqrt(mean(e^2)), both over all pairs *and* all three components. These are the
  paper's "relative translation / rotation error MAE / RMSE" and the ``rte_*_cm`` /
  ``rre_*_deg`` keys of ``metrics.json`` (translation in cm).
* Norms (GeoTransformer-style, also used for registration recall): RTE = ||t_est - t_gt||,
  RRE = geodesic angle of R_est^T R_gt (= arccos((tr - 1) / 2), computed as atan2). Reported as the
  extra keys ``rte_norm_*_cm`` and ``rre_geodesic_*_deg``.
* Registration recall: fraction of pairs with RRE < 5 deg and RTE < 2 m (the KITTI thresholds of
  the authors' code), and a strict one with RRE < 1 deg and RTE < 0.3 m.
* KITTI devkit t_rel / r_rel: the devkit's ``calcSequenceErrors`` (see :func:`kitti_devkit_errors`).
* Motion fit (extra keys ``tx_bias_cm``, ``tx_corr``): mean signed forward (x) translation error and
  the correlation of estimated with true forward translation over the pairs. A learned model that
  regresses a typical motion instead of registering shows as a bias and a low correlation even where
  its RMSE looks moderate (``tx_corr`` is None when the true forward motion varies by < 5 cm).
* ATE: RMSE of position residuals after the least-squares SE(3) (no scale) Umeyama alignment of
  the estimated positions to the ground-truth ones.
* Covariance consistency (:func:`covariance_consistency`): NEES e^T S^-1 e of each pair's error
  e = log(T_gt T_est^-1) (a left perturbation, (x, y, z, rx, ry, rz): the published covariance's
  convention) under its covariance S. A calibrated covariance gives a mean of 6 (3 for the
  translation and rotation parts alone) and 95 % of pairs within the chi-square bound; a mean far
  above says the covariance is overconfident, far below underconfident.
"""
from __future__ import annotations

import re
import resource
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from pointdifformer_ros.geometry import invert, se3_log

# The devkit's segment lengths (metres) and first-frame step (frames; "every second" at 10 Hz).
KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP = 10

RECALL_THRESHOLDS = {"rr_5deg_2m": (5.0, 2.0), "rr_1deg_0p3m": (1.0, 0.3)}

# The metrics.json keys every method object carries, in table order.
METRIC_KEYS = (
    "frames", "rte_mae_cm", "rte_rmse_cm", "rre_mae_deg", "rre_rmse_deg", "rr_5deg_2m",
    "rr_1deg_0p3m", "kitti_t_rel_pct", "kitti_r_rel_deg_per_100m", "ate_rmse_m",
    "ms_per_scan_mean", "ms_per_scan_p95", "hz", "peak_mem_mb",
)
TIMING_KEYS = ("ms_per_scan_mean", "ms_per_scan_p95", "hz", "peak_mem_mb", "gpu_peak_mem_mb", "recovery_ms_mean",
               "stages_ms_mean", "ms_by_guess")


def relative_motions(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) absolute poses -> (N-1, 4, 4) consecutive relative motions inv(P[k-1]) @ P[k]."""
    poses = np.asarray(poses, dtype=np.float64)
    return invert(poses[:-1]) @ poses[1:]


def euler_zyx_deg(rotations: np.ndarray) -> np.ndarray:
    """(M, 3, 3) -> (M, 3) Euler angles in degrees, DCP's ``npmat2euler`` (sequence "zyx")."""
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    if len(rotations) == 0:
        return np.zeros((0, 3))
    return Rotation.from_matrix(rotations).as_euler("zyx", degrees=True)


@dataclass
class PairErrors:
    """Per-pair errors of estimated relative motions against ground truth."""

    translation_m: np.ndarray  # (M, 3) t_est - t_gt
    euler_deg: np.ndarray  # (M, 3) wrapped Euler-angle differences (z, y, x)
    rte_m: np.ndarray  # (M,) ||t_est - t_gt||
    rre_deg: np.ndarray  # (M,) geodesic angle between R_est and R_gt

    def __len__(self) -> int:
        return len(self.rte_m)


def pair_errors(estimated: np.ndarray, ground_truth: np.ndarray) -> PairErrors:
    """Errors of (M, 4, 4) estimated relative motions against (M, 4, 4) ground-truth ones."""
    est = np.asarray(estimated, dtype=np.float64).reshape(-1, 4, 4)
    gt = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 4, 4)
    if est.shape != gt.shape:
        raise ValueError(f"{len(est)} estimated vs {len(gt)} ground-truth relative motions")
    dt = est[:, :3, 3] - gt[:, :3, 3]
    de = euler_zyx_deg(est[:, :3, :3]) - euler_zyx_deg(gt[:, :3, :3])
    de = (de + 180.0) % 360.0 - 180.0  # an angle crossing +-180 deg is a small error, not ~360
    r_err = np.swapaxes(est[:, :3, :3], -1, -2) @ gt[:, :3, :3]
    return PairErrors(dt, de, np.linalg.norm(dt, axis=1), np.degrees(geodesic_angle(r_err)))


def geodesic_angle(rotations: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) of (..., 3, 3) matrices: atan2(sin, cos), the same angle as
    arccos((tr - 1) / 2) but accurate for small angles, where arccos loses half the digits."""
    r = np.asarray(rotations, dtype=np.float64)
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    return np.arctan2(np.linalg.norm(vee, axis=-1) / 2.0, cos)


def _mae(x: np.ndarray) -> float | None:
    return float(np.mean(np.abs(x))) if x.size else None


def _rmse(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else None


def pair_metrics(errors: PairErrors) -> dict[str, float | None]:
    """MAE/RMSE (per-component and norms) and registration recall of per-pair errors."""
    t_cm, rte_cm = errors.translation_m * 100.0, errors.rte_m * 100.0
    out: dict[str, float | None] = {
        "rte_mae_cm": _mae(t_cm), "rte_rmse_cm": _rmse(t_cm),
        "rre_mae_deg": _mae(errors.euler_deg), "rre_rmse_deg": _rmse(errors.euler_deg),
        "rte_norm_mae_cm": _mae(rte_cm), "rte_norm_rmse_cm": _rmse(rte_cm),
        "rre_geodesic_mae_deg": _mae(errors.rre_deg), "rre_geodesic_rmse_deg": _rmse(errors.rre_deg),
    }
    for key, (deg, metres) in RECALL_THRESHOLDS.items():
        ok = (errors.rre_deg < deg) & (errors.rte_m < metres)
        out[key] = float(np.mean(ok)) if len(errors) else None
        out[key.replace("rr_", "failures_")] = int(np.sum(~ok))  # pairs off by >= metres or >= deg
    for axis, name in enumerate("xyz"):
        out[f"t{name}_mae_cm"] = _mae(t_cm[:, axis])
    for axis, name in enumerate(("yaw", "pitch", "roll")):  # "zyx" order
        out[f"{name}_mae_deg"] = _mae(errors.euler_deg[:, axis])
    return out


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length (m) at each pose, the devkit's ``trajectoryDistances``."""
    steps = np.linalg.norm(np.diff(np.asarray(poses)[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _last_frame_from_segment_length(dist: np.ndarray, first: int, length: float) -> int:
    """First frame i >= first with dist[i] > dist[first] + length, else -1 (devkit semantics)."""
    later = np.nonzero(dist[first:] > dist[first] + length)[0]
    return int(first + later[0]) if len(later) else -1


def kitti_devkit_errors(gt_poses: np.ndarray, est_poses: np.ndarray,
                        lengths: tuple[float, ...] = KITTI_LENGTHS, step: int = KITTI_STEP) -> np.ndarray:
    """The KITTI odometry devkit's ``calcSequenceErrors``: rows (first_frame, length, r_err, t_err).

    For every first frame 0, step, 2*step, ... and segment length L, the last frame is the first
    frame whose ground-truth path distance exceeds dist[first] + L (segment skipped if none);
    pose_error = inv(inv(E_f) E_l) @ (inv(G_f) G_l); r_err = arccos(clamp((a+b+c-1)/2, -1, 1)) / L
    with a, b, c the diagonal of pose_error's rotation (radians per metre); t_err = ||pose_error
    translation|| / L (metres per metre). Computed in float64 (the devkit uses float32), on the
    poses given (replay passes LiDAR poses; the devkit's are cam0 poses, which changes t_err only
    through the lever arm of the rotation error).
    """
    gt = np.asarray(gt_poses, dtype=np.float64)
    est = np.asarray(est_poses, dtype=np.float64)
    if gt.shape != est.shape:
        raise ValueError(f"{len(est)} estimated vs {len(gt)} ground-truth poses")
    dist = trajectory_distances(gt)
    rows = []
    for first in range(0, len(gt), step):
        for length in lengths:
            last = _last_frame_from_segment_length(dist, first, length)
            if last == -1:
                continue
            delta_gt = invert(gt[first]) @ gt[last]
            delta_est = invert(est[first]) @ est[last]
            err = invert(delta_est) @ delta_gt
            d = 0.5 * (err[0, 0] + err[1, 1] + err[2, 2] - 1.0)
            r_err = np.arccos(max(min(d, 1.0), -1.0))
            t_err = np.linalg.norm(err[:3, 3])
            rows.append((first, length, r_err / length, t_err / length))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4)


def kitti_drift(gt_poses: np.ndarray, est_poses: np.ndarray) -> tuple[float | None, float | None]:
    """(t_rel in %, r_rel in deg per 100 m), averaged over all devkit segments; (None, None) when
    the sequence is shorter than the shortest segment (100 m)."""
    rows = kitti_devkit_errors(gt_poses, est_poses)
    if len(rows) == 0:
        return None, None
    t_rel = float(np.mean(rows[:, 3]) * 100.0)
    r_rel = float(np.degrees(np.mean(rows[:, 2])) * 100.0)
    return t_rel, r_rel


def umeyama_se3(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 rigid transform T (no scale) minimising sum ||target_i - T source_i||^2 (Umeyama 1991)."""
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    cov = (dst - mu_d).T @ (src - mu_s) / len(src)
    u, _, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:  # reflection -> closest proper rotation
        s[2, 2] = -1.0
    rot = u @ s @ vt
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = mu_d - rot @ mu_s
    return pose


def ate_rmse(gt_poses: np.ndarray, est_poses: np.ndarray) -> float | None:
    """Absolute trajectory error (m): RMSE of position residuals after SE(3) alignment."""
    gt = np.asarray(gt_poses, dtype=np.float64)[:, :3, 3]
    est = np.asarray(est_poses, dtype=np.float64)[:, :3, 3]
    if len(gt) < 2:
        return None
    align = umeyama_se3(est, gt)
    residual = gt - (est @ align[:3, :3].T + align[:3, 3])
    return float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1))))


def runtime_stats(ms_per_scan: np.ndarray, peak_mem_mb: float | None = None) -> dict[str, float | None]:
    """Mean and 95th-percentile (linear interpolation) latency, rate in Hz, peak memory."""
    ms = np.asarray(ms_per_scan, dtype=np.float64)
    if ms.size == 0:
        return {"ms_per_scan_mean": None, "ms_per_scan_p95": None, "hz": None, "peak_mem_mb": peak_mem_mb}
    mean = float(ms.mean())
    return {"ms_per_scan_mean": mean, "ms_per_scan_p95": float(np.percentile(ms, 95)),
            "hz": 1000.0 / mean if mean > 0 else None, "peak_mem_mb": peak_mem_mb}


def evaluate(gt_poses: np.ndarray, est_poses: np.ndarray) -> dict[str, float | int | None]:
    """All accuracy metrics of one method on one sequence (no runtime keys): per-pair errors of
    the consecutive relative motions, KITTI devkit drift and ATE. Both (N, 4, 4), same frames."""
    gt_poses = np.asarray(gt_poses, dtype=np.float64)
    est_poses = np.asarray(est_poses, dtype=np.float64)
    if gt_poses.shape != est_poses.shape or gt_poses.ndim != 3 or gt_poses.shape[1:] != (4, 4):
        raise ValueError(f"pose arrays must both be (N, 4, 4); got {gt_poses.shape} and {est_poses.shape}")
    est_rel, gt_rel = relative_motions(est_poses), relative_motions(gt_poses)
    out: dict[str, float | int | None] = {"frames": int(len(gt_poses))}
    out.update(pair_metrics(pair_errors(est_rel, gt_rel)))
    out["kitti_t_rel_pct"], out["kitti_r_rel_deg_per_100m"] = kitti_drift(gt_poses, est_poses)
    out["ate_rmse_m"] = ate_rmse(gt_poses, est_poses)
    out.update(motion_fit(est_rel, gt_rel))
    out["pairs"] = int(len(est_rel))
    return out


def motion_fit(est_rel: np.ndarray, gt_rel: np.ndarray) -> dict[str, float | None]:
    """tx_bias_cm and tx_corr of relative motions (K, 4, 4); see the module docstring."""
    est_x, gt_x = est_rel[:, 0, 3], gt_rel[:, 0, 3]
    if not len(gt_x):
        return {"tx_bias_cm": None, "tx_corr": None}
    corr = None
    if gt_x.std() > 0.05 and est_x.std() > 0:  # > 5 cm spread, else the correlation measures noise
        corr = float(np.corrcoef(est_x, gt_x)[0, 1])
    return {"tx_bias_cm": float(np.mean(est_x - gt_x) * 100.0), "tx_corr": corr}


def covariance_consistency(est_rel: np.ndarray, gt_rel: np.ndarray,
                           covariances: np.ndarray) -> dict[str, float | int | None]:
    """NEES of relative motions (K, 4, 4) under their covariances (K, 6, 6); see the module docstring."""
    keys = ("nees_mean", "nees_within_95", "nees_translation_mean", "nees_rotation_mean")
    if not len(est_rel):
        return {**{k: None for k in keys}, "pairs": 0}
    errors = np.stack([se3_log(g @ invert(e)) for e, g in zip(est_rel, gt_rel)])

    def nees(part: slice) -> np.ndarray:
        block = covariances[:, part, part]
        return np.einsum("ki,ki->k", errors[:, part], np.linalg.solve(block, errors[:, part, None])[..., 0])

    full = nees(slice(0, 6))
    return {"nees_mean": float(full.mean()), "nees_within_95": float(np.mean(full <= chi2.ppf(0.95, 6))),
            "nees_translation_mean": float(nees(slice(0, 3)).mean()),
            "nees_rotation_mean": float(nees(slice(3, 6)).mean()), "pairs": int(len(full))}


class PeakMemory:
    """Peak memory while a block runs: resident set size of the process (MB) and, when torch has
    CUDA initialised, the peak CUDA allocation (MB).

    On Linux the RSS high-water mark is reset on entry (/proc/self/clear_refs), so each block gets
    its own peak; elsewhere it falls back to the process-lifetime ``ru_maxrss``.
    """

    def __init__(self, cuda: bool = False):
        self.cuda = cuda
        self.peak_mb: float | None = None
        self.gpu_peak_mb: float | None = None

    def __enter__(self) -> "PeakMemory":
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            pass
        if self.cuda:
            import torch
            torch.cuda.reset_peak_memory_stats()
        return self

    def __exit__(self, *exc: object) -> None:
        self.peak_mb = _peak_rss_mb()
        if self.cuda:
            import torch
            self.gpu_peak_mb = torch.cuda.max_memory_allocated() / 2**20


def _peak_rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            match = re.search(r"VmHWM:\s+(\d+)\s+kB", f.read())
        if match:
            return int(match.group(1)) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux
