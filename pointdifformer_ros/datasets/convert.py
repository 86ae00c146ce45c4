"""``pointdifformer convert``: KITTI / Boreas sequences (or any supported bag) -> ROS 2 bag."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Iterator

from pointdifformer_ros.datasets import add_source_arguments, detect_kind, open_sequence, source_options
from pointdifformer_ros.datasets.base import GROUND_TRUTH_TOPIC, LIDAR_FRAME, POINTS_TOPIC, WORLD_FRAME, Frame
from pointdifformer_ros.atomic import check_output_dir
from pointdifformer_ros.datasets.writers import STORAGES, write_bag
from pointdifformer_ros.errors import UserError

_TOPICS = (f"The bag holds sensor_msgs/msg/PointCloud2 scans on {POINTS_TOPIC} (frame_id '{LIDAR_FRAME}'; "
           f"fields x, y, z, intensity, plus ring and time where the data has them) and the ground-truth "
           f"LiDAR pose as nav_msgs/msg/Odometry on {GROUND_TRUTH_TOPIC} (frame_id '{WORLD_FRAME}', "
           f"child_frame_id '{LIDAR_FRAME}'), stamped with the dataset's stamps; message definitions "
           f"are embedded. OUT is a rosbag2 folder.")

_KINDS = {
    "kitti": ("kitti", "kitti-sequence"),
    "boreas": ("boreas",),
    "bag": ("bag",),
}


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, metavar="BAG", help="output rosbag2 folder")
    parser.add_argument("--storage", choices=STORAGES, default="mcap", help="bag storage (default: mcap)")
    parser.add_argument("--start", type=int, default=0, metavar="N", help="skip the first N scans")
    parser.add_argument("--limit", type=int, default=None, metavar="N", help="write at most N scans")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = f"Convert a KITTI or Boreas sequence (or re-encode a bag) to a ROS 2 bag. {_TOPICS}"
    sub = parser.add_subparsers(dest="kind", metavar="KIND", required=True)
    kitti = sub.add_parser("kitti", help="KITTI odometry: ROOT/sequences/XX/velodyne + ROOT/poses/XX.txt",
                           description=f"Convert a KITTI odometry sequence (LiDAR poses Tr^-1 P Tr). {_TOPICS}")
    kitti.add_argument("input", type=Path, metavar="ROOT", help="KITTI root (with sequences/) or sequence folder")
    add_source_arguments(kitti, "kitti")
    _common(kitti)
    boreas = sub.add_parser("boreas", help="Boreas: SEQDIR/lidar/*.bin + applanix/lidar_poses.csv",
                            description=f"Convert a Boreas sequence (LiDAR poses in ENU). {_TOPICS}")
    boreas.add_argument("input", type=Path, metavar="SEQDIR", help="Boreas sequence folder")
    _common(boreas)
    bag = sub.add_parser("bag", help="a ROS 1/ROS 2 bag (+ ground truth topic or TUM/KITTI file)",
                         description=f"Re-encode a bag's scans and ground truth. {_TOPICS}")
    bag.add_argument("input", type=Path, metavar="BAG_IN", help=".bag, .mcap, .db3 or rosbag2 folder")
    add_source_arguments(bag, "bag")
    _common(bag)


def run(args: argparse.Namespace) -> int:
    check_output_dir(args.out, args.overwrite, (args.input, getattr(args, "gt_file", None)))
    kind = detect_kind(args.input)
    if kind not in _KINDS[args.kind]:
        raise UserError(f"{args.input} is a {kind.split('-')[0]} input, not {args.kind}")
    reader = open_sequence(args.input, start=args.start, limit=args.limit, **source_options(args))
    with_pose = 0

    def frames() -> Iterator[Frame]:
        nonlocal with_pose
        for frame in reader:
            with_pose += frame.pose is not None
            yield frame

    count = write_bag(args.out, frames(), storage=args.storage, overwrite=args.overwrite, total=len(reader),
                      progress=not args.no_progress)
    skipped = len(getattr(reader, "skipped", ()))
    print(f"wrote {count} scans and {with_pose} ground-truth poses from {reader.name} to {args.out} "
          f"({args.storage})" + (f"; skipped {skipped} unreadable scan(s) (see the warning)" if skipped else ""))
    return 0
