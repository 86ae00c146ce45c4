"""The node with the map refinement (velocity guess: no model needed): accumulated covariance on
~/odometry, the per-pair one on ~/relative_pose, degenerate geometry warned and in diagnostics."""
from __future__ import annotations

import numpy as np

from test_node_support import make_cloud

from rclpy.context import Context  # noqa: E402  (after test_node_support pinned the ROS domain)
from rclpy.parameter import Parameter  # noqa: E402

from pointdifformer_ros.geometry import invert  # noqa: E402
from pointdifformer_ros.ros.conversions import matrix_from_pose_msg  # noqa: E402
from pointdifformer_ros.ros.node import OdometryNode  # noqa: E402
from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence  # noqa: E402

SEC = 1_000_000_000


def _node(context: Context) -> OdometryNode:
    overrides = [Parameter("base_frame", value="lidar"), Parameter("initial_guess", value="velocity")]
    return OdometryNode(start_worker=False, context=context, parameter_overrides=overrides)


def _clouds(preset: str, frames: int, seed: int):
    sim = list(simulate_sequence(SimConfig(preset=preset, frames=frames, seed=seed, traffic=False)))
    return sim, [make_cloud(f.points, 1_000 * SEC + k * SEC // 10, "lidar") for k, f in enumerate(sim)]


class _Log:
    def __init__(self):
        self.warnings: list[str] = []

    def warning(self, message: str) -> None:
        self.warnings.append(message)


def test_odometry_carries_the_accumulated_covariance_and_tracks_the_drive(context):
    sim, clouds = _clouds("urban", 6, 4242)
    node = _node(context)
    try:
        outs = [node.process_cloud(c) for c in clouds]
        status = {kv.key: kv.value for kv in node.diagnostics().values}
    finally:
        node.close()
        node.destroy_node()
    previous = None
    for k, out in enumerate(outs):
        pose = matrix_from_pose_msg(out.odometry.pose.pose)
        truth = invert(sim[0].pose) @ sim[k].pose
        assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.3
        cov = np.asarray(out.odometry.pose.covariance).reshape(6, 6)
        rel = np.asarray(out.relative.pose.covariance).reshape(6, 6)
        assert np.all(np.linalg.eigvalsh(cov) > 0) and np.allclose(cov, cov.T)
        if k == 1:  # the chain's origin is exact (1e-9): after one pair the two agree
            np.testing.assert_allclose(cov, rel + np.eye(6) * 1e-9, rtol=1e-9, atol=1e-15)
        if k >= 2:  # after that the accumulated covariance grows past the per-pair one
            assert not np.allclose(cov, rel) and np.trace(cov) > previous
        if k:
            assert 1e-4 <= rel[0, 0] <= 1e-2  # (2 cm)^2 floor plus the scaled Hessian: centimetres
        previous = np.trace(cov)
    assert status["initial_guess_velocity"] == str(len(clouds) - 1) and status["map_restarts"] == "0"


def test_a_corridor_is_warned_about_and_counted(context):
    _, clouds = _clouds("corridor", 6, 4243)
    node = _node(context)
    log = _Log()
    node._warn._logger = log
    try:
        outs = [node.process_cloud(c) for c in clouds]
        status = node.diagnostics()
    finally:
        node.close()
        node.destroy_node()
    assert any("degenerate geometry" in w for w in log.warnings)
    values = {kv.key: kv.value for kv in status.values}
    assert int(values["degenerate_scans"]) >= 1 and status.level == status.WARN
    rel = np.asarray(outs[-1].relative.pose.covariance).reshape(6, 6)
    assert rel[0, 0] > 3 * rel[1, 1]  # along the corridor (the LiDAR's x) the walls say nothing
