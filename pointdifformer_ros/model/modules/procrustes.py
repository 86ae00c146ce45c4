"""Weighted SVD (Kabsch/Procrustes) with learnable per-correspondence weights.

Paper: x_w = (1/K') sum w^x_i x_i, y_w = (1/K') sum w^y_i y_i, M = sum (x_i - x_w)(w^M_i (y_i - y_w))^T,
M = U S V^T, R = V U^T, t = y_w - R x_w.

Choices, and why:
* The paper's weights are 3-vectors. Per-axis weights make the estimator depend on the frame the
  points are expressed in and bias it even for perfect correspondences (y_w != R x_w + t when
  w^x != w^y or weights differ per axis), so the weights here are isotropic scalars, the subset of
  the paper's parametrisation that keeps the solution exact and equivariant: one centroid weight
  shared by x and y (w^x = w^y) and one separate covariance weight w^M. Weights are normalised to
  mean 1 (the paper's 1/K' normalisation then gives a weighted mean).
* Reflection-safe: R = V diag(1, 1, det(V U^T)) U^T.
* Computed in float64. Degenerate input (identical or collinear points, zero or non-finite weights)
  makes the rotation non-unique: such samples get valid=False, R = I, t = 0, and their SVD runs on a
  fixed well-conditioned matrix so that neither the forward nor the backward pass produces NaN.
"""
from __future__ import annotations

import torch

_SAFE_M = (3.0, 2.0, 1.0)  # distinct singular values: finite SVD gradients


def weighted_procrustes(src: torch.Tensor, ref: torch.Tensor, w_centroid: torch.Tensor, w_cov: torch.Tensor,
                        rank_tol: float = 1e-5) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(R [B,3,3], t [B,3], valid [B]) minimising sum w_i |R src_i + t - ref_i|^2; outputs in src's dtype."""
    dtype = src.dtype
    x, y = src.double(), ref.double()
    wc, wm = w_centroid.double(), w_cov.double()
    # Zero out samples with non-finite input up front: a NaN that enters the arithmetic would reach
    # the gradients even through a masked output (0 * NaN = NaN).
    finite_in = (torch.isfinite(x).all(-1).all(-1) & torch.isfinite(y).all(-1).all(-1)
                 & torch.isfinite(wc).all(-1) & torch.isfinite(wm).all(-1))
    x = torch.where(finite_in[:, None, None], x, torch.zeros_like(x))
    y = torch.where(finite_in[:, None, None], y, torch.zeros_like(y))
    wc = torch.where(finite_in[:, None], wc, torch.zeros_like(wc))
    wm = torch.where(finite_in[:, None], wm, torch.zeros_like(wm))
    wc_sum, wm_sum = wc.sum(-1, keepdim=True), wm.sum(-1, keepdim=True)
    ok = finite_in & (wc_sum[:, 0] > 1e-12) & (wm_sum[:, 0] > 1e-12)
    wc = wc / wc_sum.clamp_min(1e-12)
    wm = wm / wm_sum.clamp_min(1e-12)
    xc = (wc.unsqueeze(-1) * x).sum(1)
    yc = (wc.unsqueeze(-1) * y).sum(1)
    xd, yd = x - xc.unsqueeze(1), y - yc.unsqueeze(1)
    m = xd.transpose(1, 2) @ (wm.unsqueeze(-1) * yd)  # [B, 3, 3] = sum_i x~_i (w_i y~_i)^T

    finite = torch.isfinite(m).all(dim=(1, 2)) & torch.isfinite(xc).all(-1) & torch.isfinite(yc).all(-1)
    m_clean = torch.where(finite[:, None, None], m, torch.zeros_like(m))
    sv = torch.linalg.svdvals(m_clean.detach())
    valid = ok & finite & (sv[:, 0] > 1e-18) & (sv[:, 1] > rank_tol * sv[:, 0])

    safe = torch.diag(torch.tensor(_SAFE_M, dtype=m.dtype, device=m.device)).expand_as(m)
    m_safe = torch.where(valid[:, None, None], m_clean, safe)
    u, _, vh = torch.linalg.svd(m_safe)
    v = vh.transpose(1, 2)
    det = torch.linalg.det(v @ u.transpose(1, 2))
    d = torch.ones_like(sv)
    d = torch.cat([d[:, :2], torch.sign(det).unsqueeze(-1) + (det == 0).to(det.dtype).unsqueeze(-1)], dim=-1)
    rot = v @ torch.diag_embed(d) @ u.transpose(1, 2)
    trans = yc - (rot @ xc.unsqueeze(-1)).squeeze(-1)

    eye = torch.eye(3, dtype=rot.dtype, device=rot.device).expand_as(rot)
    rot = torch.where(valid[:, None, None], rot, eye)
    trans = torch.where(valid[:, None], torch.nan_to_num(trans), torch.zeros_like(trans))
    return rot.to(dtype), trans.to(dtype), valid
