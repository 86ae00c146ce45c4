"""The map refinement in the one pipeline: bridged gaps, knocks, degenerate geometry, covariance, safety."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.evaluation.baselines import ScanToMapOdometry
from pointdifformer_ros.evaluation.robustness import Knocks, kept_frames
from pointdifformer_ros.geometry import invert, make_pose, transform_points
from pointdifformer_ros.model.runtime import load_registrar
from pointdifformer_ros.model.store import ModelOutcome
from pointdifformer_ros.odometry.choice import best_alignment, mirror_twin
from pointdifformer_ros.odometry import pipeline as pipeline_module
from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig
from pointdifformer_ros.odometry.refinement import Alignment, MapRefiner, RefinementConfig
from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence


def _errors(relative: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    e = invert(truth) @ relative
    angle = np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(e[:3, 3])), float(angle)


@pytest.fixture(scope="module")
def urban():
    return list(simulate_sequence(SimConfig(preset="urban", sensor="hdl64", frames=24, seed=4242, traffic=False)))


@pytest.fixture(scope="module")
def corridor():
    return list(simulate_sequence(SimConfig(preset="corridor", sensor="hdl64", frames=12, seed=4243, traffic=False)))


@pytest.fixture(scope="module")
def model():
    return load_registrar(load=False)  # loaded where the pipeline runs it


def _run(pipeline, frames, knocks=None):
    """(results, true relative motions) over frames; knocks: {index: 4x4} applied to the scans."""
    results, truths, previous = [], [], None
    for i, f in enumerate(frames):
        pose, points = f.pose, f.points
        if knocks and i in knocks:
            pose, points = pose @ knocks[i], transform_points(invert(knocks[i]), f.points)
        results.append(pipeline.process(f.stamp, points, f.time))
        truths.append(np.eye(4) if previous is None else invert(previous) @ pose)
        previous = pose
    return results, truths


def test_velocity_refinement_tracks_the_drive_as_kiss_icp_does(urban):
    results, truths = _run(OdometryPipeline(None, PipelineConfig(initial_guess="velocity")), urban)
    errors = np.array([_errors(r.relative, t) for r, t in zip(results[1:], truths[1:])])
    kiss = ScanToMapOdometry("kiss-icp")
    kiss.step(urban[0].points, urban[0].time)
    kiss_errors = np.array([_errors(kiss.step(f.points, f.time), t) for f, t in zip(urban[1:], truths[1:])])
    rmse = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    assert rmse(errors[:, 0]) <= 1.05 * rmse(kiss_errors[:, 0]) + 0.005
    assert rmse(errors[:, 1]) <= 1.05 * rmse(kiss_errors[:, 1]) + 0.01
    assert np.all(errors[5:, 0] < 0.1) and np.all(errors[:, 1] < 1.0)  # past KISS-ICP's start-up threshold
    assert all(r.candidate == "velocity" for r in results[1:]) and not any(r.event for r in results)


def _failures(errors: np.ndarray, metres: float, degrees: float) -> int:
    return int(np.sum((errors[:, 0] >= metres) | (errors[:, 1] >= degrees)))


def test_dropped_frames_are_bridged_with_a_time_aware_prediction(urban):
    kept = kept_frames(len(urban), 5, seed=3)
    frames = [urban[i] for i in kept]
    assert np.diff(kept).max() > 2  # real gaps of several frames
    pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity"))  # default max_time_gap: bridged
    results, truths = _run(pipeline, frames)
    assert not any(r.first for r in results[1:]) and pipeline.stats.resets == 0
    assert [r.dt for r in results[1:]] == pytest.approx(np.diff(kept) * 0.1, abs=1e-6)
    errors = np.array([_errors(r.relative, t) for r, t in zip(results[1:], truths[1:])])
    kiss = ScanToMapOdometry("kiss-icp")
    kiss.step(frames[0].points, frames[0].time)
    kiss_errors = np.array([_errors(kiss.step(f.points, f.time), t) for f, t in zip(frames[1:], truths[1:])])
    assert _failures(errors, 2.0, 5.0) == 0
    assert _failures(errors, 0.3, 1.0) <= 1 and _failures(errors, 0.3, 1.0) < _failures(kiss_errors, 0.3, 1.0)
    assert np.median(errors[:, 0]) < 0.05


@pytest.mark.parametrize("velocity_step_gap, straight", [(0.45, False), (0.0, True)])
def test_over_a_long_gap_the_velocity_guess_goes_coarse_first(urban, velocity_step_gap, straight):
    """Live at a turn, KISS-ICP's step from the constant-velocity prediction over a long gap ran 0.5-1.3 s
    and landed in wrong minima: past velocity_step_gap that guess is refined coarse to fine like the others
    (0: straight into KISS-ICP's step, as before). With no velocity yet (the chain's second scan, here after
    0.5 s) KISS-ICP's step keeps its wide start-up gate; 0.1 s gaps take it as always. The poses are right."""
    frames = [urban[i] for i in (0, 5, 6, 7, 8, 15, 16)]  # gaps 0.5 s (no velocity yet), 0.1 s x 3, 0.7 s, 0.1 s
    pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity", velocity_step_gap=velocity_step_gap))
    fine, starts = pipeline.refiner.fine, []

    def spy(scan, start):
        starts.append(start.hessian is None)  # KISS-ICP's step from the prediction itself: no coarse step before
        return fine(scan, start)

    pipeline.refiner.fine = spy
    pipeline.process(frames[0].stamp, frames[0].points, frames[0].time)
    straight_in, errors = [], []
    for previous, frame in zip(frames, frames[1:]):
        starts.clear()
        result = pipeline.process(frame.stamp, frame.points, frame.time)
        straight_in.append(any(starts))
        errors.append(_errors(result.relative, invert(previous.pose) @ frame.pose))
    assert straight_in == [True, True, True, True, straight, True]
    assert all(t < 0.1 and r < 0.5 for t, r in errors), errors


