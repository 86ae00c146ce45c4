"""The model in its own process: the same answers as in this process, whenever they are computed; scans
that travel whole; errors that arrive as they would; a quiet exit when its parent goes."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from multiprocessing.connection import Connection

import numpy as np
import pytest
import torch

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.model.runtime import load_registrar
from pointdifformer_ros.model.store import ScanStore
from pointdifformer_ros.model.worker import LocalModel, ModelProcess, ModelProcessError, ScanChannel, register_threads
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


def _pair(executor, frames, pre, first=0, second=1, passes=1):
    """(handle of the first scan, the registration of the second to it)."""
    a = executor.submit(frames[first].points, pre, [0], None)
    b = executor.submit(frames[second].points, pre, [0], a)
    return a, executor.request(a, b, passes)()


def test_the_process_answers_as_this_process_does(frames, registrar, one_thread):
    local, child = LocalModel(registrar), ModelProcess(str(registrar.path), "cpu", "float32", threads=1)
    try:
        pre = registrar.preprocess
        first, answers = {}, {}
        for name, executor in (("local", local), ("child", child)):
            first[name], answers[name] = _pair(executor, frames, pre)
        a, b = answers["local"], answers["child"]
        np.testing.assert_allclose(a.relative, b.relative, atol=1e-5)
        assert a.quality == pytest.approx(b.quality, abs=1e-5)
        assert set(b.timings_ms) == {"preprocess", "encode", "register"}  # both scans encoded for this pair

        # a scan that fails there fails here, and the chain's previous scan is still there after it
        bad = child.submit(np.zeros((5, 3)), pre, [0], first["child"])
        with pytest.raises(ScanError, match="min_points"):
            child.request(first["child"], bad)()
        again = child.submit(frames[1].points, pre, [0], first["child"])
        repeat = child.request(first["child"], again)()
        np.testing.assert_allclose(repeat.relative, b.relative, atol=1e-6)
        assert set(repeat.timings_ms) == {"preprocess", "encode", "register"}  # only the new scan was encoded
        hypotheses = list(child.hypotheses(again, first["child"], [0.0, 90.0]))
        assert [yaw for yaw, _ in hypotheses] == [0.0, 90.0]
        here = local.submit(frames[1].points, pre, [0], first["local"])
        np.testing.assert_allclose(hypotheses[0][1], next(local.hypotheses(here, first["local"], [0.0]))[1],
                                   atol=1e-5)
        with pytest.raises(ScanError, match="holds no scan"):  # dropped: only the kept scan and the newest stay
            child.request(bad, again)()
    finally:
        child.close()
    with pytest.raises(ModelProcessError, match="model process has stopped"):
        _pair(child, frames, registrar.preprocess)


def test_a_scan_waits_here_until_a_pair_needs_it_and_encoding_ahead_answers_alike(frames, registrar, one_thread):
    """Without encode_ahead nothing travels per scan; with it the process encodes while idle. Either way,
    on the same threads, a pair's answer is the same to the bit."""
    lazy = ModelProcess(str(registrar.path), "cpu", "float32", threads=1)
    ahead = ModelProcess(str(registrar.path), "cpu", "float32", threads=1, encode_ahead=True)
    pre = registrar.preprocess
    try:
        handles = {}
        for name, executor in (("lazy", lazy), ("ahead", ahead)):
            handles[name] = [executor.submit(frames[0].points, pre, [0], None)]
            handles[name].append(executor.submit(frames[1].points, pre, [0], handles[name][0]))
        assert set(lazy._unsent) == set(handles["lazy"]) and not ahead._unsent
        time.sleep(2.0)  # the process encodes the newest scan, then the kept one
        answers = {name: executor.request(*handles[name])() for name, executor in (("lazy", lazy), ("ahead", ahead))}
    finally:
        lazy.close()
        ahead.close()
    assert set(answers["ahead"].timings_ms) == {"register"}  # both were encoded before the pair was asked for
    assert set(answers["lazy"].timings_ms) == {"preprocess", "encode", "register"}
    np.testing.assert_array_equal(answers["lazy"].relative, answers["ahead"].relative)


def test_a_killed_model_process_is_started_again_and_the_odometry_goes_on(frames, registrar):
    pipeline = OdometryPipeline(registrar, PipelineConfig(preprocess=registrar.preprocess, model_schedule="every_scan"))
    try:
        steps = [pipeline.process(f.stamp, f.points, f.time) for f in frames[:2]]
        pipeline._model._process.kill()  # out of memory, say
        pipeline._model._process.wait()
        steps += [pipeline.process(f.stamp, f.points, f.time) for f in frames[2:]]
    finally:
        pipeline.close()
    assert pipeline.stats.model_restarts == 1 and pipeline.stats.resets == 0
    assert not any(s.first for s in steps[1:]) and steps[2].model_relative is None  # the velocity guess went on
    assert steps[-1].model_relative is not None  # the new process has the previous scan again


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
        pipeline = OdometryPipeline(lazy, PipelineConfig(model_process=in_child, preprocess=registrar.preprocess,
                                                         model_schedule="every_scan", model_register_threads=1))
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


def test_scans_are_encoded_once_as_set_and_registered_on_the_threads_given(frames, one_thread):
    seen = ThreadsSeen()
    pre = load_registrar(precision="float32", load=False).preprocess
    store = ScanStore(seen, register_threads=2)
    store.add(1, frames[0].points, pre, [0], None)
    store.add(2, frames[1].points, pre, [0], 1)
    store.register(1, 2, passes=2)
    assert seen.seen == [("encode", 1), ("encode", 1), ("register", 2), ("encode", 2), ("register", 2)]
    assert torch.get_num_threads() == 1  # restored
    seen.seen.clear()
    store.register(1, 2)  # both already encoded
    assert seen.seen == [("register", 2)]
    assert not store.work()  # nothing to encode ahead unless asked to


