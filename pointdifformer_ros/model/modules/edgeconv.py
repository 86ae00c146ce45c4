"""kNN graphs and EdgeConv (DGCNN) layers, computed the cheap exact way.

EdgeConv: h_i = act(norm(max_{j in N(i)} W [x_j - x_i, x_i])). Two exact rewrites make it ~K times
cheaper than materialising the [B, N, K, 2C] edge tensor:

* W [x_j - x_i, x_i] = W1 x_j + (W2 - W1) x_i, so the matrix products run once per point and only
  the C_out-wide products are gathered over neighbours;
* in eval mode, BatchNorm is a per-channel affine map s*u + c. Folding s into W1 and W2 - W1 makes
  the remaining map u -> act(u + c) monotone non-decreasing, so the max over neighbours can be taken
  before it: max_j act(s*a_j + b_i) = act(max_j (s*a_j) + b_i), whatever the sign of s.

In training, BatchNorm needs statistics over all edges, so the edge tensor of pre-activations is
formed (still without the big matrix product).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def knn_indices(x: torch.Tensor, k: int) -> torch.Tensor:
    """Indices [B, N, k] of the k nearest neighbours (Euclidean, self included) of each row of x [B, N, C].

    A scan with fewer than k points gets all of them (k = N).
    """
    k = min(k, x.shape[1])
    sq = (x * x).sum(-1)
    # argmax of 2<x_i, x_j> - |x_j|^2 == argmin |x_i - x_j|^2 (the |x_i|^2 term is constant per row)
    score = torch.baddbmm(-sq.unsqueeze(1), x, x.transpose(1, 2), alpha=2.0)
    return blocked_topk(score, k)


def blocked_topk(score: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k largest entries of each row of score [B, N, M], exactly, in ~half topk's time.

    The columns are cut into blocks of g. If an entry is among a row's k largest, its block is among
    the k blocks with the largest maxima (otherwise k other blocks would each hold a larger entry),
    so topk over the block maxima and then over the k*g entries of the chosen blocks finds the same
    set (up to ties). torch.topk costs ~8 ns per entry scanned; this scans M/g + k*g entries per row
    instead of M, least for g ~ sqrt(M/k).
    """
    b, n, m = score.shape
    shift = max(0, round(math.log2(max(1.0, math.sqrt(m / k)))))
    g = 1 << shift
    if g < 2 or m // g < 2 * k:
        return score.topk(k, dim=-1).indices
    pad = (-m) % g
    if pad:
        score = F.pad(score, (0, pad), value=float("-inf"))
    nb = (m + pad) // g
    block_max = F.max_pool1d(score.reshape(b * n, 1, m + pad), g).view(b, n, nb)
    top_blocks = block_max.topk(k, dim=-1).indices  # [B, N, k]
    blocks = score.view(b, n, nb, g)
    cand = torch.gather(blocks, 2, top_blocks.unsqueeze(-1).expand(-1, -1, -1, g)).view(b, n, k * g)
    pick = cand.topk(k, dim=-1).indices
    return (torch.gather(top_blocks, 2, pick >> shift) << shift) + (pick & (g - 1))


def gather_neighbours(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values [B, N, C] gathered by idx [B, M, k] -> [B, M, k, C]."""
    b, n, c = values.shape
    _, m, k = idx.shape
    offset = (torch.arange(b, device=idx.device) * n).view(b, 1, 1)
    flat = (idx + offset).reshape(-1)
    return values.reshape(b * n, c).index_select(0, flat).view(b, m, k, c)


def neighbour_max(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """max_{j in N(i)} values_j -> [B, N, C]."""
    return gather_neighbours(values, idx).amax(dim=2)


class EdgeConv(nn.Module):
    """One EdgeConv layer C_in -> C_out on a given kNN graph (BatchNorm optional, LeakyReLU optional)."""

    def __init__(self, c_in: int, c_out: int, batch_norm: bool = True, activation: bool = True,
                 slope: float = 0.2):
        super().__init__()
        self.c_in, self.c_out, self.slope, self.activation = c_in, c_out, slope, activation
        # One linear map on the 2*C_in edge feature [x_j - x_i, x_i], stored as in DGCNN's 1x1 conv.
        self.weight = nn.Parameter(torch.empty(c_out, 2 * c_in))
        nn.init.kaiming_uniform_(self.weight, a=5 ** 0.5)
        self.bn = nn.BatchNorm1d(c_out) if batch_norm else None
        self.bias = None if batch_norm else nn.Parameter(torch.zeros(c_out))

    def _act(self, u: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(u, self.slope) if self.activation else u

    def forward(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        w_nbr, w_ctr = self.weight[:, : self.c_in], self.weight[:, self.c_in:]
        if self.bn is not None and self.training:
            a = x @ w_nbr.t()
            b = x @ (w_ctr - w_nbr).t()
            edges = gather_neighbours(a, idx) + b.unsqueeze(2)  # [B, N, k, C_out]
            shape = edges.shape
            edges = self.bn(edges.reshape(-1, self.c_out)).view(shape)
            return self._act(edges).amax(dim=2)
        scale, shift = self._affine()
        a = x @ (w_nbr * scale[:, None]).t()
        b = x @ ((w_ctr - w_nbr) * scale[:, None]).t() + shift
        return self._act(neighbour_max(a, idx) + b)

    def _affine(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-channel (scale, shift) of the eval-mode normalisation (identity scale without BN)."""
        if self.bn is None:
            return torch.ones_like(self.bias), self.bias
        bn = self.bn
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        return scale, bn.bias - bn.running_mean * scale


class PointwiseLinear(nn.Module):
    """Per-point linear map with optional BatchNorm + LeakyReLU (DGCNN's final 1x1 conv)."""

    def __init__(self, c_in: int, c_out: int, batch_norm: bool = True, activation: bool = True,
                 slope: float = 0.2):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=not batch_norm)
        self.bn = nn.BatchNorm1d(c_out) if batch_norm else None
        self.slope, self.activation = slope, activation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.linear(x)
        if self.bn is not None:
            shape = y.shape
            y = self.bn(y.reshape(-1, shape[-1])).view(shape)
        return F.leaky_relu(y, self.slope) if self.activation else y
