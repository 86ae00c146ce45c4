"""The model's chain per scan (HKS, encode, register against the previous scan) with two precisions of one
model file, interleaved in one process so that both see the host in the same state (this host's speed moves
by tens of per cent between runs, which separate ``bench`` runs cannot tell from a precision's effect):

    .venv/bin/python scripts/precision_ab.py ../shared/data/kitti_odometry/sequences/00/velodyne --threads 1

Each round runs every precision over the scans (KITTI .bin, or .npy (N, 3+)), alternating which goes first;
prints the median wall and CPU ms per scan of each (the first scan of a round, which has no previous, is not
counted).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def chain_times(model: str | None, scans: list[np.ndarray], precisions: list[str], rounds: int) -> dict:
    """{precision: {"wall_ms": [...], "cpu_ms": [...]}} over ``rounds`` interleaved rounds."""
    from pointdifformer_ros.model.runtime import load_registrar
    from pointdifformer_ros.preprocess import preprocess

    registrars = {p: load_registrar(model, precision=p) for p in precisions}
    first = registrars[precisions[0]]
    points = [preprocess(s, first.preprocess, 0) for s in scans]
    times: dict[str, dict[str, list[float]]] = {p: {"wall_ms": [], "cpu_ms": []} for p in precisions}
    for r in range(rounds):
        for p in precisions if r % 2 == 0 else precisions[::-1]:
            registrar = registrars[p]
            previous = registrar.encode(points[0])
            for scan in points[1:]:
                w0, c0 = time.perf_counter(), time.process_time()
                current = registrar.encode(scan)
                registrar.register(previous, current)
                times[p]["wall_ms"].append((time.perf_counter() - w0) * 1e3)
                times[p]["cpu_ms"].append((time.process_time() - c0) * 1e3)
                previous = current
    return times


def _read(path: Path) -> np.ndarray:
    from pointdifformer_ros.datasets.kitti import read_bin

    if path.suffix == ".npy":
        return np.load(path, allow_pickle=False)[:, :3].astype(np.float32)
    return read_bin(path, 4)[:, :3]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scans", type=Path, help="directory of KITTI .bin (or .npy) scans")
    parser.add_argument("--model", default=None, help="model artifact (default: the shipped one)")
    parser.add_argument("--precisions", default="float32,int8", help="comma-separated, from the file's")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (the model process "
                                                                "encodes on one)")
    parser.add_argument("--rounds", type=int, default=4)
    args = parser.parse_args(argv)
    from pointdifformer_ros.errors import UserError

    files = sorted([*args.scans.glob("*.bin"), *args.scans.glob("*.npy")]) if args.scans.is_dir() else []
    if len(files) < 2 or args.rounds < 1 or args.threads < 1:
        print(f"error: need a directory of two or more .bin/.npy scans, --rounds >= 1 and --threads >= 1 "
              f"(got {args.scans}, {args.rounds}, {args.threads})", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(args.threads)
    try:  # a truncated .bin is a one-line error too (read_bin)
        times = chain_times(args.model, [_read(f) for f in files], args.precisions.split(","), args.rounds)
    except (UserError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for precision, t in times.items():
        print(f"{precision}: {statistics.median(t['wall_ms']):.1f} ms wall, {statistics.median(t['cpu_ms']):.1f} ms CPU "
              f"per scan (medians of {len(t['wall_ms'])}; {args.threads} thread(s))")
    return 0


if __name__ == "__main__":
    sys.exit(main())
