"""Does a model register, or guess? Two checks that need no ground truth.

* Shift response: move the current scan by a known offset d and register again. A registration
  answers t' = t - d (response 1); a network that matches points by their position in the sensor
  frame, or regresses a typical motion, answers nearly the same t (response near 0).
* Reversal loop: register a pair both ways; T(a <- b) T(b <- a) should be the identity. A regressor
  of "about 1 m forward" answers forward both ways (a loop error of about 2 m).

    pointdifformer diagnostics INPUT [--model M.pt2] [--limit 12]   (or python -m pointdifformer_ros.model.diagnostics)
"""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

import numpy as np

from pointdifformer_ros.datasets import add_source_arguments, source_options
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.geometry import make_pose
from pointdifformer_ros.preprocess import PreprocessConfig, preprocess

SHIFTS = ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0))


def _encoded(registrar, scans: Sequence[np.ndarray]) -> tuple[list[np.ndarray], list[object]]:
    config = PreprocessConfig(num_points=registrar.num_points)
    points = [preprocess(s, config, seed=0) for s in scans]
    return points, [registrar.encode(p) for p in points]


def shift_response(registrar, scans: Sequence[np.ndarray], shifts: Sequence[Sequence[float]] = SHIFTS) -> float:
    """Mean response -((t' - t) . d) / |d|^2 over consecutive pairs and shifts (1 = equivariant)."""
    points, encoded = _encoded(registrar, scans)
    responses = []
    for ref, cur_points, cur in zip(encoded[:-1], points[1:], encoded[1:]):
        base = registrar.register(ref, cur).translation
        for d in np.asarray(shifts, dtype=np.float64):
            moved = registrar.encode((cur_points + d).astype(np.float32))
            shifted = registrar.register(ref, moved).translation
            responses.append(-float((shifted - base) @ d) / float(d @ d))
    return float(np.mean(responses))


def reversal_loop_cm(registrar, scans: Sequence[np.ndarray]) -> np.ndarray:
    """Per pair, |translation of T(a <- b) T(b <- a)| in cm (0 for a consistent registration)."""
    _, encoded = _encoded(registrar, scans)
    out = []
    for a, b in zip(encoded[:-1], encoded[1:]):
        forward, backward = registrar.register(a, b), registrar.register(b, a)
        loop = make_pose(forward.rotation, forward.translation) @ make_pose(backward.rotation, backward.translation)
        out.append(100.0 * np.linalg.norm(loop[:3, 3]))
    return np.asarray(out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("input", help="any replay input (KITTI/Boreas folder, bag, simulated sequence)")
    parser.add_argument("--model", help="model artifact (default: the shipped model)")
    add_source_arguments(parser, ground_truth=False)
    parser.add_argument("--start", type=int, default=0, help="first frame (default 0)")
    parser.add_argument("--limit", type=int, default=12, help="scans to use (default 12)")


def run(args: argparse.Namespace) -> int:
    """``pointdifformer diagnostics``: print the shift response and the reversal loop (UserError if bad input)."""
    if args.limit < 2 or args.start < 0:
        raise UserError("--limit must be >= 2 and --start >= 0")
    from pointdifformer_ros.datasets import open_sequence
    from pointdifformer_ros.model.runtime import load_registrar

    registrar = load_registrar(args.model)
    scans = [f.points for f in open_sequence(args.input, start=args.start, limit=args.limit, **source_options(args))]
    if len(scans) < 2:
        raise UserError(f"{args.input}: needs at least 2 scans, got {len(scans)}")
    response = shift_response(registrar, scans)
    loop = reversal_loop_cm(registrar, scans)
    print(f"model {registrar.path.name}, {len(scans)} scans of {args.input}")
    print(f"shift response {response:.2f} (1 = registers, 0 = ignores the offset)")
    print(f"reversal loop  median {np.median(loop):.1f} cm, max {loop.max():.1f} cm (0 = consistent)")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m pointdifformer_ros.model.diagnostics``, the same as ``pointdifformer diagnostics``."""
    parser = argparse.ArgumentParser(prog="python -m pointdifformer_ros.model.diagnostics")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except UserError as exc:
        print(f"diagnostics: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
