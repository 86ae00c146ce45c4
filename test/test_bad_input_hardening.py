"""Bad input, round two (issue 36): outputs that would swallow their input, KITTI scans paired by
frame number, damaged and truncated bags read as far as they go, broken links, unusable --image,
--out, --scans, --model and checkpoints, read_scan's casts, replay's skipped scans, misspelled and
default node parameters.

Refusals exit 2 with one line naming the problem, no traceback and nothing left behind; the
inputs stay as they were (and, where the command reads them, give the right poses).
"""
from __future__ import annotations

import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from test_bad_input import _check_one_line, _snapshot
from test_bag_corruption import PAD, mcap_chunks
from test_node_support import DOMAIN_ID  # noqa: F401  (pins an isolated ROS domain for the node)
from test_replay_world import make_frames

from pointdifformer_ros import cli
from pointdifformer_ros.atomic import OUTPUT_MARKER
from pointdifformer_ros.datasets import base
from pointdifformer_ros.datasets.bag import BagSequence, SkipLog
from pointdifformer_ros.datasets.base import Frame
from pointdifformer_ros.datasets.kitti import KittiSequence, write_kitti_sequence
from pointdifformer_ros.datasets.writers import write_bag
from pointdifformer_ros.model.runtime import shipped_model_path


@pytest.fixture(autouse=True)
def fresh_warnings(monkeypatch):
    """Each test sees its warnings: a process prints the same one only once."""
    monkeypatch.setattr(SkipLog, "_reported", set())
    monkeypatch.setattr(base, "_WARNED", set())


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return make_frames(6)


def _fails(capfd, argv: list[str], expected: str) -> str:
    """Run the CLI; it must exit 2 with one error line holding ``expected``."""
    assert cli.main(argv) == 2
    captured = capfd.readouterr()
    _check_one_line(captured.err, f"pointdifformer {argv[0]}: error: ", expected)
    assert "Traceback" not in captured.out
    return captured.err


def _poses(path: Path) -> np.ndarray:
    from pointdifformer_ros.datasets import open_sequence

    return np.stack([f.pose for f in open_sequence(path)])


# ---------------------------------------------------------------- 1. --out never swallows its input


@pytest.fixture
def made(tmp_path, frames) -> dict[str, Path]:
    """A bag the tool made; a marked output folder holding a bag and a KITTI root the tools made."""
    write_bag(tmp_path / "kb5", frames[:5], progress=False)
    outdir = tmp_path / "OUTDIR"
    outdir.mkdir()
    (outdir / OUTPUT_MARKER).write_text("")
    write_bag(outdir / "good", frames[:5], progress=False)
    write_kitti_sequence(outdir / "kitti", frames[:5])
    return {"kb5": tmp_path / "kb5", "outdir": outdir}


@pytest.mark.parametrize("argv, input_key, expected", [
    (["replay", "{kb5}", "--no-model", "--baseline", "icp", "--out", "{kb5}", "--overwrite"], "kb5",
     "is the input itself"),
    (["replay", "{outdir}/good", "--no-model", "--baseline", "icp", "--out", "{outdir}", "--overwrite"], "good",
     "contains the input"),
    (["convert", "kitti", "{outdir}/kitti", "--out", "{outdir}", "--overwrite"], "kitti", "contains the input"),
    (["convert", "bag", "{kb5}", "--out", "{kb5}/copy"], "kb5", "lies inside the input"),
], ids=["replay-out-is-input", "replay-out-holds-input", "convert-out-holds-input", "convert-out-inside-input"])
def test_output_apart_from_input(made, frames, capfd, argv, input_key, expected):
    places = {k: str(v) for k, v in made.items()}
    before = _snapshot(str(made["kb5"].parent))
    _fails(capfd, [a.format(**places) for a in argv], expected)
    assert _snapshot(str(made["kb5"].parent)) == before  # the input intact, nothing left
    source = {"kb5": made["kb5"], "good": made["outdir"] / "good", "kitti": made["outdir"] / "kitti"}[input_key]
    np.testing.assert_allclose(_poses(source), np.stack([f.pose for f in frames[:5]]), atol=1e-9)


# ---------------------------------------------------------------- 2. KITTI scans paired by frame number


@pytest.fixture
def kitti_gap(tmp_path, frames) -> Path:
    """Six frames, 000002.bin missing: times.txt and the poses still have a line per frame."""
    root = tmp_path / "kitti"
    write_kitti_sequence(root, frames)
    (root / "sequences/00/velodyne/000002.bin").unlink()
    return root


