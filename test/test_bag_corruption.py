"""Damaged bags: a chunk failing its checksum and a message with broken CDR are skipped, counted and
named by replay, convert and play; a bag with nothing readable is a one-line error."""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from test_node_support import DOMAIN_ID  # noqa: F401  (pins an isolated ROS domain before play runs)
from test_replay_world import make_frames

from pointdifformer_ros import cli
from pointdifformer_ros.datasets.base import Frame
from pointdifformer_ros.datasets.bag import BagSequence, SkipLog
from pointdifformer_ros.datasets.poses import write_tum
from pointdifformer_ros.datasets.writers import write_bag

N = 6
BAD_CHUNK, BAD_CDR = 2, 4  # scan indices
# 90k far-away points (beyond every range crop) make each scan > 1 MiB: one scan per MCAP chunk
PAD = np.tile(np.array([[500.0, 0.0, 0.0]], dtype=np.float32), (90_000, 1))


def mcap_chunks(data: bytes) -> list[int]:
    """Offsets of the chunk records of an MCAP file (after the 8-byte magic: op, u64 length, body)."""
    offset, chunks = 8, []
    while offset < len(data) - 8:
        op, (length,) = data[offset], struct.unpack_from("<Q", data, offset + 1)
        if op == 0x02:  # footer
            break
        if op == 0x06:
            chunks.append(offset)
        offset += 9 + length
    return chunks


def protect_chunks(data: bytearray) -> None:
    """Give every chunk its CRC-32 (rosbags writes 0, "none"; `ros2 bag record` writes real ones)."""
    for offset in mcap_chunks(bytes(data)):
        (size,) = struct.unpack_from("<Q", data, offset + 9 + 16)  # uncompressed size
        (name_len,) = struct.unpack_from("<I", data, offset + 9 + 28)  # compression name ("" here)
        records = offset + 9 + 32 + name_len + 8
        struct.pack_into("<I", data, offset + 9 + 24, zlib.crc32(data[records:records + size]))


def break_cdr(data: bytearray, stamp: float) -> None:
    """Make the scan stamped ``stamp`` undecodable: its header's frame_id length points past the message."""
    sec, nanosec = divmod(round(stamp * 1e9), 10**9)
    pattern = b"\x00\x01\x00\x00" + struct.pack("<II", sec, nanosec) + struct.pack("<I", 6) + b"lidar\x00"
    assert data.count(pattern) == 1
    struct.pack_into("<I", data, data.find(pattern) + 12, 0x7FFF_FFF0)


def damaged_bag(folder: Path, frames: list[Frame], bad_chunks: list[int], bad_cdr: list[int]) -> Path:
    """An MCAP bag of ``frames`` (one per chunk) with checksum-failing chunks and broken messages."""
    bag = folder / "damaged"
    write_bag(bag, [Frame(f.stamp, np.vstack([f.points, PAD])) for f in frames], progress=False)
    storage = bag / "damaged.mcap"
    data = bytearray(storage.read_bytes())
    for k in bad_cdr:
        break_cdr(data, frames[k].stamp)
    protect_chunks(data)
    chunks = mcap_chunks(bytes(data))
    assert len(chunks) == len(frames)
    for k in bad_chunks:
        data[chunks[k] + 200] ^= 0xFF  # a flipped byte inside the chunk's records
    storage.write_bytes(bytes(data))
    return bag


@pytest.fixture(autouse=True)
def fresh_warnings(monkeypatch):
    """Each test sees the skip warning: a process prints the same one only once (replay's methods)."""
    monkeypatch.setattr(SkipLog, "_reported", set())


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return make_frames(N)


@pytest.fixture(scope="module")
def bag(tmp_path_factory, frames) -> Path:
    return damaged_bag(tmp_path_factory.mktemp("damaged"), frames, [BAD_CHUNK], [BAD_CDR])


@pytest.fixture(scope="module")
def dead_bag(tmp_path_factory, frames) -> Path:
    """Every chunk fails its checksum."""
    return damaged_bag(tmp_path_factory.mktemp("dead"), frames[:3], [0, 1, 2], [])


KEPT = [k for k in range(N) if k not in (BAD_CHUNK, BAD_CDR)]


def test_reader_skips_and_names_the_damaged_scans(bag, frames, capsys):
    seq = BagSequence(bag)
    got = list(seq)
    assert [f.stamp for f in got] == [frames[k].stamp for k in KEPT]
    for f, k in zip(got, KEPT):  # the scans that are left are intact
        np.testing.assert_array_equal(f.points[: len(frames[k].points)], frames[k].points)
    assert len(seq.skipped) == 2
    chunk_line, cdr_line = seq.skipped.lines
    assert chunk_line.startswith(f"scan {BAD_CHUNK} of /points (recorded at 100.200000000 s)")
    assert "Chunk checksum mismatch" in chunk_line
    assert cdr_line.startswith(f"scan {BAD_CDR} of /points") and "cannot decode" in cdr_line
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "skipped 2 unreadable message(s)" in err
    # --start/--limit keep counting the damaged scans: a range of only damaged scans has nothing
    assert [f.stamp for f in BagSequence(bag, start=3, limit=2)] == [frames[3].stamp]


def test_convert_writes_the_readable_scans(bag, tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["convert", "bag", str(bag), "--out", str(out), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert f"wrote {len(KEPT)} scans" in captured.out and "skipped 2 unreadable scan(s)" in captured.out
    assert "scan 2 of /points" in captured.err and "Traceback" not in captured.err
    assert len(BagSequence(out)) == len(KEPT)


def test_replay_evaluates_the_readable_scans(bag, frames, tmp_path, capsys):
    import json

    gt = tmp_path / "gt.tum"
    write_tum(gt, np.array([f.stamp for f in frames]), np.stack([f.pose for f in frames]))
    out = tmp_path / "run"
    assert cli.main(["replay", str(bag), "--gt-file", str(gt), "--no-model", "--baseline", "icp",
                     "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert err.count("skipped 2 unreadable message(s)") == 1 and "Traceback" not in err
    m = json.loads((out / "metrics.json").read_text())["methods"]["icp"]
    assert m["frames"] == len(KEPT) and m["rte_norm_mae_cm"] < 5.0


def test_play_publishes_the_readable_scans(bag, capsys):
    assert cli.main(["play", str(bag), "--wait", "0", "--rate", "100", "--no-gt"]) == 0
    err = capsys.readouterr().err
    assert f"published {len(KEPT)} scans" in err and "skipped 2 unreadable message(s)" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("argv", [
    ["convert", "bag", "BAG", "--out", "OUT", "--no-progress"],
    ["replay", "BAG", "--no-model", "--baseline", "icp", "--out", "OUT", "--no-progress"],
    ["play", "BAG", "--wait", "0", "--no-gt"],
])
def test_nothing_readable_is_a_one_line_error(dead_bag, tmp_path, capsys, argv):
    argv = [str(dead_bag) if a == "BAG" else str(tmp_path / "out") if a == "OUT" else a for a in argv]
    assert cli.main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" not in "".join(lines) and lines[-1].startswith(f"pointdifformer {argv[0]}: error:")
    assert len(lines) == (2 if argv[0] == "play" else 1), lines  # play announces what it plays first
    assert "can be read" in lines[-1] and "Chunk checksum mismatch" in lines[-1]
    assert list(tmp_path.iterdir()) == []
