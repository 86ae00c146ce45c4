"""KISS-ICP's own loop over KITTI scans alone, beside a process encoding with the model (one torch thread, the
other core), and beside a process spinning in pure Python: whether work on the other core slows the refinement
(the reason the model does not encode ahead by default on a 2-core CPU; docs/measurements.md, Where the time goes).

    .venv/bin/python scripts/encode_contention.py ../shared/data/kitti_odometry/sequences/00/velodyne
"""
from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path

ENCODER = """
import numpy as np, torch
torch.set_num_threads(1)
from pointdifformer_ros.model.runtime import load_registrar
from pointdifformer_ros.preprocess import preprocess_samplings
registrar = load_registrar(precision="auto")
registrar.load()
points = preprocess_samplings(np.random.default_rng(0).normal(size=(40000, 3)).astype(np.float32) * 20,
                              registrar.preprocess, [0])[0]
while True:
    registrar.encode(points)
"""
SPINNER = "while True: pass"


def kiss_ms(scans: list) -> float:
    """Median ms a scan of KISS-ICP's own loop, twice over the scans (the first two not timed)."""
    from pointdifformer_ros.evaluation.baselines import KissConfig, ScanToMapOdometry

    odometry, times = ScanToMapOdometry("kiss-icp", KissConfig(num_threads=1)), []
    for scan in scans * 2:
        t0 = time.perf_counter()
        odometry.step(scan)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times[2:])


def main(argv: list[str]) -> int:
    if len(argv) != 1 or not Path(argv[0]).is_dir():
        print("usage: encode_contention.py DIR_OF_KITTI_BIN_SCANS", file=sys.stderr)
        return 2
    from pointdifformer_ros.datasets.kitti import read_bin

    scans = [read_bin(f, 4)[:, :3].copy() for f in sorted(Path(argv[0]).glob("*.bin"))]
    print(f"alone: {kiss_ms(scans):.1f} ms a scan")
    for name, code in (("beside the model encoding", ENCODER), ("beside a pure-Python spin", SPINNER)):
        other = subprocess.Popen([sys.executable, "-c", code])
        try:
            time.sleep(5.0)  # loaded and running
            print(f"{name}: {kiss_ms(scans):.1f} ms a scan")
        finally:
            other.kill()
            other.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
