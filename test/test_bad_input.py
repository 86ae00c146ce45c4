"""The bad-input matrix: user mistakes against every CLI subcommand and the node.

Each case must exit 2 with exactly one line on stderr that names the problem, no traceback, and
must leave the files it was given (and the working folder) exactly as they were. Inputs are tiny
and every case fails before any real work, so the whole matrix runs in seconds, in-process.
"""
from __future__ import annotations

import json
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from test_bag_corruption import damaged_bag
from test_datasets_bag import ROS2, _cloud_msg, _pose_msg, write_ros2_bag
from test_node_support import DOMAIN_ID  # noqa: F401  (pins an isolated ROS domain for play and the node)
from test_replay_world import make_frames

from pointdifformer_ros import cli
from pointdifformer_ros.atomic import OUTPUT_MARKER
from pointdifformer_ros.datasets.base import Frame
from pointdifformer_ros.datasets.kitti import write_kitti_sequence
from pointdifformer_ros.datasets.writers import write_bag
from pointdifformer_ros.geometry import make_pose
from pointdifformer_ros.model.runtime import shipped_model_path

PC2, POSE = "sensor_msgs/msg/PointCloud2", "geometry_msgs/msg/PoseStamped"


def _tiny_frames(n: int = 3, with_pose: bool = True) -> list[Frame]:
    rng = np.random.default_rng(0)
    return [Frame(stamp=100.0 + 0.1 * k, points=(10 * rng.normal(size=(64, 3))).astype(np.float32),
                  pose=make_pose(np.eye(3), [0.5 * k, 0.0, 0.0]) if with_pose else None,
                  intensity=np.full(64, 0.5, dtype=np.float32)) for k in range(n)]


def _bag_with_gt_quaternion(path: Path, quaternion: tuple[float, float, float, float]) -> Path:
    """Three scans and PoseStamped ground truth; message 2's quaternion is ``quaternion``."""
    messages = []
    for k in range(3):
        ns = 100_000_000_000 + k * 100_000_000
        pts = _tiny_frames()[k].points
        messages.append(("/points", PC2, ns, _cloud_msg(ROS2, ns, {a: pts[:, i] for i, a in enumerate("xyz")})))
        gt = _pose_msg(ROS2, POSE, ns, make_pose(np.eye(3), [0.5 * k, 0.0, 0.0]))
        if k == 2:
            x, y, z, w = quaternion
            gt.pose.orientation = ROS2.types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)
        messages.append(("/gt", POSE, ns, gt))
    return write_ros2_bag(path, messages)


def _model_without(path: Path, key: str) -> Path:
    """A copy of the shipped model whose metadata's ``config`` lacks ``key``."""
    with zipfile.ZipFile(shipped_model_path()) as src, zipfile.ZipFile(path, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename.endswith("extra/metadata.json"):
                meta = json.loads(data)
                del meta["config"][key]
                data = json.dumps(meta).encode()
            dst.writestr(item, data)
    return path


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("inputs")
    write_kitti_sequence(root / "kitti", _tiny_frames())
    write_kitti_sequence(root / "kitti_zero_pose", _tiny_frames())
    poses = root / "kitti_zero_pose" / "poses" / "00.txt"
    lines = poses.read_text().splitlines()
    poses.write_text("\n".join([lines[0], " ".join(["0"] * 12), *lines[2:]]) + "\n")
    write_bag(root / "bag", _tiny_frames(), progress=False)
    write_bag(root / "bag_no_gt", _tiny_frames(with_pose=False), progress=False)
    (root / "gt_zero.kitti").write_text(lines[0] + "\n" + " ".join(["0"] * 12) + "\n" + lines[2] + "\n")
    (root / "gt_zero.tum").write_text("100.0 0 0 0 0 0 0 1\n100.1 0.5 0 0 0 0 0 0\n100.2 1 0 0 0 0 0 1\n")
    (root / "bad.yaml").write_text("pointdifformer: [\n")
    paths = {
        "kitti": root / "kitti", "kitti_zero_pose": root / "kitti_zero_pose", "bag": root / "bag",
        "bag_no_gt": root / "bag_no_gt", "gt_zero_kitti": root / "gt_zero.kitti", "gt_zero_tum": root / "gt_zero.tum",
        "bad_yaml": root / "bad.yaml",
        "bag_zero_q": _bag_with_gt_quaternion(root / "bag_zero_q", (0.0, 0.0, 0.0, 0.0)),
        "bag_nan_q": _bag_with_gt_quaternion(root / "bag_nan_q", (0.0, float("nan"), 0.0, 1.0)),
        "dead_bag": damaged_bag(root, make_frames(2), [0, 1], []),
    }
    if shipped_model_path().is_file():
        paths["model_no_hks"] = _model_without(root / "no_hks.pt2", "hks")
    return {k: str(v) for k, v in paths.items()}


def _workspace(tmp_path: Path) -> dict[str, str]:
    """The case's own places: a working folder (a marked output itself), a plain file, a user's
    folder, a marked output, a home folder, and KITTI roots with a foreign sequence or a lone poses file."""
    work = tmp_path / "work"
    work.mkdir()
    (work / OUTPUT_MARKER).write_text("")
    (tmp_path / "file.txt").write_text("x")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "keep.txt").write_text("mine")
    (tmp_path / "marked").mkdir()
    (tmp_path / "marked" / OUTPUT_MARKER).write_text("")
    (tmp_path / "home").mkdir()
    (tmp_path / "sim_foreign" / "sequences" / "00").mkdir(parents=True)
    (tmp_path / "sim_foreign" / "sequences" / "00" / "keep.txt").write_text("mine")
    (tmp_path / "sim_poses" / "poses").mkdir(parents=True)
    (tmp_path / "sim_poses" / "poses" / "00.txt").write_text("mine")
    return {"tmp": str(tmp_path), "home": str(tmp_path / "home")}


