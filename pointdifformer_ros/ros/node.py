"""ROS 2 LiDAR odometry node ``pointdifformer`` (executable ``odometry_node``).

A thin rclpy adapter over :class:`pointdifformer_ros.odometry.pipeline.OdometryPipeline`, the code the
offline replay runs, so live and offline poses agree.

Subscribes ``points`` (sensor_msgs/PointCloud2; remap it). The callback only enqueues the
message; a worker thread converts, registers and publishes, stamped with the cloud's stamp:

- ``~/odometry`` (nav_msgs/Odometry): pose of ``base_frame`` in ``odom_frame`` (``base_frame`` at
  the first scan of the chain), pose covariance in ROS order (x, y, z, rx, ry, rz) from the
  registration quality (or a constant), twist in ``base_frame`` from the motion since the
  previous scan (SE(3) log / dt). The first scan of a chain publishes identity, zero twist and a
  1e6 twist variance ("unknown").
- ``~/relative_pose`` (geometry_msgs/PoseWithCovarianceStamped): the current scan's base pose in
  the previous scan's base frame. Its ``frame_id`` is ``base_frame``, meaning that frame at the
  previous scan's time (a moving frame has no other name).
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

import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import ParameterException, ParameterUninitializedException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.time import Time as RosTime
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.geometry import body_twist, invert, lidar_to_base, transform_covariance
from pointdifformer_ros.odometry.pipeline import (INITIAL_GUESSES, MAX_SAMPLINGS, REFINEMENTS, OdometryPipeline,
                                                  PipelineConfig, StepResult, covariance_from_quality)
from pointdifformer_ros.registration import Registrar
from pointdifformer_ros.pointcloud2 import read_scan, stamp_to_ns
from pointdifformer_ros.preprocess import PreprocessConfig
from pointdifformer_ros.ros.conversions import (copy_stamp, extrinsic_from_list, matrix_from_transform_msg, pose_msg,
                                                transform_msg, twist_msg)

NODE_NAME = "pointdifformer"
WARN_PERIOD_S = 5.0  # at most one warning per fault kind per this many seconds
UNKNOWN_VARIANCE = 1e6  # twist variance of a chain's first scan: no motion observed yet
_PRE = PreprocessConfig()
_PIPE = PipelineConfig()

# ----------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter: default (None = an unset double array), description, constraints."""

    name: str
    default: Any
    description: str
    choices: tuple[str, ...] = ()
    int_range: tuple[int, int] | None = None
    float_range: tuple[float, float] | None = None

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(name=self.name, description=self.description, read_only=True)
        if self.choices:
            d.additional_constraints = "one of: " + ", ".join(self.choices)
        if self.int_range is not None:
            d.integer_range = [IntegerRange(from_value=self.int_range[0], to_value=self.int_range[1], step=1)]
        if self.float_range is not None:
            d.floating_point_range = [FloatingPointRange(from_value=float(self.float_range[0]),
                                                         to_value=float(self.float_range[1]), step=0.0)]
        if self.default is None:
            d.type = ParameterType.PARAMETER_DOUBLE_ARRAY
        return d


PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("model_path", "", "exported PointDifformer model (.pt2); empty = the shipped model"),
    ParamSpec("device", "auto", "inference device; auto = cuda when available, else cpu",
              choices=("cpu", "cuda", "auto")),
    ParamSpec("num_points", _PRE.num_points, "points sampled per scan for the model", int_range=(16, 1 << 20)),
    ParamSpec("min_range", _PRE.min_range, "drop returns closer than this (m)", float_range=(0.0, 1e4)),
    ParamSpec("max_range", _PRE.max_range, "drop returns farther than this (m)", float_range=(0.0, 1e4)),
    ParamSpec("voxel_size", _PRE.voxel_size, "voxel downsampling edge (m); 0 disables", float_range=(0.0, 100.0)),
    ParamSpec("min_points", _PRE.min_points, "skip scans with fewer valid points after filtering",
              int_range=(1, 1 << 20)),
    ParamSpec("seed", _PIPE.seed, "point sampling seed (the same for every scan)", int_range=(0, 2**31 - 1)),
    ParamSpec("samplings", _PIPE.samplings, "independent samplings per scan, registrations averaged (cost x K)",
              int_range=(1, MAX_SAMPLINGS)),
    ParamSpec("refinement", _PIPE.refinement, "map: the model's estimate refined against a local map (cm "
              "precision); none: the model alone (the paper's mode)", choices=REFINEMENTS),
    ParamSpec("initial_guess", _PIPE.initial_guess, "refinement's initial guesses: auto (model and constant "
              "velocity, best fit wins), model, or velocity (no model pass; no recovery from knocks)",
              choices=INITIAL_GUESSES),
    ParamSpec("odom_frame", "odom", "odometry frame: base_frame at the first scan"),
    ParamSpec("base_frame", "base_link", "robot frame the odometry is expressed for"),
    ParamSpec("lidar_frame", "", "LiDAR frame; empty = the cloud's header.frame_id"),
    ParamSpec("base_to_lidar", None,
              "pose of the LiDAR in base_frame, [x, y, z, qx, qy, qz, qw] (as a static TF base_frame -> "
              "lidar_frame); unset = identity when the frames match, else looked up on TF"),
    ParamSpec("publish_tf", True, "broadcast odom_frame -> base_frame on /tf (needs tf2_ros)"),
    ParamSpec("invert_tf", False, "broadcast base_frame -> odom_frame instead (another node owns odom)"),
    ParamSpec("qos_reliability", "best_effort",
              "points subscription reliability; best_effort (SensorDataQoS) also accepts reliable publishers",
              choices=("best_effort", "reliable")),
    ParamSpec("queue_size", 2, "scans waiting for the worker; when full the oldest is dropped",
              int_range=(1, 1000)),
    ParamSpec("path_length", 1000, "poses kept in ~/path; 0 disables ~/path", int_range=(0, 1_000_000)),
    ParamSpec("covariance_mode", "estimate", "estimate: the refinement's (Hessian, residual, candidate "
              "spread; accumulated for ~/odometry); quality: from the per-pair score; constant",
              choices=("estimate", "quality", "constant")),
    ParamSpec("covariance_constant", 0.01, "diagonal pose variance when covariance_mode is constant",
              float_range=(1e-12, 1e6)),
    ParamSpec("max_time_gap", _PIPE.max_time_gap, "forward stamp gaps (s) up to this are bridged, a larger one "
              "resets the chain; 0 disables",
              float_range=(0.0, 1e6)),
    ParamSpec("reset_on_backwards", _PIPE.reset_on_backwards,
              "a stamp going backwards resets the chain (else that scan is skipped)"),
    ParamSpec("diagnostics_period", 5.0, "seconds between /diagnostics messages and log summaries",
              float_range=(0.1, 3600.0)),
)
PARAMETER_NAMES = tuple(p.name for p in PARAMETERS)


