"""`pointdifformer play`: topic choice, errors, and real publishing over DDS to a subscriber here."""
from __future__ import annotations

import subprocess
import time
import types
from pathlib import Path

import numpy as np
import pytest

from test_node_support import Recorder, cli_command, scene_points, stamp_ns, subprocess_env

from pointdifformer_ros import cli  # noqa: E402
from pointdifformer_ros.datasets.base import GROUND_TRUTH_TOPIC, POINTS_TOPIC, Frame  # noqa: E402
from pointdifformer_ros.datasets.writers import write_bag  # noqa: E402
from pointdifformer_ros.errors import UserError  # noqa: E402
from pointdifformer_ros.geometry import make_pose  # noqa: E402
from pointdifformer_ros.ros.play import plan_routes  # noqa: E402
from pointdifformer_ros.pointcloud2 import read_cloud  # noqa: E402

N_SCANS = 8
STAMP0 = 1_700_000_000.0


def _frames(n: int = N_SCANS) -> list[Frame]:
    return [Frame(stamp=STAMP0 + 0.1 * k, points=scene_points(1500, seed=k),
                  pose=make_pose(np.eye(3), np.array([0.5 * k, 0.0, 0.0])),
                  intensity=np.linspace(0, 1, 1500, dtype=np.float32)) for k in range(n)]


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("play") / "seq"
    write_bag(path, _frames(), progress=False)
    return path


PC2, ODOM = "sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry"


def test_plan_routes_picks_and_renames():
    topics = {"/points": types.SimpleNamespace(msgtype=PC2, msgcount=3),
              GROUND_TRUTH_TOPIC: types.SimpleNamespace(msgtype=ODOM, msgcount=3)}
    scans, gt = plan_routes(topics, Path("b"), None, "/in", None, False)
    assert (scans.source, scans.target) == ("/points", "/in") and gt.source == GROUND_TRUTH_TOPIC
    assert plan_routes(topics, Path("b"), "/points", None, None, True)[1] is None


@pytest.mark.parametrize("topics, source, gt, no_gt, message", [
    ({"/odom": (ODOM, 1)}, None, None, False, "has no sensor_msgs/msg/PointCloud2 topic"),
    ({"/a": (PC2, 1), "/b": (PC2, 1)}, None, None, False, "several PointCloud2 topics (/a, /b)"),
    ({"/a": (PC2, 1)}, "/c", None, False, "topic /c is not in"),
    ({"/a": (PC2, 1), "/o": (ODOM, 1)}, "/o", None, False, "is nav_msgs/msg/Odometry, not"),
    ({"/a": (PC2, 0)}, None, None, False, "has no messages"),
    ({"/a": (PC2, 1), "/s": ("std_msgs/msg/String", 1)}, None, "/s", False, "ground truth must be one of"),
    ({"/a": (PC2, 1)}, None, "/gt", True, "contradict"),
])
def test_plan_routes_errors(topics, source, gt, no_gt, message):
    topics = {k: types.SimpleNamespace(msgtype=t, msgcount=c) for k, (t, c) in topics.items()}
    with pytest.raises(UserError) as err:
        plan_routes(topics, Path("bag"), source, None, gt, no_gt)
    assert message in str(err.value)


@pytest.mark.parametrize("argv, message", [
    (["play", "/nonexistent/bag"], "does not exist"),
    (["play", "BAG", "--rate", "0"], "--rate must be a positive number"),
    (["play", "BAG", "--clock", "-1"], "--clock rate"),
    (["play", "BAG", "--source-topic", "/nope"], "topic /nope is not in"),
])
def test_cli_errors_are_one_line_exit_2(bag, capsys, argv, message):
    argv = [str(bag) if a == "BAG" else a for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def _play(bag: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*cli_command(), "play", str(bag), *args], env=subprocess_env(),
                          capture_output=True, text=True, timeout=timeout)


