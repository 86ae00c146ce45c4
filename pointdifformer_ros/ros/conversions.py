"""Frame math and ROS message builders for the odometry node and the bag player.

Imported only by ``node.py`` and ``play.py``: it needs the ROS message packages (not rclpy itself).

Frame conventions (REP-103/105): ``E = T_base_lidar`` is the pose of the LiDAR in ``base_frame``
(what a static TF ``base_frame -> lidar_frame`` holds, ``p_base = E p_lidar``). The pipeline's
poses are LiDAR poses in the LiDAR frame of the first scan; ``odom_frame`` is ``base_frame`` at
the first scan, so a LiDAR-frame pose ``T`` becomes the base-frame pose ``E T E^-1``.
"""
from __future__ import annotations

import array
import importlib
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, Quaternion, Transform, Twist, Vector3

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import make_pose, quaternion_xyzw, rotation_from_quaternion

# ----------------------------------------------------------------------------- frame math


def extrinsic_from_list(values: list[float] | tuple[float, ...], name: str = "base_to_lidar") -> np.ndarray:
    """4x4 pose from ``[x, y, z, qx, qy, qz, qw]``; UserError naming ``name`` when malformed.

    A quaternion whose norm is within 1 % of 1 is normalised (rounding in hand-written configs);
    anything further off is refused rather than guessed.
    """
    v = np.asarray(list(values), dtype=np.float64)
    if v.shape != (7,):
        raise UserError(f"{name} must have 7 numbers (x y z qx qy qz qw), got {v.size}")
    if not np.all(np.isfinite(v)):
        raise UserError(f"{name} has non-finite values: {v.tolist()}")
    norm = float(np.linalg.norm(v[3:]))
    if abs(norm - 1.0) > 0.01:
        raise UserError(f"{name} quaternion (qx qy qz qw) = {v[3:].tolist()} has norm {norm:.4g}; expected 1")
    return make_pose(rotation_from_quaternion(v[3:] / norm), v[:3])


# ----------------------------------------------------------------------------- messages


def copy_stamp(stamp: Any) -> Time:
    """A builtin_interfaces/Time with the same sec/nanosec (the cloud's stamp, bit for bit)."""
    return Time(sec=int(stamp.sec), nanosec=int(stamp.nanosec))


def pose_msg(pose: np.ndarray) -> Pose:
    q = quaternion_xyzw(pose[:3, :3])
    t = pose[:3, 3]
    return Pose(position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def transform_msg(pose: np.ndarray) -> Transform:
    q = quaternion_xyzw(pose[:3, :3])
    t = pose[:3, 3]
    return Transform(translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                     rotation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def twist_msg(linear: np.ndarray, angular: np.ndarray) -> Twist:
    return Twist(linear=Vector3(x=float(linear[0]), y=float(linear[1]), z=float(linear[2])),
                 angular=Vector3(x=float(angular[0]), y=float(angular[1]), z=float(angular[2])))


def matrix_from_pose_msg(pose: Any) -> np.ndarray:
    """4x4 from a geometry_msgs/Pose."""
    p, q = pose.position, pose.orientation
    return make_pose(rotation_from_quaternion(np.array([q.x, q.y, q.z, q.w])), np.array([p.x, p.y, p.z]))


def matrix_from_transform_msg(transform: Any) -> np.ndarray:
    """4x4 from a geometry_msgs/Transform."""
    t, q = transform.translation, transform.rotation
    return make_pose(rotation_from_quaternion(np.array([q.x, q.y, q.z, q.w])), np.array([t.x, t.y, t.z]))


def message_class(msgtype: str) -> type:
    """The rclpy message class for ``pkg/msg/Name``; UserError when this ROS install lacks it."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise UserError(f"{msgtype!r} is not a ROS 2 message type name (pkg/msg/Name)")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError):
        raise UserError(f"message type {msgtype} is not installed in this ROS environment") from None


def to_rclpy(value: Any, cls: type) -> Any:
    """Copy a rosbags message (dataclass) into an rclpy message of class ``cls``, field by field.

    Only the fields ``cls`` has are read, so a ROS 1 Header's ``seq`` is dropped. uint8 arrays
    (PointCloud2.data) are copied as one block, never byte by byte.
    """
    out = cls()
    for name, kind in cls.get_fields_and_field_types().items():
        src = getattr(value, name)
        current = getattr(out, name)
        if hasattr(type(current), "get_fields_and_field_types"):
            setattr(out, name, to_rclpy(src, type(current)))
        elif isinstance(current, array.array):
            buf = array.array(current.typecode)
            buf.frombytes(np.ascontiguousarray(src, dtype=np.dtype(current.typecode)).tobytes())
            setattr(out, name, buf)
        elif kind.startswith("sequence<") and not kind.startswith(("sequence<string", "sequence<bool")) \
                and "/" in kind:
            element = message_class(kind[len("sequence<"):-1].split(",")[0].replace("/", "/msg/", 1))
            setattr(out, name, [to_rclpy(item, element) for item in src])
        elif isinstance(current, np.ndarray):
            setattr(out, name, np.asarray(src, dtype=current.dtype))
        elif isinstance(current, list):
            setattr(out, name, list(src))
        else:
            setattr(out, name, type(current)(src))
    return out
