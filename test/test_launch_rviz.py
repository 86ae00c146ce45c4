"""config/pointdifformer.rviz shows what the node publishes, and ``rviz:=true`` in
launch/odometry.launch.py starts rviz2 with it, set to the launch's cloud topic and odom frame.

launch and launch_ros are not installable here: the launch file runs against the recording fakes of
test_node_unit (the same harness its parameter test uses), with the package share at the source tree.
"""
from __future__ import annotations

import sys
import tempfile

import pytest
import yaml

from test_node_unit import LAUNCH_PATH, ROOT, _launch_modules

from pointdifformer_ros.ros.node import NODE_NAME  # noqa: E402

RVIZ_PATH = ROOT / "config" / "pointdifformer.rviz"


def _displays(config: dict) -> dict[str, dict]:
    return {d["Class"].split("/")[-1]: d for d in config["Visualization Manager"]["Displays"]}


def test_rviz_config_shows_the_node_topics_in_odom():
    config = yaml.safe_load(RVIZ_PATH.read_text())
    displays = _displays(config)
    assert set(displays) == {"Grid", "TF", "PointCloud2", "Odometry", "Path"}
    assert all(d["Enabled"] for d in displays.values())
    assert config["Visualization Manager"]["Global Options"]["Fixed Frame"] == "odom"
    assert displays["PointCloud2"]["Topic"]["Value"] == "/points"  # the launch file's default points_topic
    assert displays["PointCloud2"]["Topic"]["Reliability Policy"] == "Best Effort"  # matches any publisher
    assert displays["Odometry"]["Topic"]["Value"] == f"/{NODE_NAME}/odometry"
    assert displays["Path"]["Topic"]["Value"] == f"/{NODE_NAME}/path"


@pytest.fixture
def launch(monkeypatch, tmp_path):
    """(the launch file's namespace, run(**arguments) -> the actions its OpaqueFunctions return)."""
    calls: dict = {}
    modules = _launch_modules(calls)
    modules["ament_index_python.packages"].get_package_share_directory = lambda package: str(ROOT)
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    namespace: dict = {}
    exec(compile(LAUNCH_PATH.read_text(), str(LAUNCH_PATH), "exec"), namespace)
    namespace["generate_launch_description"]()
    defaults = {k["name"] if "name" in k else a[0]: k["default_value"] for a, k in calls["DeclareLaunchArgument"]}

    def run(**arguments):
        context = type("Context", (), {"launch_configurations": dict(defaults, **arguments)})()
        return [action for _, kwargs in calls["OpaqueFunction"] for action in kwargs["function"](context)]

    return namespace, run


def test_rviz_is_off_by_default(launch):
    _, run = launch
    assert [kwargs["executable"] for _, _, kwargs in run()] == ["odometry_node"]


def test_rviz_true_starts_rviz2_on_the_launch_topic_and_frame(launch, tmp_path):
    _, run = launch
    actions = run(rviz="true", points_topic="/velodyne_points", odom_frame="world", use_sim_time="true")
    assert [kwargs["executable"] for _, _, kwargs in actions] == ["odometry_node", "rviz2"]
    rviz = actions[1][2]
    assert rviz["package"] == "rviz2" and rviz["parameters"] == [{"use_sim_time": True}]
    flag, path = rviz["arguments"]
    assert flag == "-d" and path.startswith(str(tmp_path))
    config = yaml.safe_load(open(path).read())
    assert _displays(config)["PointCloud2"]["Topic"]["Value"] == "/velodyne_points"
    assert config["Visualization Manager"]["Global Options"]["Fixed Frame"] == "world"
    assert _displays(config)["Odometry"] == _displays(yaml.safe_load(RVIZ_PATH.read_text()))["Odometry"]
    again = run(rviz="True", points_topic="/velodyne_points", odom_frame="world", use_sim_time="true")[1][2]
    assert again["arguments"][1] == path  # the same settings reuse one file
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.rsplit("/", 1)[1]]  # no partial file left


def test_rviz_defaults_keep_the_installed_view(launch):
    namespace, run = launch
    template = RVIZ_PATH.read_text()
    assert yaml.safe_load(namespace["rviz_config"](template, "/points", "odom")) == yaml.safe_load(template)
    (_, _, kwargs), = run(rviz="true")[1:]
    assert kwargs["parameters"] == []  # use_sim_time left to rviz2's default


def test_rviz_argument_must_be_a_boolean(launch):
    _, run = launch
    with pytest.raises(ValueError, match="launch argument rviz must be true or false, got 'yes'"):
        run(rviz="yes")