def test_play_publishes_every_scan_ground_truth_and_clock(bag):
    from nav_msgs.msg import Odometry
    from rosbags.highlevel import AnyReader
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    recorder = Recorder()
    try:
        recorder.subscribe(PointCloud2, "/renamed")
        recorder.subscribe(Odometry, GROUND_TRUTH_TOPIC)
        recorder.subscribe(Clock, "/clock")
        result = _play(bag, "--topic", "renamed", "--rate", "2", "--clock", "50")
        assert result.returncode == 0, result.stderr
        assert recorder.wait_for(lambda: len(recorder.got("/renamed")) == N_SCANS
                                 and len(recorder.got(GROUND_TRUTH_TOPIC)) == N_SCANS, 10)
        clouds, gts, clocks = recorder.got("/renamed"), recorder.got(GROUND_TRUTH_TOPIC), recorder.got("/clock")
        arrivals = recorder.arrivals["/renamed"]
    finally:
        recorder.close()
    assert f"published {N_SCANS} scans and {N_SCANS} ground-truth messages" in result.stderr
    with AnyReader([bag]) as reader:
        conn = next(c for c in reader.connections if c.topic == POINTS_TOPIC)
        recorded = [reader.deserialize(raw, conn.msgtype) for _, _, raw in reader.messages(connections=[conn])]
    expected_ns = [round((STAMP0 + 0.1 * k) * 1e9) for k in range(N_SCANS)]
    assert [stamp_ns(m) for m in clouds] == expected_ns and [stamp_ns(m) for m in gts] == expected_ns
    for got, want in zip(clouds, recorded):  # byte-identical payloads, same layout
        assert bytes(got.data) == bytes(want.data) and got.point_step == want.point_step
        assert [f.name for f in got.fields] == [f.name for f in want.fields] == ["x", "y", "z", "intensity"]
    assert gts[3].pose.pose.position.x == pytest.approx(1.5)
    clock_ns = [m.clock.sec * 1_000_000_000 + m.clock.nanosec for m in clocks]
    assert len(clocks) >= N_SCANS and clock_ns == sorted(clock_ns)
    assert clock_ns[0] >= expected_ns[0] - 1 and clock_ns[-1] >= expected_ns[-1]
    # --rate 2 paces the 0.7 s recording over 0.35 s: not unpaced (~0 s), not at the recorded rate (0.7 s)
    assert 0.3 < arrivals[-1] - arrivals[0] < 0.6, np.diff(arrivals)


def test_play_ros1_bag_best_effort(tmp_path):
    """A ROS 1 bag (Header with seq) is decoded and copied field by field; best effort is delivered."""
    from rclpy.qos import qos_profile_sensor_data
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import PointCloud2

    from pointdifformer_ros.pointcloud2 import create_cloud

    store = get_typestore(Stores.ROS1_NOETIC)
    t = store.types
    path = tmp_path / "scans.bag"
    points = [scene_points(800, seed=k) for k in range(5)]
    with Writer(path) as writer:
        conn = writer.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=store)
        for k, pts in enumerate(points):
            header = t["std_msgs/msg/Header"](seq=k, stamp=t["builtin_interfaces/msg/Time"](sec=50, nanosec=k * 10**8),
                                              frame_id="velodyne")
            msg = create_cloud(header, {a: pts[:, i] for i, a in enumerate("xyz")},
                               cloud_type=t["sensor_msgs/msg/PointCloud2"], field_type=t["sensor_msgs/msg/PointField"])
            writer.write(conn, 50 * 10**9 + k * 10**8, bytes(store.serialize_ros1(msg, conn.msgtype)))
    recorder = Recorder()
    try:
        recorder.subscribe(PointCloud2, "/velodyne_points", qos_profile_sensor_data)
        result = _play(path, "--qos", "best_effort", "--rate", "5")
        assert result.returncode == 0, result.stderr
        assert recorder.wait_for(lambda: len(recorder.got("/velodyne_points")) == 5, 10), result.stderr
        got = recorder.got("/velodyne_points")
    finally:
        recorder.close()
    for k, msg in enumerate(got):
        assert msg.header.frame_id == "velodyne" and stamp_ns(msg) == 50 * 10**9 + k * 10**8
        cols = read_cloud(msg)
        np.testing.assert_array_equal(np.stack([cols["x"], cols["y"], cols["z"]], 1), points[k])


