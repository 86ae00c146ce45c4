"""Validation with two sets of weights: the first COARSE passes with the run's weights, the later ones
with FINE weights (a question for the model card: do the last passes decide the share within 1 m / 5 deg?).

It is ``pointdifformer train ... --validate-only`` with ``training.validation.iterate_passes`` replaced:

    FINE=pointdifformer_ros/models/pointdifformer.pt2 COARSE=1 .venv/bin/python scripts/cascade_passes.py \
        train --config config/train_global_hdl64.yaml --out val_cascade --resume RUN5/checkpoints/best.pt \
        --validate-only --val-passes 5
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import torch

from pointdifformer_ros.cli import main
from pointdifformer_ros.model.config import ModelConfig
from pointdifformer_ros.model.pointdifformer import PointDifformer
from pointdifformer_ros.training import validation
from pointdifformer_ros.training.train import load_init_weights


def fine_model(path: Path) -> torch.nn.Module:
    weights = load_init_weights(path)
    model = PointDifformer(ModelConfig.from_dict(weights["config"]))
    model.load_state_dict(weights["model"])
    return model.eval()


def cascade(fine: torch.nn.Module, coarse_passes: int):
    """An ``iterate_passes`` whose passes from ``coarse_passes`` on run ``fine``."""

    def iterate_passes(model, batch, first, passes):
        rotation, translation = first["rotation"], first["translation"]
        encoded = {}
        for i in range(1, passes):
            m = model if i < coarse_passes else fine
            if id(m) not in encoded:
                encoded[id(m)] = m.encode(batch["ref_points"], batch["ref_hks"])
            moved = batch["src_points"] @ rotation.transpose(1, 2) + translation.unsqueeze(1)
            out = m.register(moved, m.encode(moved, batch["src_hks"]), batch["ref_points"], encoded[id(m)])
            ok = out["valid"].view(-1, 1)
            rotation = torch.where(ok.unsqueeze(-1), out["rotation"] @ rotation, rotation)
            step = (out["rotation"] @ translation.unsqueeze(-1)).squeeze(-1) + out["translation"]
            translation = torch.where(ok, step, translation)
        return rotation, translation

    return iterate_passes


if __name__ == "__main__":
    validation.iterate_passes = cascade(fine_model(Path(os.environ["FINE"])), int(os.environ.get("COARSE", "1")))
    sys.exit(main(sys.argv[1:]))
