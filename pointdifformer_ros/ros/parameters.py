"""The node's parameters: one declaration each (:data:`PARAMETERS`: name, default, meaning,
constraints), from which the ROS declarations, :class:`NodeSettings` and its validation follow.
``config/pointdifformer.yaml`` is the user-facing copy of the defaults (a test keeps them equal)."""
from __future__ import annotations

import difflib
from dataclasses import dataclass, fields, make_dataclass
from typing import Any, Callable

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import ParameterException, ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.odometry.config import (INITIAL_GUESSES, LIVE_RECOVERY_TIME_LIMIT, MAX_GAP, MAX_PASSES,
                                                MAX_RECOVERY_SHIFT_M, MAX_SAMPLINGS, MODEL_SCHEDULES, REFINEMENTS,
                                                PipelineConfig)
from pointdifformer_ros.odometry.refinement import MAX_THREADS, RefinementConfig
from pointdifformer_ros.preprocess import PreprocessConfig
from pointdifformer_ros.ros.conversions import extrinsic_from_list

_PRE = PreprocessConfig()
_PIPE = PipelineConfig()


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter: default (None = an unset double array), description, constraints."""

    name: str
    default: Any
    description: str
    choices: tuple[str, ...] = ()
    int_range: tuple[int, int] | None = None
    float_range: tuple[float, float] | None = None
    convert: Callable[[Any], Any] | None = None  # value -> setting; default: the default's type

    def setting(self, value: Any) -> Any:
        """The validated value as NodeSettings holds it."""
        if value is None:
            return None
        return self.convert(value) if self.convert is not None else type(self.default)(value)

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
    ParamSpec("model_schedule", _PIPE.model_schedule, "on_demand: the model registers a pair only where KISS-ICP's "
              "velocity step fails its checks (no velocity yet, a long gap, a fit under the gate, a step outside the "
              "prediction's basin), at about KISS-ICP's cost a scan; every_scan: every pair, the main path waiting "
              "for the model (about 2x KISS-ICP's cost on a 2-core CPU)", choices=MODEL_SCHEDULES),
    ParamSpec("model_encode_ahead", _PIPE.model_encode_ahead, "the model process encodes each new scan while "
              "idle, so that a pair it is asked for is answered sooner; on a 2-core CPU it slows every scan by "
              "12-15 % (for a GPU or spare cores)"),
    ParamSpec("model_process", _PIPE.model_process, "run the model in its own process beside the refinement "
              "(another core; with refinement map); false: one after the other in the node's process"),
    ParamSpec("model_threads", _PIPE.model_threads, "torch threads of the model process for sampling and "
              "encoding, beside the refinement", int_range=(1, 256)),
    ParamSpec("model_register_threads", _PIPE.model_register_threads, "torch threads of the model process for "
              "the registration and for recovery; 0: auto (2 with float32 attention on a CPU at >= 512 points, else 1)",
              int_range=(0, 256)),
    ParamSpec("refinement_threads", _PIPE.refine.num_threads, "threads of the refinement (KISS-ICP's "
              "registration, small_gicp): 1 leaves the other core to the model and gives the same poses on every "
              "run; more are faster where cores are free (initial_guess velocity, a GPU, many cores), the poses "
              "then move in the last bits between runs", int_range=(1, MAX_THREADS)),
    ParamSpec("model_passes", _PIPE.model_passes, "model passes per pair, each registering the scan moved by "
              "the estimate so far (cost x passes)", int_range=(1, MAX_PASSES)),
    ParamSpec("velocity_step_gap", _PIPE.velocity_step_gap, "over a longer gap (s) since the last accepted scan "
              "the velocity guess goes coarse to fine like the others, not straight into KISS-ICP's step (slow "
              "and often wrong from a poor prediction); 0: never", float_range=(0.0, MAX_GAP)),
    ParamSpec("velocity_step_fit", _PIPE.velocity_step_fit, "a constant-velocity prediction that fits the last "
              "scan below this (the fit score: a knock) goes coarse to fine like the others, not into KISS-ICP's "
              "step (which iterates long from it and often lands wrong); 0: never", float_range=(0.0, 1.0)),
    ParamSpec("recovery_fit", _PIPE.recovery_fit, "the recovery (the model on the scan turned by each of "
              "recovery_yaws_deg) runs when the best initial guess fits below this and the velocity and model "
              "guesses, refined, do not agree; 0 disables it",
              float_range=(0.0, 1.0)),
    ParamSpec("recovery_max_gap", _PIPE.recovery_max_gap, "the recovery runs only over a gap since the last "
              "accepted scan up to this (s): over a longer one a poor fit is what the gap brings, and the "
              "recovery's time would make the next gap longer; 0: any gap", float_range=(0.0, MAX_GAP)),
    ParamSpec("recovery_time_limit", LIVE_RECOVERY_TIME_LIMIT, "wall time (s) from a scan's arrival after which "
              "its recovery tries no further hypothesis: a recovery blocks the stream, and a scan that takes longer "
              "than max_time_gap resets the chain; 0: no limit (the same poses as replay on any host)",
              float_range=(0.0, MAX_GAP)),
    ParamSpec("recovery_yaws_deg", list(_PIPE.recovery_yaws_deg), "yaw hypotheses of the recovery (deg, in "
              "[-180, 180]; one model pass each); [] disables it", convert=lambda v: tuple(float(x) for x in v)),
    ParamSpec("recovery_shift_m", _PIPE.recovery_shift_m, "then, still below recovery_fit, the refinement starts "
              "again from the best moved this far along +-x and +-y (m); 0 disables it",
              float_range=(0.0, MAX_RECOVERY_SHIFT_M)),
    ParamSpec("odom_frame", "odom", "odometry frame: base_frame at the first scan"),
    ParamSpec("base_frame", "", "robot frame the odometry is expressed for; empty = the cloud's own frame "
              "(odometry of the LiDAR, as KISS-ICP's node; no extrinsic needed)"),
    ParamSpec("lidar_frame", "", "LiDAR frame; empty = the cloud's header.frame_id"),
    ParamSpec("base_to_lidar", None,
              "pose of the LiDAR in base_frame, [x, y, z, qx, qy, qz, qw] (as a static TF base_frame -> "
              "lidar_frame); unset = identity when the frames match, else looked up on TF; needs base_frame",
              convert=extrinsic_from_list),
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
PREPROCESS_PARAMETERS = tuple(f.name for f in fields(PreprocessConfig) if f.name in PARAMETER_NAMES)


def _settings_class() -> type:
    """NodeSettings: one frozen field per entry of PARAMETERS, typed by its default."""
    columns = [(p.name, Any if p.default is None else type(p.default)) for p in PARAMETERS]
    cls = make_dataclass("NodeSettings", columns, bases=(_Settings,), frozen=True)
    cls.__module__ = __name__
    return cls


class _Settings:
    """Validated node configuration: one attribute per :data:`PARAMETERS` entry (its meaning is
    there), ``base_to_lidar`` as a 4x4 matrix or None, plus the derived pipeline configuration."""

    @property
    def preprocess(self) -> PreprocessConfig:
        return PreprocessConfig(**{name: getattr(self, name) for name in PREPROCESS_PARAMETERS})

    @property
    def pipeline(self) -> PipelineConfig:
        return PipelineConfig(preprocess=self.preprocess, seed=self.seed, samplings=self.samplings,
                              max_time_gap=self.max_time_gap, reset_on_backwards=self.reset_on_backwards,
                              refinement=self.refinement, initial_guess=self.initial_guess,
                              model_schedule=self.model_schedule, model_encode_ahead=self.model_encode_ahead,
                              model_process=self.model_process, model_threads=self.model_threads,
                              model_register_threads=self.model_register_threads, model_passes=self.model_passes,
                              velocity_step_gap=self.velocity_step_gap, velocity_step_fit=self.velocity_step_fit,
                              recovery_fit=self.recovery_fit,
                              recovery_max_gap=self.recovery_max_gap,
                              recovery_yaws_deg=self.recovery_yaws_deg,
                              recovery_shift_m=self.recovery_shift_m, recovery_time_limit=self.recovery_time_limit,
                              refine=RefinementConfig(num_threads=self.refinement_threads))

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> Any:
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
                kind = "list of numbers" if isinstance(spec.default, list) else type(spec.default).__name__
                raise UserError(f"parameter {name} must be a {kind}, got {v[name]!r}")
            if spec.choices and v[name] not in spec.choices:
                raise UserError(f"parameter {name} must be one of {', '.join(spec.choices)}, got {v[name]!r}")
            low, high = spec.float_range or spec.int_range or (None, None)
            if low is not None and not (low <= v[name] <= high):
                raise UserError(f"parameter {name} must be in [{low}, {high}], got {v[name]!r}")
        if not v["odom_frame"].strip():
            raise UserError("parameter odom_frame must not be empty")
        for name in ("odom_frame", "base_frame", "lidar_frame"):
            if v[name].startswith("/") or v[name] != v[name].strip():
                raise UserError(f"parameter {name} = {v[name]!r}: tf2 frame ids have no leading '/' or spaces")
        body = "base_frame" if v["base_frame"] else "lidar_frame"  # empty base_frame: odometry of the LiDAR's frame
        if v["odom_frame"] == v[body]:
            raise UserError(f"parameters odom_frame and {body} are both {v['odom_frame']!r}; they must differ")
        try:
            PreprocessConfig(**{name: specs[name].setting(v[name]) for name in PREPROCESS_PARAMETERS})
        except UserError as exc:
            raise UserError(f"parameter {str(exc).removeprefix('preprocess.')}") from None
        settings = cls(**{name: spec.setting(v[name]) for name, spec in specs.items()})
        if not settings.base_frame and settings.base_to_lidar is not None:
            raise UserError("parameter base_to_lidar is the LiDAR's pose in base_frame: set base_frame too "
                            "(an empty base_frame is the odometry of the LiDAR's own frame)")
        try:
            settings.pipeline  # noqa: B018 (the pipeline's own checks, e.g. of recovery_yaws_deg)
        except UserError as exc:
            raise UserError(f"parameter {exc}") from None
        return settings


NodeSettings = _settings_class()


def _has_type(value: Any, expected: type) -> bool:
    if expected is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if expected is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if expected is list:
        return isinstance(value, (list, tuple)) and all(_has_type(x, float) for x in value)
    return isinstance(value, expected)


def unknown_parameters(node: Node) -> list[str]:
    """One warning per parameter given to ``node`` (params file, ``-p``) that it never declared, naming
    the nearest known one; ROS' own ``qos_overrides.*`` are known. rclpy keeps the overrides it was
    given, declared or not, in ``Node._parameter_overrides``."""
    lines = []
    for name in sorted(node._parameter_overrides):
        if node.has_parameter(name) or name.startswith("qos_overrides."):
            continue
        near = difflib.get_close_matches(name, PARAMETER_NAMES, n=1)
        lines.append(f"unknown parameter {name!r} is ignored" + (f": did you mean {near[0]!r}?" if near else
                     "; the parameters are listed in config/pointdifformer.yaml"))
    return lines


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
    for spec in PARAMETERS:  # arrays come back as array.array; "[]" in a params file as unset
        if isinstance(spec.default, list):
            values[spec.name] = [] if values[spec.name] is None else list(values[spec.name])
    if values["base_to_lidar"] is not None:
        values["base_to_lidar"] = list(values["base_to_lidar"])
        if not values["base_to_lidar"]:
            values["base_to_lidar"] = None
    return NodeSettings.from_values(values)
