"""ROS 2 LiDAR odometry node ``pointdifformer`` (executable ``odometry_node``).

A thin rclpy adapter over :class:`pointdifformer_ros.odometry.pipeline.OdometryPipeline`, the code the
offline replay runs, so live and offline poses agree.

Subscribes ``points`` (sensor_msgs/PointCloud2; remap it). The callback only enqueues the
message; a worker thread converts, registers and publishes, stamped with the cloud's stamp:

- ``~/odometry`` (nav_msgs/Odometry): pose of ``base_frame`` in ``odom_frame`` (``base_frame`` at
  the first scan of the chain; an empty ``base_frame``, the default, is the cloud's own frame: the
  odometry of the LiDAR, as KISS-ICP's node gives it, with no extrinsic to know), pose covariance in ROS order (x, y, z, rx, ry, rz) accumulated along
  the chain from the per-pair covariances (``covariance_mode: estimate``; ``quality`` / ``constant``:
  the per-pair diagonal of the model-alone mode), twist in ``base_frame`` from the motion since the
  previous scan (SE(3) log / dt). The first scan of a chain publishes identity, zero twist and a
  1e6 twist variance ("unknown").
- ``~/relative_pose`` (geometry_msgs/PoseWithCovarianceStamped): the current scan's base pose in
  the previous scan's base frame, with the per-pair covariance (the refinement's GICP Hessian and
  residuals, inflated where the guesses disagree). Its ``frame_id`` is ``base_frame``, meaning that
  frame at the previous scan's time (a moving frame has no other name).
- ``~/path`` (nav_msgs/Path, the last ``path_length`` poses), TF ``odom_frame -> base_frame``
  (or ``base_frame -> odom_frame`` with ``invert_tf``) when tf2_ros is importable.
- ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, where the aggregator and rqt_robot_monitor
  look): status ``<node name>: odometry``, hardware_id the inference device, with counts, drop rate
  and latency, every ``diagnostics_period`` seconds (through diagnostic_updater when it is
  importable), and the same line in the log.

Service ``~/reset`` (std_srvs/Trigger) restarts the pose at identity. A scan that cannot be used
(bad cloud, bad stamp, model failure, invalid registration) is skipped with a rate-limited
warning; the chain continues from the last good scan. Nothing non-finite is ever published.

QoS: the default best-effort subscription (SensorDataQoS) matches best-effort and reliable
publishers. Fast DDS's default 512 KB shared-memory segment cannot carry larger clouds (a full
HDL-64E scan is ~2 MB), so on one host best effort then loses many of them; use
``qos_reliability: reliable`` with a reliable publisher, or a Fast DDS profile with a larger
``segment_size``.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry, Path
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.time import Time as RosTime
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.odometry.pipeline import OdometryPipeline
from pointdifformer_ros.registration import Registrar
from pointdifformer_ros.pointcloud2 import NS_PER_S, read_scan, stamp_to_ns
from pointdifformer_ros.ros.conversions import matrix_from_transform_msg
from pointdifformer_ros.ros.messages import ScanOutputs, scan_outputs
from pointdifformer_ros.ros.parameters import NodeSettings, declare_settings, unknown_parameters
from pointdifformer_ros.ros.worker import LatestQueue, NodeCounters, _WarnLimiter, percentile

NODE_NAME = "pointdifformer"


# ----------------------------------------------------------------------------- node


class OdometryNode(Node):
    """PointDifformer odometry on a PointCloud2 stream (see the module docstring).

    registrar: a ready model (tests); by default the one at ``model_path`` is loaded.
    start_worker: False leaves scan processing to explicit :meth:`process_cloud` calls (tests).
    Raises UserError for bad parameters or a model that cannot be loaded.
    """

    def __init__(self, *, registrar: Registrar | None = None, start_worker: bool = True, **node_kwargs: Any):
        super().__init__(NODE_NAME, **node_kwargs)
        self.settings = declare_settings(self)
        s = self.settings
        for line in unknown_parameters(self):
            self.get_logger().warning(line)
        self._warn = _WarnLimiter(self.get_logger())
        pipeline_config = s.pipeline
        if not pipeline_config.uses_model:
            registrar, self.device, model = None, "cpu", "no model (initial_guess velocity)"
        elif registrar is None:
            registrar, model = self._load_model(s)
        else:
            self.device, model = "cpu", f"a given {type(registrar).__name__}"
        expected = None if registrar is None else registrar.num_points  # an exported model has a fixed N
        if expected is not None and int(expected) != s.preprocess.num_points:
            raise UserError(f"parameter num_points is {s.preprocess.num_points} but the model expects {expected} "
                            f"points per scan: set num_points to {expected}")
        self.pipeline = OdometryPipeline(registrar, pipeline_config)  # loads the model, here or in its process
        self._tf2 = _import_tf2()
        self._tf_broadcaster = None
        self._tf_buffer = None
        if self._tf2 is not None:
            if s.publish_tf:
                self._tf_broadcaster = self._tf2.TransformBroadcaster(self)
            if s.base_frame and s.base_to_lidar is None:
                self._tf_buffer = self._tf2.Buffer()
                self._tf_listener = self._tf2.TransformListener(self._tf_buffer, self)
        elif s.publish_tf:
            self.get_logger().info("tf2_ros is not importable: TF output disabled (~/odometry is still published)")
        self._extrinsics: dict[str, np.ndarray] = {}
        self._path: deque[PoseStamped] = deque(maxlen=max(s.path_length, 1))
        self._reset_requested = threading.Event()
        self._stats = NodeCounters()
        self._stats_lock = threading.Lock()
        self._queue = LatestQueue(s.queue_size)
        self._reported_drops = 0
        self._reported_degenerate = 0
        self._window_received = 0

        self.odometry_pub = self.create_publisher(Odometry, "~/odometry", 10)
        self.relative_pub = self.create_publisher(PoseWithCovarianceStamped, "~/relative_pose", 10)
        self.path_pub = self.create_publisher(Path, "~/path", 10) if s.path_length > 0 else None
        self._start_diagnostics(s.diagnostics_period)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_subscription(PointCloud2, "points", self._on_cloud, points_qos(s.qos_reliability))
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        if start_worker:
            self._worker = threading.Thread(target=self._run_worker, name="pointdifformer-worker", daemon=True)
            self._worker.start()
        self.get_logger().info(
            f"PointDifformer odometry on '{self.resolve_topic_name('points')}' ({s.qos_reliability}) with "
            f"{model} on {self.device}; {s.odom_frame} -> "
            f"{s.base_frame or 'the frame_id of each cloud (base_frame is empty: odometry of the LiDAR frame)'}, "
            f"N={s.preprocess.num_points}, refinement {s.refinement}, initial guess {s.initial_guess}, "
            f"model {s.model_schedule}, model process {s.model_process and s.refinement == 'map'}, "
            f"queue {s.queue_size}")

    def _load_model(self, s: NodeSettings) -> tuple[Registrar, str]:
        """The exported model on the resolved device; every failure becomes one UserError line."""
        try:
            from pointdifformer_ros.model.runtime import load_registrar, resolve_device
        except ImportError as exc:
            raise UserError(f"cannot import the model runtime: {exc}") from None
        try:
            self.device = resolve_device(s.device)
        except UserError as exc:
            raise UserError(f"parameter device: {exc}") from None
        try:
            registrar = load_registrar(s.model_path or None, device=self.device, load=False)  # loaded where it runs
        except UserError:
            raise
        except Exception as exc:  # a broken install or file: still one line, not a traceback
            raise UserError(f"cannot load model {s.model_path or '(shipped)'}: {type(exc).__name__}: {exc}") from None
        return registrar, f"{s.model_path or 'the shipped model'} ({registrar.precision} programs)"

    # -- callbacks (executor thread): never block

    def _on_cloud(self, msg: PointCloud2) -> None:
        with self._stats_lock:
            self._stats.received += 1
        self._queue.put((msg, time.monotonic()))

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._reset_requested.set()  # applied by the worker before its next scan: no lock on the pipeline
        response.success = True
        response.message = "odometry reset: the next scan starts at identity"
        self.get_logger().info("reset requested via ~/reset")
        return response

    # -- worker

    def _run_worker(self) -> None:
        while not self._stop.is_set():
            item = self._queue.get(timeout=0.1)
            if item is not None:
                self._handle(*item)

    def _handle(self, msg: PointCloud2, received: float) -> None:
        start = time.monotonic()
        try:
            outputs = self.process_cloud(msg)
            self.publish(outputs)
        except ScanError as exc:
            self._skip("scan", f"scan at {_stamp_text(msg)} skipped: {exc}")
            return
        except Exception as exc:  # model or conversion failure: keep the node and the chain alive
            if self._stop.is_set() or not self.context.ok():
                return
            self._skip("error", f"scan at {_stamp_text(msg)} skipped: {type(exc).__name__}: {exc}")
            return
        end = time.monotonic()
        with self._stats_lock:
            self._stats.published += 1
            self._stats.latency_ms.append((end - received) * 1e3)
            self._stats.processing_ms.append((end - start) * 1e3)

    def _skip(self, key: str, message: str) -> None:
        with self._stats_lock:
            self._stats.skipped += 1
        self._warn.warn(key, message)

    def reset(self) -> None:
        """Restart the odometry at identity and clear the path (worker thread or tests only)."""
        self.pipeline.reset()
        self._path.clear()
        with self._stats_lock:
            self._stats.resets += 1

    def process_cloud(self, msg: PointCloud2) -> ScanOutputs:
        """Run one cloud through the pipeline and build its messages. ScanError: scan skipped."""
        if self._reset_requested.is_set():
            self._reset_requested.clear()
            self.reset()
        s = self.settings
        lidar_frame = s.lidar_frame or msg.header.frame_id
        extrinsic = self.extrinsic(lidar_frame)
        base_frame = s.base_frame or lidar_frame
        scan = read_scan(msg)
        stamp_ns = stamp_to_ns(msg.header.stamp)
        result = self.pipeline.process(stamp_ns / NS_PER_S, scan.xyz, scan.time)  # as the bag reader
        if result.event and result.first:
            self._warn.warn("chain", result.event)
            self._path.clear()
            with self._stats_lock:
                self._stats.resets += 1
        elif result.event:  # the map was rebuilt; the pose goes on (REP-105: odom stays continuous)
            self._warn.warn("map", result.event)
        if result.degenerate:
            w, v = np.linalg.eigh(result.covariance[:3, :3])
            self._warn.warn("degenerate", f"degenerate geometry at {_stamp_text(msg)}: the scan barely constrains "
                            f"the LiDAR direction {np.round(v[:, -1], 2).tolist()} (standard deviation "
                            f"{np.sqrt(w[-1]):.3f} m; a corridor or tunnel?); the covariance carries it")
        try:
            outputs = scan_outputs(self.settings, msg.header.stamp, result, extrinsic, base_frame,
                                   tf=self._tf_broadcaster is not None)
        except ScanError:
            # Overflow from an absurd motion: restart the chain rather than carry a non-finite pose.
            self.reset()
            raise
        if outputs.path is not None:
            self._path.append(_pose_stamped(outputs.odometry))
            outputs.path.poses = list(self._path)
        return outputs

    def extrinsic(self, lidar_frame: str) -> np.ndarray:
        """T_base_lidar for this LiDAR frame (identity without base_frame: the odometry is of the LiDAR
        frame itself); ScanError (nothing published) when it is unknown."""
        s = self.settings
        if not lidar_frame:
            raise ScanError("the cloud has no header.frame_id and lidar_frame is not set")
        if not s.base_frame:
            if lidar_frame == s.odom_frame:
                raise ScanError(f"the cloud's frame is '{lidar_frame}', the odom_frame: set another odom_frame")
            return np.eye(4)
        if lidar_frame == s.base_frame:
            return np.eye(4)
        if s.base_to_lidar is not None:
            return s.base_to_lidar
        if lidar_frame in self._extrinsics:
            return self._extrinsics[lidar_frame]
        if self._tf_buffer is None:
            raise ScanError(f"base_frame '{s.base_frame}' differs from the LiDAR frame '{lidar_frame}' and "
                            "base_to_lidar is not set (tf2_ros is not importable for a TF lookup): set "
                            "base_to_lidar, or base_frame to the LiDAR frame")
        try:
            tf = self._tf_buffer.lookup_transform(s.base_frame, lidar_frame, RosTime())
        except Exception as exc:  # tf2 raises one of several lookup/connectivity/extrapolation errors
            raise ScanError(f"no TF {s.base_frame} -> {lidar_frame} yet and base_to_lidar is not set "
                            f"({type(exc).__name__}); nothing published") from None
        extrinsic = matrix_from_transform_msg(tf.transform)
        self._extrinsics[lidar_frame] = extrinsic  # mounted sensor: looked up once
        self.get_logger().info(f"LiDAR extrinsic {s.base_frame} -> {lidar_frame} taken from TF")
        return extrinsic

    def publish(self, outputs: ScanOutputs) -> None:
        self.relative_pub.publish(outputs.relative)
        self.odometry_pub.publish(outputs.odometry)
        if outputs.path is not None and self.path_pub is not None:
            self.path_pub.publish(outputs.path)
        if outputs.transform is not None and self._tf_broadcaster is not None:
            self._tf_broadcaster.sendTransform(outputs.transform)

    # -- diagnostics

    def _start_diagnostics(self, period: float) -> None:
        """Publish :meth:`diagnostics` on /diagnostics every ``period`` s: through a
        diagnostic_updater.Updater (task "odometry", which it names "<node>: odometry") when that
        package is importable, else directly, in the same form."""
        try:
            import diagnostic_updater
        except ImportError:
            self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
            self.create_timer(period, self._on_diagnostics)
            return
        self._updater = diagnostic_updater.Updater(self, period=period)
        self._updater.setHardwareID(self.device)
        self._updater.add("odometry", self._update_status)

    def _update_status(self, stat: Any) -> Any:
        """diagnostic_updater task: fill its DiagnosticStatusWrapper from :meth:`diagnostics`."""
        status = self.diagnostics()
        stat.summary(status.level, status.message)
        for kv in status.values:
            stat.add(kv.key, kv.value)
        return stat

    def diagnostics(self) -> DiagnosticStatus:
        """Counters since start plus this window's drop rate and latency; resets the window."""
        with self._stats_lock:
            st = self._stats
            latency, processing = st.latency_ms, st.processing_ms
            st.latency_ms, st.processing_ms = [], []
            received, published, skipped, resets = st.received, st.published, st.skipped, st.resets
        dropped = self._queue.dropped
        window_received = received - self._window_received
        window_dropped = dropped - self._reported_drops
        self._window_received, self._reported_drops = received, dropped
        drop_rate = window_dropped / window_received if window_received else 0.0
        status = DiagnosticStatus(name=f"{self.get_name()}: odometry", hardware_id=self.device)
        values = {
            "scans_received": received, "scans_published": published, "scans_dropped": dropped,
            "scans_skipped": skipped, "resets": resets, "queue_length": len(self._queue),
            "window_drop_rate": round(drop_rate, 4),
            "latency_ms_mean": round(float(np.mean(latency)), 2) if latency else 0.0,
            "latency_ms_p95": round(percentile(latency, 95), 2),
            "latency_ms_max": round(max(latency), 2) if latency else 0.0,
            "processing_ms_mean": round(float(np.mean(processing)), 2) if processing else 0.0,
        }
        pipe = self.pipeline.stats
        values.update({f"initial_guess_{k}": v for k, v in sorted(pipe.candidates.items()) if k != "first"})
        values.update(map_restarts=pipe.map_restarts, recoveries=pipe.recoveries, mirrors_refused=pipe.mirrors,
                      recoveries_cut=pipe.recoveries_cut, model_restarts=pipe.model_restarts,
                      model_pairs=pipe.model_pairs,
                      recovery_ms_mean=round(pipe.recovery_ms / pipe.recoveries, 1) if pipe.recoveries else 0.0,
                      degenerate_scans=pipe.degenerate)
        window_degenerate = pipe.degenerate - self._reported_degenerate
        self._reported_degenerate = pipe.degenerate
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        warn = window_dropped or drop_rate > 0 or window_degenerate
        status.level = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        status.message = (f"{len(latency)} scans in window, drop rate {100 * drop_rate:.1f} %, latency mean "
                          f"{values['latency_ms_mean']} ms, p95 {values['latency_ms_p95']} ms; "
                          f"{published}/{received} published, {dropped} dropped, {skipped} skipped"
                          + (f"; {window_degenerate} degenerate scan(s) (poorly constrained direction)"
                             if window_degenerate else ""))
        if window_received or latency:
            self.get_logger().info(status.message)
        return status

    def _on_diagnostics(self) -> None:
        array = DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()), status=[self.diagnostics()])
        self.diagnostics_pub.publish(array)

    # -- shutdown

    def close(self) -> None:
        """Stop the worker (finishing the scan in hand) and join it."""
        self._stop.set()
        self._queue.close()
        if self._worker is not None and self._worker.is_alive():
            self._worker.join(timeout=30.0)
        self.pipeline.close()


