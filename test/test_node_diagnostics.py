"""The node's diagnostics reach /diagnostics (where the aggregator and rqt_robot_monitor look) as a
DiagnosticArray whose status is named "<node>: odometry" and carries the hardware_id, directly or
through diagnostic_updater when that package is importable.
"""
from __future__ import annotations

import sys
import threading
import types

import numpy as np

from test_node_support import Recorder, make_cloud, scene_points

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rclpy.context import Context  # noqa: E402  (after test_node_support pinned the ROS domain)
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from pointdifformer_ros.registration import Registration  # noqa: E402
from pointdifformer_ros.ros.node import OdometryNode  # noqa: E402

SEC = 1_000_000_000


class StillRegistrar:
    """Test double: every pair registers as no motion, quality 0.9."""

    num_points = None

    def encode(self, points: np.ndarray) -> int:
        return len(points)

    def register(self, previous: int, current: int) -> Registration:
        return Registration(np.eye(3), np.zeros(3), 0.9, True)


def _node(context: Context, period: float) -> OdometryNode:
    overrides = [Parameter("base_frame", value="lidar"), Parameter("diagnostics_period", value=period),
                 Parameter("refinement", value="none")]  # the test double is the model alone
    return OdometryNode(registrar=StillRegistrar(), start_worker=False, context=context, parameter_overrides=overrides)


def _feed(node: OdometryNode, count: int) -> None:
    """``count`` scans through the subscription callback and the worker's handler."""
    for k in range(count):
        node._on_cloud(make_cloud(scene_points(seed=k), 1_000 * SEC + k * SEC // 10, "lidar"))
        node._handle(*node._queue.get(0.0))


def test_status_on_global_diagnostics_topic(context):
    recorder = Recorder("diagnostics_recorder")
    recorder.subscribe(DiagnosticArray, "/diagnostics")
    node = _node(context, period=0.2)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    try:
        _feed(node, 2)
        spinner.start()

        def ours():  # the updater's start-up status has no values: wait for a real one
            return [s for m in recorder.got("/diagnostics") for s in m.status
                    if s.name == "pointdifformer: odometry" and s.values]

        assert recorder.wait_for(lambda: bool(ours()), 20.0), recorder.got("/diagnostics")
        status = ours()[0]
        values = {kv.key: kv.value for kv in status.values}
        topics = dict(node.get_publisher_names_and_types_by_node(node.get_name(), node.get_namespace()))
    finally:
        executor.shutdown(timeout_sec=2.0)
        node.close()
        node.destroy_node()
        recorder.close()
    assert status.hardware_id == "cpu"
    assert status.level == DiagnosticStatus.OK
    assert (values["scans_received"], values["scans_published"], values["scans_dropped"]) == ("2", "2", "0")
    assert "2/2 published" in status.message
    assert topics["/diagnostics"] == ["diagnostic_msgs/msg/DiagnosticArray"]
    assert "/pointdifformer/diagnostics" not in topics


class _Wrapper(DiagnosticStatus):
    """The DiagnosticStatusWrapper calls the node uses: summary(level, message) and add(key, value)."""

    def summary(self, level, message):
        self.level, self.message = level, message

    def add(self, key, value):
        self.values.append(KeyValue(key=key, value=str(value)))


class _FakeUpdater:
    """diagnostic_updater.Updater's interface (ROS 2 Python): (node, period), setHardwareID, add, and
    on each update a status named "<node name>: <task name>" with the hardware id."""

    made: list["_FakeUpdater"] = []

    def __init__(self, node, period=1.0):
        self.node, self.period, self.hwid, self.tasks = node, period, "", []
        _FakeUpdater.made.append(self)

    def setHardwareID(self, hwid):  # noqa: N802  (upstream name)
        self.hwid = hwid

    def add(self, name, fn):
        self.tasks.append((name, fn))

    def update(self) -> DiagnosticArray:
        statuses = []
        for name, fn in self.tasks:
            stat = fn(_Wrapper(name=name, hardware_id=self.hwid, level=DiagnosticStatus.ERROR,
                               message="No message was set"))
            stat.name = f"{self.node.get_name()}: {stat.name}"
            statuses.append(stat)
        return DiagnosticArray(status=statuses)


def test_diagnostic_updater_is_used_when_importable(context, monkeypatch):
    _FakeUpdater.made.clear()
    monkeypatch.setitem(sys.modules, "diagnostic_updater", types.SimpleNamespace(Updater=_FakeUpdater))
    node = _node(context, period=0.7)
    try:
        _feed(node, 3)
        (updater,) = _FakeUpdater.made
        array = updater.update()
        topics = dict(node.get_publisher_names_and_types_by_node(node.get_name(), node.get_namespace()))
    finally:
        node.close()
        node.destroy_node()
    assert updater.node is node and updater.period == 0.7 and updater.hwid == "cpu"
    assert [name for name, _ in updater.tasks] == ["odometry"]
    (status,) = array.status
    values = {kv.key: kv.value for kv in status.values}
    assert (status.name, status.hardware_id, status.level) == ("pointdifformer: odometry", "cpu", DiagnosticStatus.OK)
    assert values["scans_published"] == "3" and "3/3 published" in status.message
    assert "/diagnostics" not in topics  # the updater owns the publisher, none of the node's own
