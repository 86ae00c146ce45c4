"""ROS 1 (.bag) and ROS 2 (sqlite3 / mcap, folder or single file) bags via rosbags ``AnyReader``.

Scans come from a ``sensor_msgs/PointCloud2`` topic (chosen automatically when there is
exactly one), stamped with their *header* stamp, not the record time. Ground truth, taken as
the LiDAR pose in the world frame, comes from a nav_msgs/Odometry, geometry_msgs/PoseStamped,
PoseWithCovarianceStamped or TransformStamped topic, or from a TUM or KITTI file, and is
matched to each scan by stamp (KITTI files, which have no stamps, by index; their poses are
taken as LiDAR poses, with no camera calibration applied).
Bags without embedded message definitions are decoded with the ROS 2 Humble typestore.
A message that cannot be read (an MCAP chunk failing its checksum) or decoded (bad CDR) is
skipped, counted and named in one warning line (:class:`SkipLog`); a storage file cut short is
read as far as it is intact, with a warning saying how much of it is left
(:mod:`~pointdifformer_ros.datasets.storage`); only a bag with nothing readable fails.
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import numpy as np

from pointdifformer_ros.datasets.base import GROUND_TRUTH_TOPIC, Frame, warn_once
from pointdifformer_ros.datasets.kitti import slice_range
from pointdifformer_ros.datasets.poses import read_pose_file
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import rotation_from_quaternion
from pointdifformer_ros.pointcloud2 import NS_PER_S, stamp_to_ns

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
GT_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
)
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
_NS = NS_PER_S


def is_bag(path: Path) -> bool:
    """True for a bag file (.bag/.mcap/.db3) or a rosbag2 folder (metadata.yaml)."""
    return (path.is_file() and path.suffix in BAG_SUFFIXES) or (path.is_dir() and (path / "metadata.yaml").is_file())


def default_typestore() -> Any:
    """The typestore used for bags that carry no message definitions (and by the bag writer)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def open_reader(path: Path) -> Any:
    """An opened rosbags AnyReader; problems opening become UserError. Caller closes it."""
    from rosbags.highlevel import AnyReader

    from pointdifformer_ros.datasets.storage import damage_notes, salvage

    if not path.exists():
        raise UserError(f"{path} does not exist")
    link = None
    if path.is_dir() and path.suffix == ".bag":
        # AnyReader takes any *.bag for ROS 1 by its name; a rosbag2 folder so named (simulate --format bag
        # --out S.bag) is read through a link without the suffix, kept as long as the reader
        link = tempfile.TemporaryDirectory(prefix="pointdifformer_bag_")
        (Path(link.name) / "rosbag2").symlink_to(path.resolve(), target_is_directory=True)
    try:
        reader = AnyReader([Path(link.name) / "rosbag2" if link else path], default_typestore=default_typestore())
        salvage(reader)
        reader.open()
    except Exception as exc:  # rosbags raises several unrelated types for unreadable bags
        raise UserError(f"cannot open bag {path}: {_yaml_problem(path) or ' '.join(str(exc).split())}") from None
    for note in damage_notes(reader):
        warn_once(f"{path}: {note}")
    reader.pointdifformer_link = link
    return reader


def _yaml_problem(path: Path) -> str | None:
    """Where a rosbag2 folder's metadata.yaml is not YAML, in one line; None when it parses (or is absent)."""
    import yaml

    metadata = path / "metadata.yaml"
    if not metadata.is_file():
        return None
    try:
        yaml.safe_load(metadata.read_bytes())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        return f"{metadata} is not valid YAML ({getattr(exc, 'problem', None) or type(exc).__name__}{where})"
    return None


def header_ns(msg: Any) -> int:
    return stamp_to_ns(msg.header.stamp)


def pose_of(msg: Any, msgtype: str) -> np.ndarray:
    """4x4 pose of a ground-truth message of one of GT_TYPES; UserError for a non-finite
    position or a zero-norm / non-finite quaternion (a non-unit one is normalised)."""
    if msgtype == "geometry_msgs/msg/TransformStamped":
        t, q = msg.transform.translation, msg.transform.rotation
    else:
        pose = msg.pose if msgtype == "geometry_msgs/msg/PoseStamped" else msg.pose.pose
        t, q = pose.position, pose.orientation
    xyzw = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    position = np.array([t.x, t.y, t.z], dtype=np.float64)
    if not (np.isfinite(xyzw).all() and np.linalg.norm(xyzw) > 1e-9):
        raise UserError(f"quaternion {xyzw.tolist()} is zero or not finite")
    if not np.isfinite(position).all():
        raise UserError(f"position {position.tolist()} is not finite")
    out = np.eye(4)
    out[:3, :3] = rotation_from_quaternion(xyzw)
    out[:3, 3] = position
    return out


