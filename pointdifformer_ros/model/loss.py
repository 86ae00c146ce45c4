"""The paper's L_total with learnable uncertainty weights (Kendall et al. style).

    L_point = 1/K' sum_i |R x_i + t - y^x_i|_2
    L_rt    = exp(-g_t) |t - t_gt|_2 + g_t + exp(-g_r) |R_gt^T R - I|_F + g_r
    L_total = exp(-e_p) L_point + e_p + exp(-e_rt) L_rt + e_rt

|.|_2 of the 3x3 matrix is taken as the Frobenius norm.

Two optional ground-truth correspondence terms (not in the paper; off by default) supervise the
matching directly. L_total alone reaches the features only through the SVD's pose, and a short
training run then learns a motion prior instead of matching (the step-3000 model of the first release:
forward bias +55 cm per pair and correlation 0.29 with the true motion on the held-out sequence of
MODEL_CARD.md):

    L_match   = cross-entropy of softmax_j(logits_ij) against q_ij ~ exp(-|R_gt x_i + t_gt - y_j|^2 / s^2),
                over source points with a reference point within ``matching_radius``
    L_virtual = 1/K' sum_i |R_gt x_i + t_gt - y^x_i|_2

L = L_total + matching_weight L_match + virtual_weight L_virtual. Pairs the SVD flagged invalid are left out
of the batch mean (their pose carries no gradient signal); a batch with none valid yields a zero loss
that still depends on the parameters, so backward() works.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from pointdifformer_ros.model.config import ModelConfig


@dataclass(frozen=True)
class CorrespondenceLossConfig:
    """Weights and scales (metres) of the ground-truth correspondence terms; 0 weights: the paper's loss."""

    matching_weight: float = 0.0
    matching_sigma: float = 0.5
    matching_radius: float = 1.5
    virtual_weight: float = 0.0


class PointDifformerLoss(nn.Module):
    """L_total (+ the optional correspondence terms); gamma_t, gamma_r, eta_p, eta_rt are trained with the network."""

    def __init__(self, config: ModelConfig | None = None, correspondence: CorrespondenceLossConfig | None = None):
        super().__init__()
        self.config = config
        self.correspondence = correspondence or CorrespondenceLossConfig()
        self.gamma_t = nn.Parameter(torch.zeros(()))
        self.gamma_r = nn.Parameter(torch.zeros(()))
        self.eta_p = nn.Parameter(torch.zeros(()))
        self.eta_rt = nn.Parameter(torch.zeros(()))

    def forward(self, output: dict[str, torch.Tensor], src_points: torch.Tensor, ref_points: torch.Tensor,
                rotation_gt: torch.Tensor, translation_gt: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """(loss, logs) for a batch; rotation_gt [B,3,3], translation_gt [B,3] map src into ref's frame."""
        rot, trans, valid = output["rotation"], output["translation"], output["valid"]
        src_corr, ref_corr = output["src_corr"], output["ref_corr"]
        rotation_gt = rotation_gt.to(rot.dtype)
        translation_gt = translation_gt.to(trans.dtype)

        point = (src_corr @ rot.transpose(1, 2) + trans.unsqueeze(1) - ref_corr).norm(dim=-1).mean(-1)
        t_err = (trans - translation_gt).norm(dim=-1)
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        r_err = (rotation_gt.transpose(1, 2) @ rot - eye).flatten(1).norm(dim=-1)
        l_rt = torch.exp(-self.gamma_t) * t_err + self.gamma_t + torch.exp(-self.gamma_r) * r_err + self.gamma_r
        total = torch.exp(-self.eta_p) * point + self.eta_p + torch.exp(-self.eta_rt) * l_rt + self.eta_rt
        aux = self._correspondence_terms(output, src_points, ref_points, rotation_gt, translation_gt)
        for value in aux.values():
            total = total + value

        weight = valid.to(total.dtype)
        count = weight.sum()
        loss = (torch.where(valid, total, torch.zeros_like(total)) * weight).sum() / count.clamp_min(1.0)
        if count == 0:  # keep the graph connected to every loss parameter
            loss = loss + 0.0 * (self.gamma_t + self.gamma_r + self.eta_p + self.eta_rt)

        with torch.no_grad():
            angle = torch.acos(((torch.diagonal(rotation_gt.transpose(1, 2) @ rot, dim1=1, dim2=2).sum(-1) - 1) / 2)
                               .clamp(-1.0, 1.0))
            mask = valid
            logs = {
                "loss": float(loss),
                "point": _masked_mean(point, mask),
                "rt": _masked_mean(l_rt, mask),
                "trans_err_m": _masked_mean(t_err, mask),
                "rot_err_deg": _masked_mean(angle, mask) * 180.0 / math.pi,
                "valid_frac": float(weight.mean()),
                **{name: _masked_mean(value, mask) for name, value in aux.items()},
                "gamma_t": self.gamma_t.item(), "gamma_r": self.gamma_r.item(),
                "eta_p": self.eta_p.item(), "eta_rt": self.eta_rt.item(),
            }
        return loss, logs

    def _correspondence_terms(self, output: dict[str, torch.Tensor], src_points: torch.Tensor,
                              ref_points: torch.Tensor, rotation_gt: torch.Tensor,
                              translation_gt: torch.Tensor) -> dict[str, torch.Tensor]:
        """Weighted per-pair L_match and L_virtual, [B] each, for the enabled terms."""
        cfg = self.correspondence
        terms: dict[str, torch.Tensor] = {}
        rot_gt = rotation_gt.to(src_points.dtype)
        t_gt = translation_gt.to(src_points.dtype).unsqueeze(1)
        if cfg.matching_weight > 0:
            logits = output["logits"].float()
            with torch.no_grad():
                moved = src_points @ rot_gt.transpose(1, 2) + t_gt
                d2 = torch.cdist(moved, ref_points.to(moved.dtype)).square()
                target = torch.softmax(-d2 / cfg.matching_sigma**2, dim=-1)
                overlap = (d2.min(dim=-1).values <= cfg.matching_radius**2).to(logits.dtype)
            ce = -(target * torch.log_softmax(logits, dim=-1)).sum(-1)
            match = (ce * overlap).sum(-1) / overlap.sum(-1).clamp_min(1.0)
            terms["match"] = cfg.matching_weight * match
        if cfg.virtual_weight > 0:
            src_corr, ref_corr = output["src_corr"], output["ref_corr"]
            moved = src_corr @ rot_gt.to(src_corr.dtype).transpose(1, 2) + t_gt.to(src_corr.dtype)
            terms["virtual"] = cfg.virtual_weight * (moved - ref_corr).norm(dim=-1).mean(-1)
        return terms


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> float:
    return float(values[mask].mean()) if bool(mask.any()) else float("nan")