@pytest.mark.parametrize("yaw, rescuer, passes", [(30.0, "model|recovery", 1), (30.0, "model", 2),
                                                   (45.0, "model|recovery", 1), (180.0, "recovery", 1)])
def test_the_model_rescues_a_knock_that_the_motion_prior_cannot(urban, model, yaw, rescuer, passes):
    """Scan 8 seen from a frame turned by ``yaw``: beyond the constant-velocity basin (KISS-ICP's
    step from the prediction still recovers 20 deg here), within the model's with two passes (30 deg)
    or the yaw-hypothesis recovery's (180 deg: deskewed again in the frame found, else ~0.4 m off). At 45 deg
    the shipped weights (trained on turns up to 45 deg) register it themselves, the previous ones needed the
    recovery. With one pass at 30 deg the model lands at the edge of GICP's coarse basin: on an AVX-512 CPU
    inside, on an AVX2 one ~15 deg off, where recovery steps in; either way the scan is kept."""
    frames = urban[:9]
    knocks = {8: make_pose(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), np.zeros(3))}
    alone, truths = _run(OdometryPipeline(None, PipelineConfig(initial_guess="velocity")), frames, knocks)
    # not rescued: the map is rebuilt and the pose goes on from the best refined guess, degrees off
    assert alone[8].candidate == "fallback" and _errors(alone[8].relative, truths[8])[1] > 5.0
    pipeline = OdometryPipeline(model, PipelineConfig(model_passes=passes))
    try:
        both, _ = _run(pipeline, frames, knocks)
    finally:
        pipeline.close()
    translation, rotation = _errors(both[8].relative, truths[8])
    assert translation < 0.3 and rotation < 1.0
    assert both[8].candidate in rescuer.split("|") and both[8].model_relative is not None
    assert pipeline.stats.recoveries == (1 if both[8].candidate == "recovery" else 0)
    assert pipeline.stats.map_restarts == 0


def test_corridor_geometry_shows_in_the_covariance(corridor):
    pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity"))
    results, _ = _run(pipeline, corridor)
    covs = np.array([r.covariance[:3, :3] for r in results[1:]])  # LiDAR frame ~ corridor frame here
    # the corridor runs along the LiDAR's x axis: that is the direction the walls do not constrain
    assert covs[:, 0, 0].mean() > 3 * covs[:, 1, 1].mean()
    assert pipeline.stats.degenerate >= 1 and any(r.degenerate for r in results)
    worst = max(results[1:], key=lambda r: r.covariance[0, 0])
    _, vectors = np.linalg.eigh(worst.covariance[:3, :3])
    assert abs(vectors[0, -1]) > 0.9


def test_pose_covariance_accumulates_in_the_odometry_frame(urban):
    results, _ = _run(OdometryPipeline(None, PipelineConfig(initial_guess="velocity")), urban[:5])
    assert np.allclose(results[0].pose_covariance, np.eye(6) * 1e-9)
    for before, now in zip(results[:-1], results[1:]):
        r, t = before.pose[:3, :3], before.pose[:3, 3]
        skew = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        ad = np.block([[r, skew @ r], [np.zeros((3, 3)), r]])  # left perturbation, (x, y, z, rx, ry, rz)
        np.testing.assert_allclose(now.pose_covariance, before.pose_covariance + ad @ now.covariance @ ad.T,
                                   rtol=1e-9, atol=1e-15)
        assert np.trace(now.pose_covariance) > np.trace(before.pose_covariance)
        assert np.all(np.linalg.eigvalsh(now.covariance) > 0)


