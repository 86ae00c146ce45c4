"""Shared helpers for the node and player tests (no tests here): an isolated ROS domain,
PointCloud2 builders, a threaded recorder, and synthetic frames.

Importing this module pins ROS_DOMAIN_ID (derived from the pid) and localhost-only discovery for
this test process and the subprocesses it starts, so parallel test runs do not cross-talk.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
DOMAIN_ID = 1 + os.getpid() % 99
ROS_ENV = {"ROS_DOMAIN_ID": str(DOMAIN_ID), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
os.environ.update(ROS_ENV)
os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in favour of the discovery range


def node_command() -> list[str]:
    """The ``odometry_node`` console script next to this Python (a venv), else ``python -m``."""
    script = VENV_BIN / "odometry_node"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "pointdifformer_ros.ros.node"]


def cli_command() -> list[str]:
    """The ``pointdifformer`` console script next to this Python, else ``python -m``."""
    script = VENV_BIN / "pointdifformer"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "pointdifformer_ros.cli"]


def subprocess_env() -> dict[str, str]:
    """Environment for node/player subprocesses: same domain, one BLAS thread, unbuffered output."""
    env = dict(os.environ)
    env.update(ROS_ENV, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def make_cloud(points: np.ndarray | None, stamp_ns: int, frame_id: str = "lidar",
               fields: dict[str, np.ndarray] | None = None) -> Any:
    """rclpy PointCloud2 of float32 x, y, z (or of ``fields`` exactly, when given)."""
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    from pointdifformer_ros.pointcloud2 import create_cloud

    header = Header(stamp=Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=frame_id)
    if fields is None:
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        fields = {axis: pts[:, i] for i, axis in enumerate("xyz")}
    return create_cloud(header, fields, cloud_type=PointCloud2, field_type=PointField)


def scene_points(n: int = 4000, seed: int = 0) -> np.ndarray:
    """A random scan: points 5..40 m from the sensor, z in [-2, 4] m."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, n)
    radius = rng.uniform(5, 40, n)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-2, 4, n)], 1).astype(np.float32)


class Recorder:
    """An rclpy node in its own context, spinning in a thread, that keeps every message it gets."""

    def __init__(self, name: str = "test_recorder"):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.context = Context()
        rclpy.init(context=self.context, args=[])
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.messages: dict[str, list[Any]] = {}
        self.arrivals: dict[str, list[float]] = {}  # time.monotonic() at each message's callback
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def subscribe(self, msg_type: type, topic: str, qos: Any = 100) -> None:
        with self._lock:
            self.messages.setdefault(topic, [])
            self.arrivals.setdefault(topic, [])

        def keep(msg: Any) -> None:
            with self._lock:
                self.messages[topic].append(msg)
                self.arrivals[topic].append(time.monotonic())

        self.node.create_subscription(msg_type, topic, keep, qos)

    def got(self, topic: str) -> list[Any]:
        with self._lock:
            return list(self.messages.get(topic, []))

    def clear(self) -> None:
        with self._lock:
            for v in (*self.messages.values(), *self.arrivals.values()):
                v.clear()

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.02)
        return predicate()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        self._thread.join(timeout=2.0)


def stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
