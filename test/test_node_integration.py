"""End to end over real DDS between processes: ``pointdifformer play`` of a simulated bag ->
``odometry_node`` (the exported model, loaded through model_path) -> a recorder in this process.

Live and offline agree: the node's poses equal OdometryPipeline run directly on the same bag with
the same model and settings. Also: best-effort and reliable publishers, a 5x flood, bad messages,
the reset service, SIGINT, and startup errors.

The model is the shipped one when pointdifformer_ros/models/pointdifformer.pt2 exists; otherwise a
seeded random-weight small model exported into a temporary folder. That case is a plumbing test
(the poses are whatever random weights give, compared live vs offline), not an accuracy test.
"""
from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from test_node_support import (ROOT, Recorder, cli_command, make_cloud, node_command, scene_points, stamp_ns,
                               subprocess_env)

from pointdifformer_ros.geometry import invert  # noqa: E402
from pointdifformer_ros.ros.conversions import extrinsic_from_list, matrix_from_pose_msg  # noqa: E402

SHIPPED = ROOT / "pointdifformer_ros" / "models" / "pointdifformer.pt2"
N_SCANS = 12
BASE_TO_LIDAR = [0.8, 0.0, 1.6, 0.0, 0.0, 0.0871557, 0.9961947]  # 1.6 m up, yawed 10 degrees
NODE = "/pointdifformer"
STARTUP_S = 90.0  # python + torch + model load on a busy 2-core machine


def _export_small_model(path: Path) -> None:
    """A seeded random-weight small PointDifformer through the model helper's export API."""
    import torch

    from pointdifformer_ros.model.config import ModelConfig
    from pointdifformer_ros.model.export import export_model
    from pointdifformer_ros.model.pointdifformer import PointDifformer

    torch.manual_seed(0)
    model = PointDifformer(ModelConfig.small()).eval()
    export_model(model, path, weights="random (test fixture)")


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    if SHIPPED.is_file():
        return SHIPPED
    path = tmp_path_factory.mktemp("model") / "random_small.pt2"  # plumbing only: random weights
    _export_small_model(path)
    return path


@pytest.fixture(scope="module")
def model_points(model_path) -> int:
    from pointdifformer_ros.model.artifact import read_metadata

    return int(read_metadata(model_path)["num_points"])


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory) -> Path:
    from pointdifformer_ros.simulator.simulate import SimConfig, write_simulation

    path = tmp_path_factory.mktemp("sim") / "urban"
    write_simulation(path, SimConfig(frames=N_SCANS, seed=3, columns=256, traffic=False), fmt="bag",
                     progress=False)
    return path


def _settings_values(model_path: Path, num_points: int) -> dict:
    return {"model_path": str(model_path), "device": "cpu", "num_points": num_points,
            "min_points": min(100, num_points), "base_frame": "base_link", "base_to_lidar": BASE_TO_LIDAR}


@pytest.fixture(scope="module")
def offline(sim_bag, model_path, model_points):
    """(stamps ns, LiDAR poses) from OdometryPipeline run directly on the bag: the replay path."""
    from pointdifformer_ros.datasets import open_sequence
    from pointdifformer_ros.model.runtime import load_registrar
    from pointdifformer_ros.ros.parameters import NodeSettings
    from pointdifformer_ros.odometry.pipeline import OdometryPipeline

    import torch

    settings = NodeSettings.from_values(_settings_values(model_path, model_points))
    pipeline = OdometryPipeline(load_registrar(str(model_path), device="cpu", load=False), settings.pipeline)
    stamps, poses, seconds = [], [], []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the node subprocess (OMP_NUM_THREADS=1): same reductions, same bits
    try:
        for frame in open_sequence(sim_bag):
            started = time.perf_counter()
            result = pipeline.process(frame.stamp, frame.points, frame.time)  # times: deskew, as the node
            seconds.append(time.perf_counter() - started)
            stamps.append(round(frame.stamp * 1e9))
            poses.append(result.pose)
    finally:
        torch.set_num_threads(threads)
        pipeline.close()
    return stamps, np.array(poses), float(np.median(seconds))


