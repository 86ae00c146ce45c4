"""docs/parameters.md, generated from :data:`~pointdifformer_ros.ros.parameters.PARAMETERS`:
``python -m pointdifformer_ros.ros.parameter_docs docs/parameters.md`` (a test keeps the file current)."""
from __future__ import annotations

import argparse
import sys
from typing import Any

from pointdifformer_ros.atomic import atomic_write_text
from pointdifformer_ros.ros.parameters import PARAMETERS, ParamSpec

COMMAND = "python -m pointdifformer_ros.ros.parameter_docs docs/parameters.md"
_TYPES = {bool: "bool", int: "integer", float: "double", str: "string", list: "double[]"}


def _value(value: Any) -> str:
    """A default as a ROS parameters file writes it."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return f"[{', '.join(_value(v) for v in value)}]"
    return repr(value)


def _range(spec: ParamSpec) -> str:
    if spec.choices:
        return ", ".join(f"`{c}`" for c in spec.choices)
    bounds = spec.int_range or spec.float_range
    if bounds is not None:
        return f"[{_value(bounds[0])}, {_value(bounds[1])}]"
    return "true, false" if isinstance(spec.default, bool) else "—"


def _row(spec: ParamSpec) -> str:
    kind = "double[]" if spec.default is None else _TYPES[type(spec.default)]
    default = "unset" if spec.default is None else f"`{_value(spec.default)}`"
    meaning = spec.description.replace("|", r"\|")
    return f"| `{spec.name}` | {kind} | {default} | {_range(spec)} | {meaning} |"


def markdown() -> str:
    """The parameter table of every node parameter: type, default, range, meaning."""
    return "\n".join([
        "# Node parameters",
        "",
        f"<!-- Generated from pointdifformer_ros/ros/parameters.py by `{COMMAND}`; do not edit. -->",
        "",
        "Every parameter of `odometry_node`, read once at startup (read-only). `config/pointdifformer.yaml` holds "
        "the same defaults; a value of the wrong type or outside its range or choices is refused with a one-line "
        "error naming it.",
        "",
        "| Parameter | Type | Default | Range | Meaning |",
        "|---|---|---|---|---|",
        *(_row(p) for p in PARAMETERS),
        "",
    ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Write the node parameters' Markdown table.")
    parser.add_argument("path", nargs="?", help="file to write (atomically); default: standard output")
    args = parser.parse_args(argv)
    if args.path is None:
        sys.stdout.write(markdown())
    else:
        atomic_write_text(args.path, markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
