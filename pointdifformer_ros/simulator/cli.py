"""``pointdifformer simulate``: write a simulated LiDAR sequence with exact ground truth.

Also ``--bench`` (scans per second, wall and CPU) and ``--realism-report`` (statistics side by side
with the real KITTI scans, and the bird's-eye PNG).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.optional import require
from pointdifformer_ros.simulator.presets import PRESETS
from pointdifformer_ros.simulator.sensors import SENSORS
from pointdifformer_ros.simulator.simulate import FORMATS

_DEFAULT_FRAMES = 100


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", help="output: KITTI root (sequences/00, poses/00.txt) or bag folder")
    parser.add_argument("--format", choices=FORMATS, default="kitti", help="output layout (default kitti)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="bag storage (default mcap)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="urban")
    parser.add_argument("--sensor", choices=sorted(SENSORS), default="hdl64")
    parser.add_argument("--frames", type=int, help=f"scans to simulate (default {_DEFAULT_FRAMES}; "
                                                   "10 for --realism-report, 30 for --bench)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trajectory", default="random",
                        help="random | kitti:NN[:START] | boreas:SEQUENCE[:START] (default random)")
    parser.add_argument("--noise-sigma", type=float, help="range noise sigma in metres (default: the sensor's, 0.02)")
    parser.add_argument("--no-distortion", action="store_true", help="cast every beam from the stamp pose")
    parser.add_argument("--no-traffic", action="store_true", help="no moving cars")
    parser.add_argument("--columns", type=int, help="azimuth steps per sweep (default: the sensor's)")
    parser.add_argument("--data-root", help="folder with trajectories/ and kitti_odometry/ "
                                            "(default: $POINTDIFFORMER_DATA, else ../shared/data)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output")
    parser.add_argument("--bench", action="store_true", help="measure simulation speed instead of writing")
    parser.add_argument("--realism-report", action="store_true",
                        help="compare with the real KITTI scans; writes --image")
    parser.add_argument("--image", help="bird's-eye PNG of --realism-report (default docs/images/realism_bev.png)")


def _config(args: argparse.Namespace, frames_default: int):
    from pointdifformer_ros.simulator.simulate import SimConfig

    return SimConfig(preset=args.preset, sensor=args.sensor, frames=frames_default if args.frames is None else args.frames, seed=args.seed,
                     trajectory=args.trajectory, noise_sigma=args.noise_sigma, distortion=not args.no_distortion,
                     columns=args.columns, traffic=not args.no_traffic, data_root=args.data_root)


def run(args: argparse.Namespace) -> int:
    if args.bench and args.realism_report:
        raise UserError("choose one of --bench and --realism-report")
    if args.realism_report:
        from pointdifformer_ros.simulator.realism import DEFAULT_IMAGE, realism_report
        from pointdifformer_ros.simulator.trajectory import data_root

        if args.sensor != "hdl64":
            raise UserError("--realism-report compares with KITTI's HDL-64E; use --sensor hdl64")
        require("matplotlib", "--realism-report (its bird's-eye image)")
        image = Path(args.image) if args.image else DEFAULT_IMAGE
        print(realism_report(data_root(args.data_root) / "kitti_odometry", args.preset, args.seed,
                             10 if args.frames is None else args.frames, image))
        print(f"bird's-eye view: {image}")
        return 0
    if args.bench:
        from pointdifformer_ros.simulator.bench import bench, format_bench

        print(format_bench(bench(_config(args, 30))))
        return 0
    if not args.out:
        raise UserError("--out is required (or use --bench / --realism-report)")
    from pointdifformer_ros.simulator.simulate import write_simulation

    count = write_simulation(args.out, _config(args, _DEFAULT_FRAMES), args.format, overwrite=args.overwrite,
                             storage=args.storage)
    print(f"wrote {count} scans to {args.out} ({args.format})")
    return 0