@dataclass(frozen=True)
class NodeSettings:
    """Validated node configuration (see PARAMETERS for the meaning of each field)."""

    model_path: str
    device: str
    preprocess: PreprocessConfig
    seed: int
    samplings: int
    refinement: str
    initial_guess: str
    odom_frame: str
    base_frame: str
    lidar_frame: str
    base_to_lidar: np.ndarray | None
    publish_tf: bool
    invert_tf: bool
    qos_reliability: str
    queue_size: int
    path_length: int
    covariance_mode: str
    covariance_constant: float
    max_time_gap: float
    reset_on_backwards: bool
    diagnostics_period: float

    @property
    def pipeline(self) -> PipelineConfig:
        return PipelineConfig(preprocess=self.preprocess, seed=self.seed, samplings=self.samplings,
                              max_time_gap=self.max_time_gap, reset_on_backwards=self.reset_on_backwards,
                              refinement=self.refinement, initial_guess=self.initial_guess)

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> "NodeSettings":
        """Validate parameter values (name -> value; None for an unset base_to_lidar).

        Raises UserError with one line naming the parameter.
        """
        specs = {p.name: p for p in PARAMETERS}
        unknown = sorted(set(values) - set(specs))
        if unknown:
            raise UserError(f"unknown parameter(s): {', '.join(unknown)}")
        v = {name: values.get(name, spec.default) for name, spec in specs.items()}
        for name, spec in specs.items():
            if spec.default is not None and not _has_type(v[name], type(spec.default)):
                raise UserError(f"parameter {name} must be a {type(spec.default).__name__}, got {v[name]!r}")
            if spec.choices and v[name] not in spec.choices:
                raise UserError(f"parameter {name} must be one of {', '.join(spec.choices)}, got {v[name]!r}")
            low, high = spec.float_range or spec.int_range or (None, None)
            if low is not None and not (low <= v[name] <= high):
                raise UserError(f"parameter {name} must be in [{low}, {high}], got {v[name]!r}")
        for name in ("odom_frame", "base_frame"):
            if not v[name].strip():
                raise UserError(f"parameter {name} must not be empty")
        for name in ("odom_frame", "base_frame", "lidar_frame"):
            if v[name].startswith("/") or v[name] != v[name].strip():
                raise UserError(f"parameter {name} = {v[name]!r}: tf2 frame ids have no leading '/' or spaces")
        if v["odom_frame"] == v["base_frame"]:
            raise UserError(f"parameters odom_frame and base_frame are both {v['odom_frame']!r}; they must differ")
        try:
            pre = PreprocessConfig(min_range=float(v["min_range"]), max_range=float(v["max_range"]),
                                   voxel_size=float(v["voxel_size"]), num_points=int(v["num_points"]),
                                   min_points=int(v["min_points"]))
        except UserError as exc:
            raise UserError(f"parameter {str(exc).removeprefix('preprocess.')}") from None
        extrinsic = None if v["base_to_lidar"] is None else extrinsic_from_list(v["base_to_lidar"])
        return cls(model_path=v["model_path"], device=v["device"], preprocess=pre, seed=int(v["seed"]),
                   samplings=int(v["samplings"]), refinement=v["refinement"], initial_guess=v["initial_guess"],
                   odom_frame=v["odom_frame"], base_frame=v["base_frame"], lidar_frame=v["lidar_frame"],
                   base_to_lidar=extrinsic, publish_tf=bool(v["publish_tf"]), invert_tf=bool(v["invert_tf"]),
                   qos_reliability=v["qos_reliability"], queue_size=int(v["queue_size"]),
                   path_length=int(v["path_length"]), covariance_mode=v["covariance_mode"],
                   covariance_constant=float(v["covariance_constant"]), max_time_gap=float(v["max_time_gap"]),
                   reset_on_backwards=bool(v["reset_on_backwards"]),
                   diagnostics_period=float(v["diagnostics_period"]))


def _has_type(value: Any, expected: type) -> bool:
    if expected is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if expected is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, expected)


def declare_settings(node: Node) -> NodeSettings:
    """Declare every parameter on ``node`` and return the validated settings (UserError if bad)."""
    values: dict[str, Any] = {}
    for spec in PARAMETERS:
        default = Parameter.Type.DOUBLE_ARRAY if spec.default is None else spec.default
        try:
            node.declare_parameter(spec.name, default, spec.descriptor())
            values[spec.name] = node.get_parameter(spec.name).value
        except ParameterUninitializedException:
            values[spec.name] = None  # an unset array (or "[]" in a params file)
        except ParameterException as exc:
            text = str(exc).split(": " + spec.name)[0]
            if "of type 'INTEGER" in text and "expecting type 'DOUBLE" in text:
                text += " (write it with a decimal point, e.g. 5.0 rather than 5)"
            raise UserError(f"parameter {spec.name}: {text}") from None
    if values["base_to_lidar"] is not None:
        values["base_to_lidar"] = list(values["base_to_lidar"])
        if not values["base_to_lidar"]:
            values["base_to_lidar"] = None
    return NodeSettings.from_values(values)


