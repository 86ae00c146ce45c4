"""Dataset readers behind one interface (:class:`SequenceReader` of :class:`Frame`) and writers.

``open_sequence(path)`` recognises a KITTI odometry root (``sequences/``) or sequence folder
(``sequences/XX`` with ``velodyne/``), a Boreas sequence folder (``lidar/`` + ``applanix/``) and
a ROS 1 / ROS 2 bag (``.bag``, ``.mcap``, ``.db3`` or a rosbag2 folder). One reader per format
(:data:`FORMATS`); their options are declared once (:data:`SOURCE_OPTIONS`) for every command.
"""
from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from pointdifformer_ros.datasets.base import GROUND_TRUTH_TOPIC, Frame, SequenceReader
from pointdifformer_ros.errors import UserError

__all__ = ["Frame", "SOURCE_OPTIONS", "SequenceReader", "add_source_arguments", "detect_kind", "open_sequence",
           "source_options"]


@dataclass(frozen=True)
class SourceOption:
    """One option of :func:`open_sequence` as every command spells it (``--points-topic`` for
    ``points_topic``), and the formats it applies to."""

    name: str
    help: str
    formats: tuple[str, ...]
    ground_truth: bool = False  # only a command that reads ground truth offers it

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")


SOURCE_OPTIONS: tuple[SourceOption, ...] = (
    SourceOption("sequence", "KITTI sequence id, e.g. 00 (default: the only one present)", ("kitti",)),
    SourceOption("points_topic", "PointCloud2 topic of a bag (default: the only one)", ("bag",)),
    SourceOption("gt_topic", f"ground-truth pose topic of a bag, Odometry/PoseStamped/... (default: "
                 f"{GROUND_TRUTH_TOPIC} or the only pose topic)", ("bag",), ground_truth=True),
    SourceOption("gt_file", "ground truth of a bag as a TUM or KITTI (LiDAR) pose file", ("bag",), ground_truth=True),
)


def add_source_arguments(parser: Any, fmt: str | None = None, ground_truth: bool = True) -> None:
    """Add the :data:`SOURCE_OPTIONS` of format ``fmt`` (every format when None) to an argparse
    parser or group; ``ground_truth=False`` leaves out the ground-truth ones."""
    for option in SOURCE_OPTIONS:
        if (fmt is None or fmt in option.formats) and (ground_truth or not option.ground_truth):
            parser.add_argument(option.flag, dest=option.name, default=None, help=option.help)


def source_options(args: argparse.Namespace) -> dict[str, Any]:
    """The :func:`open_sequence` keywords of parsed :func:`add_source_arguments` options."""
    values = vars(args)
    return {option.name: values.get(option.name) for option in SOURCE_OPTIONS}


def detect_kind(path: str | os.PathLike) -> str:
    """'kitti', 'kitti-sequence', 'boreas' or 'bag' for an input path; UserError otherwise."""
    from pointdifformer_ros.datasets.bag import is_bag

    path = Path(path)
    if not path.exists():
        raise UserError(f"{path} does not exist")
    if is_bag(path):
        return "bag"
    if path.is_dir():
        if (path / "sequences").is_dir():
            return "kitti"
        if (path / "velodyne").is_dir():
            return "kitti-sequence"
        if (path / "lidar").is_dir() and (path / "applanix").is_dir():
            return "boreas"
    raise UserError(f"{path} is not a KITTI, Boreas or bag input "
                    "(expected ROOT/sequences/, sequences/XX/velodyne/, lidar/ + applanix/, "
                    "a .bag/.mcap/.db3 file or a rosbag2 folder)")


def _kitti_sequence_name(root: Path, wanted: str | None) -> str:
    if wanted is not None:
        return wanted
    found = sorted(p.name for p in (root / "sequences").iterdir() if (p / "velodyne").is_dir())
    if len(found) == 1:
        return found[0]
    if not found:
        raise UserError(f"{root / 'sequences'} has no sequence with a velodyne/ folder")
    raise UserError(f"{root} has sequences {', '.join(found)}; choose one with --sequence")


def _open_bag(path: Path, kind: str, start: int, limit: int | None, points_topic: str | None = None,
              gt_topic: str | None = None, gt_file: str | os.PathLike | None = None) -> SequenceReader:
    from pointdifformer_ros.datasets.bag import BagSequence

    return BagSequence(path, points_topic=points_topic, gt_topic=gt_topic, gt_file=gt_file, start=start, limit=limit)


def _open_boreas(path: Path, kind: str, start: int, limit: int | None) -> SequenceReader:
    from pointdifformer_ros.datasets.boreas import BoreasSequence

    return BoreasSequence(path, start=start, limit=limit)


def _open_kitti(path: Path, kind: str, start: int, limit: int | None, sequence: str | None = None) -> SequenceReader:
    from pointdifformer_ros.datasets.kitti import KittiSequence

    if kind == "kitti-sequence":
        seqdir = path.resolve()
        if seqdir.parent.name != "sequences":
            raise UserError(f"{path} has velodyne/ but is not inside a KITTI sequences/ folder")
        if sequence is not None and sequence != seqdir.name:
            raise UserError(f"{path} is KITTI sequence {seqdir.name}, not {sequence}")
        return KittiSequence(seqdir.parent.parent, sequence=seqdir.name, start=start, limit=limit)
    return KittiSequence(path, sequence=_kitti_sequence_name(path, sequence), start=start, limit=limit)


@dataclass(frozen=True)
class Format:
    """One input format: its reader (``open(path, kind, start, limit, **its SOURCE_OPTIONS)``) and names."""

    open: Callable[..., SequenceReader]
    title: str  # "bag inputs", "KITTI inputs"
    article: str  # what an input of it is: "a bag"


FORMATS: dict[str, Format] = {  # detect_kind's answers, less "-sequence"
    "bag": Format(_open_bag, "bag", "a bag"),
    "boreas": Format(_open_boreas, "Boreas", "a Boreas folder"),
    "kitti": Format(_open_kitti, "KITTI", "a KITTI input"),
}


def open_sequence(path: str | os.PathLike, *, start: int = 0, limit: int | None = None,
                  **options: Any) -> SequenceReader:
    """Open any supported input as a SequenceReader (see the module docstring for the layouts).

    ``options`` are :data:`SOURCE_OPTIONS` (None: not given): ``sequence`` applies to KITTI roots
    (default: the only sequence present); ``points_topic``, ``gt_topic`` and ``gt_file`` to bags only.
    """
    known = {option.name: option for option in SOURCE_OPTIONS}
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise TypeError(f"open_sequence() got unexpected options {', '.join(unknown)}")
    path = Path(path)
    kind = detect_kind(path)
    fmt = kind.split("-")[0]
    given = {name: value for name, value in options.items() if value is not None}
    misplaced = [known[name] for name in known if name in given and fmt not in known[name].formats]
    bag_only = [option.name for option in misplaced if option.formats == ("bag",)]
    if bag_only:
        raise UserError(f"{', '.join(bag_only)} only apply to bag inputs; {path} is a {fmt} input")
    for option in misplaced:
        titles = " or ".join(FORMATS[f].title for f in option.formats)
        raise UserError(f"{option.name} only applies to {titles} inputs; {path} is {FORMATS[fmt].article}")
    return FORMATS[fmt].open(path, kind, start, limit, **given)
