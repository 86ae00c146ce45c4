"""The odometry node in-process: parameters, frames, covariance, twist, faults, TF, queue, reset.

Scans are fed straight to ``process_cloud``/``_handle`` (no DDS between processes; that is
test_node_integration.py). The registrar is a test double (``ScriptedRegistrar``): these tests
are about the adapter, not the model.
"""
from __future__ import annotations

import ast
import sys
import threading
import time
import types

import numpy as np
import pytest
import yaml
from scipy.linalg import expm, logm
from scipy.spatial.transform import Rotation

from test_node_support import ROOT, make_cloud, scene_points

import rclpy  # noqa: E402  (after test_node_support pinned the ROS domain)
from rclpy.context import Context  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from pointdifformer_ros.ros import node as node_module  # noqa: E402
from pointdifformer_ros.errors import ScanError, UserError  # noqa: E402
from pointdifformer_ros.geometry import invert, make_pose, rotation_from_quaternion  # noqa: E402
from pointdifformer_ros.preprocess import PreprocessConfig  # noqa: E402
from pointdifformer_ros.ros.node import OdometryNode  # noqa: E402
from pointdifformer_ros.ros.parameters import PARAMETER_NAMES, PARAMETERS, NodeSettings  # noqa: E402
from pointdifformer_ros.ros.worker import LatestQueue, _WarnLimiter  # noqa: E402
from pointdifformer_ros.registration import Registration  # noqa: E402
from pointdifformer_ros.geometry import body_twist  # noqa: E402
from pointdifformer_ros.ros.conversions import matrix_from_pose_msg, matrix_from_transform_msg, to_rclpy  # noqa: E402

YAML_PATH = ROOT / "config" / "pointdifformer.yaml"
LAUNCH_PATH = ROOT / "launch" / "odometry.launch.py"
SEC = 1_000_000_000
T0 = 1_000 * SEC  # first stamp (ns)
DT_NS = 100_000_000  # 10 Hz


class ScriptedRegistrar:
    """Test double: each encoded scan gets an id; register returns scripted motions in call order.

    relatives: list of 4x4 LiDAR-frame motions (current scan in previous frame), one per call.
    fail_on: call indices that raise RuntimeError (a model failure); invalid_on: calls that
    return valid=False. ``pairs`` records (previous id, current id) of every call.
    """

    num_points = None  # any count, unless a test sets what an exported model reports

    def __init__(self, relatives=None, quality: float = 0.8, fail_on=(), invalid_on=(), delay: float = 0.0):
        self.relatives = list(relatives or [])
        self.quality = quality
        self.fail_on, self.invalid_on = set(fail_on), set(invalid_on)
        self.delay = delay
        self.encoded = 0
        self.calls = 0
        self.pairs: list[tuple[int, int]] = []

    def encode(self, points: np.ndarray) -> int:
        assert points.dtype == np.float32 and points.shape[1] == 3
        time.sleep(self.delay)
        self.encoded += 1
        return self.encoded

    def register(self, previous: int, current: int) -> Registration:
        call = self.calls
        self.calls += 1
        if call in self.fail_on:
            raise RuntimeError("simulated model failure")
        self.pairs.append((previous, current))
        rel = self.relatives[min(call, len(self.relatives) - 1)] if self.relatives else np.eye(4)
        return Registration(rel[:3, :3], rel[:3, 3], self.quality, call not in self.invalid_on)


class _Contexts:
    """Private rclpy contexts for one test, shut down at its end."""

    def __init__(self):
        self.all: list[Context] = []

    def new(self, args: list[str]) -> Context:
        ctx = Context()
        rclpy.init(context=ctx, args=args)
        self.all.append(ctx)
        return ctx


@pytest.fixture
def ros():
    contexts = _Contexts()
    yield contexts
    for ctx in contexts.all:
        ctx.try_shutdown()


def _node(ros, registrar=None, start_worker=False, args=(), model_alone=True, **params):
    """An OdometryNode with a test-double model; ``args`` are command-line ROS arguments. With
    ``model_alone`` (refinement none, quality covariance) the scripted poses are what is published."""
    ctx = ros.new(["odometry_node", "--ros-args", *args] if args else [])
    if model_alone:
        params = {"refinement": "none", "covariance_mode": "quality", **params}
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    return OdometryNode(registrar=registrar or ScriptedRegistrar(), start_worker=start_worker, context=ctx,
                        parameter_overrides=overrides)


