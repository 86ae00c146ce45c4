"""Simulation speed: scene build time and scans per second, by wall clock and by process CPU time.

``pointdifformer simulate --bench [--sensor hdl64 --frames 30 ...]`` or
``python -m pointdifformer_ros.simulator.bench``. CPU time is reported next to wall time because on
a shared machine the wall clock also measures the neighbours.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.simulator.simulate import SimConfig, Simulator


@dataclass
class BenchResult:
    config: SimConfig
    rays_per_scan: int
    faces: int
    build_wall_s: float
    build_cpu_s: float
    scans: int
    points_per_scan: float
    scan_wall_s: float
    scan_cpu_s: float

    @property
    def scans_per_s_wall(self) -> float:
        return self.scans / self.scan_wall_s

    @property
    def scans_per_s_cpu(self) -> float:
        return self.scans / self.scan_cpu_s


def bench(config: SimConfig) -> BenchResult:
    """Build the scene once, then synthesise every scan of ``config`` and time both phases."""
    w0, c0 = time.perf_counter(), time.process_time()
    sim = Simulator(config)
    w1, c1 = time.perf_counter(), time.process_time()
    points = 0
    for i in range(len(sim)):
        points += len(sim.scan(i).points)
    w2, c2 = time.perf_counter(), time.process_time()
    return BenchResult(config, sim.sensor.columns * sim.sensor.rings, sim.scene.static.n_faces, w1 - w0, c1 - c0,
                       len(sim), points / len(sim), w2 - w1, c2 - c1)


def format_bench(r: BenchResult) -> str:
    c = r.config
    return "\n".join([
        f"simulator bench: preset {c.preset}, sensor {c.sensor}, {r.rays_per_scan} rays/scan, "
        f"distortion {'on' if c.distortion else 'off'}, traffic {'on' if c.traffic else 'off'}, "
        f"{os.cpu_count()} CPUs, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}",
        f"scene build: {r.build_wall_s:.2f} s wall, {r.build_cpu_s:.2f} s CPU, {r.faces} static triangles",
        f"scans: {r.scans} in {r.scan_wall_s:.2f} s wall -> {r.scans_per_s_wall:.2f} scans/s "
        f"({1000 * r.scan_wall_s / r.scans:.1f} ms/scan); CPU {r.scan_cpu_s:.2f} s -> {r.scans_per_s_cpu:.2f} scans/s "
        f"({1000 * r.scan_cpu_s / r.scans:.1f} ms/scan)",
        f"points per scan: {r.points_per_scan:.0f}",
    ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pointdifformer_ros.simulator.bench", description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="urban")
    parser.add_argument("--sensor", default="hdl64")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-distortion", action="store_true")
    args = parser.parse_args(argv)
    try:
        result = bench(SimConfig(preset=args.preset, sensor=args.sensor, frames=args.frames, seed=args.seed,
                                 distortion=not args.no_distortion))
    except UserError as exc:
        print(f"bench: error: {exc}", file=sys.stderr)
        return 2
    print(format_bench(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
