"""A live run, recorded and replayed: what the node published, and the same scans offline.

``record``: listen to a running node for SECONDS and write its ``~/odometry`` as a TUM trajectory
(stamp x y z qx qy qz qw), then print the node's last ``/diagnostics`` counters.
``replay``: run the default pipeline over the scans of BAG whose stamps the trajectory holds (the
ones the live node processed, in order; the others it dropped) and print each scan that did not
take the plain path (the model confirming KISS-ICP's step) with its time, winning guess, fit, error
against the bag's ground truth and event; then the counters and the end-point error. ``error``: how
far the recorded trajectory lies from the bag's ground truth (both from their first pose), at the end
and at worst. ``emulate``: the node's pipeline (its defaults, ``recovery_time_limit`` included) over a
bag as if live at 1x on a host ``--rate`` times slower than this one: each time it finishes a scan it
takes the newest one that has arrived (``queue_size: 1``), so the gaps open as they would live; printed
like ``replay``. This is how a live run is checked and a live cascade taken apart offline (README,
Running live):

    .venv/bin/odometry_node --ros-args --params-file config/pointdifformer.yaml -r points:=/points \\
        -p base_frame:=lidar -p qos_reliability:=reliable &
    .venv/bin/python scripts/live_scans.py record 48 run.tum & .venv/bin/pointdifformer play sim_bag --rate 1
    .venv/bin/python scripts/live_scans.py error sim_bag run.tum
    .venv/bin/python scripts/live_scans.py replay sim_bag run.tum
    .venv/bin/python scripts/live_scans.py emulate sim_bag --rate 1.4
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Callable, Iterator

import numpy as np

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.odometry.config import DEFAULT_VELOCITY_STEP_GAP, LIVE_RECOVERY_TIME_LIMIT, PipelineConfig

DIAGNOSTICS = ("scans_received", "scans_published", "scans_dropped", "map_restarts", "resets", "recoveries",
               "recoveries_cut")


def record(seconds: float, out: str, topic: str) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.node import Node

    from pointdifformer_ros.datasets.poses import write_tum
    from pointdifformer_ros.ros.conversions import matrix_from_pose_msg

    rclpy.init()
    node = Node("live_scans_recorder")
    stamps, poses, counters = [], [], {}

    def on_odometry(msg: Odometry) -> None:
        stamps.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
        poses.append(matrix_from_pose_msg(msg.pose.pose))

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith(": odometry"):
                counters.update({kv.key: kv.value for kv in status.values})

    node.create_subscription(Odometry, topic, on_odometry, 100)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    write_tum(out, np.array(stamps), np.array(poses).reshape(-1, 4, 4))
    print(json.dumps({"odometry_messages": len(stamps)} | {k: counters.get(k) for k in DIAGNOSTICS}))


def frames_at(bag: str, trajectory: str) -> tuple[list, np.ndarray]:
    """The frames of ``bag`` at the stamps of the TUM ``trajectory``, and its poses."""
    from pointdifformer_ros.datasets import open_sequence
    from pointdifformer_ros.datasets.poses import read_tum

    stamps, poses = read_tum(trajectory)
    by_stamp = {round(f.stamp, 6): f for f in open_sequence(bag)}
    missing = [s for s in stamps if round(float(s), 6) not in by_stamp]
    if missing or not len(stamps):
        raise UserError(f"{trajectory}: {len(missing)} of {len(stamps)} stamps are not scans of {bag} "
                        f"(first {missing[0] if missing else '-'})")
    return [by_stamp[round(float(s), 6)] for s in stamps], poses


def replay(bag: str, trajectory: str) -> None:
    frames, _ = frames_at(bag, trajectory)
    _run(iter(frames), frames[0], lambda pre: PipelineConfig(preprocess=pre, recovery_time_limit=0.0))


def arrivals(frames: list, rate: float) -> Iterator:
    """The frames a live node with ``queue_size: 1`` takes from ``frames`` played at 1x on a host ``rate``
    times slower than this one: the first, then each time the caller asks for the next (when it has finished
    the last), the newest whose stamp has passed, bag time running ``rate`` times faster than the clock."""
    stamps = np.array([f.stamp for f in frames])
    yield frames[0]
    start, taken = time.perf_counter(), 0  # the clock starts once the first scan is done (the node warm)
    while taken < len(frames) - 1:
        now = stamps[0] + (time.perf_counter() - start) * rate
        newest = int(np.searchsorted(stamps, now, side="right")) - 1
        if newest <= taken:
            time.sleep(max(stamps[taken + 1] - now, 0.0) / rate)
            continue
        taken = newest
        yield frames[taken]


def emulate(bag: str, rate: float, limit: float, velocity_step_gap: float, out: str | None) -> None:
    from pointdifformer_ros.datasets import open_sequence

    frames = list(open_sequence(bag))
    if not frames:
        raise UserError(f"{bag}: no scans")

    def config(preprocess: object) -> PipelineConfig:
        checked = PipelineConfig(preprocess=preprocess, recovery_time_limit=limit, velocity_step_gap=velocity_step_gap)
        # the limit is wall time on the emulated host: R times less here, where everything runs R times faster
        checked.recovery_time_limit = limit / rate
        return checked

    taken = _run(arrivals(frames, rate), frames[0], config)
    print(f"took {len(taken[0])} of {len(frames)} scans")
    if out:
        from pointdifformer_ros.datasets.poses import write_tum

        write_tum(out, np.array(taken[0]), np.array(taken[1]))


def _run(frames: Iterator, origin_frame: object, config: Callable) -> tuple[list[float], list[np.ndarray]]:
    """The node's pipeline (``config(preprocess)``) over ``frames``: prints each scan that did not take the
    plain path, then the counters and the end point's error; returns the stamps and poses published."""
    from pointdifformer_ros.geometry import invert
    from pointdifformer_ros.model.runtime import load_registrar
    from pointdifformer_ros.odometry.pipeline import OdometryPipeline

    registrar = load_registrar(None, load=False)
    pipeline = OdometryPipeline(registrar, config(registrar.preprocess))
    origin, drift, previous, stamps, poses = invert(origin_frame.pose), 0.0, None, [], []
    try:
        for i, frame in enumerate(frames):
            t0 = time.perf_counter()
            step = pipeline.process(frame.stamp, frame.points, frame.time)
            ms = (time.perf_counter() - t0) * 1e3
            stamps.append(frame.stamp)
            poses.append(step.pose)
            drift = np.linalg.norm((origin @ frame.pose)[:3, 3] - step.pose[:3, 3])
            error = "first of a chain"
            if not step.first:
                truth = invert(previous.pose) @ frame.pose
                error = f"off {np.linalg.norm((invert(truth) @ step.relative)[:3, 3]):.2f} m, dt {step.dt:.2f} s"
            if step.event or step.candidate != "model+velocity":
                print(f"{i:4d} t {frame.stamp - origin_frame.stamp:6.1f} s {ms:6.0f} ms {step.candidate:14s} "
                      f"fit {step.quality:.2f} {error}, end point {drift:.2f} m {step.event or ''}", flush=True)
            previous = frame
    finally:
        pipeline.close()
    print(pipeline.stats)
    print(f"{len(stamps)} scans; end point {drift:.2f} m off")
    return stamps, poses


