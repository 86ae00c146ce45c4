"""Training checkpoints: plain dicts of tensors and JSON-able values, saved atomically, loaded with weights_only."""
from __future__ import annotations

import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pointdifformer_ros.atomic import atomic_write
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.model.config import ModelConfig
from pointdifformer_ros.model.loss import PointDifformerLoss
from pointdifformer_ros.model.pointdifformer import PointDifformer

FORMAT = "pointdifformer-checkpoint-1"
_REQUIRED = ("format", "config", "model", "loss")


def save_checkpoint(path: str | Path, model: PointDifformer, loss: PointDifformerLoss,
                    optimizer: torch.optim.Optimizer | None = None, epoch: int = 0, step: int = 0,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write a checkpoint atomically (temp file in the same directory, then os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ckpt = {
        "format": FORMAT,
        "config": model.config.to_dict(),
        "model": model.state_dict(),
        "loss": loss.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "epoch": int(epoch),
        "step": int(step),
        "extra": dict(extra or {}),
    }
    return atomic_write(path, lambda f: torch.save(ckpt, f))


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint dict safely (weights_only=True); UserError naming the file when it is unusable."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint {path}: {'is a folder, not a file' if path.is_dir() else 'no such file'}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is not a checkpoint
        raise UserError(f"checkpoint {path}: cannot be read (not a PyTorch checkpoint: torch.save writes a zip "
                        f"archive, these {path.stat().st_size:,} bytes are none)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:  # torch's message is advice to load unsafely; name the object instead
        found = re.search(r"WeightsUnpickler error:\s*(.+?)(?:\n\n|$)", str(exc), re.S)
        what = " ".join((found.group(1) if found else type(exc).__name__).split())[:200]
        raise UserError(f"checkpoint {path}: holds more than tensors and plain values, refused ({what})") from None
    except Exception as exc:  # corrupt zip, truncated file, ...
        raise UserError(f"checkpoint {path}: cannot be read ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
    if not isinstance(ckpt, dict) or any(key not in ckpt for key in _REQUIRED):
        raise UserError(f"checkpoint {path}: not a PointDifformer checkpoint (needs keys {', '.join(_REQUIRED)})")
    if ckpt["format"] != FORMAT:
        raise UserError(f"checkpoint {path}: format {ckpt['format']!r}, expected {FORMAT!r}")
    ckpt["path"] = str(path)
    return ckpt


def build_from_checkpoint(ckpt: dict[str, Any]) -> tuple[PointDifformer, PointDifformerLoss]:
    """Model and loss with the checkpoint's config and weights (model in eval mode)."""
    where = ckpt.get("path", "checkpoint")
    config = ModelConfig.from_dict(ckpt["config"])
    model = PointDifformer(config)
    loss = PointDifformerLoss(config)
    _load_state(model, ckpt["model"], f"{where}: model")
    _load_state(loss, ckpt["loss"], f"{where}: loss")
    model.eval()
    return model, loss


def _load_state(module: nn.Module, state: Any, what: str) -> None:
    if not isinstance(state, dict):
        raise UserError(f"{what} weights are not a state dict")
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise UserError(f"{what} weights do not match the config ({str(exc).splitlines()[0][:200]})") from None
