"""`pointdifformer export`: a training checkpoint -> a self-contained model artifact (.pt2).

The two programs are specialised to batch 1 and N = --num-points (default: the config's):
    encode(points [1,N,3], hks [1,N,S]) -> (feat, self_att, cross_q, cross_k, cross_v)
    register(src_points, *src_encoded, ref_points, *ref_encoded) -> (rotation, translation, quality, valid)
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

import pointdifformer_ros
from pointdifformer_ros.atomic import check_output_file, jsonable
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.model.artifact import write_artifact
from pointdifformer_ros.model.config import ModelConfig
from pointdifformer_ros.model.int8 import quantize_linears
from pointdifformer_ros.model.pointdifformer import PointDifformer


class EncodeProgram(nn.Module):
    def __init__(self, model: PointDifformer):
        super().__init__()
        self.model = model

    def forward(self, points: torch.Tensor, hks: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.model.encode(points, hks)


class RegisterProgram(nn.Module):
    def __init__(self, model: PointDifformer):
        super().__init__()
        self.model = model

    def forward(self, src_points, src_feat, src_self, src_q, src_k, src_v,
                ref_points, ref_feat, ref_self, ref_q, ref_k, ref_v) -> tuple[torch.Tensor, ...]:
        out = self.model.register(src_points, (src_feat, src_self, src_q, src_k, src_v),
                                  ref_points, (ref_feat, ref_self, ref_q, ref_k, ref_v))
        return out["rotation"], out["translation"], out["quality"], out["valid"]


def example_inputs(model: PointDifformer, num_points: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A plausible scan-sized input for tracing (values do not matter, shapes do)."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-30, 30, (1, num_points, 3)).astype(np.float32)
    pts[..., 2] *= 0.1
    hks = rng.uniform(0.5, 1.5, (1, num_points, model.config.hks.num_times)).astype(np.float32)
    return torch.from_numpy(pts), torch.from_numpy(hks)


PRECISIONS = {"float32": None, "bfloat16": torch.bfloat16, "int8": None}
# The blocks whose linear layers the int8 programs quantise: the attention and its FFNs (their linear layers
# are about two thirds of the FLOPs). The backbone, the correspondence logits and weights, and the SVD stay float32.
INT8_BLOCKS = ("self_attention", "cross_attention")


def export_model(model: PointDifformer, out: str | Path, num_points: int | None = None,
                 training: dict[str, Any] | None = None, weights: str = "trained",
                 precisions: tuple[str, ...] = tuple(PRECISIONS)) -> Path:
    """Export ``model`` to ``out`` (the caller's model is not modified); returns the path written.

    float32 programs are always written; "bfloat16" adds a pair running the attention blocks and the
    feature flow under bf16 autocast (see PointDifformer.attention_dtype), which the runtime picks on
    CPUs with bf16 units; "int8" a pair running the attention blocks' linear layers in dynamic int8
    (model/int8.py), picked on other CPUs.
    """
    unknown = set(precisions) - set(PRECISIONS)
    if unknown:
        raise UserError(f"precision {sorted(unknown)}: expected one of {', '.join(PRECISIONS)}")
    precisions = tuple(p for p in PRECISIONS if p in set(precisions) | {"float32"})
    cfg = model.config
    n = int(cfg.num_points if num_points is None else num_points)
    if n < max(cfg.k, cfg.hks.num_eigenpairs + 2):
        raise UserError(f"--num-points {n} is too small for k={cfg.k} and {cfg.hks.num_eigenpairs} HKS eigenpairs")
    for name in ("ode_points", "ode_features", "ode_hks"):
        if not getattr(cfg, name).fixed_step:
            raise UserError(f"model config {name}.method={getattr(cfg, name).method!r} is adaptive; "
                            "export needs a fixed-step solver (euler, midpoint, rk4)")
    programs = {p: _export_programs(with_precision(model, p), n) for p in precisions}
    export_config = dataclasses.replace(cfg, num_points=n)
    metadata = {
        "num_points": n,
        "k": cfg.k,
        "hks_channels": cfg.hks.num_times,
        "config": export_config.to_dict(),
        "package_version": pointdifformer_ros.__version__,
        "torch_version": torch.__version__,
        "weights": weights,
        "training": training or {},
    }
    return write_artifact(out, programs, metadata)


def with_precision(model: PointDifformer, precision: str) -> PointDifformer:
    """An eval-mode copy of ``model`` set up for ``precision`` (the caller's model is left untouched).

    The parameters stay float32 for every precision: autocast casts the attention weights to bf16
    inside the bfloat16 programs (a few ms per scan at most, not resolvable in ``bench``), so all
    programs hold byte-identical weights that the artifact stores once (stored bf16 copies of the
    attention weights would add 6 MB and push the released file over 20 MB).
    """
    model = copy.deepcopy(model).eval()
    model.attention_dtype = PRECISIONS[precision]
    return quantize_linears(model, INT8_BLOCKS) if precision == "int8" else model


def _export_programs(model: PointDifformer, n: int) -> tuple[torch.export.ExportedProgram, torch.export.ExportedProgram]:
    pts, hks = example_inputs(model, n, seed=0)
    pts_ref, hks_ref = example_inputs(model, n, seed=1)
    with torch.no_grad():
        encode_ep = torch.export.export(EncodeProgram(model), (pts, hks))
        # distinct tensors for src and ref: export would otherwise treat aliased inputs as one input
        src_enc, ref_enc = model.encode(pts, hks), model.encode(pts_ref, hks_ref)
        register_ep = torch.export.export(RegisterProgram(model), (pts, *src_enc, pts_ref, *ref_enc))
    return encode_ep, register_ep


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, type=Path,
                        help="training checkpoint (.pt), or an exported model (.pt2) to export again")
    parser.add_argument("--out", required=True, type=Path, help="model artifact to write (.pt2)")
    parser.add_argument("--num-points", type=int, default=None,
                        help="N the artifact is specialised to (default: the checkpoint's config)")
    parser.add_argument("--no-bfloat16", action="store_true",
                        help="leave out the bfloat16-attention programs (~3x faster attention on CPUs with "
                             "AMX/AVX512-BF16, picked there at load time)")
    parser.add_argument("--no-int8", action="store_true",
                        help="leave out the int8 programs (the attention's linear layers in dynamic int8, "
                             "~2.5x faster products on CPUs without bf16 units, picked there at load time)")


def artifact_weights(path: str | Path) -> dict[str, Any]:
    """The network weights and metadata of an exported model (validated and loaded by model.artifact,
    no unpickling): {"config", "model" (state dict), "metadata"}. Its encode program holds every network
    weight and BatchNorm statistic."""
    from pointdifformer_ros.model.artifact import load_artifact

    artifact = load_artifact(path, precision="float32")
    prefix = "model."
    state = {k[len(prefix):]: v.detach().clone() for k, v in artifact.encode.state_dict().items()
             if k.startswith(prefix)}
    return {"config": artifact.metadata["config"], "model": state, "metadata": artifact.metadata}


def run(args: argparse.Namespace) -> int:
    from pointdifformer_ros.model.checkpoint import build_from_checkpoint, load_checkpoint

    check_output_file(args.out, ".pt2")  # before the minutes of export
    if args.num_points is not None and args.num_points < 1:
        raise UserError(f"--num-points must be >= 1, got {args.num_points}")
    if args.checkpoint.suffix == ".pt2":  # re-export a model, e.g. to add the int8 programs to an older file
        found = artifact_weights(args.checkpoint)
        model = PointDifformer(ModelConfig.from_dict(found["config"]))
        model.load_state_dict(found["model"])
        training, weights = found["metadata"].get("training", {}), found["metadata"].get("weights", "trained")
    else:
        ckpt = load_checkpoint(args.checkpoint)
        model, _ = build_from_checkpoint(ckpt)
        training = jsonable({"checkpoint": Path(args.checkpoint).name, "epoch": ckpt.get("epoch"),
                             "step": ckpt.get("step"), **(ckpt.get("extra") or {})}, unknown="drop")
        weights = "trained"
    left_out = {"bfloat16"} if args.no_bfloat16 else set()
    left_out |= {"int8"} if args.no_int8 else set()
    precisions = tuple(p for p in PRECISIONS if p not in left_out)
    path = export_model(model.eval(), args.out, args.num_points, training=training, weights=weights,
                        precisions=precisions)
    print(f"wrote {path} (N={args.num_points or model.config.num_points}, programs {'+'.join(precisions)}, "
          f"{path.stat().st_size / 1e6:.1f} MB)")
    return 0