def error(bag: str, trajectory: str) -> None:
    from pointdifformer_ros.geometry import invert

    frames, poses = frames_at(bag, trajectory)
    gt = np.array([f.pose for f in frames])
    off = np.linalg.norm((invert(gt[0]) @ gt)[:, :3, 3] - (invert(poses[0]) @ poses)[:, :3, 3], axis=1)
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    print(f"{len(gt)} poses over {path:.0f} m: end point {off[-1]:.2f} m off, at worst {off.max():.2f} m")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="write a running node's ~/odometry as a TUM trajectory")
    rec.add_argument("seconds", type=float)
    rec.add_argument("out")
    rec.add_argument("--topic", default="/pointdifformer/odometry")
    emu = sub.add_parser("emulate", help="the node's pipeline over BAG as if live at 1x on a host RATE times slower")
    emu.add_argument("bag")
    emu.add_argument("--rate", type=float, default=1.0, help="how many times slower the emulated host is (default 1)")
    emu.add_argument("--recovery-time-limit", type=float, default=LIVE_RECOVERY_TIME_LIMIT, metavar="S",
                     help="the node's default: %(default)s s")
    emu.add_argument("--velocity-step-gap", type=float, default=DEFAULT_VELOCITY_STEP_GAP, metavar="S",
                     help="the node's default: %(default)s s")
    emu.add_argument("--out", help="the poses of the scans taken, as a TUM trajectory (for replay)")
    for name, text in (("replay", "the default pipeline over the scans of BAG that TRAJECTORY holds"),
                       ("error", "TRAJECTORY against BAG's ground truth")):
        command = sub.add_parser(name, help=text)
        command.add_argument("bag")
        command.add_argument("trajectory", help="TUM trajectory (scripts/live_scans.py record)")
    args = parser.parse_args()
    try:
        if args.command == "record":
            record(args.seconds, args.out, args.topic)
        elif args.command == "emulate":
            if not 0.1 <= args.rate <= 100:
                raise UserError(f"--rate must be in [0.1, 100], got {args.rate}")
            emulate(args.bag, args.rate, args.recovery_time_limit, args.velocity_step_gap, args.out)
        else:
            (replay if args.command == "replay" else error)(args.bag, args.trajectory)
    except (UserError, OSError) as exc:
        print(f"live_scans: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
