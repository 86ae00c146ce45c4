"""``pointdifformer play BAG``: publish a bag's PointCloud2 scans over ROS 2 at the recorded rate.

For machines without ``ros2 bag``. Publishes the bag's only PointCloud2 topic (or
``--source-topic``) under its own name (or ``--topic``), the ground truth
(``/ground_truth/odometry`` when present, or ``--gt-topic``) under its own name, and with
``--clock`` a /clock that follows the bag's record time, all at the recorded rate x ``--rate``.
ROS 2 bags are published as the recorded CDR bytes (decoded only to check them); ROS 1 bags are
decoded and copied field by field into rclpy messages. Unreadable or undecodable messages are
skipped, reported and counted. Unless ``FASTDDS_DEFAULT_PROFILES_FILE`` or another RMW is set, the
player loads the package's Fast DDS profile for large scans (dds_profile.py), so that multi-megabyte
scans survive best effort.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pointdifformer_ros.datasets.base import GROUND_TRUTH_TOPIC
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.pointcloud2 import ns_to_stamp_parts
from pointdifformer_ros.ros.dds_profile import large_scans_profile

SETTLE_S = 0.3  # after a subscriber matches, let its side of discovery finish too
ACK_WAIT_S = 1.0  # at the end, wait at most this long for reliable readers' acknowledgements


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, help="ROS 1 (.bag) or ROS 2 (folder, .mcap, .db3) bag")
    parser.add_argument("--rate", type=float, default=1.0, metavar="R",
                        help="playback speed relative to the recorded rate (default 1)")
    parser.add_argument("--clock", type=float, nargs="?", const=40.0, default=None, metavar="HZ",
                        help="also publish /clock from the bag's record time, at HZ (default 40) and at each message")
    parser.add_argument("--source-topic", metavar="IN", help="PointCloud2 topic to play (default: the only one)")
    parser.add_argument("--topic", metavar="OUT", help="publish the scans under this name (default: IN)")
    parser.add_argument("--gt-topic", metavar="TOPIC",
                        help=f"ground-truth topic to re-publish (default: {GROUND_TRUTH_TOPIC} when the bag has it)")
    parser.add_argument("--no-gt", action="store_true", help="do not publish ground truth")
    parser.add_argument("--qos", choices=("reliable", "best_effort"), default="reliable",
                        help="reliability of the scan publisher (default reliable). Multi-megabyte scans over best "
                             "effort need the package's Fast DDS profile, which play loads unless "
                             "FASTDDS_DEFAULT_PROFILES_FILE is set")
    parser.add_argument("--loop", action="store_true", help="start over at the end, until Ctrl-C")
    parser.add_argument("--wait", type=float, default=5.0, metavar="S",
                        help="wait up to S seconds for a subscriber to the scans before starting (default 5)")


@dataclass(frozen=True)
class Route:
    """One bag topic and the name it is published under."""

    source: str
    target: str
    msgtype: str


def plan_routes(topics: dict[str, Any], bag: Path, source: str | None, target: str | None,
                gt_topic: str | None, no_gt: bool) -> tuple[Route, Route | None]:
    """(scan route, ground-truth route or None) from a reader's ``topics``; UserError if ambiguous."""
    from pointdifformer_ros.datasets.bag import GT_TYPES, POINTCLOUD2, check_gt_topic, pick_points_topic

    source = pick_points_topic(bag, topics, source, option="--source-topic")
    if topics[source].msgcount == 0:
        raise UserError(f"topic {source} in {bag} has no messages")
    scans = Route(source, target or source, POINTCLOUD2)
    if no_gt:
        if gt_topic is not None:
            raise UserError("--gt-topic and --no-gt contradict each other")
        return scans, None
    if gt_topic is not None:
        check_gt_topic(bag, topics, gt_topic)
    elif GROUND_TRUTH_TOPIC in topics and topics[GROUND_TRUTH_TOPIC].msgtype in GT_TYPES:
        gt_topic = GROUND_TRUTH_TOPIC
    if gt_topic is None:
        return scans, None
    if gt_topic == scans.target:
        raise UserError(f"--topic {scans.target} is also the ground-truth topic; choose another name")
    return scans, Route(gt_topic, gt_topic, topics[gt_topic].msgtype)


