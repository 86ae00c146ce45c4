"""Bag reader/writer: converter round trip (the Done-when check), ROS 1 / ROS 2 inputs, GT sources, bad input."""
from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from pointdifformer_ros import cli
from pointdifformer_ros.datasets import open_sequence, poses
from pointdifformer_ros.datasets.bag import BagSequence
from pointdifformer_ros.datasets.base import GROUND_TRUTH_TOPIC, POINTS_TOPIC, Frame
from pointdifformer_ros.datasets.kitti import KittiSequence
from pointdifformer_ros.datasets.writers import stamp_ns, write_bag
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import make_pose, quaternion_xyzw, rotation_from_quaternion
from pointdifformer_ros.pointcloud2 import create_cloud

ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)


# --------------------------------------------------------------------------- the Done-when check


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_convert_kitti_round_trip(kitti_root, tmp_path, capsys, storage):
    out = tmp_path / f"k.{storage}"
    rc = cli.main(["convert", "kitti", str(kitti_root), "--sequence", "00", "--out", str(out),
                   "--storage", storage, "--no-progress"])
    assert rc == 0
    assert "wrote 16 scans and 16 ground-truth poses" in capsys.readouterr().out
    source = list(KittiSequence(kitti_root, "00"))

    # 1. through the project's bag reader
    back = list(open_sequence(out))
    assert len(back) == 16
    for a, b in zip(source, back):
        assert b.stamp == a.stamp
        assert np.array_equal(b.points, a.points) and np.array_equal(b.intensity, a.intensity)
        assert b.ring is None and b.time is None
        np.testing.assert_allclose(b.pose, a.pose, rtol=0, atol=1e-9)

    # 2. through rosbags alone, without a typestore: proves the definitions are embedded
    clouds, odoms = [], []
    with AnyReader([out]) as reader:
        assert {c.topic for c in reader.connections} == {POINTS_TOPIC, GROUND_TRUTH_TOPIC}
        for conn, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert timestamp == stamp
            (clouds if conn.topic == POINTS_TOPIC else odoms).append((conn.msgtype, msg))
    assert len(clouds) == 16 and len(odoms) == 16
    for a, (msgtype, cloud), (otype, odom) in zip(source, clouds, odoms):
        assert msgtype == "sensor_msgs/msg/PointCloud2" and otype == "nav_msgs/msg/Odometry"
        assert cloud.header.frame_id == "lidar" and odom.header.frame_id == "map" and odom.child_frame_id == "lidar"
        assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [
            ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
        assert stamp_ns(a.stamp) == cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec
        data = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 4)
        assert cloud.width == len(a.points) and cloud.height == 1
        assert np.array_equal(data[:, :3], a.points) and np.array_equal(data[:, 3], a.intensity)
        p, q = odom.pose.pose.position, odom.pose.pose.orientation
        pose = make_pose(rotation_from_quaternion([q.x, q.y, q.z, q.w]), [p.x, p.y, p.z])
        np.testing.assert_allclose(pose, a.pose, rtol=0, atol=1e-9)


def test_existing_output_is_refused_and_kept(kitti_root, tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "keep").write_text("mine")
    for extra in ([], ["--overwrite"]):  # a folder the tools did not write survives --overwrite too
        rc = cli.main(["convert", "kitti", str(kitti_root), "--limit", "1", "--out", str(mine), "--no-progress",
                       *extra])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1, err
        assert ("--overwrite" in err) and ((".pointdifformer_output" in err) == bool(extra)), err
        assert (mine / "keep").read_text() == "mine"
    out = tmp_path / "k.mcap"
    for start in (0, 3):  # the tools' own output is replaced with --overwrite
        rc = cli.main(["convert", "kitti", str(kitti_root), "--limit", "2", "--start", str(start), "--out", str(out),
                       "--overwrite", "--no-progress"])
        assert rc == 0
    assert [f.stamp for f in BagSequence(out)] == [f.stamp for f in KittiSequence(kitti_root, start=3, limit=2)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.mcap", "mine"]


# --------------------------------------------------------------------------- writing test bags


def _cloud_msg(store, ns: int, arrays: dict[str, np.ndarray], frame_id: str = "lidar"):
    t = store.types
    stamp = t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    fields = {"header": {"stamp": stamp, "frame_id": frame_id}}
    if "seq" in t["std_msgs/msg/Header"].__dataclass_fields__:
        fields["header"]["seq"] = 0
    header = t["std_msgs/msg/Header"](**fields["header"])
    return create_cloud(header, arrays, cloud_type=t["sensor_msgs/msg/PointCloud2"],
                        field_type=t["sensor_msgs/msg/PointField"])


def _pose_msg(store, msgtype: str, ns: int, pose: np.ndarray):
    t = store.types
    stamp = t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    header_fields = {"stamp": stamp, "frame_id": "map"}
    if "seq" in t["std_msgs/msg/Header"].__dataclass_fields__:
        header_fields["seq"] = 0
    header = t["std_msgs/msg/Header"](**header_fields)
    q = quaternion_xyzw(pose[:3, :3])
    quat = t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
    if msgtype == "geometry_msgs/msg/TransformStamped":
        tr = t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]), rotation=quat)
        return t[msgtype](header=header, child_frame_id="lidar", transform=tr)
    p = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
                                    orientation=quat)
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return t[msgtype](header=header, pose=p)
    return t[msgtype](header=header, pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36)))