class Message(NamedTuple):
    """One message of a bag: its index within its topic, connection, record time (ns), raw data,
    and why it could not be read (None when ``raw`` is there)."""

    index: int
    connection: Any
    time_ns: int
    raw: Any
    error: str | None = None


def _reason(exc: Exception) -> str:
    text = " ".join(str(exc).split()) or "no details"
    return f"{type(exc).__name__}: {text[:200]}"


class SkipLog:
    """The messages of one bag that could not be used, for one summary line."""

    _reported: set[str] = set()

    def __init__(self, source: object):
        self.source = str(source)
        self.lines: list[str] = []

    def add(self, what: str, reason: str) -> None:
        self.lines.append(f"{what}: {reason}")

    def summary(self, shown: int = 3) -> str:
        more = len(self.lines) - shown
        return (f"skipped {len(self.lines)} unreadable message(s): " + "; ".join(self.lines[:shown])
                + (f"; and {more} more" if more > 0 else ""))

    def warn(self) -> None:
        """Print the summary on stderr (once per process for the same text), if anything was skipped."""
        line = f"warning: {self.source}: {self.summary()}"
        if self.lines and line not in SkipLog._reported:
            SkipLog._reported.add(line)
            print(line, file=sys.stderr)

    def __len__(self) -> int:
        return len(self.lines)


def _chunk_spans(reader: Any) -> list[tuple[int, int, tuple[tuple[str, int], ...]]]:
    """(first, last record time, ((topic, messages), ...)) of every chunk of the bag's MCAP files;
    empty for other storages. rosbags keeps the chunk index on its storage readers."""
    spans = []
    for bag in getattr(reader, "readers", ()):
        storage = getattr(bag, "storage", None)
        for store in getattr(storage, "storages", None) or [storage]:
            topics = {c.id: c.topic for c in getattr(store, "connections", ())}
            for chunk in getattr(store, "chunks", None) or ():
                counts = tuple(sorted((topics.get(cid, ""), n) for cid, n in chunk.channel_count.items()))
                spans.append((chunk.message_start_time, chunk.message_end_time, counts))
    return spans


def read_messages(reader: Any, connections: list[Any]) -> Iterator[Message]:
    """Every message of ``connections`` in record order, readable or not (then ``raw`` is None).

    An MCAP chunk that cannot be read (checksum mismatch, bad compression) yields its messages
    with the error, and reading resumes after it. Other storages (and a truncated MCAP file, read
    without its index) have nothing to resume from: after a read error, the messages not read yet
    are yielded with the error; so are those the bag's metadata counts but its storage lacks.
    """
    topics = {c.topic: c for c in connections}
    index = dict.fromkeys(topics, 0)
    start, last, skipped = None, -1, set()
    while True:
        try:
            for conn, ns, raw in reader.messages(connections=connections, start=start):
                yield Message(index[conn.topic], conn, ns, raw)
                index[conn.topic] += 1
                last = ns
            error, lost, bad = "", "missing from the storage file (the bag's metadata counts it)", None
        except Exception as exc:  # rosbags raises several unrelated types for damaged data
            error = _reason(exc)
            lost = f"unreadable after record time {last} ns: {error}"
            bad = min((s for s in _chunk_spans(reader) if s[1] > last and s not in skipped
                       and any(t in topics and n for t, n in s[2])), default=None)
        if bad is None:
            for topic, conn in topics.items():
                for i in range(index[topic], reader.topics[topic].msgcount):
                    yield Message(i, conn, last, None, lost)
            return
        skipped.add(bad)
        for topic, n in bad[2]:
            for _ in range(n if topic in topics else 0):
                yield Message(index[topic], topics[topic], bad[0], None, f"unreadable chunk: {error}")
                index[topic] += 1
        start = bad[1] + 1


def decode(reader: Any, message: Message) -> tuple[Any, str | None]:
    """(the decoded message, None), or (None, why) when it cannot be read or decoded."""
    if message.raw is None:
        return None, message.error
    try:
        return reader.deserialize(message.raw, message.connection.msgtype), None
    except Exception as exc:  # bad CDR surfaces as several exception types
        return None, f"cannot decode: {_reason(exc)}"


def _describe(topics: dict[str, Any]) -> str:
    return ", ".join(f"{name} ({info.msgtype})" for name, info in sorted(topics.items())) or "none"


