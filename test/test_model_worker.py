"""The model step in its own process: the same answers as in this process, errors that arrive as they would."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest
import torch

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.model.runtime import load_registrar
from pointdifformer_ros.model.worker import (LocalModel, ModelProcess, PointChannel, model_step, register_threads,
                                             torch_threads)
from pointdifformer_ros.registration import Registration
from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig
from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence


@pytest.fixture(scope="module")
def frames():
    return list(simulate_sequence(SimConfig(preset="urban", sensor="hdl64", frames=5, seed=4244, traffic=False)))


@pytest.fixture(scope="module")
def registrar():
    return load_registrar(precision="float32")


@pytest.fixture()
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the model process's default: the same arithmetic on both sides
    yield
    torch.set_num_threads(threads)


def test_the_process_answers_as_this_process_does(frames, registrar, one_thread):
    local, child = LocalModel(registrar), ModelProcess(str(registrar.path), "cpu", "float32", threads=1)
    try:
        pre = registrar.preprocess
        previous = {}
        for name, executor in (("local", local), ("child", child)):
            first = executor.start(frames[0].points, pre, [0], None)()
            assert first.relative is None
            second = executor.start(frames[1].points, pre, [0], first.handle)()
            previous[name] = (first.handle, second)
        a, b = previous["local"][1], previous["child"][1]
        np.testing.assert_allclose(a.relative, b.relative, atol=1e-5)
        assert a.quality == pytest.approx(b.quality, abs=1e-5)
        assert set(b.timings_ms) == {"preprocess", "encode", "register"}

        # a scan that fails there fails here, and the chain's previous scan is still there after it
        pending = child.start(np.zeros((5, 3)), pre, [0], previous["child"][0])
        with pytest.raises(ScanError, match="min_points"):
            pending()
        again = child.start(frames[1].points, pre, [0], previous["child"][0])()
        np.testing.assert_allclose(again.relative, b.relative, atol=1e-6)
        hypotheses = list(child.hypotheses(frames[1].points, pre, 0, [0.0, 90.0], previous["child"][0]))
        assert [yaw for yaw, _ in hypotheses] == [0.0, 90.0]
        np.testing.assert_allclose(hypotheses[0][1], next(local.hypotheses(frames[1].points, pre, 0, [0.0],
                                                                           previous["local"][0]))[1], atol=1e-5)
    finally:
        child.close()
    with pytest.raises(RuntimeError, match="model process has stopped"):
        child.start(frames[2].points, registrar.preprocess, [0], None)


def test_a_killed_model_process_is_started_again_and_the_odometry_goes_on(frames, registrar):
    pipeline = OdometryPipeline(registrar, PipelineConfig(preprocess=registrar.preprocess))
    try:
        steps = [pipeline.process(f.stamp, f.points, f.time) for f in frames[:2]]
        pipeline._model._process.kill()  # out of memory, say
        pipeline._model._process.wait()
        steps += [pipeline.process(f.stamp, f.points, f.time) for f in frames[2:]]
    finally:
        pipeline.close()
    assert pipeline.stats.model_restarts == 1 and pipeline.stats.resets == 0
    assert not any(s.first for s in steps[1:]) and steps[2].model_relative is None  # the velocity guess went on
    assert steps[-1].model_relative is not None  # the new process has the previous scan's encodings again


def test_with_the_model_as_the_only_guess_a_lost_process_restarts_the_chain(frames, registrar):
    pipeline = OdometryPipeline(registrar, PipelineConfig(preprocess=registrar.preprocess, initial_guess="model"))
    try:
        steps = [pipeline.process(f.stamp, f.points, f.time) for f in frames[:2]]
        pipeline._model._process.kill()
        pipeline._model._process.wait()
        with pytest.raises(ScanError):  # no guess for this scan: skipped, nothing changed
            pipeline.process(frames[2].stamp, frames[2].points, frames[2].time)
        restarted = pipeline.process(frames[3].stamp, frames[3].points, frames[3].time)
        after = pipeline.process(frames[4].stamp, frames[4].points, frames[4].time)
    finally:
        pipeline.close()
    assert restarted.first and "model's encodings were lost" in restarted.event and pipeline.stats.resets == 1
    assert after.candidate in ("model", "model+velocity") and not after.first and steps[1].candidate != "first"


def test_a_missing_model_file_is_a_one_line_error(tmp_path):
    with pytest.raises(UserError, match="bad.pt2"):
        ModelProcess(str(tmp_path / "bad.pt2"))


def test_the_pipeline_runs_the_model_beside_the_refinement(frames, registrar, one_thread):
    poses = {}
    for in_child in (True, False):
        lazy = load_registrar(precision="float32", load=False)
        pipeline = OdometryPipeline(lazy, PipelineConfig(model_process=in_child, preprocess=registrar.preprocess))
        assert isinstance(pipeline._model, ModelProcess if in_child else LocalModel)
        assert lazy.loaded is not in_child  # loaded where it runs, once, at startup
        try:
            steps = [pipeline.process(f.stamp, f.points, f.time) for f in frames]
        finally:
            pipeline.close()
        assert all(s.model_relative is not None for s in steps[1:])
        poses[in_child] = np.array([s.pose for s in steps])
    np.testing.assert_allclose(poses[True], poses[False], atol=1e-6)


def test_model_threads_must_be_a_positive_integer():
    with pytest.raises(UserError, match="model_threads"):
        PipelineConfig(model_threads=0)
    for bad in (1.5, -1, True):
        with pytest.raises(UserError, match="model_register_threads"):
            PipelineConfig(model_register_threads=bad)


@pytest.mark.parametrize("configured, device, precision, points, expected", [
    (3, "cpu", "float32", 512, 3), (1, "cpu", "float32", 512, 1),
    (0, "cpu", "float32", 512, 2),  # the model is the slow side: its second core is free while it registers
    (0, "cpu", "float32", 256, 1),  # the model finishes first: a second thread would slow the refinement
    (0, "cpu", "int8", 512, 2), (0, "cpu", "bfloat16", 512, 1), (0, "cuda", "float32", 512, 1)])
def test_auto_registration_threads_follow_the_side_that_waits(configured, device, precision, points, expected,
                                                              monkeypatch):
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert register_threads(configured, device, precision, points) == expected
    monkeypatch.setattr("os.cpu_count", lambda: 1)
    assert register_threads(0, "cpu", "float32", 512) == 1


class ThreadsSeen:
    """A registrar that records torch's thread count at each call."""

    num_points = None

    def __init__(self):
        self.seen = []

    def encode(self, points):
        self.seen.append(("encode", torch.get_num_threads()))
        return points

    def register(self, previous, current):
        self.seen.append(("register", torch.get_num_threads()))
        return Registration(np.eye(3), np.zeros(3), 1.0, True)