def test_kitti_gap_is_a_named_skip_and_scans_keep_their_poses(kitti_gap, frames, tmp_path, capfd):
    before = _snapshot(str(kitti_gap))
    assert cli.main(["convert", "kitti", str(kitti_gap), "--out", str(tmp_path / "bag"), "--no-progress"]) == 0
    captured = capfd.readouterr()
    assert "Traceback" not in captured.err and "wrote 5 scans and 5 ground-truth poses" in captured.out
    line, = [x for x in captured.err.splitlines() if x.startswith("warning:")]
    assert "1 frame(s) have no scan (000002.bin)" in line
    kept = [0, 1, 3, 4, 5]
    got = list(BagSequence(tmp_path / "bag"))
    assert [f.stamp for f in got] == [frames[k].stamp for k in kept]
    np.testing.assert_allclose(np.stack([f.pose for f in got]), np.stack([frames[k].pose for k in kept]), atol=1e-9)
    assert _snapshot(str(kitti_gap)) == before


def test_kitti_replay_with_a_gap_evaluates_against_the_right_poses(kitti_gap, tmp_path, capfd):
    import json

    out = tmp_path / "run"
    assert cli.main(["replay", str(kitti_gap), "--no-model", "--baseline", "icp", "--out", str(out),
                     "--no-progress"]) == 0
    err = capfd.readouterr().err
    assert "Traceback" not in err and err.count("000002.bin") == 1
    m = json.loads((out / "metrics.json").read_text())["methods"]["icp"]
    assert m["frames"] == 5 and m["rte_norm_mae_cm"] < 5.0  # by position, frames 3-5 would be ~0.5 m off


@pytest.mark.parametrize("rename, expected", [
    ("000007.bin", "has 6 timestamps for 5 scans in"),
    ("notanumber.bin", "KITTI scan names must be frame numbers"),
])
def test_kitti_scan_past_the_poses_or_unnumbered_is_one_line(kitti_gap, tmp_path, capfd, rename, expected):
    velodyne = kitti_gap / "sequences/00/velodyne"
    (velodyne / "000005.bin").rename(velodyne / rename)
    before = _snapshot(str(kitti_gap))
    for argv in (["convert", "kitti", str(kitti_gap), "--out", str(tmp_path / "bag")],
                 ["replay", str(kitti_gap), "--no-model", "--baseline", "icp"]):
        err = _fails(capfd, argv, expected)
        assert rename not in ("000007.bin",) or "scan 000007.bin (frame 7) is past its end" in err
    assert _snapshot(str(kitti_gap)) == before and not (tmp_path / "bag").exists()


# ---------------------------------------------------------------- 3. damaged chunks, truncated bags


def _big(frames: list[Frame]) -> list[Frame]:
    """Frames of > 1 MiB each (far-away padding beyond every range crop): one scan per MCAP chunk."""
    return [Frame(f.stamp, np.vstack([f.points, PAD]), pose=f.pose) for f in frames]


