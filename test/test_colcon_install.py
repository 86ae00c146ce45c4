"""A real colcon build of the package into a temporary workspace, then its installed executables run
with the install space's setup script, as ``ros2 run`` would find them (lib/pointdifformer_ros/ under
the prefix the ament index gives): ``pointdifformer --help``, and ``odometry_node`` with the installed
parameter file and shipped model, fed two scans over DDS and stopped with SIGINT.
"""
from __future__ import annotations

import importlib.util
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_node_support import ROOT, Recorder, make_cloud, scene_points, stamp_ns, subprocess_env

PACKAGE = "pointdifformer_ros"
SOURCES = ("setup.py", "setup.cfg", "package.xml", "resource", "config", "launch", PACKAGE)
STARTUP_S = 90.0  # python + torch + model load on a busy 2-core machine
TOPIC = "/colcon_points"

pytestmark = pytest.mark.skipif(importlib.util.find_spec("colcon_ros") is None,
                                reason="colcon is not installed (pip install -r requirements.txt)")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """A workspace with a copy of the package in src/, built with colcon (the build is the fixture)."""
    if not (ROOT / PACKAGE / "models" / "pointdifformer.pt2").is_file():
        pytest.skip("the shipped model is not in this checkout")
    ws = tmp_path_factory.mktemp("colcon_ws")
    src = ws / "src" / PACKAGE
    src.mkdir(parents=True)
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)
    env = dict(os.environ, COLCON_HOME=str(ws / "colcon_home"))  # no user defaults or mixins
    result = subprocess.run([sys.executable, "-m", "colcon", "build", "--event-handlers", "console_cohesion+"],
                            cwd=ws, env=env, capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stdout + result.stderr
    return ws


def _sourced(ws: Path, command: str) -> list[str]:
    """bash: source install/setup.sh, resolve the package prefix through the ament index, run ``command``
    with $LIB = the package's executable folder."""
    prefix = (f"{shlex.quote(sys.executable)} -c 'from ament_index_python.packages import get_package_prefix; "
              f"print(get_package_prefix(\"{PACKAGE}\"))'")
    script = (f"set -e; cd {shlex.quote(str(ws))}; . install/setup.sh; PREFIX=$({prefix}); "
              f"LIB=$PREFIX/lib/{PACKAGE}; SHARE=$PREFIX/share/{PACKAGE}; {command}")
    return ["bash", "-c", script]


def test_install_space_layout(workspace):
    prefix = workspace / "install" / PACKAGE
    assert sorted(p.name for p in (prefix / "lib" / PACKAGE).iterdir()) == ["odometry_node", "pointdifformer"]
    share = prefix / "share" / PACKAGE
    for name in ("package.xml", "config/pointdifformer.yaml", "config/pointdifformer.rviz", "launch/odometry.launch.py"):
        assert (share / name).is_file(), name
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    site = next((prefix / "lib").glob("python3*/site-packages"))
    assert (site / PACKAGE / "models" / "pointdifformer.pt2").is_file()
    assert (site / PACKAGE / "ros" / "fastdds_large_scans.xml").is_file()  # play loads it


def test_installed_cli_runs_from_the_install_space(workspace):
    probe = f"{shlex.quote(sys.executable)} -c 'import {PACKAGE}; print({PACKAGE}.__file__)'"
    result = subprocess.run(_sourced(workspace, f"{probe}; $LIB/pointdifformer --help"),
                            env=subprocess_env(), capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    imported_from, _, usage = result.stdout.partition("\n")
    assert imported_from.startswith(str(workspace / "install" / PACKAGE))  # not the checkout or the venv
    assert usage.startswith("usage: pointdifformer") and "replay" in usage and "play" in usage
    assert "Traceback" not in result.stderr


def test_installed_node_processes_scans_and_stops_on_sigint(workspace, tmp_path):
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import PointCloud2

    log_path = tmp_path / "node.log"
    command = (f"exec $LIB/odometry_node --ros-args --params-file $SHARE/config/pointdifformer.yaml "
               f"-p device:=cpu -p base_frame:=lidar -r points:={TOPIC}")
    recorder = Recorder("colcon_recorder")
    recorder.subscribe(Odometry, "/pointdifformer/odometry")
    with open(log_path, "w") as log:
        proc = subprocess.Popen(_sourced(workspace, command), env=subprocess_env(), stdout=log,
                                stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + STARTUP_S
        while "PointDifformer odometry on" not in log_path.read_text():
            assert proc.poll() is None, f"odometry_node exited with {proc.returncode}:\n{log_path.read_text()}"
            assert time.monotonic() < deadline, f"odometry_node not ready:\n{log_path.read_text()}"
            time.sleep(0.1)
        pub = recorder.node.create_publisher(PointCloud2, TOPIC, QoSProfile(depth=10))
        assert recorder.wait_for(lambda: pub.get_subscription_count() > 0, 20.0)
        # the node subscribes best-effort (SensorDataQoS): a scan may be lost on a loaded host, so scans go
        # on arriving, 0.1 s apart in stamp, until two poses have come back
        stamps: list[int] = []
        for k in range(10):
            stamps.append(2_000 * 10**9 + k * 100_000_000)
            pub.publish(make_cloud(scene_points(seed=k), stamps[-1], "lidar"))
            if recorder.wait_for(lambda: len(recorder.got("/pointdifformer/odometry")) >= 2, 6.0):
                break
        received = [stamp_ns(m) for m in recorder.got("/pointdifformer/odometry")]
        assert len(received) >= 2, log_path.read_text()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            returncode = proc.wait(20.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            returncode = proc.wait()
        recorder.close()
    log = log_path.read_text()
    assert received == sorted(set(received)) and set(received) <= set(stamps)  # each pose stamped as its scan
    assert "shipped model" in log and f"'{TOPIC}'" in log
    assert returncode == 0 and "Traceback" not in log, log