# ----------------------------------------------------------------------------- queue and stats


class LatestQueue:
    """Bounded FIFO that keeps the newest items: putting into a full queue drops the oldest."""

    def __init__(self, maxlen: int):
        self._items: deque[Any] = deque()
        self._maxlen = maxlen
        self._cv = threading.Condition()
        self._closed = False
        self.dropped = 0

    def put(self, item: Any) -> bool:
        """Enqueue; returns False when an older item was dropped to make room."""
        with self._cv:
            dropped = len(self._items) >= self._maxlen
            if dropped:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cv.notify()
            return not dropped

    def get(self, timeout: float) -> Any | None:
        """Oldest item, or None after ``timeout`` seconds or once closed."""
        with self._cv:
            if not self._items and not self._closed:
                self._cv.wait(timeout)
            return self._items.popleft() if self._items and not self._closed else None

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def __len__(self) -> int:
        with self._cv:
            return len(self._items)


@dataclass
class _Stats:
    received: int = 0
    published: int = 0
    skipped: int = 0
    resets: int = 0
    latency_ms: list[float] = field(default_factory=list)  # callback -> published, this window
    processing_ms: list[float] = field(default_factory=list)  # worker start -> published, this window


class _WarnLimiter:
    """At most one warning per key per period; the next one says how many were suppressed."""

    def __init__(self, logger: Any, period: float = WARN_PERIOD_S, clock: Any = time.monotonic):
        self._logger = logger
        self._period = period
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warn(self, key: str, message: str) -> None:
        now = self._clock()
        with self._lock:
            if now - self._last.get(key, -math.inf) < self._period:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last[key] = now
            count = self._suppressed.pop(key, 0)
        suffix = f" ({count} similar warning(s) suppressed)" if count else ""
        self._logger.warning(message + suffix)


