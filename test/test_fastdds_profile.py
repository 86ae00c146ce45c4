"""The package's Fast DDS profile for large scans: Fast DDS loads it and maps a 16 MB shared-memory
segment; who loads it (play, unless the user chose a profile or another RMW); ``pointdifformer dds-profile``.

The segment's size is read from the process's own memory map (Linux), so a profile that Fast DDS
cannot parse, or that no longer reaches the transport, fails here rather than as lost scans.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from test_node_support import cli_command, subprocess_env

from pointdifformer_ros.ros.dds_profile import LARGE_SCANS_PROFILE as PROFILE  # noqa: E402
from pointdifformer_ros.ros.dds_profile import PROFILE_ENV, large_scans_profile  # noqa: E402

# Publishes one message, then prints the largest Fast DDS data segment this process has mapped.
SEGMENT_PROBE = r"""
import re, time, rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("segment_probe")
pub = node.create_publisher(String, "/segment_probe", 10)
sub = node.create_subscription(String, "/segment_probe", lambda msg: None, 10)
time.sleep(0.5)
pub.publish(String(data="probe"))
rclpy.spin_once(node, timeout_sec=0.5)
sizes = [0]
for line in open("/proc/self/maps"):
    if re.search(r"/dev/shm/fastdds_[0-9a-f]{16}$", line.strip()):
        start, end = (int(x, 16) for x in line.split()[0].split("-"))
        sizes.append(end - start)
print(max(sizes))
node.destroy_node()
rclpy.shutdown()
"""


def _largest_segment(profile: Path | None) -> int:
    env = subprocess_env()
    env.pop("FASTDDS_DEFAULT_PROFILES_FILE", None)
    if profile is not None:
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(profile)
    result = subprocess.run([sys.executable, "-c", SEGMENT_PROBE], env=env, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert "Error" not in result.stderr, result.stderr  # Fast DDS reports XML it cannot parse, then goes on
    return int(result.stdout.split()[-1])


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="reads the memory map (Linux)")
def test_the_large_scans_profile_gives_a_16_mb_segment():
    default = _largest_segment(None)
    assert 0 < default < 1 << 20  # Fast DDS's default: 512 KB and its bookkeeping
    assert _largest_segment(PROFILE) >= 16 << 20


@pytest.mark.parametrize("env, loads", [
    ({}, True),
    ({"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}, True),
    ({"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}, False),  # not Fast DDS: nothing to set
    ({PROFILE_ENV: "/etc/my_profile.xml"}, False),  # the user's own profile stays
])
def test_the_profile_is_loaded_unless_the_user_chose(monkeypatch, env, loads):
    for key in (PROFILE_ENV, "RMW_IMPLEMENTATION"):  # set first, so that monkeypatch restores their absence too
        monkeypatch.setenv(key, "")
        monkeypatch.delenv(key)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    with large_scans_profile() as profile:
        assert profile == (PROFILE if loads else None)
        assert os.environ.get(PROFILE_ENV) == (str(PROFILE) if loads else env.get(PROFILE_ENV))
    assert os.environ.get(PROFILE_ENV) == env.get(PROFILE_ENV)  # as before


def test_the_cli_prints_the_profile_path():
    result = subprocess.run([*cli_command(), "dds-profile"], env=subprocess_env(), capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0 and Path(result.stdout.strip()) == PROFILE and PROFILE.is_file()
