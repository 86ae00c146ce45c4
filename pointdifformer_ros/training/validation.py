"""Validation: the replay tool's relative-motion metrics on held-out pairs, gathered over ranks."""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from pointdifformer_ros.evaluation.metrics import pair_errors, pair_metrics
from pointdifformer_ros.training import ddp
from pointdifformer_ros.training.data import PairDataset

# The metrics written to train_log.csv as val_<key> (the per-source ones go to RUN_DIR/val/*.json).
VAL_KEYS = ("rte_rmse_cm", "rre_rmse_deg", "rte_norm_rmse_cm", "rre_geodesic_rmse_deg",
            "rte_mae_cm", "rre_mae_deg", "rr_5deg_2m", "rr_1deg_0p3m")


@torch.no_grad()
def validate(module: torch.nn.Module, loader: DataLoader, device: torch.device, info: ddp.DistInfo,
             names: list[str], pair_source: np.ndarray, progress: bool = False) -> dict[str, Any]:
    """Relative-motion metrics (the replay tool's) on the validation pairs, gathered over ranks."""
    was_training = module.training
    module.eval()
    keys, est, gt, losses = [], [], [], []
    batches = loader
    if progress:
        from tqdm import tqdm

        batches = tqdm(loader, desc="validate", unit="batch", leave=False, dynamic_ncols=True)
    for idx, batch in batches:
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        loss, _, out = module(batch)
        b = len(idx)
        e = torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
        e[:, :3, :3], e[:, :3, 3] = out["rotation"].double().cpu(), out["translation"].double().cpu()
        g = torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
        g[:, :3, :3], g[:, :3, 3] = batch["rotation"].double().cpu(), batch["translation"].double().cpu()
        keys.append(idx.numpy())
        est.append(e.numpy())
        gt.append(g.numpy())
        losses.append(np.full(b, float(loss)))
    module.train(was_training)
    local = [np.concatenate(x) if x else np.zeros((0,) + shape) for x, shape in
             ((keys, ()), (est, (4, 4)), (gt, (4, 4)), (losses, ()))]
    gathered = ddp.all_gather_objects(local, info)
    k, e, g, lo = (np.concatenate([part[i] for part in gathered]) for i in range(4))
    order = np.argsort(k, kind="stable")
    k, e, g, lo = k[order], e[order], g[order], lo[order]
    result: dict[str, Any] = {"pairs": int(len(k)), "loss": float(lo.mean()) if len(lo) else None}
    result.update(pair_metrics(pair_errors(e, g)))
    per_source = {}
    for si, name in enumerate(names):
        sel = pair_source[k] == si
        if sel.any():
            per_source[name] = {"pairs": int(sel.sum()), **pair_metrics(pair_errors(e[sel], g[sel]))}
    result["per_source"] = per_source
    return result


class IndexedDataset(torch.utils.data.Dataset):
    """Validation items with their index, so results can be gathered in order across ranks."""

    def __init__(self, base: PairDataset):
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> tuple[int, dict[str, torch.Tensor]]:
        return i, self.base[i]


def val_score(val: dict[str, Any]) -> float:
    """Lower is better: translation and rotation RMSE relative to the release bar (20 cm, 0.5°)."""
    t, r = val.get("rte_norm_rmse_cm"), val.get("rre_geodesic_rmse_deg")
    if t is None or r is None:
        return math.inf
    return t / 20.0 + r / 0.5