def _snapshot(*roots: str) -> list[tuple[str, int]]:
    """Every file and folder under ``roots`` (hidden ones too) with its size."""
    out = []
    for root in roots:
        for p in sorted(Path(root).rglob("*")):
            out.append((str(p), p.stat().st_size if p.is_file() else -1))
    return out


OUT = "{tmp}/out"
# (id, argv, expected text in the error line, modules that are made unimportable)
CLI_CASES = [
    # replay: output folder (data safety, writability before any work)
    ("replay-out-under-a-file", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--out", "{tmp}/file.txt/out"],
     "is not a folder", ()),
    ("replay-out-in-proc", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--out", "/proc/pdf_out"],
     "is not writable", ()),
    ("replay-out-is-a-file", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--out", "{tmp}/file.txt"],
     "exists and is not a folder", ()),
    ("replay-overwrite-foreign-folder", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--out", "{tmp}/mine",
                                         "--overwrite"], "was not written by pointdifformer", ()),
    ("replay-existing-output", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--out", "{tmp}/marked"],
     "already exists (pass --overwrite", ()),
    ("replay-overwrite-cwd", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--out", ".", "--overwrite"],
     "never replaces", ()),
    ("replay-overwrite-parent", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--out", "..", "--overwrite"],
     "never replaces", ()),
    ("replay-overwrite-home", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--out", "{home}",
                               "--overwrite"], "never replaces", ()),
    # replay: options and inputs
    ("replay-missing-input", ["replay", "{tmp}/nope", "--no-model", "--baseline", "icp"], "does not exist", ()),
    ("replay-nothing-to-run", ["replay", "{kitti}", "--no-model"], "nothing to run", ()),
    ("replay-samplings-0", ["replay", "{kitti}", "--samplings", "0"], "--samplings must be in [1, 16]", ()),
    ("replay-limit-1", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--limit", "1"], "--limit must be >= 2",
     ()),
    ("replay-start-negative", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--start", "-1"],
     "--start must be >= 0", ()),
    ("replay-robustness-and-noise", ["replay", "{kitti}", "--no-model", "--baseline", "icp", "--robustness",
                                     "--noise-sigma", "0.1"], "drop --noise-sigma", ()),
    ("replay-unknown-topic", ["replay", "{bag}", "--points-topic", "/nope", "--no-model", "--baseline", "icp"],
     "topic /nope is not in", ()),
    ("replay-no-ground-truth", ["replay", "{bag_no_gt}", "--no-model", "--baseline", "icp"], "--gt-file", ()),
    ("replay-missing-model", ["replay", "{kitti}", "--model", "{tmp}/nope.pt2"], "nope.pt2: no such file", ()),
    ("replay-model-lacks-hks", ["replay", "{kitti}", "--model", "{model_no_hks}"], "metadata lacks 'config.hks'", ()),
    # replay: missing optional dependencies fail before the model or the input is touched
    ("replay-no-small-gicp", ["replay", "{kitti}", "--baseline", "icp"], "pip install small_gicp", ("small_gicp",)),
    ("replay-no-kiss-icp", ["replay", "{kitti}", "--no-model", "--baseline", "kiss-icp"], "pip install kiss-icp",
     ("kiss_icp",)),
    ("replay-no-matplotlib", ["replay", "{kitti}", "--baseline", "icp", "--out", OUT], "pip install matplotlib",
     ("matplotlib",)),
    # replay: ground truth and damaged bags
    ("replay-zero-quaternion", ["replay", "{bag_zero_q}", "--gt-topic", "/gt", "--no-model", "--baseline", "icp"],
     "/gt: ground-truth message 2 (stamp 100.200000000 s): quaternion [0.0, 0.0, 0.0, 0.0] is zero", ()),
    ("replay-nan-quaternion", ["replay", "{bag_nan_q}", "--gt-topic", "/gt", "--no-model", "--baseline", "icp"],
     "ground-truth message 2 (stamp 100.200000000 s): quaternion [0.0, nan, 0.0, 1.0] is zero or not finite", ()),
    ("replay-kitti-zero-pose", ["replay", "{kitti_zero_pose}", "--no-model", "--baseline", "icp"],
     "00.txt:2: pose 1 is not a rigid transform", ()),
    ("replay-gt-file-zero-pose", ["replay", "{bag_no_gt}", "--gt-file", "{gt_zero_kitti}", "--no-model", "--baseline",
                                  "icp"], "gt_zero.kitti:2: pose 1 is not a rigid transform", ()),
    ("replay-gt-file-zero-quaternion", ["replay", "{bag_no_gt}", "--gt-file", "{gt_zero_tum}", "--no-model",
                                        "--baseline", "icp"], "gt_zero.tum:2: zero quaternion in pose 1", ()),
    ("replay-nothing-readable", ["replay", "{dead_bag}", "--no-model", "--baseline", "icp", "--out", OUT],
     "no scan can be read (unreadable chunk: ReaderError: Chunk checksum mismatch.)", ()),
    # convert
    ("convert-missing-input", ["convert", "kitti", "{tmp}/nope", "--out", OUT], "does not exist", ()),
    ("convert-out-under-a-file", ["convert", "kitti", "{kitti}", "--out", "{tmp}/file.txt/bag"], "is not a folder", ()),
    ("convert-out-in-proc", ["convert", "kitti", "{kitti}", "--out", "/proc/pdf_bag"], "is not writable", ()),
    ("convert-overwrite-foreign-folder", ["convert", "kitti", "{kitti}", "--out", "{tmp}/mine", "--overwrite"],
     "was not written by pointdifformer", ()),
    ("convert-existing-output", ["convert", "kitti", "{kitti}", "--out", "{tmp}/marked"], "already exists", ()),
    ("convert-overwrite-cwd", ["convert", "kitti", "{kitti}", "--out", ".", "--overwrite"], "never replaces", ()),
    ("convert-wrong-kind", ["convert", "boreas", "{kitti}", "--out", OUT], "is a kitti input, not boreas", ()),
    ("convert-gt-topic-and-file", ["convert", "bag", "{bag}", "--gt-topic", "/gt", "--gt-file", "{gt_zero_tum}",
                                   "--out", OUT], "either as a topic or as a file", ()),
    ("convert-kitti-zero-pose", ["convert", "kitti", "{kitti_zero_pose}", "--out", OUT], "pose 1 is not a rigid", ()),
    ("convert-zero-quaternion", ["convert", "bag", "{bag_zero_q}", "--gt-topic", "/gt", "--out", OUT],
     "ground-truth message 2", ()),
    ("convert-nothing-readable", ["convert", "bag", "{dead_bag}", "--out", OUT], "no scan can be read", ()),
    # simulate
    ("simulate-no-out", ["simulate", "--frames", "2"], "--out is required", ()),
    ("simulate-out-under-a-file", ["simulate", "--frames", "2", "--out", "{tmp}/file.txt/sim"], "is not a folder", ()),
    ("simulate-out-in-proc", ["simulate", "--frames", "2", "--out", "/proc/pdf_sim"], "is not writable", ()),
    ("simulate-overwrite-foreign-sequence", ["simulate", "--frames", "2", "--out", "{tmp}/sim_foreign", "--overwrite"],
     "was not written by pointdifformer", ()),
    ("simulate-lone-poses-file", ["simulate", "--frames", "2", "--out", "{tmp}/sim_poses", "--overwrite"],
     "exists without the sequence folder", ()),
    ("simulate-bag-existing-output", ["simulate", "--frames", "2", "--format", "bag", "--out", "{tmp}/marked"],
     "already exists", ()),
    ("simulate-overwrite-home", ["simulate", "--frames", "2", "--format", "bag", "--out", "{home}", "--overwrite"],
     "never replaces", ()),
    ("simulate-realism-no-matplotlib", ["simulate", "--realism-report", "--data-root", "{tmp}/nope"],
     "pip install matplotlib", ("matplotlib",)),
    # play
    ("play-bad-topic-name", ["play", "{bag}", "--topic", "bad topic!!"], "'/bad topic!!' is not a valid ROS 2 topic", ()),
    ("play-missing-bag", ["play", "{tmp}/nope"], "does not exist", ()),
    ("play-rate-0", ["play", "{bag}", "--rate", "0"], "--rate must be a positive number", ()),
    ("play-unknown-source", ["play", "{bag}", "--source-topic", "/nope"], "topic /nope is not in", ()),
    ("play-gt-contradiction", ["play", "{bag}", "--gt-topic", "/x", "--no-gt"], "contradict", ()),
]