def test_convert_writes_chunk_crcs_and_a_damaged_chunk_is_named(frames, tmp_path, capfd):
    bag = tmp_path / "bag"
    write_bag(bag, _big(frames), progress=False)
    storage = bag / "bag.mcap"
    data = bytearray(storage.read_bytes())
    chunk = mcap_chunks(bytes(data))[2]
    data[chunk + 600_000:chunk + 600_256] = bytes(256)  # 256 bytes inside scan 2's points
    storage.write_bytes(bytes(data))
    assert cli.main(["convert", "bag", str(bag), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    captured = capfd.readouterr()
    assert "Traceback" not in captured.err
    scans = next(x for x in captured.err.splitlines() if "unreadable message(s): scan " in x)
    assert scans.count("unreadable chunk: ReaderError: Chunk checksum mismatch") == 2  # the chunk's two scans
    assert "wrote 4 scans" in captured.out and "skipped 2 unreadable scan(s)" in captured.out
    got = list(BagSequence(tmp_path / "out"))
    kept = [next(k for k, f in enumerate(frames) if f.stamp == g.stamp) for g in got]
    assert len(kept) == 4
    np.testing.assert_allclose(np.stack([f.pose for f in got]), np.stack([frames[k].pose for k in kept]), atol=1e-9)
    for f, k in zip(got, kept):
        np.testing.assert_array_equal(f.points[:len(frames[k].points)], frames[k].points)


@pytest.mark.parametrize("storage, lost", [("mcap", "cut short or damaged at its end (File end magic is invalid.)"),
                                           ("sqlite3", "cut short")])
def test_a_truncated_bag_gives_what_is_intact_and_says_what_is_lost(frames, tmp_path, capfd, storage, lost):
    bag = tmp_path / "bag"
    write_bag(bag, _big(frames), storage=storage, progress=False)
    file = next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))
    data = file.read_bytes()
    file.write_bytes(data[:len(data) // 2])
    before = _snapshot(str(bag))
    assert cli.main(["convert", "bag", str(bag), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    captured = capfd.readouterr()
    assert "Traceback" not in captured.err
    note = next(x for x in captured.err.splitlines() if lost in x)
    assert f"of the {len(data):,} bytes" in note if storage == "sqlite3" else f"{len(data) // 2:,} bytes" in note
    got = list(BagSequence(tmp_path / "out"))
    assert 2 <= len(got) < len(frames)
    assert f"wrote {len(got)} scans" in captured.out and f"skipped {len(frames) - len(got)} unreadable" in captured.out
    np.testing.assert_allclose(np.stack([f.pose for f in got]), np.stack([f.pose for f in frames[:len(got)]]),
                               atol=1e-9)
    base._WARNED.clear()  # the same warning again, for replay
    assert cli.main(["replay", str(bag), "--no-model", "--baseline", "icp", "--no-progress"]) == 0
    captured = capfd.readouterr()
    assert "Traceback" not in captured.err and lost in captured.err and "icp" in captured.out
    assert _snapshot(str(bag)) == before


# ---------------------------------------------------------------- 4. empty scans at the reader level


def test_an_empty_scan_reads_as_zero_points(tmp_path, frames):
    from test_node_support import make_cloud

    from pointdifformer_ros.pointcloud2 import read_scan

    write_kitti_sequence(tmp_path / "k", frames[:2])
    (tmp_path / "k/sequences/00/velodyne/000001.bin").write_bytes(b"")
    assert [f.points.shape for f in KittiSequence(tmp_path / "k")] == [frames[0].points.shape, (0, 3)]
    nan = np.full(5, np.nan, dtype=np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_scan(make_cloud(np.zeros((0, 3), np.float32), 1)).xyz.shape == (0, 3)
        assert read_scan(make_cloud(None, 1, fields={"x": nan, "y": nan, "z": nan})).xyz.shape == (0, 3)


@pytest.mark.parametrize("points, times, expected", [
    (np.zeros((0, 3)), None, "no finite points (0 points)"),
    (np.full((300, 3), np.nan), None, "no finite points (300 points)"),
    (np.zeros(5), None, "must be an (N, 3) array"),
    (None, np.zeros(3), "per-point times must be 300 numbers"),
])
def test_an_empty_or_malformed_scan_is_a_scan_error_and_the_chain_goes_on(frames, points, times, expected):
    """The pipeline's API: an empty cloud, an all-NaN one, a wrong shape or times of the wrong length is a
    ScanError naming it (the scan skipped), not a TypeError or IndexError, and the chain goes on."""
    from pointdifformer_ros.errors import ScanError
    from pointdifformer_ros.model.runtime import load_registrar
    from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig

    registrar = load_registrar(load=False)
    pipeline = OdometryPipeline(registrar, PipelineConfig(preprocess=registrar.preprocess))
    try:
        first = pipeline.process(frames[0].stamp, frames[0].points)
        bad = frames[0].points[:300] if points is None else points
        with pytest.raises(ScanError, match=re.escape(expected)):
            pipeline.process(frames[1].stamp, bad, times)
        after = pipeline.process(frames[1].stamp, frames[1].points)
    finally:
        pipeline.close()
    assert first.first and not after.first and np.isfinite(after.pose).all()


def test_replay_skips_an_empty_scan_by_name(tmp_path, frames, capfd):
    """A 0-byte .bin in the default pipeline's replay: the scan is skipped with its reason, the rest evaluated."""
    root = tmp_path / "kitti"
    write_kitti_sequence(root, frames)
    (root / "sequences/00/velodyne/000003.bin").write_bytes(b"")
    assert cli.main(["replay", str(root), "--no-progress", "--out", str(tmp_path / "out")]) == 0
    err = capfd.readouterr().err
    assert "Traceback" not in err
    line, = [x for x in err.splitlines() if "skipped" in x]
    assert line.startswith("warning: pointdifformer skipped 1 of 6 scans: frame 3: scan has no finite points"), line
    assert (tmp_path / "out/metrics.json").is_file()


# ---------------------------------------------------------------- 5. broken links among the scans


@pytest.mark.parametrize("link, expected", [("dangling", "is a dangling symbolic link"),
                                            ("loop", "is a symbolic link loop")])
def test_broken_scan_links_are_one_line(tmp_path, frames, capfd, link, expected):
    kitti = tmp_path / "kitti"
    write_kitti_sequence(kitti, frames[:3])
    scan = kitti / "sequences/00/velodyne/000001.bin"
    scan.unlink()
    boreas = tmp_path / "boreas"
    (boreas / "lidar").mkdir(parents=True)
    (boreas / "applanix").mkdir()
    np.zeros((4, 6), np.float32).tofile(boreas / "lidar" / "1000000.bin")
    for path in (scan, boreas / "lidar" / "1100000.bin"):
        os.symlink(tmp_path / "nowhere.bin" if link == "dangling" else path.name, path)
    before = _snapshot(str(tmp_path))
    _fails(capfd, ["convert", "kitti", str(kitti), "--out", str(tmp_path / "bag")], expected)
    _fails(capfd, ["replay", str(kitti), "--no-model", "--baseline", "icp"], expected)
    _fails(capfd, ["convert", "boreas", str(boreas), "--out", str(tmp_path / "bag")], expected)
    assert _snapshot(str(tmp_path)) == before


# ---------------------------------------------------------------- 6. --image that is a folder


def test_realism_image_that_is_a_folder(tmp_path, capfd):
    pytest.importorskip("matplotlib")
    (tmp_path / "imgs").mkdir()
    before = _snapshot(str(tmp_path))
    _fails(capfd, ["simulate", "--realism-report", "--image", str(tmp_path / "imgs"), "--data-root",
                   str(tmp_path / "nope")], "imgs is a folder; give the .png file to write")
    assert _snapshot(str(tmp_path)) == before


def test_bev_figure_leaves_no_partial_file(tmp_path):
    pytest.importorskip("matplotlib")
    from pointdifformer_ros.simulator.realism import bev_figure

    (tmp_path / "imgs").mkdir()
    pts = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(OSError):
        bev_figure(pts, pts, "test", tmp_path / "imgs")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["imgs"] and not list((tmp_path / "imgs").iterdir())


# ---------------------------------------------------------------- 8. a misspelled node parameter


def _ros_node(args: list[str], **params):
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from test_node_unit import ScriptedRegistrar

    from pointdifformer_ros.ros.node import OdometryNode

    ctx = Context()
    rclpy.init(context=ctx, args=["odometry_node", "--ros-args", *args])
    params = {"refinement": "none", "covariance_mode": "quality", **params}
    node = OdometryNode(registrar=ScriptedRegistrar(), start_worker=False, context=ctx,
                        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    return node, ctx


def test_a_misspelled_parameter_is_named_with_the_nearest_one(tmp_path, capfd):
    params = tmp_path / "params.yaml"
    params.write_text("pointdifformer:\n  ros__parameters:\n    max_rang: 50.0\n")
    node, ctx = _ros_node(["--params-file", str(params), "-p", "frobnicate:=1"])
    try:
        assert node.settings.max_range == 80.0  # the default: max_rang is not max_range
    finally:
        node.destroy_node()
        ctx.try_shutdown()
    err = capfd.readouterr().err
    assert "unknown parameter 'max_rang' is ignored: did you mean 'max_range'?" in err
    assert "unknown parameter 'frobnicate' is ignored; the parameters are listed in" in err
    assert "use_sim_time" not in err and "Traceback" not in err


# ---------------------------------------------------------------- 9. unclear errors, late errors


def test_broken_metadata_yaml_is_one_line(made, capfd):
    (made["kb5"] / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: [9\n")
    _fails(capfd, ["replay", str(made["kb5"]), "--no-model", "--baseline", "icp"],
           "metadata.yaml is not valid YAML (")


@pytest.fixture
def scans(tmp_path) -> Path:
    folder = tmp_path / "scans"
    folder.mkdir()
    for i in range(3):
        np.zeros((200, 4), np.float32).tofile(folder / f"{i:06d}.bin")
    (folder / "000001.bin").write_bytes(bytes(498421 * 4 + 2))
    return folder


@pytest.mark.parametrize("argv, expected", [
    (["bench", "--scans", "{scans}", "--num-points", "64", "--repeats", "1", "--warmup", "0"],
     "000001.bin is truncated: 1993686 bytes is not a multiple of 16"),
    (["bench", "--scans", "{tmp}/missing", "--num-points", "64"], "--scans {tmp}/missing: no such folder"),
    (["bench", "--model", "{tmp}", "--num-points", "64"], "is a folder, not a .pt2 file"),
    (["replay", "{kb5}", "--model", "{tmp}"], "is a folder, not a .pt2 file"),
    (["export", "--checkpoint", "{model}", "--out", "{tmp}"], "is a folder; give the .pt2 file to write"),
    (["export", "--checkpoint", "{model}", "--out", "{tmp}/m.pt2", "--num-points", "0"],
     "--num-points must be >= 1, got 0"),
    (["export", "--checkpoint", "{random}", "--out", "{tmp}/m.pt2"], "cannot be read (not a PyTorch checkpoint"),
], ids=["bench-truncated-scan", "bench-missing-scans", "bench-model-folder", "replay-model-folder",
        "export-out-folder", "export-num-points-0", "export-random-checkpoint"])
def test_fast_one_line_errors(made, scans, tmp_path, capfd, argv, expected):
    model = shipped_model_path()
    if not model.is_file():
        pytest.skip("no shipped model in this checkout")
    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    places = {"scans": str(scans), "tmp": str(tmp_path), "kb5": str(made["kb5"]), "model": str(model),
              "random": str(tmp_path / "random.pt")}
    before = _snapshot(str(tmp_path))
    err = _fails(capfd, [a.format(**places) for a in argv], expected.format(**places))
    assert err.count("error:") == 1 and "weights_only" not in err
    assert _snapshot(str(tmp_path)) == before


# ---------------------------------------------------------------- 10. casts and skipped scans


def test_read_scan_drops_float64_beyond_float32_without_numpy_warnings():
    from test_node_support import make_cloud

    from pointdifformer_ros.pointcloud2 import read_scan

    fields = {"x": np.array([1e39, 1.0, 2.0]), "y": np.zeros(3), "z": np.zeros(3),
              "intensity": np.array([1e300, 1.0, 2.0]), "ring": np.array([np.nan, 1.0, -4.0], np.float32)}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scan = read_scan(make_cloud(None, 1, fields=fields))
    assert scan.xyz.tolist() == [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]] and np.isfinite(scan.xyz).all()
    assert scan.ring.tolist() == [1, 0] and scan.intensity.tolist() == [1.0, 2.0]
    fields["x"] = np.array([1.0, 1.0, 2.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scan = read_scan(make_cloud(None, 1, fields=fields))
    assert scan.ring.tolist() == [0, 1, 0] and scan.intensity[0] == np.inf


def test_replay_names_its_skipped_scans(tmp_path, frames, capfd):
    root = tmp_path / "kitti"
    write_kitti_sequence(root, frames)
    times = root / "sequences/00/times.txt"
    stamps = times.read_text().splitlines()
    stamps[3] = stamps[2]  # scan 3 repeats scan 2's stamp
    times.write_text("\n".join(stamps) + "\n")
    assert cli.main(["replay", str(root), "--no-model", "--baseline", "icp", "--no-progress"]) == 0
    err = capfd.readouterr().err
    line, = [x for x in err.splitlines() if "skipped" in x]
    assert line.startswith("warning: icp skipped 1 of 6 scans: frame 3: duplicate stamp"), line


# ---------------------------------------------------------------- 11. the node's default frame


def test_default_node_publishes_odometry_of_the_cloud_frame(capfd):
    from test_node_support import make_cloud, scene_points

    node, ctx = _ros_node([])
    try:
        outs = [node.process_cloud(make_cloud(scene_points(seed=k), 10**12 + k * 10**8, "lidar")) for k in range(2)]
    finally:
        node.destroy_node()
        ctx.try_shutdown()
    for out in outs:
        assert (out.odometry.header.frame_id, out.odometry.child_frame_id) == ("odom", "lidar")
        assert out.relative.header.frame_id == "lidar"
        assert out.transform is None or (out.transform.header.frame_id, out.transform.child_frame_id) == ("odom",
                                                                                                         "lidar")
    assert "odom -> the frame_id of each cloud (base_frame is empty" in capfd.readouterr().err


def test_a_cloud_in_the_odom_frame_is_skipped_by_name():
    from test_node_support import make_cloud, scene_points

    from pointdifformer_ros.errors import ScanError

    node, ctx = _ros_node([])
    try:
        with pytest.raises(ScanError, match="the cloud's frame is 'odom', the odom_frame"):
            node.process_cloud(make_cloud(scene_points(), 10**12, "odom"))
    finally:
        node.destroy_node()
        ctx.try_shutdown()
