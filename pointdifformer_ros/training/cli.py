"""``pointdifformer train``: train PointDifformer from a YAML config (alone or under torchrun).

    pointdifformer train --config config/train_release.yaml --out runs/release
    pointdifformer train --config ... --out runs/release --resume runs/release/checkpoints/last.pt --steps 20000
    pointdifformer train --config config/train_global.yaml --out RUN --init pointdifformer_ros/models/pointdifformer.pt2
    torchrun --nproc_per_node 2 -m pointdifformer_ros.cli train --config ... --out runs/ddp
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from pointdifformer_ros.errors import UserError


def _bounded(kind: type, minimum: float, strict: bool):
    """argparse type: a number of ``kind`` that is > minimum (strict) or >= minimum."""
    word = "an integer" if kind is int else "a number"
    relation = ">" if strict else ">="

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {word}, got {text!r}") from None
        if not (value > minimum if strict else value >= minimum):
            raise argparse.ArgumentTypeError(f"expected {word} {relation} {minimum:g}, got {value}")
        return value

    return parse


_positive_int = _bounded(int, 1, strict=False)
_non_negative_int = _bounded(int, 0, strict=False)
_positive_float = _bounded(float, 0, strict=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, type=Path, help="training YAML (see config/train_release.yaml)")
    parser.add_argument("--out", required=True, type=Path, help="run directory: checkpoints, logs, cache")
    parser.add_argument("--resume", type=Path, help="continue from this checkpoint (model, optimiser, step, RNG)")
    parser.add_argument("--init", type=Path,
                        help="start a new run from these weights: a checkpoint or a .pt2 model such as the "
                             "shipped one (num_points may differ)")
    parser.add_argument("--steps", type=_positive_int, help="override train.max_steps (the schedule's length)")
    parser.add_argument("--stop-after", type=_positive_int,
                        help="end the run at this step without shortening the schedule (--resume continues it)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set data.src_offset_prob=0.5 (repeatable)")
    parser.add_argument("--epochs", type=_positive_int, help="override train.epochs")
    parser.add_argument("--batch-size", type=_positive_int, help="override train.batch_size (per process)")
    parser.add_argument("--lr", type=_positive_float, help="override train.lr")
    parser.add_argument("--workers", type=_non_negative_int, help="override train.num_workers (DataLoader)")
    parser.add_argument("--num-points", type=_positive_int,
                        help="override preprocess.num_points (N; e.g. with --init to fine-tune at another N)")
    parser.add_argument("--seed", type=_non_negative_int, help="override the config's seed")
    parser.add_argument("--cache", type=Path, help="override data.cache_dir (share a cache between runs)")
    parser.add_argument("--device", default="auto", choices=("cpu", "cuda", "auto"), help="default: auto")
    parser.add_argument("--threads", type=_positive_int, help="torch intra-op threads per process")
    parser.add_argument("--prepare-only", action="store_true", help="build the data cache, then stop")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--val-passes", type=_positive_int,
                        help="override train.val_passes: model passes per validation pair (as model_passes)")
    parser.add_argument("--validate-only", action="store_true",
                        help="validate the --init or --resume weights on data.val (RUN/val/step_*.json), train nothing")
    parser.add_argument("--val-precision", choices=("float32", "int8"), default="float32",
                        help="with --validate-only: int8 runs the attention's linear layers as the int8 programs do")


def run(args: argparse.Namespace) -> int:
    from pointdifformer_ros.training.config import load_config, replace
    from pointdifformer_ros.training.train import RunOptions, train

    cfg = load_config(args.config, args.overrides)
    cfg = replace(cfg, max_steps=args.steps, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                  num_workers=args.workers, val_passes=args.val_passes)
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, seed=args.seed)
    if args.num_points is not None:
        model = {k: v for k, v in cfg.model.items() if k != "num_points"}  # N follows preprocess
        cfg = dataclasses.replace(cfg, preprocess={**cfg.preprocess, "num_points": args.num_points}, model=model)
    if args.cache is not None:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, cache_dir=str(args.cache.resolve())))
    if args.resume is not None and not args.resume.is_file():
        raise UserError(f"--resume {args.resume}: no such checkpoint")
    if args.init is not None and not args.init.is_file():
        raise UserError(f"--init {args.init}: no such checkpoint")
    opts = RunOptions(out=args.out, resume=args.resume, device=args.device, threads=args.threads,
                      progress=not args.no_progress, prepare_only=args.prepare_only, init=args.init,
                      stop_after=args.stop_after, validate_only=args.validate_only, val_precision=args.val_precision)
    if args.val_precision != "float32" and not args.validate_only:
        raise UserError("--val-precision needs --validate-only (training runs in float32)")
    if args.validate_only and args.init is None and args.resume is None:
        raise UserError("--validate-only needs the weights: --init MODEL_OR_CHECKPOINT or --resume CHECKPOINT")
    result = train(cfg, opts)
    if not result.main:  # under torchrun only rank 0 reports
        return 0
    if args.prepare_only:
        print(f"data cache ready under {cfg.data.cache_dir or args.out / 'cache'}")
        return 0
    val = result.val or {}
    if args.validate_only:
        print(validation_summary(val))
        return 0
    line = f"trained {result.step} steps in {result.wall_s:.0f} s -> {args.out / 'checkpoints' / 'last.pt'}"
    if val:
        line += (f"; val RTE RMSE {val.get('rte_norm_rmse_cm', float('nan')):.2f} cm, "
                 f"RRE RMSE {val.get('rre_geodesic_rmse_deg', float('nan')):.3f} deg, "
                 f"recall(5deg,2m) {100 * (val.get('rr_5deg_2m') or 0):.1f} %")
    print(line)
    return 0


def validation_summary(val: dict) -> str:
    """Lines: the share within the refinement's basin (1 m, 5 deg) overall and per source, the forward bias."""
    lines = [f"{val.get('pairs')} held-out pairs: {100 * (val.get('rr_5deg_1m') or 0):.1f} % within 1 m and 5 deg, "
             f"forward bias {val.get('tx_bias_cm', float('nan')):+.1f} cm, t RMSE "
             f"{val.get('rte_norm_rmse_cm', float('nan')):.1f} cm, r RMSE {val.get('rre_geodesic_rmse_deg', float('nan')):.2f} deg"]
    for name, s in (val.get("per_source") or {}).items():
        lines.append(f"  {name}: {100 * (s.get('rr_5deg_1m') or 0):.1f} % of {s['pairs']} pairs, "
                     f"bias {s.get('tx_bias_cm', float('nan')):+.1f} cm")
    bins = val.get("tx_bias_by_motion_cm") or {}
    lines.append("  forward bias by true motion: " + ", ".join(
        f"{k} {b['tx_bias_cm']:+.0f} cm" for k, b in bins.items() if b.get("tx_bias_cm") is not None))
    return "\n".join(lines)