def test_a_failing_scan_changes_nothing_not_even_a_due_reset(urban):
    pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity", max_time_gap=1.0))
    for f in urban[:3]:
        pipeline.process(f.stamp, f.points, f.time)
    pose, stats = pipeline.pose, (pipeline.stats.resets, dict(pipeline.stats.candidates))
    late = urban[3].stamp + 5.0  # a time jump that would reset the chain ...
    with pytest.raises(ScanError):
        pipeline.process(late, urban[3].points[:20], None)  # ... on a scan that cannot be used
    np.testing.assert_array_equal(pipeline.pose, pose)
    assert (pipeline.stats.resets, pipeline.stats.candidates) == stats
    step = pipeline.process(urban[3].stamp, urban[3].points, urban[3].time)  # the chain goes on
    assert not step.first and step.event is None
    reset = pipeline.process(urban[4].stamp + 5.0, urban[4].points, urban[4].time)
    assert reset.first and "time jump" in reset.event and pipeline.stats.resets == 1
    np.testing.assert_array_equal(reset.pose, np.eye(4))


def test_no_fitting_guess_rebuilds_the_map_and_keeps_the_pose_continuous(urban, corridor):
    pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity", recovery_yaws_deg=()))
    for f in urban[:4]:
        pipeline.process(f.stamp, f.points, f.time)
    before = pipeline.pose
    elsewhere = corridor[0]  # another place entirely
    result = pipeline.process(urban[4].stamp, elsewhere.points, elsewhere.time)
    assert result.candidate == "fallback" and not result.first and "map rebuilt" in result.event
    assert pipeline.stats.map_restarts == 1
    np.testing.assert_allclose(result.pose, before @ result.relative)  # continuous: REP-105's odom
    assert np.linalg.norm(result.relative[:3, 3]) < 2.0  # the prediction, not a jump
    assert result.covariance[0, 0] >= 1.0  # a weak constraint
    follow = pipeline.process(urban[5].stamp, corridor[1].points, corridor[1].time)
    assert follow.event is None and follow.candidate == "velocity"  # the rebuilt map serves the next scan


def _low_overlap(pipeline, scale):
    """Every fit of the next scans scaled by ``scale``: a right alignment overlapping less, as after a long gap."""
    fit = pipeline.refiner.fit
    pipeline.refiner.fit = lambda scan, relative, stride=1: scale * fit(scan, relative, stride)


def test_with_nothing_over_the_gate_the_best_refined_guess_continues_the_pose(urban):
    """A live run's 2.1 s gap: the velocity guess refined to 0.18 m but fitted 0.27 < min_fit, and the
    pose went on from the model's estimate, 10 m off. Here the scan is moved 0.8 m (the prediction is
    0.9 m off) and every fit halved: the map is rebuilt, the pose goes on from the refined guess."""
    pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity", recovery_yaws_deg=()))
    for f in urban[:4]:
        pipeline.process(f.stamp, f.points, f.time)
    moved = make_pose(np.eye(3), [0.8, 0.0, 0.0])
    truth = invert(urban[3].pose) @ urban[8].pose @ moved
    prediction = pipeline.refiner.predict(urban[8].stamp - urban[3].stamp)
    _low_overlap(pipeline, 0.5)
    result = pipeline.process(urban[8].stamp, transform_points(invert(moved), urban[8].points), urban[8].time)
    assert result.candidate == "fallback" and pipeline.stats.map_restarts == 1 and "refined velocity" in result.event
    assert _errors(prediction, truth)[0] > 0.5
    translation, rotation = _errors(result.relative, truth)
    assert translation < 0.1 and rotation < 0.5 and result.covariance[0, 0] >= 1.0


class _FarModel:
    """The model's stand-in: every registration 10 m off, as the model is beyond the motions it knows."""

    def submit(self, points, preprocess, seeds, keep):
        return 1

    def request(self, previous, handle, passes):
        return lambda: ModelOutcome(make_pose(np.eye(3), [10.0, 0.0, 0.0]), 0.5)

    def close(self):
        pass


