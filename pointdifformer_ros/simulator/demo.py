"""The embedded demo sequence: simulated once with a fixed seed and cached (no ../shared data needed)."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from pointdifformer_ros.atomic import staged_directory
from pointdifformer_ros.errors import UserError

# A fixed-seed urban HDL-64E sequence on a random smooth trajectory (no ../shared data needed):
# 200 scans, ~175 m, enough for the KITTI devkit's 100 m segments. Training must hold this seed out.
DEMO_SIM = {"preset": "urban", "sensor": "hdl64", "frames": 200, "seed": 9001, "trajectory": "random"}


def cache_root() -> Path:
    """$POINTDIFFORMER_ROS_CACHE, else $XDG_CACHE_HOME/pointdifformer_ros, else ~/.cache/pointdifformer_ros."""
    explicit = os.environ.get("POINTDIFFORMER_ROS_CACHE")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pointdifformer_ros"


def _demo_key(config: dict[str, object]) -> str:
    """Cache key: the sim config, the package version and the simulator's source, so a changed
    simulator never serves a stale sequence."""
    import hashlib

    import pointdifformer_ros
    from pointdifformer_ros import simulator

    digest = hashlib.sha256(json.dumps({**config, "version": pointdifformer_ros.__version__},
                                       sort_keys=True).encode())
    for src in sorted(Path(simulator.__file__).parent.glob("*.py")):
        digest.update(src.name.encode() + b"\0" + src.read_bytes())
    return digest.hexdigest()[:16]


def demo_sequence(progress: bool = True, config: dict[str, object] | None = None) -> Path:
    """Path of the demo's KITTI-layout sequence, simulating it into the cache the first time."""
    from pointdifformer_ros.simulator.simulate import SimConfig, write_simulation

    config = dict(DEMO_SIM if config is None else config)
    root = cache_root()
    path = root / f"demo-{config['preset']}-{config['sensor']}-{_demo_key(config)}"
    if (path / "sequences" / "00" / "velodyne").is_dir() and (path / "poses" / "00.txt").is_file():
        return path
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create the cache directory {root}: {exc.strerror}") from None
    print(f"simulating the demo sequence ({config['frames']} {config['sensor']} scans, once; cached in {path})",
          file=sys.stderr)
    try:
        with staged_directory(path) as tmp:
            write_simulation(tmp, SimConfig(**config), "kitti", progress=progress)  # type: ignore[arg-type]
    except UserError:  # another run finished first: use its copy
        if not (path / "poses" / "00.txt").is_file():
            raise
    return path