def test_the_registration_runs_on_the_threads_given_once_the_scan_is_encoded(frames, one_thread):
    seen = ThreadsSeen()
    pre = load_registrar(precision="float32", load=False).preprocess
    first = model_step(seen, frames[0].points, pre, [0], None, register_threads=2)[0]
    model_step(seen, frames[1].points, pre, [0], first, passes=2, register_threads=2)
    assert seen.seen == [("encode", 1), ("encode", 1), ("register", 2), ("encode", 2), ("register", 2)]
    assert torch.get_num_threads() == 1  # restored
    seen.seen.clear()
    model_step(seen, frames[1].points, pre, [0], first, register_threads=None)
    assert seen.seen == [("encode", 1), ("register", 1)]


def test_the_process_answers_to_the_bit_however_long_it_is_left_waiting(frames, registrar, one_thread):
    """Taken at once or a second later (the refinement still running), the process registers on the same
    threads, so the answer is the same to the last bit, and the same as model_step's here on those threads
    (one and two threads differ in the last bit: the pose must not follow timing)."""
    child = ModelProcess(str(registrar.path), "cpu", "float32", threads=1, register_threads=2)
    pre = registrar.preprocess
    try:
        first = child.start(frames[0].points, pre, [0], None)()
        waited = child.start(frames[1].points, pre, [0], first.handle)()
        first = child.start(frames[0].points, pre, [0], None)()
        pending = child.start(frames[1].points, pre, [0], first.handle)
        time.sleep(1.0)
        busy = pending()
        yaws = next(child.hypotheses(frames[1].points, pre, 0, [30.0], first.handle))[1]
    finally:
        child.close()
    np.testing.assert_array_equal(busy.relative, waited.relative)
    here_first = model_step(registrar, frames[0].points, pre, [0], None)[0]
    here = model_step(registrar, frames[1].points, pre, [0], here_first, register_threads=2)[1]
    np.testing.assert_array_equal(waited.relative, here)
    local = LocalModel(registrar)
    with torch_threads(2):
        here_yaws = next(local.hypotheses(frames[1].points, pre, 0, [30.0], here_first))[1]
    np.testing.assert_array_equal(yaws, here_yaws)