NODE_CASES = [
    ("node-missing-params-file", ["--params-file", "{tmp}/nope.yaml"], "--params-file {tmp}/nope.yaml: no such file"),
    ("node-malformed-params-file", ["--params-file", "{bad_yaml}"], "Couldn't parse params file"),
    ("node-samplings-0", ["-p", "samplings:=0"], "parameter samplings"),
    ("node-device", ["-p", "device:=tpu"], "parameter device must be one of cpu, cuda, auto"),
    ("node-num-points-text", ["-p", "num_points:=abc"], "expecting type 'INTEGER'"),
    ("node-max-range-integer", ["-p", "max_range:=5"], "write it with a decimal point"),
    ("node-extrinsic-length", ["-p", "base_to_lidar:=[1.0,2.0]"], "base_to_lidar must have 7 numbers"),
    ("node-same-frames", ["-p", "base_frame:=odom"], "they must differ"),
    ("node-frame-slash", ["-p", "lidar_frame:=/velodyne"], "no leading '/'"),
    ("node-missing-model", ["-p", "model_path:={tmp}/nope.pt2"], "nope.pt2: no such file"),
    ("node-model-lacks-hks", ["-p", "model_path:={model_no_hks}"], "metadata lacks 'config.hks'"),
]


def _fill(args: list[str], places: dict[str, str]) -> list[str]:
    try:
        return [a.format(**places) for a in args]
    except KeyError as exc:
        pytest.skip(f"no {exc.args[0]} in this checkout")