def pick_points_topic(path: Path, topics: dict[str, Any], wanted: str | None,
                      option: str = "--points-topic") -> str:
    """``wanted`` checked to be a PointCloud2 topic of the bag, or the bag's only one; UserError otherwise.

    ``topics`` maps names to rosbags connection info (``msgtype``, ``msgcount``); ``option`` is the
    command-line flag named in the error when the choice is ambiguous.
    """
    if wanted is not None:
        if wanted not in topics:
            raise UserError(f"topic {wanted} is not in {path}; available: {_describe(topics)}")
        if topics[wanted].msgtype != POINTCLOUD2:
            raise UserError(f"topic {wanted} in {path} is {topics[wanted].msgtype}, not {POINTCLOUD2}")
        return wanted
    clouds = sorted(t for t, info in topics.items() if info.msgtype == POINTCLOUD2)
    if not clouds:
        raise UserError(f"{path} has no {POINTCLOUD2} topic; available: {_describe(topics)}")
    if len(clouds) > 1:
        raise UserError(f"{path} has several PointCloud2 topics ({', '.join(clouds)}); choose one with {option}")
    return clouds[0]


def check_gt_topic(path: Path, topics: dict[str, Any], wanted: str) -> str:
    """``wanted``, checked to be a pose topic of the bag (one of GT_TYPES); UserError otherwise."""
    if wanted not in topics:
        raise UserError(f"topic {wanted} is not in {path}; available: {_describe(topics)}")
    if topics[wanted].msgtype not in GT_TYPES:
        raise UserError(f"topic {wanted} in {path} is {topics[wanted].msgtype}; ground truth must be one of "
                        f"{', '.join(GT_TYPES)}")
    return wanted


def _pick_gt_topic(path: Path, topics: dict[str, Any], wanted: str | None) -> str | None:
    if wanted is not None:
        return check_gt_topic(path, topics, wanted)
    candidates = sorted(t for t, info in topics.items() if info.msgtype in GT_TYPES and info.msgcount > 0)
    if GROUND_TRUTH_TOPIC in candidates:
        return GROUND_TRUTH_TOPIC
    if len(candidates) > 1:
        raise UserError(f"{path} has several pose topics ({', '.join(candidates)}); choose the ground truth "
                        f"with --gt-topic")
    return candidates[0] if candidates else None


