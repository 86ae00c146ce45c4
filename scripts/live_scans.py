"""A live run, recorded and replayed: what the node published, and the same scans offline.

``record``: listen to a running node for SECONDS and write its ``~/odometry`` as a TUM trajectory
(stamp x y z qx qy qz qw), then print the node's last ``/diagnostics`` counters.
``replay``: run the default pipeline over the scans of BAG whose stamps the trajectory holds (the
ones the live node processed, in order; the others it dropped) and print each scan that did not
take the plain path (the model confirming KISS-ICP's step) with its time, winning guess, fit, error
against the bag's ground truth and event; then the counters and the end-point error. ``error``: how
far the recorded trajectory lies from the bag's ground truth (both from their first pose), at the end
and at worst. This is how a live run is checked and a live cascade taken apart offline (README,
Running live):

    .venv/bin/odometry_node --ros-args --params-file config/pointdifformer.yaml -r points:=/points \\
        -p base_frame:=lidar -p qos_reliability:=reliable &
    .venv/bin/python scripts/live_scans.py record 48 run.tum & .venv/bin/pointdifformer play sim_bag --rate 1
    .venv/bin/python scripts/live_scans.py error sim_bag run.tum
    .venv/bin/python scripts/live_scans.py replay sim_bag run.tum
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

DIAGNOSTICS = ("scans_received", "scans_published", "scans_dropped", "map_restarts", "resets", "recoveries")


def record(seconds: float, out: str, topic: str) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.node import Node

    rclpy.init()
    node = Node("live_scans_recorder")
    rows, counters = [], {}

    def on_odometry(msg: Odometry) -> None:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        rows.append([msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9, p.x, p.y, p.z, q.x, q.y, q.z, q.w])

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith(": odometry"):
                counters.update({kv.key: kv.value for kv in status.values})

    node.create_subscription(Odometry, topic, on_odometry, 100)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    np.savetxt(out, np.array(rows).reshape(-1, 8), fmt="%.9f")
    print(json.dumps({"odometry_messages": len(rows)} | {k: counters.get(k) for k in DIAGNOSTICS}))


def replay(bag: str, trajectory: str) -> None:
    from pointdifformer_ros.datasets import open_sequence
    from pointdifformer_ros.geometry import invert
    from pointdifformer_ros.model.runtime import load_registrar
    from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig

    wanted = {round(float(s), 6) for s in np.loadtxt(trajectory, ndmin=2)[:, 0]}
    frames = [f for f in open_sequence(bag) if round(f.stamp, 6) in wanted]
    registrar = load_registrar(None, load=False)
    pipeline = OdometryPipeline(registrar, PipelineConfig(preprocess=registrar.preprocess))
    previous = origin = None
    try:
        for i, frame in enumerate(frames):
            t0 = time.perf_counter()
            step = pipeline.process(frame.stamp, frame.points, frame.time)
            ms = (time.perf_counter() - t0) * 1e3
            origin = frame.pose if origin is None else origin
            drift = np.linalg.norm((invert(origin) @ frame.pose)[:3, 3] - step.pose[:3, 3])
            error = ""
            if previous is not None:
                truth = invert(previous.pose) @ frame.pose
                error = f"off {np.linalg.norm((invert(truth) @ step.relative)[:3, 3]):.2f} m, dt {step.dt:.2f} s"
            previous = frame
            if step.event or step.candidate != "model+velocity":
                print(f"{i:4d} t {frame.stamp - frames[0].stamp:6.1f} s {ms:6.0f} ms {step.candidate:14s} "
                      f"fit {step.quality:.2f} {error}, end point {drift:.2f} m {step.event or ''}", flush=True)
    finally:
        pipeline.close()
    print(pipeline.stats)
    print(f"{len(frames)} scans; end point {drift:.2f} m off")


def error(bag: str, trajectory: str) -> None:
    from scipy.spatial.transform import Rotation

    from pointdifformer_ros.datasets import open_sequence
    from pointdifformer_ros.geometry import invert

    rows = np.loadtxt(trajectory, ndmin=2)
    truth = {round(f.stamp, 6): f.pose for f in open_sequence(bag)}
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = Rotation.from_quat(rows[:, 4:8]).as_matrix(), rows[:, 1:4]
    gt = np.array([truth[round(float(s), 6)] for s in rows[:, 0]])
    off = np.linalg.norm((invert(gt[0]) @ gt)[:, :3, 3] - (invert(poses[0]) @ poses)[:, :3, 3], axis=1)
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    print(f"{len(rows)} poses over {path:.0f} m: end point {off[-1]:.2f} m off, at worst {off.max():.2f} m")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="write a running node's ~/odometry as a TUM trajectory")
    rec.add_argument("seconds", type=float)
    rec.add_argument("out")
    rec.add_argument("--topic", default="/pointdifformer/odometry")
    rep = sub.add_parser("replay", help="the default pipeline over the scans of BAG that TRAJECTORY holds")
    rep.add_argument("bag")
    rep.add_argument("trajectory", help="TUM trajectory: the first column holds the stamps")
    err = sub.add_parser("error", help="TRAJECTORY against BAG's ground truth")
    err.add_argument("bag")
    err.add_argument("trajectory")
    args = parser.parse_args()
    if args.command == "record":
        record(args.seconds, args.out, args.topic)
    else:
        (replay if args.command == "replay" else error)(args.bag, args.trajectory)


if __name__ == "__main__":
    main()