@pytest.mark.parametrize("last, carried", [(8, "model"), (23, "velocity")])
def test_over_a_gap_past_recovery_max_gap_nothing_fitting_carries_the_motion_prior(urban, last, carried):
    """Nothing fits (the model's refined guess 0.16, the velocity guess 0.12, as at a live 1.8 s gap where
    the model's was 10.8 m off and the velocity guess 1.8 m): over a gap up to recovery_max_gap the better fit
    continues the pose; over a longer one (2 s here) the refined velocity guess does."""
    pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity", recovery_yaws_deg=()))
    pipeline._model = _FarModel()
    for f in urban[:4]:
        pipeline.process(f.stamp, f.points, f.time)
    fits = {"velocity": 0.12, "model": 0.16}
    pipeline.refiner.coarse = lambda scan, guess, candidate, **_: Alignment(guess, fits[candidate], candidate)
    prediction = pipeline.refiner.predict(urban[last].stamp - urban[3].stamp)
    result = pipeline.process(urban[last].stamp, urban[last].points, urban[last].time)
    assert result.candidate == "fallback" and f"refined {carried} guess" in result.event
    expected = prediction if carried == "velocity" else make_pose(np.eye(3), [10.0, 0.0, 0.0])
    np.testing.assert_allclose(result.relative, expected, atol=1e-9)


def test_guesses_that_agree_need_no_yaw_hypotheses(urban, model):
    """The scan moved 2.2 m: KISS-ICP's step from the prediction (2.3 m off) and the model (~1 m off)
    disagree, so both guesses are refined; both land on the pose, which fits under recovery_fit (fits
    scaled by 0.65). Two guesses, one without a motion prior, agree: the yaw hypotheses (2-3 s live) do
    not run."""
    pipeline = OdometryPipeline(model, PipelineConfig())
    try:
        for f in urban[:4]:
            pipeline.process(f.stamp, f.points, f.time)
        moved = make_pose(np.eye(3), [2.2, 0.0, 0.0])
        truth = invert(urban[3].pose) @ urban[8].pose @ moved
        _low_overlap(pipeline, 0.65)
        result = pipeline.process(urban[8].stamp, transform_points(invert(moved), urban[8].points), urban[8].time)
    finally:
        pipeline.close()
    assert result.candidate in ("velocity", "model") and 0.3 <= result.quality < 0.4
    assert pipeline.stats.recoveries == 0
    translation, rotation = _errors(result.relative, truth)
    assert translation < 0.3 and rotation < 1.0


def test_kept_frames_and_knocks_are_seeded():
    kept = kept_frames(100, 10, seed=7)
    assert kept[0] == 0 and np.all((np.diff(kept) >= 1) & (np.diff(kept) <= 10)) and kept[-1] < 100
    np.testing.assert_array_equal(kept, kept_frames(100, 10, seed=7))
    assert not np.array_equal(kept, kept_frames(100, 10, seed=8))
    assert len(set(np.diff(kept).tolist())) >= 6  # gaps spread over 1..10
    np.testing.assert_array_equal(kept_frames(5, 1, seed=0), np.arange(5))
    knocks = Knocks(22.5, 2.5, 0.5)
    hits = [knocks.transform(3, i) for i in range(400)]
    share = np.mean([h is not None for h in hits])
    assert 0.4 < share < 0.6
    yaws = np.degrees([np.arctan2(h[1, 0], h[0, 0]) for h in hits if h is not None])
    shifts = np.array([h[:2, 3] for h in hits if h is not None])
    assert np.abs(yaws).max() <= 22.5 and np.abs(yaws).max() > 20 and np.abs(shifts).max() <= 2.5
    again = [knocks.transform(3, i) for i in range(400)]
    assert all((a is None and b is None) or np.array_equal(a, b) for a, b in zip(hits, again))


def test_recovery_refuses_mirror_solutions_that_fit_alike():
    """A symmetric scene: the truth and its 180 deg twin fit alike; neither is picked."""
    turn = make_pose(Rotation.from_euler("z", 180, degrees=True).as_matrix(), np.zeros(3))
    truth = Alignment(make_pose(np.eye(3), [1.0, 0, 0]), 0.55, "recovery:0")
    twin = Alignment(turn @ truth.relative, 0.53, "recovery:180")
    near = Alignment(make_pose(Rotation.from_euler("z", 60, degrees=True).as_matrix(), [1.0, 0, 0]), 0.54, "model")
    assert mirror_twin([truth, twin], truth, 0.05) is twin
    assert mirror_twin([truth, near], truth, 0.05) is None  # 60 deg apart: not a mirror
    assert mirror_twin([truth, Alignment(twin.relative, 0.3, "x")], truth, 0.05) is None  # fits far worse