@dataclass
class ScanOutputs:
    """Everything published for one scan."""

    odometry: Odometry
    relative: PoseWithCovarianceStamped
    transform: TransformStamped | None  # None when TF output is off
    path: Path | None  # None when path_length is 0


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else 0.0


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
        self._warn = _WarnLimiter(self.get_logger())
        pipeline_config = s.pipeline
        if not pipeline_config.uses_model:
            registrar, self.device, model = None, "cpu", "no model (initial_guess velocity)"
        elif registrar is None:
            registrar, model = self._load_model(s)
        else:
            self.device, model = "cpu", f"a given {type(registrar).__name__}"
        expected = getattr(registrar, "num_points", None)  # an exported model has a fixed N
        if expected is not None and int(expected) != s.preprocess.num_points:
            raise UserError(f"parameter num_points is {s.preprocess.num_points} but the model expects {expected} "
                            f"points per scan: set num_points to {expected}")
        try:
            self.pipeline = OdometryPipeline(registrar, pipeline_config)
        except UserError as exc:
            raise UserError(f"parameter refinement: {exc}") from None
        self._tf2 = _import_tf2()
        self._tf_broadcaster = None
        self._tf_buffer = None
        if self._tf2 is not None:
            if s.publish_tf:
                self._tf_broadcaster = self._tf2.TransformBroadcaster(self)
            if s.base_to_lidar is None:
                self._tf_buffer = self._tf2.Buffer()
                self._tf_listener = self._tf2.TransformListener(self._tf_buffer, self)
        elif s.publish_tf:
            self.get_logger().info("tf2_ros is not importable: TF output disabled (~/odometry is still published)")
        self._extrinsics: dict[str, np.ndarray] = {}
        self._path: deque[PoseStamped] = deque(maxlen=max(s.path_length, 1))
        self._reset_requested = threading.Event()
        self._stats = _Stats()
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
            f"{model} on {self.device}; {s.odom_frame} -> {s.base_frame}, "
            f"N={s.preprocess.num_points}, refinement {s.refinement}, initial guess {s.initial_guess}, "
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
            # one torch thread when the refinement runs beside the model (see load_registrar)
            threads = 1 if s.refinement == "map" and self.device == "cpu" else None
            registrar = load_registrar(s.model_path or None, device=self.device, cpu_threads=threads)
        except UserError:
            raise
        except Exception as exc:  # a broken install or file: still one line, not a traceback
            raise UserError(f"cannot load model {s.model_path or '(shipped)'}: {type(exc).__name__}: {exc}") from None
        return registrar, s.model_path or "the shipped model"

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
        scan = read_scan(msg)
        stamp_ns = stamp_to_ns(msg.header.stamp)
        result = self.pipeline.process(stamp_ns / 1_000_000_000, scan.xyz, scan.time)  # as the bag reader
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
            outputs = self._outputs(msg, result, extrinsic)
        except ScanError:
            # Overflow from an absurd motion: restart the chain rather than carry a non-finite pose.
            self.reset()
            raise
        if outputs.path is not None:
            self._path.append(_pose_stamped(outputs.odometry))
            outputs.path.poses = list(self._path)
        return outputs

    def extrinsic(self, lidar_frame: str) -> np.ndarray:
        """T_base_lidar for this LiDAR frame; ScanError (nothing published) when it is unknown."""
        s = self.settings
        if lidar_frame == s.base_frame:
            return np.eye(4)
        if s.base_to_lidar is not None:
            return s.base_to_lidar
        if lidar_frame in self._extrinsics:
            return self._extrinsics[lidar_frame]
        if not lidar_frame:
            raise ScanError("the cloud has no header.frame_id and lidar_frame is not set")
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

    def _outputs(self, msg: PointCloud2, result: StepResult, extrinsic: np.ndarray) -> ScanOutputs:
        s = self.settings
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
        stamp = copy_stamp(msg.header.stamp)
        odom = Odometry(header=Header(stamp=stamp, frame_id=s.odom_frame), child_frame_id=s.base_frame)
        odom.pose.pose = pose_msg(pose)
        odom.pose.covariance = pose_covariance.reshape(-1)
        odom.twist.twist = twist_msg(linear, angular)
        odom.twist.covariance = twist_covariance.reshape(-1)
        rel = PoseWithCovarianceStamped(header=Header(stamp=copy_stamp(msg.header.stamp), frame_id=s.base_frame))
        rel.pose.pose = pose_msg(relative)
        rel.pose.covariance = covariance.reshape(-1)
        transform = None
        if self._tf_broadcaster is not None:
            transform = TransformStamped(header=Header(stamp=copy_stamp(msg.header.stamp)))
            if s.invert_tf:
                transform.header.frame_id, transform.child_frame_id = s.base_frame, s.odom_frame
                transform.transform = transform_msg(invert(pose))
            else:
                transform.header.frame_id, transform.child_frame_id = s.odom_frame, s.base_frame
                transform.transform = transform_msg(pose)
        path = None
        if s.path_length > 0:
            path = Path(header=Header(stamp=copy_stamp(msg.header.stamp), frame_id=s.odom_frame))
        return ScanOutputs(odometry=odom, relative=rel, transform=transform, path=path)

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
            "latency_ms_p95": round(_percentile(latency, 95), 2),
            "latency_ms_max": round(max(latency), 2) if latency else 0.0,
            "processing_ms_mean": round(float(np.mean(processing)), 2) if processing else 0.0,
        }
        pipe = self.pipeline.stats
        values.update({f"initial_guess_{k}": v for k, v in sorted(pipe.candidates.items()) if k != "first"})
        values.update(map_restarts=pipe.map_restarts, recoveries=pipe.recoveries,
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
