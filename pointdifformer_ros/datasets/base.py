"""The one interface every dataset reader implements: an iterable of :class:`Frame`."""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Iterator, Protocol

import numpy as np

# Topic and frame names written by the converters and the simulator, read by replay and play.
POINTS_TOPIC = "/points"
GROUND_TRUTH_TOPIC = "/ground_truth/odometry"
LIDAR_FRAME = "lidar"
WORLD_FRAME = "map"  # ground truth is a map-fixed pose of the LiDAR (REP-105)

_WARNED: set[str] = set()


def warn_once(line: str) -> None:
    """Print ``warning: line`` on stderr once per process (a command opens its input more than once)."""
    if line not in _WARNED:
        _WARNED.add(line)
        print(f"warning: {line}", file=sys.stderr)


@dataclass
class Frame:
    """One LiDAR scan with its stamp and, when known, the ground-truth pose of the LiDAR.

    stamp: scan header stamp in seconds.
    points: (N, 3) float32 x, y, z in the LiDAR frame (metres).
    pose: (4, 4) float64 LiDAR pose in the world frame, or None.
    intensity, ring, time: optional per-point (N,) arrays; time is seconds relative to stamp.
    """

    stamp: float
    points: np.ndarray
    pose: np.ndarray | None = None
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    time: np.ndarray | None = None


class SequenceReader(Protocol):
    """A sequence of frames in stamp order. ``len`` is the number of frames it will yield."""

    name: str

    @property
    def has_ground_truth(self) -> bool:
        """Whether the frames carry ground-truth poses."""

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Frame]: ...