def points_qos(reliability: str) -> QoSProfile:
    """SensorDataQoS (best effort, depth 5) or its reliable counterpart."""
    if reliability == "best_effort":
        return qos_profile_sensor_data
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=10,
                      durability=DurabilityPolicy.VOLATILE)


def _import_tf2() -> Any | None:
    try:
        import tf2_ros
    except ImportError:
        return None
    return tf2_ros


def _pose_stamped(odom: Odometry) -> PoseStamped:
    return PoseStamped(header=odom.header, pose=odom.pose.pose)


def _stamp_text(msg: PointCloud2) -> str:
    try:
        return f"{int(msg.header.stamp.sec)}.{int(msg.header.stamp.nanosec):09d}"
    except Exception:
        return "?"


def _check_params_files(argv: list[str]) -> None:
    """Name a missing ``--params-file`` plainly (rcl reports it as a parse failure with C sources)."""
    import os

    for i, arg in enumerate(argv):
        if arg == "--params-file":
            path = argv[i + 1] if i + 1 < len(argv) else None
            if path is None or not os.path.isfile(path):
                raise UserError(f"--params-file {path or '(missing)'}: no such file")


def main(args: list[str] | None = None) -> int:
    """Entry point of ``odometry_node``: 0 on a normal or Ctrl-C exit, 2 on bad configuration."""
    import re

    from rclpy.logging import LoggingSeverity, get_logger_level, set_logger_level

    previous = get_logger_level("rcl")
    set_logger_level("rcl", LoggingSeverity.FATAL)  # rcl logs a bad argument itself: no second line
    try:
        _check_params_files(sys.argv[1:] if args is None else list(args))
        rclpy.init(args=args)
    except (UserError, RuntimeError) as exc:  # rclpy's RCLError: bad ROS arguments or parameter file
        message = " ".join(re.sub(r",? at \S+:\d+", "", str(exc)).split())
        print(f"odometry_node: error: {message}", file=sys.stderr)
        return 2
    finally:
        if get_logger_level("rcl") == LoggingSeverity.FATAL:  # unless --log-level set it meanwhile
            set_logger_level("rcl", previous)
    node: OdometryNode | None = None
    try:
        node = OdometryNode()
    except UserError as exc:
        print(f"odometry_node: error: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        rclpy.try_shutdown()
        return 0
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