def test_a_tie_keeps_the_motion_prior_but_not_under_the_gate():
    """The velocity guess wins a tie, unless that tie would take the pick under min_fit while
    another guess fits over it (the map would be rebuilt though a guess passed)."""
    velocity = Alignment(make_pose(np.eye(3), [1.0, 0, 0]), 0.299, "velocity")
    model = Alignment(make_pose(np.eye(3), [1.02, 0, 0]), 0.311, "model")
    gated, ungated = RefinementConfig(tie=0.02, min_fit=0.3), RefinementConfig(tie=0.02, min_fit=0.0)
    assert best_alignment([velocity, model], gated) is model
    assert best_alignment([velocity, model], ungated) is velocity  # no gate: the prior wins the tie
    assert best_alignment([Alignment(velocity.relative, 0.52, "velocity"), Alignment(model.relative, 0.53, "model")],
                          gated).candidate == "velocity"  # both over the gate: the prior wins
    low = [Alignment(velocity.relative, 0.20, "velocity"), Alignment(model.relative, 0.21, "model")]
    assert best_alignment(low, gated) is low[0]  # both under it: the prior still wins, and the pipeline falls back


class _TurnedModel:
    """Recovery's model stand-in: each hypothesis returns the scan turned by its yaw."""

    def hypotheses(self, handle, previous, yaws, passes):
        return [(y, make_pose(Rotation.from_euler("z", y, degrees=True).as_matrix(), [1.0, 0, 0])) for y in yaws]


@pytest.mark.parametrize("primary_fit, expected", [(0.35, "model"), (0.2, "mirror:model")])
def test_a_mirror_in_the_recovery_keeps_a_primary_guess_that_fits(primary_fit, expected):
    """Recovery runs below recovery_fit (0.4), above min_fit (0.3) too. When its hypotheses find
    mirror solutions that fit alike (a little better than the primary guess), a primary guess that fits
    (>= min_fit) stands; one that does not gives no pick at all (the map is rebuilt), and the pose goes on
    from that primary guess, not from a hypothesis (a live run: the model's estimate 12 m off)."""
    pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity", recovery_yaws_deg=(0.0, 180.0)))
    pipeline._model, pipeline._previous, pipeline._current = _TurnedModel(), 1, 2
    pipeline.refiner.coarse = lambda scan, guess, candidate, **_: Alignment(guess, primary_fit + 0.03, candidate)
    primary = Alignment(make_pose(np.eye(3), [1.3, 0, 0]), primary_fit, "model")
    chosen = pipeline._recover(None, [primary], primary)
    assert chosen.candidate == expected and pipeline.stats.recoveries == 1 and pipeline.stats.mirrors == 1
    assert chosen.fit == (primary_fit if expected == "model" else 0.0)
    assert np.array_equal(chosen.relative, primary.relative)


def test_recovery_fit_gates_the_yaw_hypotheses(urban, model):
    """recovery_fit 0, or a gap over recovery_max_gap: a 180 deg knock is not recovered (the map is
    rebuilt); recovery_fit 1: the hypotheses run wherever the guesses are refined, and a primary guess
    that is right still wins."""
    frames = urban[:9]
    half_turn = {8: make_pose(Rotation.from_euler("z", 180.0, degrees=True).as_matrix(), np.zeros(3))}
    never = OdometryPipeline(model, PipelineConfig(recovery_fit=0.0))
    try:
        results, _ = _run(never, frames, half_turn)
    finally:
        never.close()
    assert never.stats.recoveries == 0 and results[8].candidate == "fallback" and never.stats.map_restarts == 1
    # the same knock after a gap longer than recovery_max_gap (every gap here, 0.1 s, is): no recovery
    long_gaps = OdometryPipeline(model, PipelineConfig(recovery_max_gap=0.05))
    try:
        results, _ = _run(long_gaps, frames, half_turn)
    finally:
        long_gaps.close()
    assert long_gaps.stats.recoveries == 0 and results[8].candidate == "fallback"
    turn = {8: make_pose(Rotation.from_euler("z", 30.0, degrees=True).as_matrix(), np.zeros(3))}
    always = OdometryPipeline(model, PipelineConfig(recovery_fit=1.0, model_passes=2))
    try:
        results, truths = _run(always, frames, turn)
    finally:
        always.close()
    translation, rotation = _errors(results[8].relative, truths[8])
    assert always.stats.recoveries >= 1 and translation < 0.3 and rotation < 1.0 and always.stats.map_restarts == 0


