"""scripts/live_scans.py: the live node's stream emulated offline takes the scans a live node would."""
from __future__ import annotations

import subprocess
import sys
import time
from types import SimpleNamespace

from script_helpers import SCRIPTS, load_script

SCRIPT = SCRIPTS / "live_scans.py"


def _taken(frames, rate, work_s):
    taken = []
    for frame in load_script("live_scans").arrivals(frames, rate):
        taken.append(frame.stamp)
        time.sleep(work_s)
    return taken


def test_a_node_that_keeps_up_takes_every_scan_and_a_slow_one_the_newest():
    """At 1x a consumer faster than the stream takes every scan; one that works 0.25 s a scan of a 10 Hz
    stream takes the newest each time, so gaps of two or more scans open once the clock runs (it starts after
    the first scan, the node's warm-up), and the last scan is still taken. --rate 2 (a host twice as slow)
    opens wider gaps for the same work."""
    frames = [SimpleNamespace(stamp=0.1 * i) for i in range(12)]
    sparse = [SimpleNamespace(stamp=0.4 * i) for i in range(4)]  # 2.5 Hz: room for a late wake-up
    assert _taken(sparse, 1.0, 0.0) == [f.stamp for f in sparse]
    slow = _taken(frames, 1.0, 0.25)
    steps = [round((b - a) / 0.1) for a, b in zip(slow, slow[1:])]
    assert slow[0] == 0.0 and slow[-1] == frames[-1].stamp and min(steps[1:]) >= 2
    slower = _taken(frames, 2.0, 0.25)
    assert len(slower) < len(slow) and slower[-1] == frames[-1].stamp


def test_a_bad_rate_is_a_one_line_error():
    run = subprocess.run([sys.executable, str(SCRIPT), "emulate", "sim_bag", "--rate", "0"], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 2 and run.stderr.strip() == "live_scans: --rate must be in [0.1, 100], got 0.0"
