"""Write frames as a ROS 2 bag (mcap or sqlite3) with PointCloud2 scans and Odometry ground truth.

Message definitions are embedded (rosbag2 format version 9), so the bag reads back without a
typestore; MCAP chunks carry their CRC-32, so later damage inside one is found on reading. The bag
is written under a temporary folder next to the output and renamed into place only when complete (:func:`~pointdifformer_ros.atomic.staged_directory`).
"""
from __future__ import annotations

import os
import sys
from decimal import Decimal
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from pointdifformer_ros.atomic import staged_directory
from pointdifformer_ros.datasets.bag import default_typestore
from pointdifformer_ros.datasets.base import GROUND_TRUTH_TOPIC, LIDAR_FRAME, POINTS_TOPIC, WORLD_FRAME, Frame
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import quaternion_xyzw
from pointdifformer_ros.pointcloud2 import NS_PER_S, ns_to_stamp_parts

STORAGES = ("mcap", "sqlite3")
_NS = NS_PER_S


def stamp_ns(stamp: float) -> int:
    """Nanoseconds of a stamp in seconds, via its shortest decimal repr.

    A float such as 1628184886.518266 (a Boreas µs stamp) is only ~0.2 µs precise; going through
    ``repr`` keeps the decimal it was made from, so the bag holds 518266000 ns, and reading it
    back as ``ns / 1e9`` returns the same float.
    """
    value = float(stamp)
    if not np.isfinite(value) or value < 0:
        raise UserError(f"stamp {stamp!r} is not a finite, non-negative number of seconds")
    return int((Decimal(repr(value)) * _NS).to_integral_value())


class _Messages:
    """Builds serialized PointCloud2 / Odometry messages with the rosbags typestore classes."""

    def __init__(self, lidar_frame: str, world_frame: str):
        self.store = default_typestore()
        types = self.store.types
        self.Header = types["std_msgs/msg/Header"]
        self.Time = types["builtin_interfaces/msg/Time"]
        self.PointCloud2 = types["sensor_msgs/msg/PointCloud2"]
        self.PointField = types["sensor_msgs/msg/PointField"]
        self.types = types
        self.lidar_frame = lidar_frame
        self.world_frame = world_frame

    def header(self, ns: int, frame_id: str) -> Any:
        sec, nanosec = ns_to_stamp_parts(ns)
        return self.Header(stamp=self.Time(sec=sec, nanosec=nanosec), frame_id=frame_id)

    def cloud(self, frame: Frame, ns: int) -> bytes:
        from pointdifformer_ros.pointcloud2 import create_cloud

        pts = np.asarray(frame.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise UserError(f"frame at stamp {frame.stamp} has points of shape {pts.shape}; expected (N, 3)")
        arrays = {axis: pts[:, i].astype(np.float32) for i, axis in enumerate("xyz")}
        for name, values, dtype in (("intensity", frame.intensity, np.float32), ("ring", frame.ring, np.uint16),
                                    ("time", frame.time, np.float32)):
            if values is not None:
                arrays[name] = np.asarray(values).astype(dtype, copy=False).reshape(-1)
        msg = create_cloud(self.header(ns, self.lidar_frame), arrays, cloud_type=self.PointCloud2,
                           field_type=self.PointField)
        return bytes(self.store.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))

    def odometry(self, pose: np.ndarray, ns: int) -> bytes:
        t = self.types
        q = quaternion_xyzw(pose[:3, :3])
        msg = t["nav_msgs/msg/Odometry"](
            header=self.header(ns, self.world_frame),
            child_frame_id=self.lidar_frame,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=float(pose[0, 3]), y=float(pose[1, 3]),
                                                          z=float(pose[2, 3])),
                    orientation=t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                                 w=float(q[3]))),
                covariance=np.zeros(36)),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                                   angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
                covariance=np.zeros(36)))
        return bytes(self.store.serialize_cdr(msg, "nav_msgs/msg/Odometry"))


def write_bag(path: str | os.PathLike, frames: Iterable[Frame], *, storage: str = "mcap",
              points_topic: str = POINTS_TOPIC, gt_topic: str = GROUND_TRUTH_TOPIC,
              lidar_frame: str = LIDAR_FRAME, world_frame: str = WORLD_FRAME, overwrite: bool = False,
              total: int | None = None, progress: bool = True) -> int:
    """Write frames to a rosbag2 folder at ``path``; returns the number of scans written.

    Each frame becomes a PointCloud2 on ``points_topic`` (x, y, z float32, plus intensity
    float32, ring uint16 and time float32 [s relative to the stamp] when the frame has them)
    and, when it has a pose, a nav_msgs/Odometry on ``gt_topic`` (frame_id ``world_frame``,
    child_frame_id ``lidar_frame``), both stamped and recorded at the frame's stamp.
    ``total`` sizes the progress bar (stderr).
    """
    from rosbags.rosbag2 import StoragePlugin
    from tqdm import tqdm

    from pointdifformer_ros.datasets.storage import ChecksummedWriter

    if storage not in STORAGES:
        raise UserError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
    messages = _Messages(lidar_frame, world_frame)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    count = 0
    # the storage file inside is named after the folder, so the staged folder has the final name
    with staged_directory(path, overwrite, create=False) as staged:
        with ChecksummedWriter(staged, version=9, storage_plugin=plugin) as writer, \
                tqdm(total=total, unit="scan", desc=f"writing {Path(path).name}", disable=not progress,
                     file=sys.stderr) as bar:
            points_conn = writer.add_connection(points_topic, "sensor_msgs/msg/PointCloud2", typestore=messages.store)
            gt_conn = None
            for frame in frames:
                ns = stamp_ns(frame.stamp)
                writer.write(points_conn, ns, messages.cloud(frame, ns))
                if frame.pose is not None:
                    if gt_conn is None:
                        gt_conn = writer.add_connection(gt_topic, "nav_msgs/msg/Odometry", typestore=messages.store)
                    writer.write(gt_conn, ns, messages.odometry(np.asarray(frame.pose, dtype=np.float64), ns))
                count += 1
                bar.update(1)
        if count == 0:
            raise UserError("no frames to write")
    return count
