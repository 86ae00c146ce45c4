"""PointDifformer (Point Cloud Diffusion Transformer), split for odometry.

``encode`` holds everything that depends on one scan (Point-Diffusion Net, HKS embedding,
self-attention, the per-scan projections of the cross-attention) and runs once per scan;
``register`` does the pairwise rest (cross-attention products, correspondences, weighted SVD).
Convention: src = current scan X, ref = previous scan Y; the result maps src into ref's frame,
ref ~ R src + t.
"""
from __future__ import annotations

import contextlib

import torch
from torch import nn

from pointdifformer_ros.model.config import ModelConfig
from pointdifformer_ros.model.modules.attention import CrossAttention, SelfAttentionHKS
from pointdifformer_ros.model.modules.correspondence import CorrespondenceWeights, attention_correspondences
from pointdifformer_ros.model.modules.edgeconv import EdgeConv, PointwiseLinear, knn_indices
from pointdifformer_ros.model.modules.ode import EdgeConvField, FeatureField, GraphODE
from pointdifformer_ros.model.modules.procrustes import weighted_procrustes

Encoded = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


class PointDiffusionNet(nn.Module):
    """F^X = F_G(X) (+) Z_f(T_f), with F_G = F_GNN_G o F_GNN_P (paper eq. "embeddingF")."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.k, self.dynamic = cfg.k, cfg.dynamic_graph
        # 3D points refinement: dZ_p/dt = f_GNN_P(Z_p), Z_p(0) = X, on the kNN graph of X.
        self.point_ode = GraphODE(EdgeConvField(3, cfg.point_dims, cfg.leaky_slope), cfg.ode_points)
        dims = [3, *cfg.dgcnn_dims]
        self.dgcnn = nn.ModuleList(EdgeConv(dims[i], dims[i + 1], batch_norm=True, slope=cfg.leaky_slope)
                                   for i in range(len(cfg.dgcnn_dims)))
        self.dgcnn_out = PointwiseLinear(sum(cfg.dgcnn_dims), cfg.feature_dim, batch_norm=True, slope=cfg.leaky_slope)
        # dZ_f/dt = f_GNN_F(Z_f), Z_f(0) = F_G(X), on the kNN graph of F_G(X) in feature space.
        self.feature_ode = GraphODE(FeatureField(cfg.feature_dim, cfg.leaky_slope), cfg.ode_features)

    def forward(self, x: torch.Tensor, feature_ode_context: contextlib.AbstractContextManager | None = None) -> torch.Tensor:
        """F^X [B, N, 2d] of (scaled) points [B, N, 3]; the feature flow runs inside feature_ode_context
        (PointDifformer passes its bf16 autocast when inference precision asks for it)."""
        z_p = self.point_ode(x, knn_indices(x, self.k))
        h, hs = z_p, []
        idx = knn_indices(z_p, self.k)
        for i, layer in enumerate(self.dgcnn):
            if i > 0 and self.dynamic:
                idx = knn_indices(h, self.k)
            h = layer(h, idx)
            hs.append(h)
        f_g = self.dgcnn_out(torch.cat(hs, dim=-1))
        idx = knn_indices(f_g, self.k)
        with feature_ode_context or contextlib.nullcontext():
            z_f = self.feature_ode(f_g, idx)
        return torch.cat([f_g, z_f.float()], dim=-1)


class HKSEmbedding(nn.Module):
    """Graph neural PDE filter on the kNN graph of the heat kernel signatures, then an FC layer."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.k = cfg.k
        width = cfg.hks.num_times
        self.ode = GraphODE(EdgeConvField(width, (cfg.hks_hidden, cfg.hks_hidden), cfg.leaky_slope), cfg.ode_hks)
        self.fc = nn.Linear(width, cfg.hks_embed_dim)

    def forward(self, hks: torch.Tensor) -> torch.Tensor:
        return self.fc(self.ode(hks, knn_indices(hks, self.k)))