class _CountedModel:
    """Recovery's model stand-in: hypotheses one at a time, counting those handed out and whether the
    stream was closed (a model process is told to stop)."""

    def __init__(self):
        self.handed, self.closed = 0, False

    def hypotheses(self, handle, previous, yaws, passes):
        try:
            for y in yaws:
                self.handed += 1
                yield y, make_pose(Rotation.from_euler("z", y, degrees=True).as_matrix(), [1.0, 0, 0])
        finally:
            self.closed = True


@pytest.mark.parametrize("limit, refined", [(0.0, 4 + 7), (6.5, 4 + 3), (3.5, 4)])
def test_the_recovery_time_limit_stops_the_hypotheses_and_the_model(monkeypatch, limit, refined):
    """Live, a recovery blocks the stream, and a scan over max_time_gap resets the chain: with
    recovery_time_limit no hypothesis is refined once the scan has taken that long (a clock that each
    coarse step moves by 1 s: the four shifted starts first, then three hypotheses within 6.5 s, or none
    within 3.5 s), and the model stops making more. Without a limit all are refined."""
    clock = [0.0]
    monkeypatch.setattr(pipeline_module.time, "perf_counter", lambda: clock[0])
    pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity", recovery_time_limit=limit))
    pipeline._model, pipeline._previous, pipeline._current = _CountedModel(), 1, 2
    coarse = []

    def refine(scan, guess, candidate, **_):
        clock[0] += 1.0
        coarse.append(candidate)
        return Alignment(guess, 0.1, candidate)

    pipeline.refiner.coarse = refine
    primary = Alignment(np.eye(4), 0.1, "velocity")
    pipeline._recover(None, [primary], primary, limit if limit > 0 else float("inf"))  # the scan began at 0
    assert len(coarse) == refined and pipeline.stats.recoveries == 1 and pipeline.stats.recoveries_cut == (limit > 0)
    assert pipeline._model.handed == {0.0: 7, 6.5: 4, 3.5: 0}[limit]
    assert pipeline._model.closed == (limit != 3.5)  # a stream never read has nothing to close
    assert coarse.count("recovery:shift") == 4


class _NoHypotheses:
    """Recovery's model stand-in whose yaw hypotheses find nothing."""

    def hypotheses(self, handle, previous, yaws, passes):
        return []


@pytest.mark.parametrize("shift, mended", [(2.0, True), (0.0, False)])
def test_recovery_shifts_mend_a_coarse_result_stuck_in_a_wrong_minimum(urban, shift, mended):
    """A guess 3 m off lands the coarse step in a wrong minimum 2.6 m from the truth (fit below the
    gate); the recovery's starts shifted by recovery_shift_m reach the truth; with 0 nothing does."""
    pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity", recovery_shift_m=shift))
    pipeline._model = _NoHypotheses()
    refiner = pipeline.refiner
    previous, scan = (refiner.prepare(urban[i].points, urban[i].time, np.zeros(6)) for i in (4, 6))
    refiner.previous = previous
    truth = invert(urban[4].pose) @ urban[6].pose
    primary = refiner.coarse(scan, make_pose(np.eye(3), [0.0, -3.0, 0.0]) @ truth, "model")
    assert _errors(primary.relative, truth)[0] > 1.0 and primary.fit < refiner.config.min_fit
    chosen = pipeline._recover(scan, [primary], primary)
    translation, rotation = _errors(chosen.relative, truth)
    if mended:
        assert chosen.candidate == "recovery:shift" and translation < 0.05 and rotation < 0.2 and chosen.fit > 0.5
    else:
        assert chosen is primary
    assert pipeline.stats.recoveries == 1 and pipeline.stats.recovery_ms > 0


def test_the_covariances_built_later_and_on_two_threads_are_the_same(urban):
    """The coarse step builds every point's covariance when it first needs one, on covariance_threads: the
    covariances (each point's alone) and what the coarse step computes from them must not change."""
    refiner = OdometryPipeline(None, PipelineConfig(initial_guess="velocity")).refiner
    now = refiner.complete(refiner.prepare(urban[3].points, urban[3].time, np.zeros(6)), threads=1)
    later = refiner.prepare(urban[3].points, urban[3].time, np.zeros(6), index=False)
    assert later.cloud is None and later.tree is None
    assert refiner.index(later) is later and later.tree is not None and not later.covariances
    assert refiner.complete(later, threads=2) is later and later.covariances
    assert np.array_equal(np.asarray(now.cloud.covs()), np.asarray(later.cloud.covs()))
    cloud = later.cloud
    refiner.complete(later, threads=1)
    assert later.cloud is cloud  # built once
    refiner.previous = refiner.prepare(urban[2].points, urban[2].time, np.zeros(6))
    truth = invert(urban[2].pose) @ urban[3].pose
    a, b = refiner.coarse(now, truth, "velocity"), refiner.coarse(later, truth, "velocity")
    assert np.array_equal(a.relative, b.relative) and np.array_equal(a.hessian, b.hessian) and a.fit == b.fit


