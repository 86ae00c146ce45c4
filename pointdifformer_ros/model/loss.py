"""The paper's L_total with learnable uncertainty weights (Kendall et al. style).

    L_point = 1/K' sum_i |R x_i + t - y^x_i|_2
    L_rt    = exp(-g_t) |t - t_gt|_2 + g_t + exp(-g_r) |R_gt^T R - I|_F + g_r
    L_total = exp(-e_p) L_point + e_p + exp(-e_rt) L_rt + e_rt

|.|_2 of the 3x3 matrix is taken as the Frobenius norm. Pairs the SVD flagged invalid are left out
of the batch mean (their pose carries no gradient signal); a batch with none valid yields a zero loss
that still depends on the parameters, so backward() works.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from pointdifformer_ros.model.config import ModelConfig


class PointDifformerLoss(nn.Module):
    """L_total; gamma_t, gamma_r, eta_p, eta_rt are trained together with the network."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config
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
                "gamma_t": self.gamma_t.item(), "gamma_r": self.gamma_r.item(),
                "eta_p": self.eta_p.item(), "eta_rt": self.eta_rt.item(),
            }
        return loss, logs


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> float:
    return float(values[mask].mean()) if bool(mask.any()) else float("nan")
