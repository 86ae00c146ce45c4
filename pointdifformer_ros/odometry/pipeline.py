"""The scan -> pose pipeline shared by the ROS node and the replay tool.

The model proposes, the map refines. Per scan: KISS-ICP's step from a time-aware constant-velocity
prediction; where that step is in doubt (no velocity yet, a long gap, a poor fit, a knock) the model,
in its own process, registers the scan to the previous one (``model_schedule: on_demand``; or every
pair, ``every_scan``). When the model's estimate confirms the step it is kept; otherwise every guess is
refined coarse to fine (:mod:`.refinement`), the best fit wins, and a poor best runs the recovery. The
pose and its covariance accumulate. ``refinement: none`` is the paper's model alone.
Nothing here imports ROS, so offline replay and the live node run the exact same code.

With ``samplings`` K > 1 each scan is sampled K times (seeds seed .. seed + K - 1) and the K pairwise
registrations are averaged: most of a learned model's per-pair error comes from which N points the
random sampling happened to keep, and that part averages out (K times the model's cost).
"""
from __future__ import annotations

import logging
import time
from typing import Iterator

import numpy as np

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.geometry import adjoint, invert
from pointdifformer_ros.model.worker import LocalModel, ModelProcess, ModelProcessError, PendingStep, register_threads
from pointdifformer_ros.odometry.choice import best_alignment, guesses_agree, guesses_turn_alike, mirror_twin
from pointdifformer_ros.odometry.config import PipelineConfig
from pointdifformer_ros.odometry.refinement import Alignment, MapRefiner, PreparedScan
from pointdifformer_ros.odometry.results import PipelineStats, StepResult, covariance_from_quality
from pointdifformer_ros.registration import Registrar

LOG = logging.getLogger(__name__)
# The odometry frame is the chain's first scan, so its pose is exact; a tiny variance keeps the
# accumulated covariance positive definite, as downstream filters require.
ORIGIN_VARIANCE = 1e-9


