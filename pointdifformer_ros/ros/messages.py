"""The messages the node publishes for one scan: odometry, relative pose, TF and path header."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry, Path
from std_msgs.msg import Header

from pointdifformer_ros.errors import ScanError
from pointdifformer_ros.geometry import body_twist, invert, lidar_to_base, transform_covariance
from pointdifformer_ros.odometry.results import StepResult, covariance_from_quality
from pointdifformer_ros.ros.conversions import copy_stamp, pose_msg, transform_msg, twist_msg
from pointdifformer_ros.ros.parameters import NodeSettings

UNKNOWN_VARIANCE = 1e6  # twist variance of a chain's first scan: no motion observed yet


@dataclass
class ScanOutputs:
    """Everything published for one scan."""

    odometry: Odometry
    relative: PoseWithCovarianceStamped
    transform: TransformStamped | None  # None when TF output is off
    path: Path | None  # None when path_length is 0


def scan_outputs(s: NodeSettings, stamp: Time, result: StepResult, extrinsic: np.ndarray, base_frame: str,
                 tf: bool) -> ScanOutputs:
    """The messages of one pipeline step, in ``base_frame`` (the parameter, or the cloud's frame where it is
    empty), stamped with the cloud's ``stamp``; ``tf``: also the transform. ScanError when anything would be
    non-finite."""
    pose = lidar_to_base(result.pose, extrinsic)
    relative = lidar_to_base(result.relative, extrinsic)
    if s.covariance_mode == "estimate":
        covariance = transform_covariance(result.covariance, extrinsic)
        pose_covariance = transform_covariance(result.pose_covariance, extrinsic)
    else:
        covariance = transform_covariance(
            covariance_from_quality(result.quality, s.covariance_mode, s.covariance_constant), extrinsic)
        pose_covariance = covariance
    if result.first or result.dt is None:
        linear, angular = np.zeros(3), np.zeros(3)
        twist_covariance = np.eye(6) * UNKNOWN_VARIANCE
    else:
        dt = result.dt
        with np.errstate(over="ignore", invalid="ignore"):  # caught by the finiteness check below
            linear, angular = body_twist(relative, dt)
            twist_covariance = covariance / (dt * dt)
    for name, value in (("pose", pose), ("relative pose", relative), ("covariance", covariance),
                        ("pose covariance", pose_covariance), ("twist", np.r_[linear, angular]),
                        ("twist covariance", twist_covariance)):
        if not np.all(np.isfinite(value)):
            raise ScanError(f"non-finite {name}; odometry reset to keep NaN off the outputs")
    odom = Odometry(header=Header(stamp=copy_stamp(stamp), frame_id=s.odom_frame), child_frame_id=base_frame)
    odom.pose.pose = pose_msg(pose)
    odom.pose.covariance = pose_covariance.reshape(-1)
    odom.twist.twist = twist_msg(linear, angular)
    odom.twist.covariance = twist_covariance.reshape(-1)
    rel = PoseWithCovarianceStamped(header=Header(stamp=copy_stamp(stamp), frame_id=base_frame))
    rel.pose.pose = pose_msg(relative)
    rel.pose.covariance = covariance.reshape(-1)
    transform = None
    if tf:
        transform = TransformStamped(header=Header(stamp=copy_stamp(stamp)))
        if s.invert_tf:
            transform.header.frame_id, transform.child_frame_id = base_frame, s.odom_frame
            transform.transform = transform_msg(invert(pose))
        else:
            transform.header.frame_id, transform.child_frame_id = s.odom_frame, base_frame
            transform.transform = transform_msg(pose)
    path = None
    if s.path_length > 0:
        path = Path(header=Header(stamp=copy_stamp(stamp), frame_id=s.odom_frame))
    return ScanOutputs(odometry=odom, relative=rel, transform=transform, path=path)
