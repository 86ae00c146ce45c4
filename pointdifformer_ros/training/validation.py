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
            "rte_mae_cm", "rre_mae_deg", "rr_5deg_2m", "rr_1deg_0p3m", "rr_5deg_1m", "tx_bias_cm")
# Bins of the true ground-plane motion per pair (m; at 10 Hz, gap-1 pairs: speed / 10) for the forward bias.
MOTION_BINS_M = (0.0, 0.5, 1.0, 2.0, 4.0, 7.0, math.inf)


@torch.no_grad()
def validate(module: torch.nn.Module, loader: DataLoader, device: torch.device, info: ddp.DistInfo,
             names: list[str], pair_source: np.ndarray, progress: bool = False, passes: int = 1) -> dict[str, Any]:
    """Relative-motion metrics (the replay tool's) on the validation pairs, gathered over ranks; with
    ``passes`` > 1 each further pass registers the source moved by the estimate so far (the pipeline's
    ``model_passes``; the loss is the first pass's)."""
    modes = [(m, m.training) for m in module.modules()]  # each layer's, e.g. a frozen BatchNorm's eval
    module.eval()
    keys, est, gt, losses = [], [], [], []
    batches = loader
    if progress:
        from tqdm import tqdm

        batches = tqdm(loader, desc="validate", unit="batch", leave=False, dynamic_ncols=True)
    for idx, batch in batches:
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        loss, _, out = module(batch)
        rotation, translation = iterate_passes(module.model, batch, out, passes)
        b = len(idx)
        e = torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
        e[:, :3, :3], e[:, :3, 3] = rotation.double().cpu(), translation.double().cpu()
        g = torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
        g[:, :3, :3], g[:, :3, 3] = batch["rotation"].double().cpu(), batch["translation"].double().cpu()
        keys.append(idx.numpy())
        est.append(e.numpy())
        gt.append(g.numpy())
        losses.append(np.full(b, float(loss)))
    for m, training in modes:
        m.train(training)
    local = [np.concatenate(x) if x else np.zeros((0,) + shape) for x, shape in
             ((keys, ()), (est, (4, 4)), (gt, (4, 4)), (losses, ()))]
    gathered = ddp.all_gather_objects(local, info)
    k, e, g, lo = (np.concatenate([part[i] for part in gathered]) for i in range(4))
    order = np.argsort(k, kind="stable")
    k, e, g, lo = k[order], e[order], g[order], lo[order]
    result: dict[str, Any] = {"pairs": int(len(k)), "loss": float(lo.mean()) if len(lo) else None}
    result.update(global_metrics(e, g))
    result["tx_bias_by_motion_cm"] = motion_bias(e, g)
    # Pairs of two different scans (the frame-gap pairs; the rest pair two samplings of one scan): the
    # cross-viewpoint matching that real consecutive scans ask for, and where a forward bias shows.
    base = getattr(loader.dataset, "base", None)
    if isinstance(base, PairDataset):
        sel = k < len(base.pairs)
        result["two_scans"] = {"pairs": int(sel.sum()), **global_metrics(e[sel], g[sel]),
                               "tx_bias_by_motion_cm": motion_bias(e[sel], g[sel])}
    per_source = {}
    for si, name in enumerate(names):
        sel = pair_source[k] == si
        if sel.any():
            per_source[name] = {"pairs": int(sel.sum()), **global_metrics(e[sel], g[sel])}
    result["per_source"] = per_source
    return result


def iterate_passes(model: torch.nn.Module, batch: dict[str, torch.Tensor], first: dict[str, torch.Tensor],
                   passes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(rotation [B,3,3], translation [B,3]) after ``passes`` passes, starting from the first pass's output;
    a pair whose further pass is invalid keeps its estimate (as registration.register_passes)."""
    rotation, translation = first["rotation"], first["translation"]
    ref_encoded = model.encode(batch["ref_points"], batch["ref_hks"]) if passes > 1 else None
    for _ in range(passes - 1):
        moved = batch["src_points"] @ rotation.transpose(1, 2) + translation.unsqueeze(1)
        out = model.register(moved, model.encode(moved, batch["src_hks"]), batch["ref_points"], ref_encoded)
        ok = out["valid"].view(-1, 1)
        rotation = torch.where(ok.unsqueeze(-1), out["rotation"] @ rotation, rotation)
        translation = torch.where(ok, (out["rotation"] @ translation.unsqueeze(-1)).squeeze(-1) + out["translation"],
                                  translation)
    return rotation, translation


def global_metrics(est: np.ndarray, gt: np.ndarray) -> dict[str, Any]:
    """pair_metrics plus the global registrar's: share within the refinement's basin (1 m and 5 deg,
    ``rr_5deg_1m``) and the signed forward-translation bias ``tx_bias_cm``."""
    errors = pair_errors(est, gt)
    out = pair_metrics(errors)
    out["rr_5deg_1m"] = float(np.mean((errors.rre_deg < 5.0) & (errors.rte_m < 1.0))) if len(errors) else None
    out["tx_bias_cm"] = float(100.0 * errors.translation_m[:, 0].mean()) if len(errors) else None
    return out


def motion_bias(est: np.ndarray, gt: np.ndarray) -> dict[str, dict[str, Any]]:
    """Per MOTION_BINS_M bin of true ground-plane motion: pairs and mean signed forward error (cm)."""
    moved = np.linalg.norm(gt[:, :2, 3], axis=1)
    err = 100.0 * (est[:, 0, 3] - gt[:, 0, 3])
    out = {}
    for lo, hi in zip(MOTION_BINS_M[:-1], MOTION_BINS_M[1:]):
        sel = (moved >= lo) & (moved < hi)
        out[f"{lo:g}-{hi:g}m"] = {"pairs": int(sel.sum()), "tx_bias_cm": float(err[sel].mean()) if sel.any() else None}
    return out


class IndexedDataset(torch.utils.data.Dataset):
    """Validation items with their index, so results can be gathered in order across ranks."""

    def __init__(self, base: PairDataset):
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> tuple[int, dict[str, torch.Tensor]]:
        return i, self.base[i]


def val_score(val: dict[str, Any], select: str = "rmse") -> float:
    """Lower is better. "rmse": translation and rotation RMSE relative to the release bar (20 cm, 0.5°);
    "basin": the share of pairs outside the refinement's basin, ties broken by that RMSE score."""
    t, r = val.get("rte_norm_rmse_cm"), val.get("rre_geodesic_rmse_deg")
    if select == "basin" and val.get("rr_5deg_1m") is not None and t is not None and r is not None:
        return 1.0 - val["rr_5deg_1m"] + 1e-6 * (t / 20.0 + r / 0.5)
    if t is None or r is None:
        return math.inf
    return t / 20.0 + r / 0.5
