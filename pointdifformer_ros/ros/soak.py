"""``pointdifformer soak``: many scans through the running node, resident memory sampled along the way.

A simulated sequence is looped (stamps keep rising at the sensor period; at each loop the scene jumps
back to its start, which the odometry meets as a knock) into the node's subscription callback, with
the node spinning its timers (diagnostics) as it does live. It passes when the resident memory after
warm-up stays within ``--max-growth`` and every received scan is accounted for: published, skipped
or dropped by the queue (and so counted). The model's own process (``model_process``, the default with
a model) is sampled too, and held to the same limit: a leak there would not show in the node's memory.
A benchmark, not a CI test.
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from pointdifformer_ros.errors import UserError

SEC = 1_000_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scans", type=int, default=10_000, help="scans to push through the node (default 10000)")
    parser.add_argument("--rate", type=float, default=0.0,
                        help="publish at this many Hz (0: as fast as the node takes them, without drops)")
    parser.add_argument("--preset", default="urban", help="simulated scene (default urban)")
    parser.add_argument("--sensor", default="hdl64", help="simulated sensor (default hdl64)")
    parser.add_argument("--frames", type=int, default=50, help="frames of the looped sequence (default 50)")
    parser.add_argument("--seed", type=int, default=9700, help="simulation seed (default 9700)")
    parser.add_argument("--initial-guess", default="auto", choices=("auto", "model", "velocity"))
    parser.add_argument("--refinement", default="map", choices=("map", "none"))
    parser.add_argument("--max-growth", type=float, default=5.0, help="allowed RSS growth after warm-up (%%)")
    parser.add_argument("--sample-every", type=int, default=100, help="scans between RSS samples")


def resident_mb(pid: int | str = "self") -> float:
    """Current (not peak) resident set size of a process (default: this one), MB."""
    path = f"/proc/{pid}/status"
    try:
        with open(path) as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError as exc:
        raise UserError(f"cannot read the resident memory ({path}: {exc.strerror})") from None
    raise UserError(f"cannot read the resident memory ({path} has no VmRSS)")


def children_mb(parent: int | None = None, proc: Path = Path("/proc")) -> float:
    """Summed resident memory (MB) of the live child processes of ``parent`` (default: this process),
    e.g. the model process; 0 when there are none."""
    parent = os.getpid() if parent is None else parent
    total = 0.0
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = dict(line.split(":", 1) for line in (entry / "status").read_text().splitlines() if ":" in line)
        except OSError:  # it ended meanwhile
            continue
        if int(fields.get("PPid", "0")) == parent and "VmRSS" in fields:  # a zombie has no VmRSS
            total += int(fields["VmRSS"].split()[0]) / 1024.0
    return total


def _clouds(args: argparse.Namespace) -> list[tuple[dict[str, np.ndarray], float]]:
    from pointdifformer_ros.simulator.simulate import SimConfig, simulate_sequence

    frames = list(simulate_sequence(SimConfig(preset=args.preset, sensor=args.sensor, frames=args.frames,
                                              seed=args.seed)))
    out = []
    for f in frames:
        fields = {axis: np.ascontiguousarray(f.points[:, i], dtype=np.float32) for i, axis in enumerate("xyz")}
        if f.time is not None:
            fields["time"] = np.asarray(f.time, dtype=np.float32)
        out.append((fields, f.stamp))
    return out


def run(args: argparse.Namespace) -> int:
    if args.scans < 10 or args.frames < 2 or args.sample_every < 1 or args.rate < 0:
        raise UserError("need --scans >= 10, --frames >= 2, --sample-every >= 1 and --rate >= 0")
    import rclpy
    from builtin_interfaces.msg import Time
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    from pointdifformer_ros.pointcloud2 import create_cloud
    from pointdifformer_ros.ros.node import OdometryNode

    clouds = _clouds(args)
    period = clouds[1][1] - clouds[0][1]
    context = Context()
    rclpy.init(context=context, args=[])
    params = [Parameter("base_frame", value="lidar"), Parameter("initial_guess", value=args.initial_guess),
              Parameter("refinement", value=args.refinement), Parameter("diagnostics_period", value=5.0),
              Parameter("queue_size", value=2)]
    node = OdometryNode(context=context, parameter_overrides=params)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    samples: list[tuple[int, float, float]] = []
    started = time.perf_counter()
    try:
        for i in range(args.scans):
            fields, _ = clouds[i % len(clouds)]
            stamp = 1_000 * SEC + int(round(i * period * SEC))
            header = Header(stamp=Time(sec=stamp // SEC, nanosec=stamp % SEC), frame_id="lidar")
            msg = create_cloud(header, fields, cloud_type=PointCloud2, field_type=PointField)
            if args.rate > 0:
                time.sleep(max(0.0, started + i / args.rate - time.perf_counter()))
            else:
                while len(node._queue):  # as fast as it goes, without drops
                    time.sleep(0.001)
            node._on_cloud(msg)  # the subscription callback
            if i % args.sample_every == 0:
                samples.append((i, resident_mb(), children_mb()))
                print(f"scan {i:6d}: RSS {samples[-1][1]:7.1f} MB, model process {samples[-1][2]:7.1f} MB",
                      file=sys.stderr, flush=True)
        while len(node._queue):
            time.sleep(0.01)
        time.sleep(0.5)  # the scan in hand
    finally:
        node.close()
        status = {kv.key: kv.value for kv in node.diagnostics().values}
        executor.shutdown()
        spinner.join(timeout=10.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return _report(args, samples, status, time.perf_counter() - started)


def _growth(values: list[float]) -> tuple[float, float, float, float]:
    """(after warm-up, peak, last, growth %) of RSS samples; growth 0 for a process that never ran."""
    base, peak, last = values[0], max(values), values[-1]
    return base, peak, last, 100.0 * (peak - base) / base if base > 0 else 0.0


def _report(args: argparse.Namespace, samples: list[tuple[int, float, float]], status: dict[str, str],
            seconds: float) -> int:
    warm = [s for s in samples if s[0] >= args.scans // 10]
    base, peak, last, growth = _growth([s[1] for s in warm])
    model_base, model_peak, model_last, model_growth = _growth([s[2] for s in warm])
    received, published = int(status["scans_received"]), int(status["scans_published"])
    dropped, skipped = int(status["scans_dropped"]), int(status["scans_skipped"])
    accounted = published + dropped + skipped == received == args.scans
    print(f"soak: {args.scans} scans in {seconds:.0f} s ({args.scans / seconds:.1f} Hz); RSS after warm-up "
          f"{base:.1f} MB, peak {peak:.1f} MB, last {last:.1f} MB: growth {growth:.2f} % "
          f"(limit {args.max_growth} %); model process {model_base:.1f} MB, peak {model_peak:.1f} MB, last "
          f"{model_last:.1f} MB: growth {model_growth:.2f} %; received {received}, published {published}, dropped {dropped} "
          f"(queue), skipped {skipped}; map restarts {status.get('map_restarts')}, recoveries "
          f"{status.get('recoveries')}; {'all accounted for' if accounted else 'SCANS UNACCOUNTED FOR'}")
    return 0 if accounted and max(growth, model_growth) <= args.max_growth else 1