def _check_arguments(args: argparse.Namespace) -> None:
    if not args.rate > 0 or args.rate == float("inf"):
        raise UserError(f"--rate must be a positive number, got {args.rate}")
    if args.clock is not None and not 0 < args.clock <= 10_000:
        raise UserError(f"--clock rate must be in (0, 10000] Hz, got {args.clock}")
    if not 0 <= args.wait <= 3600:
        raise UserError(f"--wait must be between 0 and 3600 s, got {args.wait}")
    for name in ("source_topic", "topic", "gt_topic"):
        value = getattr(args, name)
        if value is not None and not value.startswith("/"):
            setattr(args, name, "/" + value)  # bag topics are absolute names
    if args.topic is not None:
        _check_topic_name(args.topic, "--topic")


def _check_topic_name(name: str, what: str) -> None:
    """UserError unless ``name`` is a valid fully qualified ROS 2 topic name."""
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.validate_full_topic_name import validate_full_topic_name

    try:
        validate_full_topic_name(name)
    except InvalidTopicNameException as exc:
        reason = str(exc).splitlines()[0].split(": ", 1)[-1].rstrip(":")
        raise UserError(f"{what} {name!r} is not a valid ROS 2 topic name: {reason}") from None


class _Player:
    """The rclpy side: publishers, /clock, pacing. Owns its own rclpy context."""

    def __init__(self, routes: list[Route], qos: str, clock_hz: float | None, is_ros2: bool, reader: Any):
        import rclpy
        from rclpy.context import Context
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions

        from pointdifformer_ros.ros.conversions import message_class

        self.context = Context()
        # Python's own SIGINT handling: Ctrl-C raises KeyboardInterrupt here, the CLI reports it.
        rclpy.init(args=[sys.argv[0]], context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("pointdifformer_play", context=self.context)
        self.reader = reader
        self.is_ros2 = is_ros2
        self.classes = {r.source: message_class(r.msgtype) for r in routes}
        reliability = ReliabilityPolicy.RELIABLE if qos == "reliable" else ReliabilityPolicy.BEST_EFFORT
        self.publishers = {}
        for i, r in enumerate(routes):
            profile = QoSProfile(depth=10, reliability=reliability if i == 0 else ReliabilityPolicy.RELIABLE)
            self.publishers[r.source] = self.node.create_publisher(self.classes[r.source], r.target, profile)
        self.scan_publisher = self.publishers[routes[0].source]
        self.clock_period = None if clock_hz is None else 1.0 / clock_hz
        self.clock_pub = None
        if clock_hz is not None:
            from rosgraph_msgs.msg import Clock

            self._clock_cls = Clock
            self.clock_pub = self.node.create_publisher(Clock, "/clock", QoSProfile(depth=10))

    def wait_for_subscriber(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while self.scan_publisher.get_subscription_count() == 0:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        time.sleep(SETTLE_S)
        return True

    def publish_clock(self, ns: int) -> None:
        if self.clock_pub is not None:
            from builtin_interfaces.msg import Time

            sec, nanosec = ns_to_stamp_parts(ns)
            self.clock_pub.publish(self._clock_cls(clock=Time(sec=sec, nanosec=nanosec)))

    def sleep_until(self, wall: float, bag_ns_at: Any, until_ns: int) -> None:
        """Sleep until monotonic time ``wall`` (bag time ``until_ns``); /clock ticks meanwhile."""
        while True:
            remaining = wall - time.monotonic()
            if remaining <= 0:
                return
            if self.clock_period is None:
                time.sleep(remaining)
                return
            time.sleep(min(remaining, self.clock_period))
            # Never past the next message's time: /clock must not run backwards when it is sent.
            self.publish_clock(min(bag_ns_at(time.monotonic()), until_ns))

    def publish(self, connection: Any, rawdata: Any, decoded: Any) -> None:
        if self.is_ros2:
            data = rawdata if isinstance(rawdata, bytes) else bytes(rawdata)  # the recorded CDR as is
        else:
            from pointdifformer_ros.ros.conversions import to_rclpy

            data = to_rclpy(decoded, self.classes[connection.topic])
        self.publishers[connection.topic].publish(data)

    def close(self) -> None:
        from rclpy.duration import Duration

        # Give reliable readers a moment to acknowledge the last scans (Fast DDS asks for acks on
        # its heartbeat, every few seconds, so waiting for all of them would add seconds to each run).
        deadline = time.monotonic() + ACK_WAIT_S
        for pub in self.publishers.values():
            pub.wait_for_all_acked(Duration(seconds=max(deadline - time.monotonic(), 0.0)))
        time.sleep(0.1)
        self.node.destroy_node()
        self.context.try_shutdown()


def run(args: argparse.Namespace) -> int:
    from pointdifformer_ros.datasets.bag import SkipLog, decode, open_reader, read_messages

    _check_arguments(args)
    reader = open_reader(args.bag)
    player = None
    try:
        if reader.message_count == 0:
            raise UserError(f"{args.bag} is an empty bag (no messages)")
        scans, gt = plan_routes(reader.topics, args.bag, args.source_topic, args.topic, args.gt_topic, args.no_gt)
        routes = [scans] + ([gt] if gt else [])
        for route in routes:
            if route.target == route.source:
                _check_topic_name(route.target, f"topic in {args.bag} (rename it with --topic)"
                                  if route is scans else f"ground-truth topic in {args.bag}")
        connections = [c for r in routes for c in reader.topics[r.source].connections]
        if reader.is2:
            for c in connections:
                fmt = getattr(getattr(c, "ext", None), "serialization_format", "cdr")
                if fmt != "cdr":
                    raise UserError(f"topic {c.topic} in {args.bag} is serialized as {fmt!r}; only cdr is supported")
        with large_scans_profile() as profile:  # read when the player's participant starts
            player = _Player(routes, args.qos, args.clock, reader.is2, reader)
        n_scans = reader.topics[scans.source].msgcount
        print(f"play: {n_scans} scans {scans.source} -> {scans.target} ({args.qos})"
              + (f", ground truth {gt.source}" if gt else "") + (", /clock" if args.clock else "")
              + f" at {args.rate:g}x" + (f"; Fast DDS profile {profile.name}" if profile else ""), file=sys.stderr)
        if args.wait > 0 and not player.wait_for_subscriber(args.wait):
            print(f"play: no subscriber on {scans.target} after {args.wait:g} s; publishing anyway", file=sys.stderr)
        counts = {r.source: 0 for r in routes}
        skips = SkipLog(args.bag)
        started = time.monotonic()
        while True:
            wall0, bag0 = time.monotonic(), None
            for message in read_messages(reader, connections):
                connection, ns = message.connection, message.time_ns
                decoded, why = decode(reader, message)
                if decoded is None:
                    skips.add(f"message {message.index} of {connection.topic} (recorded at {ns / 1e9:.9f} s)", why)
                    continue
                if bag0 is None:
                    bag0 = ns
                wall = wall0 + (ns - bag0) * 1e-9 / args.rate
                player.sleep_until(wall, lambda now, b=bag0: b + int((now - wall0) * args.rate * 1e9), ns)
                player.publish_clock(ns)
                player.publish(connection, message.raw, decoded)
                counts[connection.topic] += 1
            if not counts[scans.source]:
                raise UserError(f"none of the {n_scans} scans on {scans.source} in {args.bag} can be read "
                                f"({skips.summary(1)})")
            skips.warn()
            if not args.loop:
                break
        elapsed = time.monotonic() - started
        print(f"play: published {counts[scans.source]} scans"
              + (f" and {counts[gt.source]} ground-truth messages" if gt else "") + f" in {elapsed:.2f} s"
              + (f"; skipped {len(skips)} unreadable message(s) per pass" if skips else ""), file=sys.stderr)
        return 0
    finally:
        if player is not None:
            player.close()
        reader.close()