@pytest.mark.parametrize("bad", [0, True, 2.0, 257])
def test_refinement_threads_must_be_a_count(bad):
    with pytest.raises(UserError, match=r"refinement.num_threads must be an integer in \[1, 256\]"):
        RefinementConfig(num_threads=bad)


def test_the_linearisation_and_fit_on_two_threads_are_the_same(urban):
    """small_gicp's searches find the same neighbours on any thread count, so the covariance's terms and
    the fit score do not move with refinement threads."""
    truth = invert(urban[2].pose) @ urban[3].pose
    results = []
    for threads in (1, 2):
        refiner = MapRefiner(RefinementConfig(num_threads=threads))
        refiner.previous = refiner.prepare(urban[2].points, urban[2].time, np.zeros(6))
        scan = refiner.prepare(urban[3].points, urban[3].time, np.zeros(6))
        results.append(refiner.linearise(scan, Alignment(truth, refiner.fit(scan, truth), "velocity")))
    one, two = results
    assert np.array_equal(one.hessian, two.hessian) and one.error == two.error and one.inliers == two.inliers
    assert one.fit == two.fit > 0.5


_THREADED_RUN = """
import json, sys
import numpy as np
from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig
from pointdifformer_ros.odometry.refinement import RefinementConfig
scans = np.load(sys.argv[1])
pipeline = OdometryPipeline(None, PipelineConfig(initial_guess="velocity", refine=RefinementConfig(num_threads=2)))
n = len(scans["stamps"])
out = [pipeline.process(float(scans["stamps"][i]), scans[f"p{i}"], scans[f"t{i}"]).relative.tolist() for i in range(n)]
print(json.dumps(out))
"""