def _cloud(k: int, points=None, frame="lidar", stamp=None):
    """Scan k (10 Hz from T0): random points seeded by k, unless points/stamp are given."""
    points = scene_points(seed=abs(k)) if points is None else points
    return make_cloud(points, T0 + k * DT_NS if stamp is None else stamp, frame)


def _se3(xi: np.ndarray) -> np.ndarray:
    """exp of a twist (v, w) by the matrix exponential (independent of the code under test)."""
    m = np.zeros((4, 4))
    v, w = xi[:3], xi[3:]
    m[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    m[:3, 3] = v
    return expm(m)


def _vee(m: np.ndarray) -> np.ndarray:
    return np.array([m[0, 3], m[1, 3], m[2, 3], m[2, 1], m[0, 2], m[1, 0]])


# Pose of the LiDAR in base_link: 1.2 m forward, 1.8 m up, yawed 30 deg and pitched 10 deg.
EXTRINSIC_LIST = [1.2, -0.3, 1.8, *(float(x) for x in Rotation.from_euler("zyx", [30, 10, 0], degrees=True).as_quat())]
EXTRINSIC = make_pose(rotation_from_quaternion(np.array(EXTRINSIC_LIST[3:])), np.array(EXTRINSIC_LIST[:3]))


# ----------------------------------------------------------------------------- parameters and files


def _yaml_params() -> dict:
    data = yaml.safe_load(YAML_PATH.read_text())
    return data["pointdifformer"]["ros__parameters"]


def test_yaml_matches_declared_defaults(ros):
    node = _node(ros, model_alone=False)
    try:
        declared = {}
        for name in PARAMETER_NAMES + ("use_sim_time",):
            p = node.get_parameter_or(name, None) if name != "base_to_lidar" else None
            declared[name] = None if p is None else p.value
        yml = _yaml_params()
        assert set(yml) == set(declared)
        for name, value in yml.items():
            if name == "base_to_lidar":
                assert value == [] and node.settings.base_to_lidar is None
            else:
                assert value == declared[name] and type(value) is type(declared[name]), name
        for spec in PARAMETERS:  # descriptors carry a description and are read-only
            d = node.describe_parameter(spec.name)
            assert d.description and d.read_only
    finally:
        node.destroy_node()


def test_params_file_loads_through_rcl_to_the_defaults(ros):
    default = _node(ros)
    expected = default.settings
    default.destroy_node()
    node = _node(ros, args=["--params-file", str(YAML_PATH)])
    try:
        assert node.settings == expected  # base_to_lidar is None in both, so == compares every field
        assert expected.base_to_lidar is None
    finally:
        node.destroy_node()


@pytest.mark.parametrize("values, message", [
    ({"device": "gpu"}, "device must be one of cpu, cuda, auto"),
    ({"min_range": 50.0, "max_range": 10.0}, "max_range"),
    ({"base_to_lidar": [0.0] * 6}, "base_to_lidar must have 7 numbers"),
    ({"base_to_lidar": [0.0] * 7}, "base_to_lidar quaternion"),
    ({"base_to_lidar": [0.0, 0.0, float("nan"), 0.0, 0.0, 0.0, 1.0]}, "non-finite"),
    ({"odom_frame": "base_link", "base_frame": "base_link"}, "must differ"),
    ({"base_frame": "/base_link"}, "leading '/'"),
    ({"odom_frame": ""}, "odom_frame must not be empty"),
    ({"base_frame": "odom"}, "odom_frame and base_frame are both 'odom'"),
    ({"lidar_frame": "odom"}, "odom_frame and lidar_frame are both 'odom'"),
    ({"base_to_lidar": [0.0] * 6 + [1.0]}, "base_to_lidar is the LiDAR's pose in base_frame: set base_frame too"),
    ({"covariance_mode": "learned"}, "covariance_mode must be one of estimate, quality, constant"),
    ({"queue_size": 0}, "queue_size must be in [1, 1000]"),
    ({"num_points": 1024.5}, "num_points must be a int"),
    ({"frobnicate": 1}, "unknown parameter(s): frobnicate"),
    ({"recovery_fit": 1.5}, "recovery_fit must be in [0.0, 1.0]"),
    ({"recovery_shift_m": -2.0}, "recovery_shift_m must be in [0.0, 10.0]"),
    ({"recovery_max_gap": -0.5}, "recovery_max_gap must be in [0.0, 60.0]"),
    ({"recovery_time_limit": 61.0}, "recovery_time_limit must be in [0.0, 60.0]"),
    ({"velocity_step_gap": -0.1}, "velocity_step_gap must be in [0.0, 60.0]"),
    ({"refinement_threads": 0}, "refinement_threads must be in [1, 256]"),
    ({"recovery_yaws_deg": [30.0, 200.0]}, "parameter recovery_yaws_deg must be finite degrees in [-180, 180]"),
    ({"recovery_yaws_deg": ["a"]}, "recovery_yaws_deg must be a list of numbers"),
])
def test_bad_settings_give_one_line_naming_the_parameter(values, message):
    with pytest.raises(UserError) as err:
        NodeSettings.from_values(values)
    assert message in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("args, message", [
    (["-p", "num_points:=5"], "parameter num_points"),  # outside the descriptor's range
    (["-p", "max_range:=abc"], "parameter max_range"),  # wrong type
    (["-p", "base_to_lidar:=[0,0,0,0,0,0,1]"], "parameter base_to_lidar"),  # integers, not doubles
    (["-p", "recovery_yaws_deg:=[30,-30]"], "parameter recovery_yaws_deg"),
])
def test_bad_command_line_parameters_raise_user_error(ros, args, message):
    with pytest.raises(UserError, match=message.replace("[", r"\[")):
        _node(ros, args=args)


def test_refinement_threads_reach_the_refinement():
    settings = NodeSettings.from_values({"refinement_threads": 2, "initial_guess": "velocity"})
    assert settings.pipeline.refine.num_threads == 2 and NodeSettings.from_values({}).pipeline.refine.num_threads == 1


def test_quaternion_close_to_unit_is_normalised():
    q = np.array([0.0, 0.0, 0.3827, 0.9239]) * 1.004
    settings = NodeSettings.from_values({"base_to_lidar": [0.0, 0.0, 0.0, *q.tolist()], "base_frame": "base_link"})
    r = settings.base_to_lidar[:3, :3]
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)


