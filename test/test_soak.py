"""`pointdifformer soak`'s memory accounting: the model's own process is sampled and held to the limit."""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.ros import soak

pytestmark = pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="needs Linux /proc")


def test_children_mb_counts_a_live_child_and_forgets_it_once_it_ends():
    before = soak.children_mb()
    # a child that holds ~64 MB resident until told to go
    child = subprocess.Popen([sys.executable, "-c", "import sys; b = bytearray(64 << 20); sys.stdin.read()"],
                             stdin=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30.0
        while soak.children_mb() - before < 60.0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert soak.children_mb() - before >= 60.0
        assert soak.resident_mb(child.pid) >= 60.0
    finally:
        child.communicate(b"")
    assert soak.children_mb() - before < 1.0
    assert soak.children_mb(parent=child.pid) == 0.0  # it has none


def test_resident_mb_of_a_missing_process_is_one_line():
    with pytest.raises(UserError, match=r"cannot read the resident memory \(/proc/999999999/status"):
        soak.resident_mb(999_999_999)


def _args(**kw) -> argparse.Namespace:
    return argparse.Namespace(scans=kw.get("scans", 1000), max_growth=kw.get("max_growth", 5.0))


STATUS = {"scans_received": "1000", "scans_published": "990", "scans_dropped": "4", "scans_skipped": "6",
          "map_restarts": "0", "recoveries": "0"}


def _samples(node: list[float], model: list[float]) -> list[tuple[int, float, float]]:
    return [(i * 100, n, m) for i, (n, m) in enumerate(zip(node, model))]


def test_report_fails_when_only_the_model_process_grows(capsys):
    steady = [300.0] * 10
    assert soak._report(_args(), _samples(steady, [400.0] * 10), STATUS, 10.0) == 0
    leaking = [400.0 + 10.0 * i for i in range(10)]  # +22 % after warm-up
    assert soak._report(_args(), _samples(steady, leaking), STATUS, 10.0) == 1
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "model process 410.0 MB, peak 490.0 MB" in line and "growth 19.51 %" in line


def test_report_without_a_model_process_judges_the_node_alone():
    no_model = [0.0] * 10
    assert soak._report(_args(), _samples([300.0] * 10, no_model), STATUS, 10.0) == 0
    assert soak._report(_args(), _samples([300.0 + 5 * i for i in range(10)], no_model), STATUS, 10.0) == 1


def test_report_fails_when_scans_are_unaccounted_for():
    lost = dict(STATUS, scans_published="989")
    assert soak._report(_args(), _samples([300.0] * 10, [400.0] * 10), lost, 10.0) == 1