def test_hypotheses_arrive_one_by_one_and_a_stream_closed_early_leaves_the_process_in_step(frames, registrar,
                                                                                          one_thread):
    """The recovery refines each hypothesis as it arrives and may stop early (its time limit): closing the
    stream stops the model process, and what it found before the stop does not reach the next request."""
    child = ModelProcess(str(registrar.path), "cpu", "float32", threads=1)
    pre, yaws = registrar.preprocess, [0.0, 30.0, 60.0, 90.0, 180.0]
    try:
        first = child.start(frames[0].points, pre, [0], None)()
        whole = list(child.hypotheses(frames[1].points, pre, 0, yaws, first.handle))
        stream = child.hypotheses(frames[1].points, pre, 0, yaws, first.handle)
        assert next(stream)[0] == 0.0
        stream.close()
        step = child.start(frames[1].points, pre, [0], first.handle)()
        again = list(child.hypotheses(frames[1].points, pre, 0, yaws[:2], first.handle))
    finally:
        child.close()
    assert [yaw for yaw, _ in whole] == yaws
    assert step.relative is not None and step.relative.shape == (4, 4)  # a step's answer, not a stale hypothesis
    np.testing.assert_allclose(step.relative, whole[0][1], atol=1e-6)  # yaw 0 is the plain registration
    assert [yaw for yaw, _ in again] == yaws[:2] and np.array_equal(again[1][1], whole[1][1])


def test_model_passes_run_alike_in_the_process_and_move_the_estimate(frames, registrar, one_thread):
    """Two passes: the process and this process agree, and the second pass changes the first pass's
    answer (it registers the scan moved by it)."""
    local, child = LocalModel(registrar), ModelProcess(str(registrar.path), "cpu", "float32", threads=1)
    pre, answers = registrar.preprocess, {}
    try:
        for name, executor in (("local", local), ("child", child)):
            first = executor.start(frames[0].points, pre, [0], None)()
            for passes in (1, 2):
                answers[name, passes] = executor.start(frames[2].points, pre, [0], first.handle, passes)().relative
                first = executor.start(frames[0].points, pre, [0], None)()  # the child keeps only the last two
            answers[name, "yaws"] = list(executor.hypotheses(frames[2].points, pre, 0, [0.0, 30.0], first.handle, 2))
    finally:
        child.close()
    np.testing.assert_allclose(answers["child", 2], answers["local", 2], atol=1e-5)
    # recovery's hypotheses take the same passes: the unturned one is the two-pass answer
    for (_, a), (_, b) in zip(answers["child", "yaws"], answers["local", "yaws"]):
        np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(answers["local", "yaws"][0][1], answers["local", 2], atol=1e-5)
    assert np.abs(answers["local", 2][:3, 3] - answers["local", 1][:3, 3]).max() > 1e-3


@pytest.mark.parametrize("shared", [True, False])
def test_scans_reach_the_model_process_whole_through_shared_memory_or_the_socket(shared):
    """A scan written into the channel reads back bit for bit (x, y, z and any further columns, larger
    scans growing the memory), and reading copies it: the next scan may overwrite the memory."""
    sender = PointChannel.create() if shared else PointChannel(None)
    receiver = PointChannel(os.dup(sender.fd) if shared else None)  # the model process's own descriptor
    rng = np.random.default_rng(3)
    try:
        for n, columns, dtype in ((1000, 4, np.float32), (50_000, 3, np.float32), (2000, 3, np.float64)):
            scan = rng.normal(size=(n, columns)).astype(dtype)
            got = receiver.read(sender.write(scan))
            assert got.dtype == np.float32 and got.shape[0] == n
            assert np.array_equal(got[:, :3], scan[:, :3].astype(np.float32))
            if shared:
                sender.write(np.zeros_like(scan, dtype=np.float32))
                assert np.array_equal(got[:, :3], scan[:, :3].astype(np.float32))
    finally:
        receiver.close()
        sender.close()