class NodeProcess:
    """``odometry_node`` as a subprocess with its log in a file."""

    def __init__(self, log: Path, params: dict, remaps: tuple[str, ...] = ()):
        args = [a for remap in remaps for a in ("-r", remap)]
        for key, value in params.items():
            text = ("[" + ",".join(repr(float(x)) for x in value) + "]" if isinstance(value, list)
                    else str(value).lower() if isinstance(value, bool) else str(value))
            args += ["-p", f"{key}:={text}"]
        self.log_path = log
        self._log = open(log, "w")
        self.proc = subprocess.Popen([*node_command(), "--ros-args", *args], env=subprocess_env(),
                                     stdout=self._log, stderr=subprocess.STDOUT)

    def log(self) -> str:
        return self.log_path.read_text()

    def wait_ready(self, timeout: float = STARTUP_S) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if "PointDifformer odometry on" in self.log():
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"odometry_node exited with {self.proc.returncode}:\n{self.log()}")
            time.sleep(0.1)
        raise AssertionError(f"odometry_node not ready after {timeout} s:\n{self.log()}")

    def interrupt(self, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


@pytest.fixture(scope="module")
def recorder():
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry, Path as PathMsg

    rec = Recorder("integration_recorder")
    rec.subscribe(Odometry, f"{NODE}/odometry")
    rec.subscribe(PoseWithCovarianceStamped, f"{NODE}/relative_pose")
    rec.subscribe(PathMsg, f"{NODE}/path")
    rec.subscribe(DiagnosticArray, "/diagnostics")  # every node's status, told apart by name
    yield rec
    rec.close()


@pytest.fixture(scope="module")
def node(tmp_path_factory, model_path, model_points, recorder):
    params = dict(_settings_values(model_path, model_points), queue_size=64, diagnostics_period=0.5,
                  max_time_gap=0.0)
    proc = NodeProcess(tmp_path_factory.mktemp("node") / "node.log", params)
    proc.wait_ready()
    yield proc
    proc.interrupt()


def _play(bag: Path, *args: str) -> subprocess.CompletedProcess:
    result = subprocess.run([*cli_command(), "play", str(bag), *args], env=subprocess_env(),
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return result


def _reset(recorder: Recorder, node: str = NODE) -> None:
    from std_srvs.srv import Trigger

    client = recorder.node.create_client(Trigger, f"{node}/reset")
    try:
        assert client.wait_for_service(timeout_sec=20.0)
        future = client.call_async(Trigger.Request())
        assert recorder.wait_for(future.done, 20.0)
        assert future.result().success
    finally:
        recorder.node.destroy_client(client)
    time.sleep(0.2)  # the worker applies the reset before its next scan


def _odometry(recorder: Recorder, count: int, timeout: float = 120.0) -> list:
    topic = f"{NODE}/odometry"
    assert recorder.wait_for(lambda: len(recorder.got(topic)) >= count, timeout), \
        f"{len(recorder.got(topic))} of {count} odometry messages"
    return recorder.got(topic)


def _diagnostics(recorder: Recorder, node: str = NODE) -> dict:
    """The values of ``node``'s latest "<name>: odometry" status on /diagnostics."""
    name = f"{node.lstrip('/')}: odometry"
    statuses = [s for m in recorder.got("/diagnostics") for s in m.status if s.name == name and s.values]
    assert statuses, f"no {name!r} status on /diagnostics"
    assert statuses[-1].hardware_id == "cpu"
    return {kv.key: kv.value for kv in statuses[-1].values}


def _check_against_offline(msgs: list, offline) -> None:
    stamps, lidar_poses, _ = offline
    assert [stamp_ns(m) for m in msgs] == stamps  # one Odometry per scan, same stamps, in order
    extrinsic = extrinsic_from_list(BASE_TO_LIDAR)
    for msg, lidar_pose in zip(msgs, lidar_poses):
        assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
        expected = extrinsic @ lidar_pose @ invert(extrinsic)
        np.testing.assert_allclose(matrix_from_pose_msg(msg.pose.pose), expected, atol=1e-5)
        values = np.r_[np.asarray(msg.pose.covariance), np.asarray(msg.twist.covariance)]
        assert np.all(np.isfinite(values)) and np.asarray(msg.pose.covariance)[0] > 0
    np.testing.assert_allclose(matrix_from_pose_msg(msgs[0].pose.pose), np.eye(4), atol=1e-12)


def test_live_equals_offline_with_a_reliable_publisher(node, recorder, sim_bag, offline, model_path):
    from pointdifformer_ros.model.runtime import load_registrar

    assert f"({load_registrar(model_path, load=False).precision} programs)" in node.log()  # the startup line says
    recorder.clear()
    _play(sim_bag, "--qos", "reliable", "--rate", "2")
    msgs = _odometry(recorder, N_SCANS)
    time.sleep(0.5)
    assert len(recorder.got(f"{NODE}/odometry")) == N_SCANS  # no extra messages either
    _check_against_offline(msgs, offline)
    rel = recorder.got(f"{NODE}/relative_pose")
    assert [stamp_ns(m) for m in rel] == offline[0]
    for k in range(1, N_SCANS):  # odometry_k = odometry_{k-1} * relative_k, all in base_link
        chained = matrix_from_pose_msg(msgs[k - 1].pose.pose) @ matrix_from_pose_msg(rel[k].pose.pose)
        np.testing.assert_allclose(chained, matrix_from_pose_msg(msgs[k].pose.pose), atol=1e-6)
    speed = np.linalg.norm([msgs[-1].twist.twist.linear.x, msgs[-1].twist.twist.linear.y])
    step = np.linalg.norm(matrix_from_pose_msg(rel[-1].pose.pose)[:2, 3])
    assert speed == pytest.approx(step / 0.1, rel=0.05)  # twist = motion over the 0.1 s between scans
    path = recorder.got(f"{NODE}/path")[-1]
    assert len(path.poses) == N_SCANS and path.header.frame_id == "odom"


def test_best_effort_publisher_after_reset(node, recorder, sim_bag, offline):
    """Over best effort a ~330 KB scan is lost when the publisher's 512 KB shared-memory segment still
    holds the one before (on a loaded host 3 of 30 plays lost scan 1): play loads the package's Fast
    DDS profile (0 of 30 lost)."""
    _reset(recorder)
    recorder.clear()
    _play(sim_bag, "--qos", "best_effort", "--rate", "2")
    msgs = _odometry(recorder, N_SCANS)
    _check_against_offline(msgs, offline)  # the reset restarted the chain at identity


def test_bad_messages_are_survived(node, recorder):
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import PointCloud2

    _reset(recorder)
    recorder.clear()
    t0 = 2_000 * 10**9
    step = 100_000_000
    good = scene_points(6000, seed=1)
    few = good[:20]
    nan = np.full((1000, 3), np.nan, np.float32)
    sequence = [
        ("good", make_cloud(good, t0)),
        ("empty", make_cloud(np.zeros((0, 3)), t0 + step)),
        ("missing z", make_cloud(None, t0 + 2 * step, fields={"x": good[:, 0], "y": good[:, 1]})),
        ("all NaN", make_cloud(nan, t0 + 3 * step)),
        ("too few points", make_cloud(few, t0 + 4 * step)),
        ("duplicate stamp", make_cloud(good, t0)),
        ("good", make_cloud(good, t0 + 5 * step)),
        ("backwards", make_cloud(good, t0 - step)),  # resets the chain: identity again
        ("good", make_cloud(good, t0)),
    ]
    for msg in sequence:
        msg[1].header.frame_id = "lidar"
    pub = recorder.node.create_publisher(PointCloud2, "/points", QoSProfile(depth=20))
    try:
        assert recorder.wait_for(lambda: pub.get_subscription_count() > 0, 20.0)
        time.sleep(0.3)
        for _, msg in sequence:
            pub.publish(msg)
            time.sleep(0.05)
        msgs = _odometry(recorder, 4)
        time.sleep(1.0)
    finally:
        recorder.node.destroy_publisher(pub)
    msgs = recorder.got(f"{NODE}/odometry")
    assert [stamp_ns(m) for m in msgs] == [t0, t0 + 5 * step, t0 - step, t0]
    poses = [matrix_from_pose_msg(m.pose.pose) for m in msgs]
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(poses[2], np.eye(4), atol=1e-12)
    assert all(np.all(np.isfinite(p)) for p in poses)
    assert node.proc.poll() is None
    assert recorder.wait_for(lambda: int(_diagnostics(recorder)["scans_skipped"]) >= 5, 5.0)
    log = node.log()
    assert "Traceback" not in log and "skipped" in log and "odometry reset" in log


def test_flood_at_5x_drops_frames_but_stays_live(tmp_path, model_path, model_points, recorder, sim_bag, offline):
    """queue_size 1, a reliable subscription, scans at 5x the recorded 10 Hz.

    50 Hz overloads the shipped model (~100 ms per scan). The small random-weight model can be
    faster than that, so the rate is raised until scans arrive 3x faster than the pipeline ran
    offline on this machine: the test is about overload, whatever the model's speed.
    """
    from nav_msgs.msg import Odometry

    rate = max(5.0, 3 * 0.1 / offline[2])  # interval 0.1 s / rate <= a third of the time per scan
    params = dict(_settings_values(model_path, model_points), queue_size=1, qos_reliability="reliable",
                  diagnostics_period=0.5, max_time_gap=0.0)
    name = "/pointdifformer_flood"  # beside the module's node, on its own input topic
    recorder.subscribe(Odometry, f"{name}/odometry")
    flood = NodeProcess(tmp_path / "flood.log", params, remaps=("__node:=pointdifformer_flood",
                                                                "points:=/flood_points"))
    try:
        flood.wait_ready()
        _play(sim_bag, "--qos", "reliable", "--rate", f"{rate:.3f}", "--topic", "/flood_points")
        last = offline[0][-1]
        topic = f"{name}/odometry"
        assert recorder.wait_for(lambda: any(stamp_ns(m) == last for m in recorder.got(topic)), 60.0)
        time.sleep(1.2)  # a diagnostics period after the last scan
        msgs = recorder.got(topic)
        diag = _diagnostics(recorder, name)
        assert flood.proc.poll() is None
        received, dropped = int(diag["scans_received"]), int(diag["scans_dropped"])
        assert 1 < len(msgs) < N_SCANS and dropped > 0 and len(msgs) + dropped == received <= N_SCANS
        assert int(diag["scans_skipped"]) == 0
        for m in msgs:
            assert np.all(np.isfinite(matrix_from_pose_msg(m.pose.pose)))
        _reset(recorder, name)  # still answers services
    finally:
        assert flood.interrupt() == 0
    assert "Traceback" not in flood.log()


def test_sigint_exits_cleanly(node):
    assert node.interrupt() == 0
    assert "Traceback" not in node.log()


@pytest.mark.parametrize("args, message", [
    (["-p", "device:=gpu"], "parameter device must be one of cpu, cuda, auto"),
    (["-p", "model_path:=/nonexistent/model.pt2"], "/nonexistent/model.pt2"),
    (["-p", "base_to_lidar:=[0.0,0.0,1.0]"], "base_to_lidar must have 7 numbers"),
])
def test_startup_errors_exit_2_with_one_line(args, message):
    result = subprocess.run([*node_command(), "--ros-args", "-p", "device:=cpu", *args],
                            env=subprocess_env(), capture_output=True, text=True, timeout=STARTUP_S)
    assert result.returncode == 2
    assert message in result.stderr and "Traceback" not in result.stderr + result.stdout