def test_model_point_count_must_match_num_points(ros):
    registrar = ScriptedRegistrar()
    registrar.num_points = 128  # what an exported model reports
    with pytest.raises(UserError, match=f"num_points is {PreprocessConfig().num_points} but the model expects 128 points per scan"):
        _node(ros, registrar)
    _node(ros, registrar, num_points=128).destroy_node()


def test_cuda_without_a_gpu_is_a_startup_error(ros):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    with pytest.raises(UserError, match="parameter device: .*no CUDA device"):
        OdometryNode(context=ros.new([]), parameter_overrides=[Parameter("device", value="cuda")])


def _launch_modules(calls: dict) -> dict:
    """Fake launch, launch_ros and ament_index_python that record what the launch file builds."""

    class LaunchConfiguration:
        def __init__(self, name):
            self.name = name

        def perform(self, context):
            return context.launch_configurations[self.name]

    def record(kind):
        def make(*args, **kwargs):
            calls.setdefault(kind, []).append((args, kwargs))
            return (kind, args, kwargs)
        return make

    mods = {name: types.ModuleType(name) for name in
            ("launch", "launch.actions", "launch.substitutions", "launch_ros", "launch_ros.actions",
             "ament_index_python", "ament_index_python.packages")}
    mods["launch"].LaunchDescription = record("LaunchDescription")
    mods["launch.actions"].DeclareLaunchArgument = record("DeclareLaunchArgument")
    mods["launch.actions"].OpaqueFunction = record("OpaqueFunction")
    mods["launch.substitutions"].LaunchConfiguration = LaunchConfiguration
    mods["launch_ros.actions"].Node = record("Node")
    mods["ament_index_python.packages"].get_package_share_directory = lambda pkg: f"/opt/share/{pkg}"
    return mods