class PointDifformer(nn.Module):
    """The registration network. See the module docstring for the encode/register split."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.backbone = PointDiffusionNet(config)
        self.hks_embedding = HKSEmbedding(config)
        self.self_attention = SelfAttentionHKS(config.d_model, config.heads, config.hks_embed_dim,
                                               config.hks_head_dim, config.ffn_hidden)
        self.cross_attention = CrossAttention(config.d_model, config.heads, config.ffn_hidden)
        self.weights = CorrespondenceWeights(config.d_model, config.weight_hidden)
        # Inference option, not part of the architecture: run the attention blocks (self-attention,
        # cross-attention and their FFNs: ~80 % of the FLOPs) and the 256-d feature flow's field under
        # autocast to this dtype, e.g. torch.bfloat16 on CPUs with AMX/AVX512-BF16. Coordinates, every
        # kNN graph, the correspondence logits/softmax and the SVD stay float32/float64 (bf16 logits moved
        # KITTI poses by cm; these choices move them by < 5 mm / 0.02 deg, measured); encodings are float32.
        self.attention_dtype: torch.dtype | None = None

    def _attention_autocast(self, like: torch.Tensor) -> torch.autocast:
        return torch.autocast(like.device.type, dtype=self.attention_dtype or torch.bfloat16,
                              enabled=self.attention_dtype is not None)

    def encode(self, points: torch.Tensor, hks: torch.Tensor) -> Encoded:
        """Per-scan features (F, F_s_att, Q_c, K_c, V_c), each [B, N, d_model], from points [B, N, 3] and HKS [B, N, S]."""
        feat = self.backbone(points * self.config.input_scale, self._attention_autocast(points))
        hks_embed = self.hks_embedding(hks)
        with self._attention_autocast(feat):
            s_att, s_att_n = self.self_attention(feat, hks_embed)
            q, k, v = self.cross_attention.project(s_att, s_att_n)
        return feat, s_att.float(), q.float(), k.float(), v.float()

    def register(self, src_points: torch.Tensor, src_encoded: Encoded, ref_points: torch.Tensor,
                 ref_encoded: Encoded) -> dict[str, torch.Tensor]:
        """Pose of src in ref's frame from two encodings.

        Returns rotation [B,3,3], translation [B,3], quality [B] in [0,1], valid [B] bool, and for the
        loss: src_corr [B,K',3] (x_i), ref_corr [B,K',3] (y^x_i), weight [B,K'] (covariance weights),
        logits [B,N,M] (the full correspondence attention logits).
        """
        f_x, s_x, q_x, k_x, v_x = src_encoded
        f_y, s_y, q_y, k_y, v_y = ref_encoded
        with self._attention_autocast(f_x):
            sc_x = self.cross_attention(s_x, q_x, k_y, v_y).float()
            sc_y = self.cross_attention(s_y, q_y, k_x, v_x).float()
        corr = attention_correspondences(f_x + sc_x, f_y + sc_y, src_points, ref_points, self.config.topk_ratio)
        w_centroid, w_cov = self.weights(corr)
        rotation, translation, valid = weighted_procrustes(corr.src, corr.ref, w_centroid, w_cov,
                                                           self.config.svd_rank_tol)
        residual = (corr.src @ rotation.transpose(1, 2) + translation.unsqueeze(1) - corr.ref).norm(dim=-1)
        inlier = torch.exp(-(residual / self.config.quality_scale) ** 2)
        quality = (w_cov * inlier).sum(-1) / w_cov.sum(-1).clamp_min(1e-12)
        quality = torch.where(valid, quality.clamp(0.0, 1.0), torch.zeros_like(quality))
        return {"rotation": rotation, "translation": translation, "quality": quality, "valid": valid,
                "src_corr": corr.src, "ref_corr": corr.ref, "weight": w_cov,
                "logits": corr.logits}

    def forward(self, src_points: torch.Tensor, src_hks: torch.Tensor, ref_points: torch.Tensor,
                ref_hks: torch.Tensor) -> dict[str, torch.Tensor]:
        """register(encode(src), encode(ref)).

        Both scans go through encode as one batch when their shapes match, so that in training the
        BatchNorm statistics are shared by src and ref like the running statistics used in eval
        (separate batches would let BatchNorm remove each scan's own mean, an offset invariance that
        eval mode does not have).
        """
        if src_points.shape == ref_points.shape and src_hks.shape == ref_hks.shape:
            both = self.encode(torch.cat([src_points, ref_points]), torch.cat([src_hks, ref_hks]))
            b = src_points.shape[0]
            return self.register(src_points, tuple(t[:b] for t in both), ref_points, tuple(t[b:] for t in both))
        return self.register(src_points, self.encode(src_points, src_hks), ref_points, self.encode(ref_points, ref_hks))