class BagSequence:
    """Frames from a PointCloud2 topic of a bag, with ground truth when a pose topic or gt_file gives it.

    A scan with no ground-truth stamp within ``gt_tolerance_s`` (default 5 ms) raises UserError
    when it is reached (it is skipped when ground-truth messages were unreadable: its pose may be one). ``start``/``limit`` count PointCloud2 messages in record order, unreadable
    ones included; ``skipped`` (a :class:`SkipLog`) lists the scans the last full iteration skipped.
    """

    def __init__(self, path: str | os.PathLike, points_topic: str | None = None, gt_topic: str | None = None,
                 gt_file: str | os.PathLike | None = None, start: int = 0, limit: int | None = None,
                 gt_tolerance_s: float = 0.005):
        self.path = Path(path)
        self.name = self.path.stem if self.path.is_file() else self.path.name
        if gt_topic is not None and gt_file is not None:
            raise UserError("give ground truth either as a topic or as a file, not both")
        self.gt_tolerance_ns = int(round(gt_tolerance_s * 1e9))
        self.skipped = SkipLog(self.path)
        reader = open_reader(self.path)
        try:
            topics = reader.topics
            if reader.message_count == 0:
                raise UserError(f"{self.path} is an empty bag (no messages)")
            self.points_topic = pick_points_topic(self.path, topics, points_topic)
            total = topics[self.points_topic].msgcount
            if total == 0:
                raise UserError(f"topic {self.points_topic} in {self.path} has no messages")
            self._check_fields(reader, topics[self.points_topic].connections)
            self.gt_topic = None if gt_file is not None else _pick_gt_topic(self.path, topics, gt_topic)
            self._gt_ns: np.ndarray | None = None
            self._gt_poses: np.ndarray | None = None
            self._gt_lost = 0  # unreadable ground-truth messages: a scan may have lost its pose with them
            if self.gt_topic is not None:
                self._gt_ns, self._gt_poses = self._read_gt_topic(reader, topics[self.gt_topic])
        finally:
            reader.close()
        self.gt_file = None if gt_file is None else Path(gt_file)
        if self.gt_file is not None:
            stamps, poses = read_pose_file(self.gt_file)
            if stamps is None and len(poses) != total:
                raise UserError(f"{self.gt_file} has {len(poses)} poses for {total} scans on {self.points_topic}")
            self._gt_poses = poses
            if stamps is not None:
                self._gt_ns = np.round(stamps * 1e9).astype(np.int64)
        self.first, self.count = slice_range(total, start, limit, f"{self.path} {self.points_topic}")

    @property
    def has_ground_truth(self) -> bool:
        return self._gt_poses is not None

    def _check_fields(self, reader: Any, connections: list[Any]) -> None:
        """Fail before any output is written when the scans lack x, y or z (or none decodes)."""
        from pointdifformer_ros.pointcloud2 import read_scan

        why = None
        for message in read_messages(reader, connections):
            msg, why = decode(reader, message)
            if msg is not None:
                try:
                    read_scan(msg)
                except UserError as exc:
                    raise UserError(f"{self.path} {self.points_topic}: {exc}") from None
                return
        raise UserError(f"{self.path} {self.points_topic}: no scan can be read ({why})")

    def _read_gt_topic(self, reader: Any, info: Any) -> tuple[np.ndarray, np.ndarray]:
        stamps, poses = [], []
        skips = SkipLog(self.path)
        for message in read_messages(reader, info.connections):
            msg, why = decode(reader, message)
            if msg is None:
                skips.add(f"ground-truth message {message.index} of {self.gt_topic}", why)
                continue
            try:
                poses.append(pose_of(msg, message.connection.msgtype))
            except UserError as exc:
                raise UserError(f"{self.path} {self.gt_topic}: ground-truth message {message.index} "
                                f"(stamp {header_ns(msg) / _NS:.9f} s): {exc}") from None
            stamps.append(header_ns(msg))
        skips.warn()
        self._gt_lost = len(skips)
        if not poses:
            raise UserError(f"ground-truth topic {self.gt_topic} in {self.path} has no readable messages")
        ns = np.asarray(stamps, dtype=np.int64)
        order = np.argsort(ns, kind="stable")
        return ns[order], np.stack(poses)[order]

    def _gt_for(self, index: int, stamp_ns: int) -> np.ndarray | None:
        if self._gt_poses is None:
            return None
        if self._gt_ns is None:  # KITTI file: one pose per scan, in order
            return self._gt_poses[index].copy()
        k = int(np.searchsorted(self._gt_ns, stamp_ns))
        near = [j for j in (k - 1, k) if 0 <= j < len(self._gt_ns)]
        best = min(near, key=lambda j: abs(int(self._gt_ns[j]) - stamp_ns))
        if abs(int(self._gt_ns[best]) - stamp_ns) > self.gt_tolerance_ns:
            source = self.gt_file or f"{self.path} {self.gt_topic}"
            raise UserError(f"no ground truth within {self.gt_tolerance_ns / 1e6:g} ms of scan at stamp "
                            f"{stamp_ns // _NS}.{stamp_ns % _NS:09d} s (from {source})")
        return self._gt_poses[best].copy()

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[Frame]:
        """The readable scans of the range; the others are skipped, reported and kept in ``skipped``."""
        from pointdifformer_ros.pointcloud2 import read_scan

        self.skipped = skips = SkipLog(self.path)
        yielded = 0
        reader = open_reader(self.path)
        try:
            for message in read_messages(reader, reader.topics[self.points_topic].connections):
                index = message.index
                if index < self.first:
                    continue
                if index >= self.first + self.count:
                    break
                what = f"scan {index} of {self.points_topic} (recorded at {message.time_ns / _NS:.9f} s)"
                msg, why = decode(reader, message)
                if msg is None:
                    skips.add(what, why)
                    continue
                try:
                    scan = read_scan(msg)
                except UserError as exc:
                    skips.add(what, str(exc))
                    continue
                stamp_ns = header_ns(msg)
                try:
                    pose = self._gt_for(index, stamp_ns)
                except UserError as exc:
                    if not self._gt_lost:
                        raise
                    skips.add(what, f"its ground truth is among the unreadable messages ({exc})")
                    continue
                yield Frame(stamp=stamp_ns / _NS, points=scan.xyz, pose=pose,
                            intensity=scan.intensity, ring=scan.ring, time=scan.time)
                yielded += 1
        finally:
            reader.close()
        if not yielded:
            raise UserError(f"{self.path} {self.points_topic}: none of the {self.count} scans in the chosen range "
                            f"can be read ({skips.summary(1)})")
        skips.warn()