def test_launch_file_sets_only_parameters_the_node_declares(monkeypatch):
    source = LAUNCH_PATH.read_text()
    compile(source, str(LAUNCH_PATH), "exec")
    tree = ast.parse(source)
    table = next(n for n in tree.body if isinstance(n, ast.Assign) and n.targets[0].id == "PARAMETER_ARGUMENTS")
    parameters = {param for param, _ in ast.literal_eval(table.value).values()}
    declared = set(PARAMETER_NAMES) | {"use_sim_time"}
    assert parameters <= declared and parameters <= set(_yaml_params())

    calls: dict = {}
    for name, mod in _launch_modules(calls).items():
        monkeypatch.setitem(sys.modules, name, mod)
    namespace: dict = {}
    exec(compile(source, str(LAUNCH_PATH), "exec"), namespace)
    namespace["generate_launch_description"]()
    defaults = {a[0] if a else k["name"]: k["default_value"] for a, k in calls["DeclareLaunchArgument"]}
    assert defaults["params_file"] == "/opt/share/pointdifformer_ros/config/pointdifformer.yaml"
    function = calls["OpaqueFunction"][0][1]["function"]
    context = types.SimpleNamespace(launch_configurations=dict(defaults, base_frame="velodyne",
                                                               publish_tf="False"))
    (_, _, node_kwargs), = function(context)
    assert node_kwargs["executable"] == "odometry_node" and node_kwargs["name"] == node_module.NODE_NAME
    params_file, overrides = node_kwargs["parameters"]
    assert params_file == defaults["params_file"]
    assert overrides == {"base_frame": "velodyne", "publish_tf": False}  # empty arguments keep the file's values
    assert node_kwargs["remappings"] == [("points", "/points")]


# ----------------------------------------------------------------------------- frames, covariance, twist


def test_odometry_is_expressed_for_base_frame_with_a_nontrivial_extrinsic(ros):
    xi = np.array([8.0, 0.4, 0.1, 0.02, -0.01, 0.35])  # body twist of base_link (m/s, rad/s)
    dt = DT_NS / SEC
    base_step = _se3(xi * dt)
    lidar_step = invert(EXTRINSIC) @ base_step @ EXTRINSIC  # what the model measures in the LiDAR frame
    node = _node(ros, ScriptedRegistrar([lidar_step], quality=0.5), base_to_lidar=EXTRINSIC_LIST,
                 base_frame="base_link")
    try:
        for k in range(5):
            out = node.process_cloud(_cloud(k))
            odom, rel = out.odometry, out.relative
            assert (odom.header.frame_id, odom.child_frame_id, rel.header.frame_id) == ("odom", "base_link",
                                                                                       "base_link")
            assert (odom.header.stamp.sec, odom.header.stamp.nanosec) == divmod(T0 + k * DT_NS, SEC)
            np.testing.assert_allclose(matrix_from_pose_msg(odom.pose.pose), _se3(xi * dt * k), atol=1e-9)
            twist = odom.twist.twist
            got = np.array([twist.linear.x, twist.linear.y, twist.linear.z,
                            twist.angular.x, twist.angular.y, twist.angular.z])
            if k == 0:
                np.testing.assert_allclose(matrix_from_pose_msg(rel.pose.pose), np.eye(4), atol=1e-12)
                assert np.all(got == 0) and odom.twist.covariance[0] >= 1e5
            else:
                np.testing.assert_allclose(matrix_from_pose_msg(rel.pose.pose), base_step, atol=1e-9)
                np.testing.assert_allclose(got, xi, atol=1e-9)
        assert len(out.path.poses) == 5 and out.path.header.frame_id == "odom"
    finally:
        node.destroy_node()


def test_covariance_is_the_registration_covariance_carried_into_base_frame(ros):
    """A LiDAR-frame perturbation xi of the motion is Ad xi in base_link; Ad is measured column by
    column with expm/logm (not the code's formula), and the covariance must be Ad C Ad^T."""
    lidar_step = _se3(np.array([1.0, 0.1, 0.0, 0.0, 0.0, 0.05]))
    quality = 0.6
    node = _node(ros, ScriptedRegistrar([lidar_step], quality=quality), base_to_lidar=EXTRINSIC_LIST,
                 base_frame="base_link")
    try:
        node.process_cloud(_cloud(0))
        out = node.process_cloud(_cloud(1))
    finally:
        node.destroy_node()
    cov = np.asarray(out.odometry.pose.covariance).reshape(6, 6)
    np.testing.assert_array_equal(cov, np.asarray(out.relative.pose.covariance).reshape(6, 6))
    lidar_cov = np.diag([0.01] * 3 + [1e-4] * 3) / quality**2  # the documented base variances / quality^2
    base_step = EXTRINSIC @ lidar_step @ invert(EXTRINSIC)
    eps = 1e-5
    adjoint = np.stack([_vee(np.real(logm(invert(base_step) @ EXTRINSIC @ lidar_step @ _se3(eps * e)
                                          @ invert(EXTRINSIC)))) / eps for e in np.eye(6)], axis=1)
    np.testing.assert_allclose(cov, adjoint @ lidar_cov @ adjoint.T, rtol=1e-4, atol=1e-12)
    twist_cov = np.asarray(out.odometry.twist.covariance).reshape(6, 6)
    np.testing.assert_allclose(twist_cov, cov / (DT_NS / SEC) ** 2)