def test_the_process_answers_to_the_bit_however_long_it_is_left_waiting(frames, registrar, one_thread):
    """Taken at once or a second later (the refinement still running), the process registers on the same
    threads, so the answer is the same to the last bit, and the same as a ScanStore's here on those threads
    (one and two threads differ in the last bit: the pose must not follow timing)."""
    child = ModelProcess(str(registrar.path), "cpu", "float32", threads=1, register_threads=2)
    pre = registrar.preprocess
    try:
        _, waited = _pair(child, frames, pre)
        first = child.submit(frames[0].points, pre, [0], None)
        second = child.submit(frames[1].points, pre, [0], first)
        pending = child.request(first, second)
        time.sleep(1.0)
        busy = pending()
        yaws = next(iter(child.hypotheses(second, first, [30.0])))[1]
    finally:
        child.close()
    np.testing.assert_array_equal(busy.relative, waited.relative)
    store = ScanStore(registrar, register_threads=2)
    store.add(1, frames[0].points, pre, [0], None)
    store.add(2, frames[1].points, pre, [0], 1)
    np.testing.assert_array_equal(waited.relative, store.register(1, 2).relative)
    np.testing.assert_array_equal(yaws, next(store.hypotheses(2, 1, [30.0]))[1])


def test_hypotheses_arrive_one_by_one_and_a_stream_closed_early_leaves_the_process_in_step(frames, registrar,
                                                                                          one_thread):
    """The recovery refines each hypothesis as it arrives and may stop early (its time limit), or before
    it reads any: closing the stream stops the model process, and what it found before the stop does not
    reach the next request."""
    child = ModelProcess(str(registrar.path), "cpu", "float32", threads=1)
    pre, yaws = registrar.preprocess, [0.0, 30.0, 60.0, 90.0, 180.0]
    try:
        first = child.submit(frames[0].points, pre, [0], None)
        current = child.submit(frames[1].points, pre, [0], first)
        whole = list(child.hypotheses(current, first, yaws))
        stream = child.hypotheses(current, first, yaws)
        assert next(stream)[0] == 0.0
        stream.close()
        child.hypotheses(current, first, yaws).close()  # never read
        step = child.request(first, current)()
        again = list(child.hypotheses(current, first, yaws[:2]))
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
            for passes in (1, 2):
                first, answer = _pair(executor, frames, pre, 0, 2, passes)
                answers[name, passes] = answer.relative
            current = executor.submit(frames[2].points, pre, [0], first)
            answers[name, "yaws"] = list(executor.hypotheses(current, first, [0.0, 30.0], 2))
    finally:
        child.close()
    np.testing.assert_allclose(answers["child", 2], answers["local", 2], atol=1e-5)
    # recovery's hypotheses take the same passes: the unturned one is the two-pass answer
    for (_, a), (_, b) in zip(answers["child", "yaws"], answers["local", "yaws"]):
        np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(answers["local", "yaws"][0][1], answers["local", 2], atol=1e-5)
    assert np.abs(answers["local", 2][:3, 3] - answers["local", 1][:3, 3]).max() > 1e-3


def test_scans_travel_whole_each_in_its_own_memory_and_a_later_one_overwrites_none():
    """A scan sent reads back bit for bit (x, y, z of any dtype and columns, an empty one too), and sending
    the next scan before the first is read changes nothing of the first: the sender never waits."""
    ours, theirs = socket.socketpair()
    sender = ScanChannel(socket.socket(fileno=os.dup(ours.fileno())))
    receiver = ScanChannel(socket.socket(fileno=os.dup(theirs.fileno())))
    conn_out, conn_in = Connection(ours.detach()), Connection(theirs.detach())
    rng = np.random.default_rng(3)
    scans = [rng.normal(size=(n, columns)).astype(dtype)
             for n, columns, dtype in ((1000, 4, np.float32), (50_000, 3, np.float32), (2000, 3, np.float64), (0, 3, np.float32))]
    try:
        for k, scan in enumerate(scans):  # all sent before any is read
            sender.send(conn_out, ("scan", k), scan)
        for k, scan in enumerate(scans):
            message = conn_in.recv()
            got = receiver.receive(message[-1])
            assert message[:2] == ("scan", k) and got.dtype == np.float32 and got.shape == (len(scan), 3)
            assert np.array_equal(got, scan[:, :3].astype(np.float32))
    finally:
        for item in (sender.sock, receiver.sock, conn_out, conn_in):
            item.close()


def test_ctrl_c_ends_replay_and_its_model_process_quietly(tmp_path):
    """Ctrl-C reaches the whole process group: replay says 'interrupted' (130) and the model process, its
    parent gone, exits without a traceback."""
    from pointdifformer_ros.cli import main

    assert main(["simulate", "--preset", "urban", "--sensor", "hdl64", "--frames", "60", "--seed", "5",
                 "--out", str(tmp_path / "seq")]) == 0
    process = subprocess.Popen([sys.executable, "-m", "pointdifformer_ros.cli", "replay", str(tmp_path / "seq"),
                                "--knocks", "22.5,2.5", "--no-progress"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    time.sleep(6.0)  # the model process loaded and registering
    os.killpg(process.pid, signal.SIGINT)
    _, err = process.communicate(timeout=60)
    text = err.decode()
    assert process.returncode == 130 and "Traceback" not in text and "BrokenPipe" not in text, text
    assert text.strip().splitlines()[-1] == "pointdifformer replay: interrupted"