def test_play_delivers_multi_megabyte_scans_over_best_effort(tmp_path):
    """2 MB scans (a KITTI HDL-64E's size) at 10 Hz over best effort: every one arrives, because play loads
    the package's Fast DDS profile (with Fast DDS's default 512 KB segment a KITTI bag lost 8 of 16)."""
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    frames = [Frame(stamp=STAMP0 + 0.1 * k, points=scene_points(130_000, seed=k), pose=np.eye(4),
                    intensity=np.zeros(130_000, np.float32)) for k in range(N_SCANS)]
    path = tmp_path / "large"
    write_bag(path, frames, progress=False)
    recorder = Recorder()
    try:
        recorder.subscribe(PointCloud2, POINTS_TOPIC, qos_profile_sensor_data)
        result = _play(path, "--qos", "best_effort", "--no-gt")
        assert result.returncode == 0, result.stderr
        assert "Fast DDS profile fastdds_large_scans.xml" in result.stderr
        recorder.wait_for(lambda: len(recorder.got(POINTS_TOPIC)) == N_SCANS, 10)
        got = recorder.got(POINTS_TOPIC)
    finally:
        recorder.close()
    assert [stamp_ns(m) for m in got] == [round(f.stamp * 1e9) for f in frames]
    assert len(got[0].data) >= 2_000_000


def test_play_keeps_a_users_dds_profile(bag, tmp_path):
    from pointdifformer_ros.ros.dds_profile import LARGE_SCANS_PROFILE

    own = tmp_path / "own_profile.xml"
    own.write_text(LARGE_SCANS_PROFILE.read_text())
    env = dict(subprocess_env(), FASTDDS_DEFAULT_PROFILES_FILE=str(own))
    result = subprocess.run([*cli_command(), "play", str(bag), "--wait", "0", "--rate", "10", "--no-gt"], env=env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert f"published {N_SCANS} scans in" in result.stderr and "Fast DDS profile" not in result.stderr


def test_play_without_subscriber_waits_then_publishes(bag):
    started = time.monotonic()
    result = _play(bag, "--wait", "0.5", "--rate", "10", "--no-gt")
    assert result.returncode == 0
    assert "no subscriber on /points after 0.5 s; publishing anyway" in result.stderr
    assert f"published {N_SCANS} scans in" in result.stderr
    assert time.monotonic() - started < 30


def test_loop_runs_until_ctrl_c(bag):
    import signal

    from sensor_msgs.msg import PointCloud2

    recorder = Recorder()
    try:
        recorder.subscribe(PointCloud2, POINTS_TOPIC)
        # a shell runs a background job (`make test &`) with SIGINT ignored, and Python keeps an inherited
        # ignore: give the player the default disposition a terminal's Ctrl-C meets
        proc = subprocess.Popen([*cli_command(), "play", str(bag), "--loop", "--rate", "4"],
                                env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            looped = recorder.wait_for(lambda: len(recorder.got(POINTS_TOPIC)) > N_SCANS + 2, 30)
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                _, err = proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()  # never leave a looping player behind
                raise
        stamps = [stamp_ns(m) for m in recorder.got(POINTS_TOPIC)]
    finally:
        recorder.close()
    assert looped, err
    assert proc.returncode == 130 and "pointdifformer play: interrupted" in err and "Traceback" not in err
    assert stamps[N_SCANS] == stamps[0]  # the second pass starts over with the bag's own stamps