def test_two_refinement_threads_move_the_poses_in_the_last_bits_only(urban, tmp_path):
    """KISS-ICP's thread limit is per process (its first registration sets it), so the two-thread run is a
    fresh process: KISS-ICP's and small_gicp's parallel reductions may change the last bits, nothing more."""
    frames = urban[:8]
    np.savez(tmp_path / "scans.npz", stamps=np.array([f.stamp for f in frames]),
             **{f"p{i}": f.points for i, f in enumerate(frames)}, **{f"t{i}": f.time for i, f in enumerate(frames)})
    run = subprocess.run([sys.executable, "-c", _THREADED_RUN, str(tmp_path / "scans.npz")], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    two = np.array(json.loads(run.stdout.strip().splitlines()[-1]))
    one, _ = _run(OdometryPipeline(None, PipelineConfig(initial_guess="velocity")), frames)
    for a, b in zip(one, two):
        t, r = _errors(a.relative, b)
        assert t < 1e-6 and r < 1e-5


def test_only_the_coarse_step_builds_every_covariance(urban):
    """KISS-ICP's step, its linearisation and the fit need the k-d trees only (the covariances cost ~25 ms a
    scan); a coarse step completes both clouds, the previous one too."""
    refiner = OdometryPipeline(None, PipelineConfig(initial_guess="velocity")).refiner
    first = refiner.prepare(urban[0].points, urban[0].time, np.zeros(6), index=False)
    refiner.accept(first, np.eye(4), None, np.eye(4))
    assert refiner.previous.tree is not None and not refiner.previous.covariances  # the next scan's target
    second = refiner.prepare(urban[1].points, urban[1].time, np.zeros(6), index=False)
    truth = invert(urban[0].pose) @ urban[1].pose
    found = refiner.linearise(second, Alignment(truth, refiner.fit(refiner.index(second), truth), "velocity"))
    assert found.hessian is not None and found.inliers > 100 and found.fit > 0.3
    assert not second.covariances and not first.covariances
    refiner.coarse(second, truth, "velocity")
    assert second.covariances and first.covariances


def test_the_linearisation_sums_small_gicps_own_terms(urban):
    """Over every cloud point, the numpy GICP normal equations are small_gicp's (its covariances, its
    Hessian at the pose); over the probe (a fifth), scaled to the cloud, they give nearly the same covariance."""
    import small_gicp

    from pointdifformer_ros.geometry import nearest_rotation
    from pointdifformer_ros.odometry.refinement import gicp_normal_equations, plane_covariances

    refiner = OdometryPipeline(None, PipelineConfig(initial_guess="velocity")).refiner
    c = refiner.config
    previous, scan = (refiner.complete(refiner.prepare(urban[i].points, urban[i].time, np.zeros(6))) for i in (5, 6))
    covs = plane_covariances(scan.cloud_points, scan.tree, scan.cloud_points, c.num_neighbors)
    np.testing.assert_allclose(covs, np.asarray(scan.cloud.covs())[:, :3, :3], atol=1e-6)
    pose = nearest_rotation(invert(urban[5].pose) @ urban[6].pose @ make_pose(np.eye(3), [0.05, -0.03, 0.0]))
    hessian, _, inliers = gicp_normal_equations(scan.cloud_points, covs, previous.cloud_points, previous.tree, pose,
                                                c.coarse_gates[-1], c.num_neighbors)
    theirs = small_gicp.align(previous.cloud, scan.cloud, previous.tree, init_T_target_source=pose,
                              registration_type="GICP", max_correspondence_distance=c.coarse_gates[-1],
                              max_iterations=1)
    assert inliers == theirs.num_inliers
    np.testing.assert_allclose(hessian, np.asarray(theirs.H), rtol=1e-6, atol=1e-6 * np.abs(theirs.H).max())
    refiner.previous = previous
    step = Alignment(pose, 0.5, "velocity")
    full = Alignment(pose, 0.5, "velocity", np.asarray(theirs.H), float(theirs.error), int(theirs.num_inliers))
    (ours, ours_condition), (exact, exact_condition) = refiner.covariance(refiner.linearise(scan, step), []), \
        refiner.covariance(full, [])
    np.testing.assert_allclose(np.sqrt(np.diag(ours)), np.sqrt(np.diag(exact)), rtol=0.15)
    assert 0.8 < ours_condition / exact_condition < 1.25


def test_smallest_eigenvectors_in_closed_form_match_eigh():
    from pointdifformer_ros.geometry import smallest_eigenvectors

    rng = np.random.default_rng(3)
    axes = Rotation.random(500, random_state=4).as_matrix()
    spectra = np.concatenate([rng.uniform(0.0, 1.0, (497, 3)), [[1.0, 1.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 2.0]]])
    matrices = axes @ (spectra[:, :, None] * np.eye(3)) @ axes.transpose(0, 2, 1)
    ours = smallest_eigenvectors(matrices)
    theirs = np.linalg.eigh(matrices)[1][:, :, 0]
    assert np.allclose(np.linalg.norm(ours, axis=1), 1.0)
    values = np.einsum("mi,mij,mj->m", ours, matrices, ours)  # the Rayleigh quotient: the smallest eigenvalue
    np.testing.assert_allclose(values, np.linalg.eigvalsh(matrices)[:, 0], atol=1e-9)
    clear = np.sort(spectra, axis=1)[:, 1] - np.sort(spectra, axis=1)[:, 0] > 1e-3
    assert np.all(np.abs(np.einsum("mi,mi->m", ours, theirs))[clear] > 1 - 1e-9)


@pytest.mark.parametrize("sweep_start", [-0.1, -0.05, 0.0])  # the driver stamps the sweep's end, middle, start
def test_the_deskewed_scan_lies_in_the_frame_of_its_header_stamp(sweep_start):
    """Per-point times are relative to the header stamp, and the pose published with that stamp is the
    pose at it: deskewing must bring every point to the stamp's frame, wherever in the sweep it falls
    (kiss-icp's own deskew goes to the sweep's last point: up to 1.4 m off here for a mid-sweep stamp)."""
    from scipy.spatial import cKDTree

    from pointdifformer_ros.geometry import se3_exp
    from pointdifformer_ros.odometry.refinement import MapRefiner

    rng = np.random.default_rng(7)
    direction = rng.normal(size=(20_000, 3))
    world = direction / np.linalg.norm(direction, axis=1, keepdims=True) * rng.uniform(5.0, 50.0, (20_000, 1))
    times = sweep_start + np.sort(rng.uniform(0.0, 0.1, 20_000))
    velocity = np.array([8.0, 0.5, 0.1, 0.02, 0.01, 0.4])  # body twist per second (v, w)
    observed = np.stack([transform_points(invert(se3_exp(velocity * t)), w[None])[0] for t, w in zip(times, world)])
    scan = MapRefiner().prepare(observed, times, velocity)
    assert scan.deskewed
    distance, _ = cKDTree(world).query(scan.frame)
    assert len(scan.frame) > 19_000 and distance.max() < 1e-6
    raw, _ = cKDTree(world).query(observed)
    assert np.median(raw) > 0.05  # the sweep's motion was there to undo