A, B = 0.01, 1e-4  # documented pose variances at quality 1: translation (m^2), rotation (rad^2)


@pytest.mark.parametrize("quality, scale", [
    (1.0, 1.0),  # the base variances
    (0.1, 100.0),  # 1 / quality^2
    (1.5, 1.0),  # quality is clipped to 1 from above
    (1e-6, 1e6),  # and to 1e-3 from below
])
def test_pose_and_twist_covariance_in_fixed_numbers(ros, quality, scale):
    node = _node(ros, ScriptedRegistrar([_se3(np.array([1.0, 0, 0, 0, 0, 0]))], quality=quality), base_frame="lidar")
    try:
        node.process_cloud(_cloud(0))
        out = node.process_cloud(_cloud(1))
    finally:
        node.destroy_node()
    expected = np.diag([A * scale] * 3 + [B * scale] * 3)
    np.testing.assert_allclose(np.asarray(out.odometry.pose.covariance).reshape(6, 6), expected, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(out.odometry.twist.covariance).reshape(6, 6), expected * 100.0,
                               rtol=1e-9)  # / dt^2, dt = 0.1 s


def test_covariance_in_base_link_with_a_real_extrinsic_in_fixed_numbers(ros):
    """LiDAR 1 m ahead of base_link, yawed 90 deg: Ad = [[R, [p]x R], [0, R]] on an isotropic
    covariance gives a I + b [p]x [p]x^T, b [p]x and b I, with p = (1, 0, 0), worked out by hand."""
    extrinsic = [1.0, 0.0, 0.0, 0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
    node = _node(ros, ScriptedRegistrar([_se3(np.array([1.0, 0, 0, 0, 0, 0]))], quality=1.0),
                 base_to_lidar=extrinsic, base_frame="base_link")
    try:
        node.process_cloud(_cloud(0))
        out = node.process_cloud(_cloud(1))
    finally:
        node.destroy_node()
    expected = np.array([[A, 0, 0, 0, 0, 0],
                         [0, A + B, 0, 0, 0, -B],
                         [0, 0, A + B, 0, B, 0],
                         [0, 0, 0, B, 0, 0],
                         [0, 0, B, 0, B, 0],
                         [0, -B, 0, 0, 0, B]])
    np.testing.assert_allclose(np.asarray(out.odometry.pose.covariance).reshape(6, 6), expected, atol=1e-15)
    np.testing.assert_allclose(np.asarray(out.odometry.twist.covariance).reshape(6, 6), expected * 100.0, atol=1e-13)


def test_constant_covariance_mode(ros):
    node = _node(ros, covariance_mode="constant", covariance_constant=0.05, base_frame="lidar")
    try:
        out = node.process_cloud(_cloud(0))
    finally:
        node.destroy_node()
    np.testing.assert_allclose(np.asarray(out.odometry.pose.covariance).reshape(6, 6), np.eye(6) * 0.05)


def test_body_twist_small_rotation_branch_and_bad_dt():
    xi = np.array([3.0, 0.0, 0.1, 0.0, 0.0, 2e-8])
    lin, ang = body_twist(_se3(xi * 0.05), 0.05)
    np.testing.assert_allclose(np.r_[lin, ang], xi, atol=1e-9)
    with pytest.raises(ValueError):
        body_twist(np.eye(4), 0.0)


# ----------------------------------------------------------------------------- missing extrinsic and TF


def test_missing_extrinsic_publishes_nothing_and_warns(ros, monkeypatch):
    monkeypatch.setattr(node_module, "_import_tf2", lambda: None)
    registrar = ScriptedRegistrar()
    node = _node(ros, registrar, base_frame="base_link")  # vs the cloud's "lidar", no base_to_lidar, no tf2_ros
    published = []
    monkeypatch.setattr(node, "publish", published.append)
    warnings = []
    monkeypatch.setattr(node._warn, "_logger", types.SimpleNamespace(warning=warnings.append))
    try:
        with pytest.raises(ScanError, match="base_to_lidar is not set"):
            node.process_cloud(_cloud(0))
        for k in range(1, 4):
            node._handle(_cloud(k), time.monotonic())
    finally:
        node.destroy_node()
    assert published == [] and registrar.encoded == 0  # nothing computed, nothing published
    assert len(warnings) == 1 and "base_link" in warnings[0]  # rate-limited: one warning for three scans


class _FakeTf2:
    """Stands in for tf2_ros: records broadcasts, answers lookups from a dict."""

    def __init__(self, transforms):
        self.sent = []
        self.lookups = []
        fake = self

        class TransformBroadcaster:
            def __init__(self, node):
                pass

            def sendTransform(self, transform):
                fake.sent.append(transform)

        class Buffer:
            def lookup_transform(self, target, source, when):
                fake.lookups.append((target, source))
                if (target, source) not in transforms:
                    raise LookupError(f"{target} -> {source} unknown")
                return transforms[(target, source)]

        self.TransformBroadcaster = TransformBroadcaster
        self.Buffer = Buffer
        self.TransformListener = lambda buffer, node: None


@pytest.mark.parametrize("invert_tf", [False, True])
def test_tf_broadcast_and_extrinsic_from_tf(ros, monkeypatch, invert_tf):
    from geometry_msgs.msg import TransformStamped

    from pointdifformer_ros.ros.conversions import transform_msg

    tf = TransformStamped()
    tf.transform = transform_msg(EXTRINSIC)
    fake = _FakeTf2({("base_link", "lidar"): tf})
    monkeypatch.setattr(node_module, "_import_tf2", lambda: fake)
    step = _se3(np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.1]))
    node = _node(ros, ScriptedRegistrar([step]), invert_tf=invert_tf, base_frame="base_link")
    try:
        outs = [node.process_cloud(_cloud(k)) for k in range(3)]
        for out in outs:
            node.publish(out)
        with pytest.raises(ScanError, match="no TF base_link -> other"):
            node.process_cloud(_cloud(3, frame="other"))
    finally:
        node.destroy_node()
    assert fake.lookups.count(("base_link", "lidar")) == 1  # looked up once, then cached
    assert len(fake.sent) == 3
    pose = matrix_from_pose_msg(outs[-1].odometry.pose.pose)
    np.testing.assert_allclose(pose, EXTRINSIC @ step @ step @ invert(EXTRINSIC), atol=1e-9)
    sent = fake.sent[-1]
    if invert_tf:
        assert (sent.header.frame_id, sent.child_frame_id) == ("base_link", "odom")
        np.testing.assert_allclose(matrix_from_transform_msg(sent.transform), invert(pose), atol=1e-9)
    else:
        assert (sent.header.frame_id, sent.child_frame_id) == ("odom", "base_link")
        np.testing.assert_allclose(matrix_from_transform_msg(sent.transform), pose, atol=1e-9)