def _check_one_line(err: str, prefix: str, expected: str) -> None:
    assert "Traceback" not in err, err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert err.startswith(prefix) and expected in err, err


@pytest.fixture
def case_dir(tmp_path, tmp_path_factory, monkeypatch, inputs):
    places = {**inputs, **_workspace(tmp_path)}
    monkeypatch.chdir(tmp_path / "work")
    monkeypatch.setenv("HOME", places["home"])
    caches = tmp_path_factory.mktemp("caches")  # the libraries' own caches and logs are not the tools' output
    for name in ("MPLCONFIGDIR", "ROS_HOME"):
        monkeypatch.setenv(name, str(caches))
    before = _snapshot(str(tmp_path), str(Path(inputs["kitti"]).parent))
    yield places
    assert _snapshot(str(tmp_path), str(Path(inputs["kitti"]).parent)) == before  # nothing written, nothing left


@pytest.mark.parametrize("argv, expected, missing", [c[1:] for c in CLI_CASES], ids=[c[0] for c in CLI_CASES])
def test_cli(case_dir, capfd, monkeypatch, argv, expected, missing):
    for module in missing:
        monkeypatch.setitem(sys.modules, module, None)  # "import module" raises ImportError
    argv = _fill(argv, case_dir)
    assert cli.main(argv) == 2
    captured = capfd.readouterr()
    _check_one_line(captured.err, f"pointdifformer {argv[0]}: error: ", expected.format(**case_dir))
    assert "Traceback" not in captured.out


@pytest.mark.parametrize("args, expected", [c[1:] for c in NODE_CASES], ids=[c[0] for c in NODE_CASES])
def test_node(case_dir, capfd, args, expected):
    from pointdifformer_ros.ros import node

    assert node.main(["odometry_node", "--ros-args", *_fill(args, case_dir)]) == 2
    captured = capfd.readouterr()
    _check_one_line(captured.err, "odometry_node: error: ", expected.format(**case_dir))


@pytest.mark.parametrize("values, expected", [
    ({"no_such_parameter": 1}, "unknown parameter(s): no_such_parameter"),
    ({"publish_tf": "yes"}, "parameter publish_tf must be a bool"),
    ({"min_range": 50.0, "max_range": 10.0}, "parameter "),
    ({"base_to_lidar": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}, "has norm 0"),
], ids=["unknown", "bool-as-text", "min-above-max", "zero-quaternion-extrinsic"])
def test_node_settings(values, expected):
    from pointdifformer_ros.errors import UserError
    from pointdifformer_ros.ros.parameters import NodeSettings

    with pytest.raises(UserError) as err:
        NodeSettings.from_values(values)
    assert expected in str(err.value) and "\n" not in str(err.value)


def test_the_matrix_is_large_enough():
    assert len(CLI_CASES) + len(NODE_CASES) >= 40
    assert {c[1][0] for c in CLI_CASES} == {"replay", "convert", "simulate", "play"}
