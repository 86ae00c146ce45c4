"""The scan -> pose pipeline shared by the ROS node and the replay tool.

The model proposes, the map refines. Per scan: the model samples, encodes (once per scan, cached)
and registers against the previous scan, in its own process; meanwhile KISS-ICP's step runs from a
time-aware constant-velocity prediction. When the model's estimate confirms that step it is kept;
otherwise both guesses are refined coarse to fine (:mod:`.refinement`) and the best fit wins. The
pose and its covariance accumulate. ``refinement: none`` is the paper's model alone.
Nothing here imports ROS, so offline replay and the live node run the exact same code.

With ``samplings`` K > 1 each scan is sampled K times (seeds seed .. seed + K - 1) and the K pairwise
registrations are averaged: most of a learned model's per-pair error comes from which N points the
random sampling happened to keep, and that part averages out (K times the model's cost).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.geometry import adjoint, invert
from pointdifformer_ros.model.worker import LocalModel, ModelProcess, ModelProcessError, PendingStep, register_threads
from pointdifformer_ros.odometry.choice import best_alignment, guesses_agree, mirror_twin
from pointdifformer_ros.odometry.config import PipelineConfig
from pointdifformer_ros.odometry.refinement import Alignment, MapRefiner, PreparedScan
from pointdifformer_ros.registration import Registrar

LOG = logging.getLogger(__name__)
# The odometry frame is the chain's first scan, so its pose is exact; a tiny variance keeps the
# accumulated covariance positive definite, as downstream filters require.
ORIGIN_VARIANCE = 1e-9


@dataclass
class StepResult:
    stamp: float
    relative: np.ndarray  # (4, 4) current scan in previous scan's frame (identity on the first scan)
    pose: np.ndarray  # (4, 4) current scan in the odometry frame (first scan of the chain)
    quality: float  # in [0, 1]: the fit score with refinement, the model's quality without
    first: bool  # first scan of a chain (after start or a reset)
    event: str | None = None  # why the chain was reset or the map rebuilt, if it was
    timings_ms: dict[str, float] = field(default_factory=dict)
    dt: float | None = None  # seconds since the previous accepted scan (None on a chain's first)
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))  # of relative, previous frame
    pose_covariance: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))  # of pose, odometry frame
    candidate: str = "first"  # which initial guess won: model, velocity, model+velocity, recovery, fallback
    model_relative: np.ndarray | None = None  # the model's own estimate of relative (None if not run)
    degenerate: bool = False  # the geometry leaves a translation direction poorly constrained
    condition: float | None = None  # condition number of the translation covariance (refinement only)


@dataclass
class PipelineStats:
    """Counters since construction (diagnostics, replay's metrics.json)."""

    candidates: dict[str, int] = field(default_factory=dict)
    resets: int = 0  # chain resets (time jumps, stamps going backwards)
    map_restarts: int = 0  # no candidate fitted: map rebuilt from the scan
    recoveries: int = 0  # yaw-hypothesis recovery runs
    recovery_ms: float = 0.0
    mirrors: int = 0  # recoveries refused: mirror solutions fitted alike (a symmetric scene)
    recoveries_cut: int = 0  # recoveries stopped short by recovery_time_limit
    model_restarts: int = 0  # the model process stopped and was started again
    degenerate: int = 0


class OdometryPipeline:
    """Stateful odometry over a stream of scans. Each scan is encoded exactly once.

    With ``refinement: map`` the model's registration and a constant-velocity prediction are
    initial guesses for :class:`~pointdifformer_ros.odometry.refinement.MapRefiner`. With a model
    file and ``model_process`` the model runs in its own process while KISS-ICP's step runs here (a
    thread would not do: the C++ parts hold the GIL). Nothing changes unless the scan is accepted:
    a scan that raises ScanError leaves the chain as it was. ``close()`` stops the model process.
    """

    def __init__(self, registrar: Registrar | None, config: PipelineConfig | None = None):
        self.config = config or PipelineConfig()
        if registrar is None and self.config.uses_model:
            raise UserError("this pipeline configuration needs a model (initial_guess velocity runs without one)")
        self.registrar = registrar
        self.refiner = MapRefiner(self.config.refine) if self.config.refinement == "map" else None
        self._model = self._executor(registrar) if self.config.uses_model else None
        self.stats = PipelineStats()
        self.reset()

    def _executor(self, registrar: Registrar | None) -> LocalModel | ModelProcess | None:
        if registrar is None:
            return None
        from pointdifformer_ros.model.runtime import ModelRegistrar

        if self.config.model_process and self.refiner is not None and isinstance(registrar, ModelRegistrar):
            threads = register_threads(self.config.model_register_threads, registrar.device, registrar.precision,
                                       registrar.num_points)
            return ModelProcess(str(registrar.path), registrar.device, registrar.precision, self.config.model_threads,
                                threads)
        if isinstance(registrar, ModelRegistrar):
            registrar.load()  # here, at startup: a file that cannot be loaded fails now, not on the first scan
        return LocalModel(registrar)

    def close(self) -> None:
        """Stop the model process, if one runs."""
        if self._model is not None:
            self._model.close()

    def reset(self) -> None:
        """Forget the previous scan and the map; restart the pose at identity."""
        self._previous: list[object] | None = None
        self._previous_stamp: float | None = None
        self._pose = np.eye(4)
        self._pose_covariance = np.eye(6) * ORIGIN_VARIANCE
        if self.refiner is not None:
            self.refiner.reset()

    @property
    def pose(self) -> np.ndarray:
        return self._pose.copy()

    def process(self, stamp: float, points: np.ndarray, times: np.ndarray | None = None) -> StepResult:
        """Run one scan (times: per-point seconds, any offset, for deskew). Raises ScanError (chain
        untouched) when the scan cannot be used."""
        event = self._check_stamp(stamp)
        first = event is not None or self._previous_stamp is None
        if not first and self._previous is None and (self.refiner is None or self.config.initial_guess == "model"):
            event, first = "the model's encodings were lost (its process was restarted); odometry reset", True
        dt = None if first else stamp - self._previous_stamp  # type: ignore[operator]
        timings: dict[str, float] = {}
        if self.refiner is None:
            encoded, model_rel, quality = self._model_result(self._start_model(points, first), timings)
            if first:
                return self._commit(stamp, event, encoded, np.eye(4), 1.0, np.zeros((6, 6)), "first", None,
                                    dt, timings)
            if model_rel is None:
                raise ScanError("registration invalid (degenerate correspondences); scan skipped, chain kept")
            cov = covariance_from_quality(quality)
            return self._commit(stamp, event, encoded, model_rel, quality, cov, "model", model_rel, dt, timings)
        return self._refined_step(stamp, points, times, event, first, dt, timings)

    # ---------------------------------------------------------------- model

    def _start_model(self, points: np.ndarray, first: bool) -> PendingStep:
        assert self._model is not None
        seeds = range(self.config.seed, self.config.seed + self.config.samplings)
        try:
            return self._model.start(points, self.config.preprocess, seeds, None if first else self._previous,
                                     self.config.model_passes)
        except ModelProcessError as exc:
            self._restart_model(exc)
            return self._model.start(points, self.config.preprocess, seeds, None)

    def _restart_model(self, exc: ModelProcessError) -> None:
        """A fresh model process; the old one's encodings are gone, so the next scan has no previous one."""
        assert self._model is not None
        LOG.warning("%s; starting a new one", exc)
        self._model.close()
        self._model = self._executor(self.registrar)
        self._previous = None
        self.stats.model_restarts += 1

    def _model_result(self, pending: PendingStep,
                      timings: dict[str, float]) -> tuple[object, np.ndarray | None, float]:
        """(encodings handle, relative or None, quality) of a started model step."""
        t0 = time.perf_counter()
        try:
            outcome = pending()
        except ModelProcessError as exc:
            self._restart_model(exc)
            raise ScanError(f"{exc} during this scan; a new one is started") from None
        timings.update(outcome.timings_ms)
        timings["model_wait"] = (time.perf_counter() - t0) * 1e3
        return outcome.handle, outcome.relative, outcome.quality

    # ---------------------------------------------------------------- refinement

    def _refined_step(self, stamp: float, points: np.ndarray, times: np.ndarray | None, event: str | None,
                      first: bool, dt: float | None, timings: dict[str, float]) -> StepResult:
        refiner, cfg, c = self.refiner, self.config, self.config.refine
        assert refiner is not None
        t_start = time.perf_counter()
        pending = self._start_model(points, first) if self._model is not None else None  # runs beside what follows
        t0 = time.perf_counter()
        timings["model_start"] = (t0 - t_start) * 1e3
        scan = refiner.prepare(points, times, np.zeros(6) if first else refiner.deskew_velocity, index=False)
        timings["prepare"] = (time.perf_counter() - t0) * 1e3
        prediction = np.eye(4) if first else refiner.predict(float(dt))  # type: ignore[arg-type]
        alignments: list[Alignment] = []
        step = None
        velocity = not first and cfg.initial_guess != "model"
        # KISS-ICP's own step from the prediction (its prior holds along a degenerate direction; with no
        # velocity yet, its initial threshold is the widest gate), unless a long gap makes the prediction poor
        if velocity and (not _longer(dt, cfg.velocity_step_gap) or not refiner.velocity.any()):
            step = refiner.fine(scan, Alignment(prediction, 0.0, "velocity"))
        t1 = time.perf_counter()
        timings["velocity"] = (t1 - t0) * 1e3 - timings["prepare"]
        refiner.index(scan)
        if step is not None:  # the GICP normal equations at KISS-ICP's step, for the covariance
            step = refiner.linearise(scan, step)
            alignments.append(step)
        timings["gicp"] = (time.perf_counter() - t1) * 1e3  # the cloud's tree and the linearisation
        encoded, model_rel = None, None
        if pending is not None:
            try:
                encoded, model_rel, _ = self._model_result(pending, timings)
            except ScanError:
                if cfg.initial_guess == "model":
                    raise  # auto goes on with the velocity guess alone
        if first:
            self.reset()
            refiner.accept(scan, np.eye(4), None, np.eye(4))
            return self._commit(stamp, event, encoded, np.eye(4), 1.0, np.zeros((6, 6)), "first", None, dt, timings)
        t1 = time.perf_counter()
        if step is not None and step.fit >= c.min_fit and (model_rel is None or c.confirms(model_rel, step.relative)):
            if model_rel is not None:
                step.candidate = "model+velocity"  # the model confirms the step: one refinement serves both
            best = fine = self._slide(scan, step, prediction)
        else:  # something is off (a gap, a knock, a model far away): refine every guess coarse to fine
            if velocity:
                alignments.append(refiner.coarse(scan, prediction, "velocity"))
            if model_rel is not None:
                alignments.append(refiner.coarse(scan, model_rel, "model"))
            if not alignments:
                raise ScanError("no initial guess (the model gave no valid registration); scan skipped, chain kept")
            best = best_alignment(alignments, c)
            if (best.fit < cfg.recovery_fit and cfg.recovery_yaws_deg and self._model is not None
                    and self._previous is not None and not guesses_agree(alignments, best, c)
                    and not _longer(dt, cfg.recovery_max_gap)):
                limit = cfg.recovery_time_limit
                best = self._recover(scan, points, alignments, best, t_start + limit if limit > 0 else float("inf"))
            fine = None
        timings["coarse"] = (time.perf_counter() - t1) * 1e3  # the guesses refined coarse (and recovery)
        t2 = time.perf_counter()
        if best.fit < c.min_fit:
            # the best-fitting refined guess, as above, though under the gate: after a long gap a right
            # alignment overlaps less (a 2.1 s gap of a live run: the velocity guess refined 0.18 m off at
            # fit 0.27, the model's 10 m off). Over a gap longer than recovery_max_gap the refined velocity
            # guess: under the gate a fit says little, and the model is beyond the motions it knows (a live
            # 1.8 s gap: the model's 10.8 m off at fit 0.16, the velocity guess 1.8 m at 0.12). A mirror
            # refusal carries the best refined primary guess
            carried = best
            if _longer(dt, cfg.recovery_max_gap):
                carried = max((a for a in alignments if a.candidate == "velocity"), key=lambda a: a.fit, default=best)
            fallback = carried.relative
            source = f"refined {carried.candidate.removeprefix('mirror:').split(':')[0]} guess"
            refiner.restart_map(scan, fallback)
            self.stats.map_restarts += 1
            cov = np.diag([1.0] * 3 + [0.1] * 3)  # nothing fitted: a weak constraint, not a confident one
            why = ("mirror solutions fit alike" if best.candidate.startswith("mirror")
                   else f"best fit {best.fit:.2f} < min_fit {c.min_fit}")
            reason = f"no initial guess fits ({why}); map rebuilt from this scan, pose continued from the {source}"
            return self._commit(stamp, reason, encoded, fallback, best.fit, cov, "fallback", model_rel, dt, timings)
        if fine is None:
            fine = best if best is step else refiner.fine(scan, best)
            if fine.fit < best.fit - c.tie or not c.same_basin(fine.relative, best.relative):
                fine = best  # the map pulled it away from a better scan fit: keep the coarse estimate
        smooth = c.same_basin(prediction, fine.relative)
        if not smooth and scan.deskewed:  # deskewed with the prior's velocity in a frame the scan does not have
            scan, fine = self._deskew_again(scan, fine, points, times)
        cov, condition = refiner.covariance(fine, [a for a in alignments if a is not best])
        refiner.accept(scan, fine.relative, dt, prediction, smooth)
        timings["refine"] = (time.perf_counter() - t2) * 1e3
        return self._commit(stamp, event, encoded, fine.relative, fine.fit, cov, best.candidate.split(":")[0],
                            model_rel, dt, timings, condition)

    def _slide(self, scan: PreparedScan, step: Alignment, prediction: np.ndarray) -> Alignment:
        """Where the geometry constrains a direction weakly (a highway, a corridor) the prior holds
        KISS-ICP's step back along it; scan-to-scan GICP slides along it. KISS-ICP's step from GICP's
        result is kept when it fits as well (simulated corridor: 55 cm RMSE against 70 cm)."""
        assert self.refiner is not None
        c = self.config.refine
        if self.refiner.covariance(step, [])[1] <= self.config.slide_condition:
            return step
        slid = self.refiner.coarse(scan, prediction, step.candidate)
        if c.same_basin(prediction, slid.relative):
            return step
        moved = self.refiner.fine(scan, slid)
        return moved if moved.fit >= step.fit - c.tie and c.same_basin(moved.relative, slid.relative) else step

    def _deskew_again(self, scan: PreparedScan, found: Alignment, points: np.ndarray,
                      times: np.ndarray | None) -> tuple[PreparedScan, Alignment]:
        """After an abrupt motion (a knock: 180 deg smeared a simulated scan by ~0.4 m) the scan is
        deskewed again with the velocity expressed in the frame just found, and refined from there."""
        refiner, c = self.refiner, self.config.refine
        assert refiner is not None
        redone = refiner.prepare(points, times, adjoint(invert(found.relative)) @ refiner.deskew_velocity)
        again = refiner.fine(redone, refiner.coarse(redone, found.relative, found.candidate))
        return (redone, again) if again.fit >= found.fit - c.tie else (scan, found)

    def _recover(self, scan: PreparedScan, points: np.ndarray, alignments: list[Alignment],
                 primary: Alignment, deadline: float = float("inf")) -> Alignment:
        """The primary guesses fit poorly (best: ``primary``): the model on the scan turned by each
        recovery yaw, each refined coarse while the model works on the next; then, if the best still fits
        below ``recovery_fit``, coarse from it moved by ``recovery_shift_m``; each only before ``deadline``
        (``time.perf_counter``: the scan's start plus ``recovery_time_limit``). A primary guess still wins a tie."""
        assert self._model is not None and self.refiner is not None
        t0 = time.perf_counter()
        cfg = self.config
        found = iter(self._model.hypotheses(points, cfg.preprocess, cfg.seed, cfg.recovery_yaws_deg,
                                            self._previous, cfg.model_passes))
        try:
            for yaw, guess in found:
                if time.perf_counter() >= deadline:
                    break
                alignments.append(self.refiner.coarse(scan, guess, f"recovery:{yaw:g}"))
        finally:
            getattr(found, "close", lambda: None)()  # a model process stops computing hypotheses
        self.stats.recoveries += 1
        best = best_alignment(alignments, cfg.refine)
        cut = time.perf_counter() >= deadline
        self.stats.recoveries_cut += int(cut)
        if best.fit < cfg.recovery_fit and cfg.recovery_shift_m > 0 and not cut:
            alignments.extend(self.refiner.shifted(scan, best, cfg.recovery_shift_m, "recovery:shift"))
            best = best_alignment(alignments, cfg.refine)
        self.stats.recovery_ms += (time.perf_counter() - t0) * 1e3
        if mirror_twin(alignments, best, cfg.refine.ambiguity) is not None:
            self.stats.mirrors += 1
            if primary.fit >= cfg.refine.min_fit:
                return primary  # the hypotheses cannot tell mirrors apart: keep what fitted without them
            # a symmetric scene: refuse to pick; the pose goes on from the best primary guess, refined (a live
            # run's 2.4 s gap at a turn: the model's estimate 12 m off, continued three times, drifted 73 m)
            return Alignment(primary.relative, 0.0, f"mirror:{primary.candidate}")
        return best

    # ---------------------------------------------------------------- bookkeeping

    def _commit(self, stamp: float, event: str | None, encoded: list[object] | None, relative: np.ndarray,
                quality: float, covariance: np.ndarray, candidate: str, model_relative: np.ndarray | None,
                dt: float | None, timings: dict[str, float], condition: float | None = None) -> StepResult:
        first = candidate == "first"
        if first and self.refiner is None:
            self.reset()
        if first and event is not None:
            self.stats.resets += 1
        ad = adjoint(self._pose)
        self._pose_covariance = self._pose_covariance + ad @ covariance @ ad.T
        # the refiner keeps the pose it refined against its map; the model alone accumulates here
        self._pose = self.refiner.pose.copy() if self.refiner is not None else self._pose @ relative
        self._previous = encoded
        self._previous_stamp = stamp
        self.stats.candidates[candidate] = self.stats.candidates.get(candidate, 0) + 1
        degenerate = condition is not None and condition > self.config.degenerate_condition
        self.stats.degenerate += int(degenerate)
        return StepResult(stamp, relative.copy(), self.pose, float(quality), first, event, timings, dt,
                          covariance, self._pose_covariance.copy(), candidate, model_relative, degenerate, condition)

    def _check_stamp(self, stamp: float) -> str | None:
        """Why this scan starts a new chain (None: it continues the chain). Changes nothing."""
        if not np.isfinite(stamp):
            raise ScanError(f"stamp {stamp} is not finite")
        last = self._previous_stamp
        if last is None:
            return None
        if stamp == last:
            raise ScanError(f"duplicate stamp {stamp:.9f}; scan skipped")
        if stamp < last:
            if not self.config.reset_on_backwards:
                raise ScanError(f"stamp went backwards ({stamp:.9f} < {last:.9f}); scan skipped")
            return f"stamp went backwards ({stamp:.9f} < {last:.9f}); odometry reset"
        gap = self.config.max_time_gap
        if gap > 0 and stamp - last > gap:
            return f"time jump of {stamp - last:.3f} s > max_time_gap {gap} s; odometry reset"
        return None


def _longer(dt: float | None, setting: float) -> bool:
    """Whether a gap ``dt`` exceeds a gap setting (0: no setting, never)."""
    return dt is not None and 0 < setting < dt


def covariance_from_quality(quality: float, mode: str = "quality", constant: float = 0.01,
                            base_translation: float = 0.01, base_rotation: float = 1e-4) -> np.ndarray:
    """6x6 pose covariance in ROS order (x, y, z, rx, ry, rz).

    mode "quality": variances grow as quality drops (quality 1 -> base values, 0.1 -> 100x).
    mode "constant": ``constant`` on the diagonal.
    """
    if mode == "constant":
        return np.eye(6) * constant
    q = float(np.clip(quality, 1e-3, 1.0))
    scale = 1.0 / (q * q)
    return np.diag([base_translation] * 3 + [base_rotation] * 3) * scale