# ----------------------------------------------------------------------------- faults


def test_bad_scans_are_skipped_and_the_chain_continues(ros):
    step = _se3(np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    registrar = ScriptedRegistrar([step])
    node = _node(ros, registrar, base_frame="lidar")
    nan = np.full((500, 3), np.nan, np.float32)
    few = scene_points(50)
    try:
        node.process_cloud(_cloud(0))
        bad = {
            "empty": make_cloud(np.zeros((0, 3)), T0 + DT_NS),
            "missing z": make_cloud(None, T0 + DT_NS, fields={"x": few[:, 0], "y": few[:, 1]}),
            "all NaN": make_cloud(nan, T0 + DT_NS),
            "too few points": make_cloud(few, T0 + DT_NS),
            "duplicate stamp": _cloud(5, stamp=T0),
        }
        for name, msg in bad.items():
            with pytest.raises(ScanError):
                node.process_cloud(msg)
        out = node.process_cloud(_cloud(1))
        assert registrar.encoded == 2 and registrar.pairs == [(1, 2)]  # bad scans never reached the model
        np.testing.assert_allclose(matrix_from_pose_msg(out.odometry.pose.pose), step, atol=1e-12)

        # A model failure and an invalid registration: skipped, chain kept.
        registrar.fail_on, registrar.invalid_on = {registrar.calls}, {registrar.calls + 1}
        published = []
        node.publish = published.append
        node._handle(_cloud(2), time.monotonic())
        with pytest.raises(ScanError, match="registration invalid"):
            node.process_cloud(_cloud(3))
        out = node.process_cloud(_cloud(4))
        assert registrar.pairs[-1] == (2, 5)  # registered against the last good scan
        assert published == []
        np.testing.assert_allclose(matrix_from_pose_msg(out.odometry.pose.pose), step @ step, atol=1e-12)
        assert node._stats.skipped == 1 and len(out.path.poses) == 3
    finally:
        node.destroy_node()


def test_stamp_backwards_and_time_jump_reset_the_chain(ros):
    step = _se3(np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    node = _node(ros, ScriptedRegistrar([step]), base_frame="lidar", max_time_gap=0.5)
    try:
        node.process_cloud(_cloud(0))
        node.process_cloud(_cloud(1))
        back = node.process_cloud(_cloud(-3))
        np.testing.assert_allclose(matrix_from_pose_msg(back.odometry.pose.pose), np.eye(4))
        assert len(back.path.poses) == 1 and back.odometry.twist.twist.linear.x == 0.0
        node.process_cloud(_cloud(-2))
        jump = node.process_cloud(_cloud(20))  # 2.2 s later > max_time_gap
        np.testing.assert_allclose(matrix_from_pose_msg(jump.odometry.pose.pose), np.eye(4))
        assert node._stats.resets == 2
    finally:
        node.destroy_node()
    strict = _node(ros, ScriptedRegistrar([step]), base_frame="lidar", reset_on_backwards=False)
    try:
        strict.process_cloud(_cloud(5))
        with pytest.raises(ScanError, match="backwards"):
            strict.process_cloud(_cloud(4))
        out = strict.process_cloud(_cloud(6))
        np.testing.assert_allclose(matrix_from_pose_msg(out.odometry.pose.pose), step)
    finally:
        strict.destroy_node()


def test_non_finite_motion_never_reaches_the_outputs(ros):
    huge = make_pose(np.eye(3), np.array([1e308, 0.0, 0.0]))
    node = _node(ros, ScriptedRegistrar([huge]), base_frame="lidar")
    try:
        node.process_cloud(_cloud(0))
        with pytest.raises(ScanError, match="non-finite twist"):
            node.process_cloud(_cloud(1))  # a finite pose, but 1e308 m / 0.1 s overflows
        out = node.process_cloud(_cloud(2))  # the chain restarted
        np.testing.assert_allclose(matrix_from_pose_msg(out.odometry.pose.pose), np.eye(4))
    finally:
        node.destroy_node()


def test_reset_service_restarts_at_identity(ros):
    from std_srvs.srv import Trigger

    step = _se3(np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.2]))
    node = _node(ros, ScriptedRegistrar([step]), base_frame="lidar")
    try:
        for k in range(3):
            node.process_cloud(_cloud(k))
        response = node._on_reset(Trigger.Request(), Trigger.Response())
        assert response.success
        out = node.process_cloud(_cloud(3))
        np.testing.assert_allclose(matrix_from_pose_msg(out.odometry.pose.pose), np.eye(4))
        assert len(out.path.poses) == 1
        out = node.process_cloud(_cloud(4))
        np.testing.assert_allclose(matrix_from_pose_msg(out.odometry.pose.pose), step, atol=1e-12)
    finally:
        node.destroy_node()


