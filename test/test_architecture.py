"""The package's rooms: each imports only from the rooms below it, none in a circle, no module too long."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "pointdifformer_ros"

# Lowest first. A room may import from its own layer's modules and from any layer below.
LAYERS: list[set[str]] = [
    {"errors", "geometry", "atomic", "registration", "preprocess", "pointcloud2", "optional"},  # numpy core
    {"datasets"},  # one reader per format
    {"model", "simulator"},  # the network and its runtime; the LiDAR simulator
    {"odometry"},  # the scan -> pose pipeline and its map refinement
    {"evaluation"},  # replay, baselines, metrics, robustness, reports, bench
    {"training"},
    {"ros"},  # the only rclpy user
    {"cli"},
]
ROOMS = ("odometry", "evaluation", "ros", "datasets", "model", "simulator", "training")
MAX_LINES = 450
ONE_JOB = {  # long, but each holds one job
    "simulator/scene.py",  # the procedural scene builder
    "training/config.py",  # the training recipe's schema and its validation
    "training/train.py",  # the training loop (resumable, DDP, validation, checkpoints)
    "training/data.py",  # the pair dataset and its sampling
}


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imports() -> dict[str, set[str]]:
    """Room -> rooms it imports from (within pointdifformer_ros)."""
    out: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        room = _room(".".join(rel.parts))
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("pointdifformer_ros"):
                targets = ([f"pointdifformer_ros.{a.name}" for a in node.names]
                           if node.module == "pointdifformer_ros" else [node.module])
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.startswith("pointdifformer_ros.")]
            for target in targets:
                if _room(target) and _room(target) != room:
                    out.setdefault(room, set()).add(_room(target))
    return out


def _layer(room: str) -> int:
    return next(i for i, rooms in enumerate(LAYERS) if room in rooms)


def test_the_rooms_are_there():
    for room in ROOMS:
        assert (PACKAGE / room / "__init__.py").is_file(), room
    found = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"} | {p.name for p in PACKAGE.iterdir()
                                                                              if (p / "__init__.py").is_file()}
    known = set().union(*LAYERS)
    assert found <= known, f"modules without a layer: {sorted(found - known)}"


def test_no_import_reaches_up():
    upward = [(room, target) for room, targets in _imports().items() for target in targets
              if _layer(target) > _layer(room)]
    assert not upward, f"imports from a higher layer: {upward}"


def test_no_circles_between_rooms():
    graph = _imports()

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        for nxt in graph.get(start, ()):
            if nxt == goal or (nxt not in seen and reaches(nxt, goal, seen | {nxt})):
                return True
        return False

    circles = sorted(room for room in graph if reaches(room, room, {room}))
    assert not circles, f"rooms in an import circle: {circles}"


def test_no_module_is_too_long():
    long = {str(p.relative_to(PACKAGE)): n for p in PACKAGE.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert set(long) <= ONE_JOB, f"modules over {MAX_LINES} lines: {long}"
