"""The Fast DDS profile for large scans over best effort, and ``pointdifformer dds-profile``.

Fast DDS's default shared-memory segment (512 KB a process) cannot carry a multi-megabyte scan, and
over best effort such scans are lost (half of a KITTI bag at 10 Hz). The shipped profile gives a
16 MB segment. It has to be in the publisher's environment before its first participant starts.
"""
from __future__ import annotations

import argparse
import contextlib
import os
from pathlib import Path
from typing import Iterator

PROFILE_ENV = "FASTDDS_DEFAULT_PROFILES_FILE"
LARGE_SCANS_PROFILE = Path(__file__).resolve().with_name("fastdds_large_scans.xml")
FAST_DDS_RMWS = ("", "rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")  # "": the default RMW, Fast DDS


@contextlib.contextmanager
def large_scans_profile() -> Iterator[Path | None]:
    """Within: the shipped profile in this process's environment, unless the user chose a profile or another RMW.

    Create the process's first rclpy context within (Fast DDS reads the file once, at its first
    participant); the environment is restored on leaving. Yields the profile when it was set.
    """
    if os.environ.get(PROFILE_ENV) or os.environ.get("RMW_IMPLEMENTATION", "") not in FAST_DDS_RMWS:
        yield None
        return
    os.environ[PROFILE_ENV] = str(LARGE_SCANS_PROFILE)
    try:
        yield LARGE_SCANS_PROFILE
    finally:
        os.environ.pop(PROFILE_ENV, None)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = (f"For a LiDAR driver on this host: export {PROFILE_ENV}=$(pointdifformer dds-profile) "
                     "in its environment before it starts.")


def run(args: argparse.Namespace) -> int:
    print(LARGE_SCANS_PROFILE)
    return 0