# ----------------------------------------------------------------------------- real time


def test_latest_queue_drops_the_oldest():
    q = LatestQueue(2)
    assert q.put(1) and q.put(2) and not q.put(3) and not q.put(4)
    assert q.dropped == 2 and [q.get(0.0), q.get(0.0), q.get(0.0)] == [3, 4, None]
    q.put(5)
    q.close()
    assert q.get(0.0) is None


class GatedRegistrar(ScriptedRegistrar):
    """Its first encode blocks until ``gate`` is set: the model is "busy" for as long as the test wants."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.gate = threading.Event()

    def encode(self, points: np.ndarray) -> int:
        self.gate.wait(timeout=10.0)
        return super().encode(points)


def test_worker_keeps_the_latest_scan_under_a_flood(ros):
    """The callback never waits for the (busy) model; the worker drops the oldest and ends on the newest."""
    registrar = GatedRegistrar()
    node = _node(ros, registrar, start_worker=True, base_frame="lidar", queue_size=1)
    published = []
    node.publish = published.append
    clouds = [_cloud(k) for k in range(12)]
    try:
        for msg in clouds:
            node._on_cloud(msg)  # a callback that waited for the model would block here for 10 s
        assert registrar.encoded == 0 and not published  # every callback returned while the model was busy
        registrar.gate.set()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (published and published[-1].odometry.header.stamp ==
                                                   clouds[-1].header.stamp):
            time.sleep(0.01)
        status = {kv.key: kv.value for kv in node.diagnostics().values}
    finally:
        registrar.gate.set()
        node.close()
        node.destroy_node()
    assert published[-1].odometry.header.stamp == clouds[-1].header.stamp
    # the worker held one scan (the first, or a later one if it started late); queue size 1 kept the newest
    assert len(published) in (1, 2) and node._queue.dropped == 12 - len(published)
    assert int(status["scans_dropped"]) == node._queue.dropped and float(status["window_drop_rate"]) > 0.8


def test_latency_counts_from_the_callback_not_from_the_worker(ros):
    """Scans that waited 0.5 s in the queue report 0.5 s more latency than processing time."""
    node = _node(ros, ScriptedRegistrar(delay=0.02), base_frame="lidar")
    node.publish = lambda outputs: None
    try:
        for k in range(2):  # the second pair encodes both scans: 40 ms of model time over the two
            node._handle(_cloud(k), time.monotonic() - 0.5)  # received by the callback 0.5 s ago
        status = {kv.key: kv.value for kv in node.diagnostics().values}
    finally:
        node.destroy_node()
    latency, processing = float(status["latency_ms_mean"]), float(status["processing_ms_mean"])
    assert processing >= 20.0  # the model's 2 x 20 ms over two scans
    assert 499.9 <= latency - processing < 530.0, (latency, processing)  # both rounded to 0.01 ms


def test_warn_limiter_counts_suppressed_messages():
    lines = []
    now = [100.0]
    limiter = _WarnLimiter(types.SimpleNamespace(warning=lines.append), period=10.0, clock=lambda: now[0])
    for _ in range(4):
        limiter.warn("scan", "bad scan")
    limiter.warn("chain", "reset")
    now[0] += 11.0
    limiter.warn("scan", "bad scan")
    assert lines == ["bad scan", "reset", "bad scan (3 similar warning(s) suppressed)"]


# ----------------------------------------------------------------------------- conversions


def test_rosbags_messages_copy_into_rclpy_messages():
    from nav_msgs.msg import Odometry
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import PointCloud2

    from pointdifformer_ros.pointcloud2 import create_cloud, read_cloud

    store = get_typestore(Stores.ROS1_NOETIC)  # a ROS 1 Header has seq: it must be dropped
    t = store.types
    header = t["std_msgs/msg/Header"](seq=7, stamp=t["builtin_interfaces/msg/Time"](sec=12, nanosec=34),
                                      frame_id="velo")
    pts = scene_points(100)
    src = create_cloud(header, {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2],
                                "ring": np.arange(100, dtype=np.uint16)},
                       cloud_type=t["sensor_msgs/msg/PointCloud2"], field_type=t["sensor_msgs/msg/PointField"])
    out = to_rclpy(src, PointCloud2)
    assert (out.header.stamp.sec, out.header.stamp.nanosec, out.header.frame_id) == (12, 34, "velo")
    assert [f.name for f in out.fields] == ["x", "y", "z", "ring"] and out.point_step == src.point_step
    got, want = read_cloud(out), read_cloud(src)
    assert all(np.array_equal(got[k], want[k]) for k in want)
    cov = np.arange(36, dtype=np.float64)
    odom_src = t["nav_msgs/msg/Odometry"](
        header=header, child_frame_id="base",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0),
                                             orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0,
                                                                                           w=1.0)),
            covariance=cov),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=t["geometry_msgs/msg/Vector3"](x=0.5, y=0.0, z=0.0),
                                               angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.1)),
            covariance=cov))
    odom = to_rclpy(odom_src, Odometry)
    assert odom.child_frame_id == "base" and odom.pose.pose.position.y == 2.0 and odom.twist.twist.angular.z == 0.1
    assert np.array_equal(odom.pose.covariance, cov)