class OdometryPipeline:
    """Stateful odometry over a stream of scans. Each scan is encoded at most once.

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
        self._current: int | None = None  # the model's handle of the scan in hand
        self.reset()

    def _executor(self, registrar: Registrar | None) -> LocalModel | ModelProcess | None:
        if registrar is None:
            return None
        from pointdifformer_ros.model.runtime import ModelRegistrar

        cfg = self.config
        if cfg.model_process and self.refiner is not None and isinstance(registrar, ModelRegistrar):
            threads = register_threads(cfg.model_register_threads, registrar.device, registrar.precision,
                                       registrar.num_points)
            # encoding beside the refinement takes model_threads; where the refinement waits for each
            # encoding (on demand, nothing encoded ahead) the registration's threads serve it
            beside = cfg.model_schedule == "every_scan" or cfg.model_encode_ahead
            return ModelProcess(str(registrar.path), registrar.device, registrar.precision,
                                cfg.model_threads if beside else threads, threads, cfg.model_encode_ahead)
        if isinstance(registrar, ModelRegistrar):
            registrar.load()  # here, at startup: a file that cannot be loaded fails now, not on the first scan
        return LocalModel(registrar)

    def close(self) -> None:
        """Stop the model process, if one runs."""
        if self._model is not None:
            self._model.close()

    def reset(self) -> None:
        """Forget the previous scan and the map; restart the pose at identity."""
        self._previous: int | None = None  # the model's handle of the last accepted scan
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
        points, times = checked_scan(points, times)
        event = self._check_stamp(stamp)
        first = event is not None or self._previous_stamp is None
        if not first and self._previous is None and (self.refiner is None or self.config.initial_guess == "model"):
            event, first = "the model's encodings were lost (its process was restarted); odometry reset", True
        dt = None if first else stamp - self._previous_stamp  # type: ignore[operator]
        timings: dict[str, float] = {}
        if self.refiner is None:
            self._submit(points)
            if first:
                return self._commit(stamp, event, np.eye(4), 1.0, np.zeros((6, 6)), "first", None,
                                    dt, timings)
            model_rel, quality = self._model_result(self._request(), timings)
            if model_rel is None:
                raise ScanError("registration invalid (degenerate correspondences); scan skipped, chain kept")
            cov = covariance_from_quality(quality)
            return self._commit(stamp, event, model_rel, quality, cov, "model", model_rel, dt, timings)
        return self._refined_step(stamp, points, times, event, first, dt, timings)

    # ---------------------------------------------------------------- model

    def _submit(self, points: np.ndarray) -> None:
        """Hand the scan to the model, which never makes this wait (no model: nothing)."""
        self._current = None
        if self._model is None:
            return
        seeds = range(self.config.seed, self.config.seed + self.config.samplings)
        try:
            self._current = self._model.submit(points, self.config.preprocess, seeds, self._previous)
        except ModelProcessError as exc:
            self._restart_model(exc)
            self._current = self._model.submit(points, self.config.preprocess, seeds, None)

    def _request(self) -> PendingStep | None:
        """Ask the model for the registration of this scan to the previous one (None: no pair)."""
        if self._current is None or self._previous is None:
            return None
        assert self._model is not None
        try:
            return self._model.request(self._previous, self._current, self.config.model_passes)
        except ModelProcessError as exc:
            self._restart_model(exc)
            raise ScanError(f"{exc} during this scan; a new one is started") from None

    def _restart_model(self, exc: ModelProcessError) -> None:
        """A fresh model process; the old one's scans are gone, so the next scan has no previous one."""
        assert self._model is not None
        LOG.warning("%s; starting a new one", exc)
        self._model.close()
        self._model = self._executor(self.registrar)
        self._previous = self._current = None
        self.stats.model_restarts += 1

    def _ask(self) -> PendingStep | None:
        """:meth:`_request`, or for auto on a lost model process None: the velocity guess goes on alone."""
        try:
            return self._request()
        except ScanError:
            if self.config.initial_guess == "model":
                raise
            return None

    def _model_result(self, pending: PendingStep | None,
                      timings: dict[str, float]) -> tuple[np.ndarray | None, float]:
        """(relative or None, quality) of a requested registration (None: nothing was requested)."""
        if pending is None:
            return None, 0.0
        t0 = time.perf_counter()
        try:
            outcome = pending()
        except ModelProcessError as exc:
            self._restart_model(exc)
            raise ScanError(f"{exc} during this scan; a new one is started") from None
        timings.update(outcome.timings_ms)
        timings["model_wait"] = (time.perf_counter() - t0) * 1e3
        self.stats.model_pairs += 1
        return outcome.relative, outcome.quality

    def _model_guess(self, pending: PendingStep | None, timings: dict[str, float]) -> np.ndarray | None:
        """The model's relative pose from a requested registration (None: none requested, or none valid;
        with initial_guess auto a lost model process is None too: the velocity guess goes on alone)."""
        try:
            return self._model_result(pending, timings)[0]
        except ScanError:
            if self.config.initial_guess == "model":
                raise
            return None

    def _needs_model(self, step: Alignment, prediction: np.ndarray) -> bool:
        """Whether KISS-ICP's velocity step is in doubt (``model_schedule: on_demand``): it fits under the
        gate, left the prediction's basin, or there was no velocity to predict with (a chain's second scan,
        after a map restart)."""
        assert self.refiner is not None
        c = self.config.refine
        return step.fit < c.min_fit or not self.refiner.velocity.any() or not c.confirms(prediction, step.relative)

    # ---------------------------------------------------------------- refinement

    def _refined_step(self, stamp: float, points: np.ndarray, times: np.ndarray | None, event: str | None,
                      first: bool, dt: float | None, timings: dict[str, float]) -> StepResult:
        refiner, cfg, c = self.refiner, self.config, self.config.refine
        assert refiner is not None
        t_start = time.perf_counter()
        self._submit(points)
        every_scan = cfg.model_schedule == "every_scan" and not first
        pending = self._ask() if every_scan else None  # runs beside what follows
        t0 = time.perf_counter()
        timings["model_start"] = (t0 - t_start) * 1e3
        scan = refiner.prepare(points, times, np.zeros(6) if first else refiner.deskew_velocity, index=False)
        timings["prepare"] = (time.perf_counter() - t0) * 1e3
        prediction = np.eye(4) if first else refiner.predict(float(dt))  # type: ignore[arg-type]
        alignments: list[Alignment] = []
        step = None
        velocity = not first and cfg.initial_guess != "model"
        # KISS-ICP's own step from the prediction (its prior holds along a degenerate direction; with no
        # velocity yet, its initial threshold is the widest gate), unless a long gap or the prediction's own
        # fit says the prediction is poor: from there the step iterates long and often lands wrong
        moving = velocity and refiner.velocity.any()
        gap = _longer(dt, cfg.velocity_step_gap)
        knocked = moving and refiner.fit(scan, prediction, stride=4) < cfg.velocity_step_fit  # a quick look
        if velocity and (not moving or not (gap or knocked)):
            step = refiner.fine(scan, Alignment(prediction, 0.0, "velocity"))
        # on demand the model is asked now where the velocity guess is in doubt, and registers while the
        # step is linearised; over a gap, only once the velocity guess refined coarse fits poorly (below)
        on_demand = not first and not every_scan
        if on_demand and (not velocity or knocked or (step is not None and self._needs_model(step, prediction))):
            pending = self._ask()
        t1 = time.perf_counter()
        timings["velocity"] = (t1 - t0) * 1e3 - timings["prepare"]
        refiner.index(scan)
        if step is not None:  # the GICP normal equations at KISS-ICP's step, for the covariance
            step = refiner.linearise(scan, step)
            alignments.append(step)
        timings["gicp"] = (time.perf_counter() - t1) * 1e3  # the cloud's tree and the linearisation
        model_rel = self._model_guess(pending, timings)
        if first:
            self.reset()
            refiner.accept(scan, np.eye(4), None, np.eye(4))
            return self._commit(stamp, event, np.eye(4), 1.0, np.zeros((6, 6)), "first", None, dt, timings)
        t1 = time.perf_counter()
        if step is not None and step.fit >= c.min_fit and (model_rel is None or c.confirms(model_rel, step.relative)):
            if model_rel is not None:
                step.candidate = "model+velocity"  # the model confirms the step: one refinement serves both
            best = fine = self._slide(scan, step, prediction)
        else:  # something is off (a gap, a knock, a model far away): refine every guess coarse to fine
            if velocity:
                alignments.append(refiner.coarse(scan, prediction, "velocity"))
            if on_demand and pending is None and alignments[-1].fit < cfg.recovery_fit:
                pending = self._ask()
                model_rel = self._model_guess(pending, timings)
            if model_rel is not None:
                alignments.append(refiner.coarse(scan, model_rel, "model"))
            if not alignments:
                raise ScanError("no initial guess (the model gave no valid registration); scan skipped, chain kept")
            best = best_alignment(alignments, c)
            if (best.fit < cfg.recovery_fit and cfg.recovery_yaws_deg and self._current is not None
                    and self._previous is not None and not guesses_agree(alignments, best, c)
                    and not _longer(dt, cfg.recovery_max_gap)):
                limit = cfg.recovery_time_limit
                best = self._recover(scan, alignments, best, t_start + limit if limit > 0 else float("inf"))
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
            return self._commit(stamp, reason, fallback, best.fit, cov, "fallback", model_rel, dt, timings)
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
        return self._commit(stamp, event, fine.relative, fine.fit, cov, best.candidate.split(":")[0],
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

    def _recover(self, scan: PreparedScan, alignments: list[Alignment],
                 primary: Alignment, deadline: float = float("inf")) -> Alignment:
        """The primary guesses fit poorly (best: ``primary``). First each primary guess (one per basin) moved
        by ``recovery_shift_m``: over a gap a wrong minimum holds a guess metres short of the truth. Then, if
        the best still fits below ``recovery_fit`` and the velocity and model guesses do not turn alike (a
        knock turned one of them), the model on the scan turned by each recovery yaw, each
        refined coarse while the model works on the next, and the best of those moved by the shift in turn.
        Each only before ``deadline`` (``time.perf_counter``: the scan's start plus ``recovery_time_limit``).
        The coarse steps run on the sparse cloud. A primary guess still wins a tie."""
        assert self._model is not None and self.refiner is not None
        t0 = time.perf_counter()
        cfg, c = self.config, self.config.refine
        self.stats.recoveries += 1
        starts: list[Alignment] = []
        for guess in (a for a in alignments if a.candidate in ("velocity", "model")):
            if not any(c.same_basin(guess.relative, other.relative) for other in starts):
                starts.append(guess)
        found: Iterator[tuple[float, np.ndarray]] = iter(())
        try:  # the hypotheses requested first: a model process computes them while the shifted steps run here
            found = iter(self._model.hypotheses(self._current, self._previous, cfg.recovery_yaws_deg,
                                                cfg.model_passes))
            self._shift(scan, alignments, starts, deadline)
            best = best_alignment(alignments, c)
            turned = not guesses_turn_alike(alignments, c.same_basin_deg)
            if turned and best.fit < cfg.recovery_fit and time.perf_counter() < deadline:
                for yaw, guess in found:
                    if time.perf_counter() >= deadline:
                        break
                    alignments.append(self.refiner.coarse(scan, guess, f"recovery:{yaw:g}", sparse=True))
        except ScanError as exc:  # the model could not go on: the guesses so far decide
            LOG.warning("recovery: %s", exc)
        except ModelProcessError as exc:
            self._restart_model(exc)
        finally:
            getattr(found, "close", lambda: None)()  # a model process stops computing hypotheses
        best = best_alignment(alignments, c)
        if best.candidate.startswith("recovery:") and best.candidate != "recovery:shift" and best.fit < cfg.recovery_fit:
            self._shift(scan, alignments, [best], deadline)
            best = best_alignment(alignments, c)
        self.stats.recoveries_cut += int(time.perf_counter() >= deadline)
        self.stats.recovery_ms += (time.perf_counter() - t0) * 1e3
        if mirror_twin(alignments, best, cfg.refine.ambiguity) is not None:
            self.stats.mirrors += 1
            if primary.fit >= cfg.refine.min_fit:
                return primary  # the hypotheses cannot tell mirrors apart: keep what fitted without them
            # a symmetric scene: refuse to pick; the pose goes on from the best primary guess, refined (a live
            # run's 2.4 s gap at a turn: the model's estimate 12 m off, continued three times, drifted 73 m)
            return Alignment(primary.relative, 0.0, f"mirror:{primary.candidate}")
        return best

    def _shift(self, scan: PreparedScan, alignments: list[Alignment], starts: list[Alignment],
               deadline: float) -> None:
        """Sparse coarse steps from each of ``starts`` moved by ``recovery_shift_m``, added to ``alignments``."""
        assert self.refiner is not None
        shift = self.config.recovery_shift_m
        for start in starts:
            if shift <= 0 or time.perf_counter() >= deadline:
                return
            alignments.extend(self.refiner.shifted(scan, start, shift, "recovery:shift"))

    # ---------------------------------------------------------------- bookkeeping

    def _commit(self, stamp: float, event: str | None, relative: np.ndarray,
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
        self._previous = self._current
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


def checked_scan(points: np.ndarray, times: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """``points`` as an (N, >= 3) array with finite x, y, z somewhere, ``times`` as N floats; a ScanError
    that says what is wrong otherwise (an empty cloud, a wrong shape, times of another length)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3 or not np.issubdtype(points.dtype, np.number):
        raise ScanError(f"scan must be an (N, 3) array of numbers, got shape {points.shape} of {points.dtype}; "
                        "scan skipped, chain kept")
    if len(points) == 0 or not np.isfinite(points[:, :3]).all(axis=1).any():
        raise ScanError(f"scan has no finite points ({len(points)} points); scan skipped, chain kept")
    if times is not None:
        times = np.asarray(times)
        if times.shape != (len(points),) or not np.issubdtype(times.dtype, np.number):
            raise ScanError(f"per-point times must be {len(points)} numbers, one per point, got shape {times.shape}; "
                            "scan skipped, chain kept")
    return points, times


def _longer(dt: float | None, setting: float) -> bool:
    """Whether a gap ``dt`` exceeds a gap setting (0: no setting, never)."""
    return dt is not None and 0 < setting < dt
