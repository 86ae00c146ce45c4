"""The `pointdifformer` command: one entry point, one module per subcommand.

Each subcommand module defines ``add_arguments(parser)`` and ``run(args) -> int``;
``run`` raises :class:`UserError` for bad input, which becomes a one-line error and exit 2. Modules are imported only when their subcommand is chosen, so
``pointdifformer --help`` stays fast and a missing optional dependency of one tool does
not break the others.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from pointdifformer_ros.errors import UserError

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "convert": ("pointdifformer_ros.datasets.convert", "convert a KITTI or Boreas sequence to a ROS 2 bag"),
    "simulate": ("pointdifformer_ros.simulator.cli", "simulate a LiDAR sequence with exact ground truth"),
    "replay": ("pointdifformer_ros.evaluation.replay", "run the odometry pipeline on a bag or dataset and evaluate it"),
    "soak": ("pointdifformer_ros.ros.soak", "soak test: many scans through the running node, resident memory sampled"),
    "play": ("pointdifformer_ros.ros.play", "publish a bag's PointCloud2 scans (and ground truth, /clock) over ROS 2"),
    "dds-profile": ("pointdifformer_ros.ros.dds_profile",
                    "print the path of the Fast DDS profile for large scans over best effort (for a LiDAR driver)"),
    "train": ("pointdifformer_ros.training.cli", "train PointDifformer on simulated or recorded sequences"),
    "export": ("pointdifformer_ros.model.export", "export a training checkpoint to a self-contained model artifact"),
    "bench": ("pointdifformer_ros.evaluation.bench", "measure per-scan model latency by stage"),
    "diagnostics": ("pointdifformer_ros.model.diagnostics", "does a model register, or guess? (no ground truth needed)"),
}


def _build_parser(chosen: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pointdifformer", description="PointDifformer LiDAR odometry tools.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_line) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_line, description=help_line)
        if name == chosen:
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser



def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    if chosen not in SUBCOMMANDS:
        chosen = None
    parser = _build_parser(chosen)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except UserError as exc:
        print(f"pointdifformer {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pointdifformer {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
