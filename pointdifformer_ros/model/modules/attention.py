"""Self-attention with the additive heat-kernel term, cross-attention and the FFN of the paper.

Notation follows the paper's "Self-Cross Attention Embedding Based on Heat Kernel Signature":

    F_s_att(F)    = W^S [softmax(Q K^T / sqrt(d_S) + Q_H K_H^T / sqrt(d_H)) V]_heads + F
    F_s_att_n(F)  = FFN(F_s_att) + F_s_att
    F_c_att^X     = W^C [softmax(Q_c^X K_c^Y^T / sqrt(d_C)) V_c^Y]_heads
                    with Q_c^X from norm(F_s_att^X), K_c^Y, V_c^Y from norm(F_s_att_n^Y)
    F_sc^X        = norm(FFN(F_s_att^X + F_c_att^X) + F_s_att^X + F_c_att^X)

Everything up to and including Q_c, K_c, V_c depends on one scan only and is computed once per scan
(:class:`SelfAttentionHKS` + :meth:`CrossAttention.project`); only the two softmax-attention products,
W^C and the final FFN run per pair. Softmax attention uses the fused
``scaled_dot_product_attention``; the HKS term enters as its additive float mask.

Choices the paper leaves open: LayerNorm is the "normalisation"; the FFN is pre-norm
Linear(LN(x)) -> ReLU -> Linear; the same cross-attention weights serve both directions.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """[B, N, H*D] -> [B, H, N, D]."""
    b, n, c = x.shape
    return x.view(b, n, heads, c // heads).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """[B, H, N, D] -> [B, N, H*D]."""
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


class FeedForward(nn.Module):
    """FFN(x) = W2 ReLU(W1 LN(x)) (the residual is added by the caller, as in the paper's equations)."""

    def __init__(self, d_model: int, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(d_model)
        self.fc1 = nn.Linear(d_model, hidden)
        self.fc2 = nn.Linear(hidden, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.relu(self.fc1(self.norm(x))))


class SelfAttentionHKS(nn.Module):
    """F_s_att(F) with the heat kernel embedding's additive logits; returns (F_s_att, F_s_att_n)."""

    def __init__(self, d_model: int, heads: int, hks_dim: int, hks_head_dim: int, ffn_hidden: int):
        super().__init__()
        self.heads, self.d_head, self.hks_head_dim = heads, d_model // heads, hks_head_dim
        self.norm = nn.LayerNorm(d_model)
        self.norm_hks = nn.LayerNorm(hks_dim)
        self.qkv = nn.Linear(d_model, 3 * d_model)  # W^SQ, W^SK, W^SV for all heads
        self.hks_qk = nn.Linear(hks_dim, 2 * heads * hks_head_dim)  # W^HQ, W^HK
        self.out = nn.Linear(d_model, d_model)  # W^S
        self.ffn = FeedForward(d_model, ffn_hidden)

    def forward(self, feat: torch.Tensor, hks_embed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q, k, v = (split_heads(t, self.heads) for t in self.qkv(self.norm(feat)).chunk(3, dim=-1))
        hq, hk = (split_heads(t, self.heads) for t in self.hks_qk(self.norm_hks(hks_embed)).chunk(2, dim=-1))
        bias = (hq * self.hks_head_dim**-0.5) @ hk.transpose(-1, -2)  # [B, H, N, N]
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # scale 1/sqrt(d_S) by default
        s_att = self.out(merge_heads(att)) + feat
        return s_att, self.ffn(s_att) + s_att


class CrossAttention(nn.Module):
    """F_c_att and the per-pair tail of the self-cross block."""

    def __init__(self, d_model: int, heads: int, ffn_hidden: int):
        super().__init__()
        self.heads = heads
        self.norm_q = nn.LayerNorm(d_model)
        self.norm_kv = nn.LayerNorm(d_model)
        self.q = nn.Linear(d_model, d_model)  # W^CQ
        self.kv = nn.Linear(d_model, 2 * d_model)  # W^CK, W^CV
        self.out = nn.Linear(d_model, d_model)  # W^C
        self.ffn = FeedForward(d_model, ffn_hidden)
        self.norm_out = nn.LayerNorm(d_model)

    def project(self, s_att: torch.Tensor, s_att_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-scan part: (Q_c from this scan as the query side, K_c, V_c as the key/value side)."""
        q = self.q(self.norm_q(s_att))
        k, v = self.kv(self.norm_kv(s_att_n)).chunk(2, dim=-1)
        return q, k, v

    def forward(self, s_att: torch.Tensor, q: torch.Tensor, k_other: torch.Tensor, v_other: torch.Tensor) -> torch.Tensor:
        """F_sc of one scan given its cached (F_s_att, Q_c) and the other scan's (K_c, V_c)."""
        att = F.scaled_dot_product_attention(split_heads(q, self.heads), split_heads(k_other, self.heads),
                                             split_heads(v_other, self.heads))
        sc_att = s_att + self.out(merge_heads(att))
        return self.norm_out(self.ffn(sc_att) + sc_att)