def _scene(n: int = 4, seed: int = 0) -> tuple[list[int], list[dict[str, np.ndarray]], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    stamps = [1_700_000_000_000_000_000 + i * 100_000_000 for i in range(n)]
    clouds, gts = [], []
    for i in range(n):
        m = 30 + i
        clouds.append({"x": rng.normal(size=m).astype(np.float32), "y": rng.normal(size=m).astype(np.float32),
                       "z": rng.normal(size=m).astype(np.float32), "intensity": rng.random(m).astype(np.float32)})
        gts.append(make_pose(rotation_from_quaternion(rng.normal(size=4)), rng.normal(size=3)))
    return stamps, clouds, gts


def write_ros2_bag(path: Path, messages: list[tuple[str, str, int, object]], storage: str = "mcap") -> Path:
    """messages: (topic, msgtype, record ns, message) — written with embedded definitions."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {}
        for topic, msgtype, ns, msg in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ROS2)
            writer.write(conns[topic], ns, ROS2.serialize_cdr(msg, msgtype))
    return path


def _scan_messages(store, stamps, clouds, topic=POINTS_TOPIC):
    return [(topic, "sensor_msgs/msg/PointCloud2", ns, _cloud_msg(store, ns, c)) for ns, c in zip(stamps, clouds)]


def _assert_frames(frames: list[Frame], stamps, clouds, gts=None):
    assert len(frames) == len(stamps)
    for i, frame in enumerate(frames):
        assert frame.stamp == stamps[i] / 1e9
        xyz = np.column_stack([clouds[i]["x"], clouds[i]["y"], clouds[i]["z"]])
        assert np.array_equal(frame.points, xyz) and np.array_equal(frame.intensity, clouds[i]["intensity"])
        if gts is None:
            assert frame.pose is None
        else:
            np.testing.assert_allclose(frame.pose, gts[i], atol=1e-12)


# --------------------------------------------------------------------------- reading


@pytest.mark.parametrize("gt_type", ["nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
                                     "geometry_msgs/msg/PoseWithCovarianceStamped",
                                     "geometry_msgs/msg/TransformStamped"])
def test_ground_truth_message_types(tmp_path, gt_type):
    stamps, clouds, gts = _scene()
    if gt_type == "nav_msgs/msg/Odometry":
        frames = [Frame(stamp=ns / 1e9, points=np.column_stack([c["x"], c["y"], c["z"]]), pose=g,
                        intensity=c["intensity"]) for ns, c, g in zip(stamps, clouds, gts)]
        path = tmp_path / "b"
        assert write_bag(path, frames, progress=False) == 4
    else:
        # GT recorded 1 ms late and stamped 2 ms late, in a different order of topics
        gt = [("/gt", gt_type, ns + 1_000_000, _pose_msg(ROS2, gt_type, ns + 2_000_000, g))
              for ns, g in zip(stamps, gts)]
        path = write_ros2_bag(tmp_path / "b", gt + _scan_messages(ROS2, stamps, clouds))
    seq = BagSequence(path)
    _assert_frames(list(seq), stamps, clouds, gts)


def test_header_stamps_not_record_time_and_start_limit(tmp_path):
    stamps, clouds, _ = _scene(5)
    messages = [(t, m, ns + 40_000_000, msg) for t, m, ns, msg in _scan_messages(ROS2, stamps, clouds)]
    path = write_ros2_bag(tmp_path / "b.mcap", messages, storage="sqlite3")
    seq = BagSequence(path, start=1, limit=3)
    assert len(seq) == 3
    _assert_frames(list(seq), stamps[1:4], clouds[1:4])


def test_ros1_bag(tmp_path):
    from rosbags.rosbag1 import Writer

    stamps, clouds, gts = _scene()
    path = tmp_path / "in.bag"
    with Writer(path) as writer:
        pc = writer.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ROS1)
        gt = writer.add_connection("/gt", "geometry_msgs/msg/PoseStamped", typestore=ROS1)
        for ns, cloud, pose in zip(stamps, clouds, gts):
            writer.write(pc, ns, ROS1.serialize_ros1(_cloud_msg(ROS1, ns, cloud), "sensor_msgs/msg/PointCloud2"))
            writer.write(gt, ns, ROS1.serialize_ros1(_pose_msg(ROS1, "geometry_msgs/msg/PoseStamped", ns, pose),
                                                     "geometry_msgs/msg/PoseStamped"))
    seq = open_sequence(path)
    assert isinstance(seq, BagSequence) and seq.points_topic == "/velodyne_points" and seq.gt_topic == "/gt"
    _assert_frames(list(seq), stamps, clouds, gts)


def test_rosbag2_folder_named_like_a_ros1_bag(tmp_path):
    """simulate --format bag --out S.bag writes a rosbag2 folder S.bag/; it reads as one, not as ROS 1."""
    stamps, clouds, gts = _scene(3)
    frames = [Frame(stamp=ns / 1e9, points=np.column_stack([c["x"], c["y"], c["z"]]), pose=g,
                    intensity=c["intensity"]) for ns, c, g in zip(stamps, clouds, gts)]
    write_bag(tmp_path / "drive.bag", frames, progress=False)
    assert (tmp_path / "drive.bag" / "metadata.yaml").is_file()
    seq = open_sequence(tmp_path / "drive.bag")
    assert isinstance(seq, BagSequence)
    _assert_frames(list(seq), stamps, clouds, gts)


def test_ros2_bag_without_definitions_uses_default_typestore(tmp_path):
    stamps, clouds, _ = _scene(2)
    path = write_ros2_bag(tmp_path / "old", _scan_messages(ROS2, stamps, clouds), storage="sqlite3")
    with sqlite3.connect(path / "old.db3") as db:  # what a bag recorded before definitions were stored looks like
        db.execute("DELETE FROM message_definitions")
    with pytest.raises(Exception, match="no type definitions"):
        with AnyReader([path]):
            pass
    _assert_frames(list(BagSequence(path)), stamps, clouds)


def test_single_storage_file_and_write_sqlite3(tmp_path):
    stamps, clouds, gts = _scene(3)
    frames = [Frame(stamp=ns / 1e9, points=np.column_stack([c["x"], c["y"], c["z"]]), pose=g,
                    intensity=c["intensity"], ring=np.arange(len(c["x"]), dtype=np.uint16),
                    time=np.linspace(0, 0.1, len(c["x"])).astype(np.float32)) for ns, c, g in zip(stamps, clouds, gts)]
    write_bag(tmp_path / "s", frames, storage="sqlite3", progress=False)
    back = list(open_sequence(tmp_path / "s" / "s.db3"))  # the bare storage file opens too
    _assert_frames(back, stamps, clouds, gts)
    for a, b in zip(frames, back):
        assert np.array_equal(a.ring, b.ring) and np.array_equal(a.time, b.time)


def test_ground_truth_from_tum_and_kitti_files(tmp_path):
    stamps, clouds, gts = _scene()
    path = write_ros2_bag(tmp_path / "b", _scan_messages(ROS2, stamps, clouds))
    poses.write_tum(tmp_path / "gt.tum", np.array(stamps) / 1e9 + 0.001, np.stack(gts))
    _assert_frames(list(BagSequence(path, gt_file=tmp_path / "gt.tum")), stamps, clouds, gts)
    poses.write_kitti_poses(tmp_path / "gt.kitti", np.stack(gts))
    seq = BagSequence(path, gt_file=tmp_path / "gt.kitti", start=2)
    _assert_frames(list(seq), stamps[2:], clouds[2:], gts[2:])
    poses.write_kitti_poses(tmp_path / "short.kitti", np.stack(gts[:3]))
    with pytest.raises(UserError, match="short.kitti has 3 poses for 4 scans"):
        BagSequence(path, gt_file=tmp_path / "short.kitti")


def test_ground_truth_topic_choice(tmp_path):
    stamps, clouds, gts = _scene(2)
    odo = "geometry_msgs/msg/PoseWithCovarianceStamped"
    pose_msgs = lambda topic, shift: [(topic, "geometry_msgs/msg/PoseStamped", ns,  # noqa: E731
                                       _pose_msg(ROS2, "geometry_msgs/msg/PoseStamped", ns, g @ shift))
                                      for ns, g in zip(stamps, gts)]
    shift = make_pose(np.eye(3), [1.0, 0.0, 0.0])
    two = write_ros2_bag(tmp_path / "two", _scan_messages(ROS2, stamps, clouds) + pose_msgs("/a", np.eye(4))
                         + pose_msgs("/b", shift))
    with pytest.raises(UserError, match=r"several pose topics \(/a, /b\); choose the ground truth with --gt-topic"):
        BagSequence(two)
    _assert_frames(list(BagSequence(two, gt_topic="/b")), stamps, clouds, [g @ shift for g in gts])
    with pytest.raises(UserError, match="topic /c is not in"):
        BagSequence(two, gt_topic="/c")
    gt_named = pose_msgs("/a", np.eye(4)) + [(GROUND_TRUTH_TOPIC, odo, ns, _pose_msg(ROS2, odo, ns, g @ shift))
                                             for ns, g in zip(stamps, gts)]
    named = write_ros2_bag(tmp_path / "named", _scan_messages(ROS2, stamps, clouds) + gt_named)
    assert BagSequence(named).gt_topic == GROUND_TRUTH_TOPIC


# --------------------------------------------------------------------------- bad input through the CLI


def _fails(capsys, tmp_path: Path, *args: str) -> str:
    out = tmp_path / "out.mcap"
    rc = cli.main(["convert", "bag", *args, "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith("pointdifformer convert: error: ")
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out.mcap")]
    return err


def test_bag_bad_inputs(tmp_path, capsys):
    stamps, clouds, gts = _scene(3)
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(tmp_path / "empty", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection(POINTS_TOPIC, "sensor_msgs/msg/PointCloud2", typestore=ROS2)
    assert "is an empty bag (no messages)" in _fails(capsys, tmp_path, str(tmp_path / "empty"))

    good = write_ros2_bag(tmp_path / "good", _scan_messages(ROS2, stamps, clouds))
    err = _fails(capsys, tmp_path, str(good), "--points-topic", "/lidar")
    assert "topic /lidar is not in" in err and "/points (sensor_msgs/msg/PointCloud2)" in err
    assert "topic /nope is not in" in _fails(capsys, tmp_path, str(good), "--gt-topic", "/nope")

    no_x = [{k: v for k, v in c.items() if k != "x"} for c in clouds]
    bad = write_ros2_bag(tmp_path / "nox", _scan_messages(ROS2, stamps, no_x))
    assert "PointCloud2 has no 'x' field" in _fails(capsys, tmp_path, str(bad))

    several = write_ros2_bag(tmp_path / "several", _scan_messages(ROS2, stamps, clouds)
                             + _scan_messages(ROS2, stamps, clouds, topic="/other"))
    assert "several PointCloud2 topics (/other, /points)" in _fails(capsys, tmp_path, str(several))

    stamped = "geometry_msgs/msg/PoseStamped"
    late = write_ros2_bag(tmp_path / "late", _scan_messages(ROS2, stamps, clouds) + [
        ("/gt", stamped, ns, _pose_msg(ROS2, stamped, ns + k * 20_000_000, g))
        for k, (ns, g) in enumerate(zip(stamps, gts))])
    err = _fails(capsys, tmp_path, str(late))  # the 2nd scan has no GT within 5 ms: fails mid-way, no output
    assert "no ground truth within 5 ms of scan at stamp 1700000000.100000000 s" in err

    (tmp_path / "x.mcap").write_bytes(b"not a bag")
    assert "cannot open bag" in _fails(capsys, tmp_path, str(tmp_path / "x.mcap"))
    assert "does not exist" in _fails(capsys, tmp_path, str(tmp_path / "missing.bag"))
