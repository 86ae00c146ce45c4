"""Unit tests of the PointDifformer building blocks (kNN/EdgeConv, ODE, attention, correspondences, SVD)."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation
from torchdiffeq import odeint

from pointdifformer_ros.model.config import ODEConfig
from pointdifformer_ros.model.modules.attention import SelfAttentionHKS, merge_heads, split_heads
from pointdifformer_ros.model.modules.correspondence import attention_correspondences, num_selected
from pointdifformer_ros.model.modules.edgeconv import EdgeConv, gather_neighbours, knn_indices
from pointdifformer_ros.model.modules.ode import EdgeConvField, FeatureField, GraphODE, fixed_grid_odeint
from pointdifformer_ros.model.modules.procrustes import weighted_procrustes


def _rigid(seed: int, angle_deg: float = 40.0) -> tuple[torch.Tensor, torch.Tensor]:
    """A rotation of angle_deg about a random axis and a random translation (float64)."""
    g = torch.Generator().manual_seed(seed)
    axis = F.normalize(torch.randn(3, generator=g, dtype=torch.float64), dim=0)
    rot = torch.tensor(Rotation.from_rotvec(axis.numpy() * math.radians(angle_deg)).as_matrix())
    return rot, torch.randn(3, generator=g, dtype=torch.float64) * 3


@pytest.mark.parametrize("n, k", [(200, 7), (1024, 20), (333, 5), (30, 20)])
def test_knn_matches_brute_force(n, k):
    x = torch.randn(2, n, 5, generator=torch.Generator().manual_seed(n))
    idx = knn_indices(x, k)
    ref = torch.cdist(x, x).argsort(dim=-1)[..., :k]
    assert idx.shape == (2, n, k)
    assert torch.equal(idx.sort(-1).values, ref.sort(-1).values)


def _edgeconv_reference(conv: EdgeConv, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Textbook EdgeConv: explicit [x_j - x_i, x_i] edge tensor, then linear, norm, act, max."""
    nbr = gather_neighbours(x, idx)
    ctr = x.unsqueeze(2).expand_as(nbr)
    edges = torch.cat([nbr - ctr, ctr], dim=-1) @ conv.weight.t()
    if conv.bn is not None:
        edges = conv.bn(edges.reshape(-1, conv.c_out)).view(edges.shape)
    else:
        edges = edges + conv.bias
    edges = F.leaky_relu(edges, conv.slope) if conv.activation else edges
    return edges.amax(dim=2)


@pytest.mark.parametrize("batch_norm", [True, False])
def test_edgeconv_fast_path_is_exact(batch_norm):
    torch.manual_seed(0)
    conv = EdgeConv(6, 12, batch_norm=batch_norm)
    if batch_norm:  # eval statistics with scales of both signs: the max/min subtlety
        with torch.no_grad():
            conv.bn.weight.copy_(torch.randn(12))
            conv.bn.bias.copy_(torch.randn(12))
            conv.bn.running_mean.copy_(torch.randn(12))
            conv.bn.running_var.copy_(torch.rand(12) + 0.5)
        assert (conv.bn.weight < 0).any() and (conv.bn.weight > 0).any()
    else:
        with torch.no_grad():
            conv.bias.copy_(torch.randn(12))
    x = torch.randn(3, 50, 6)
    idx = knn_indices(x, 9)
    conv.eval()
    torch.testing.assert_close(conv(x, idx), _edgeconv_reference(conv, x, idx), rtol=1e-5, atol=1e-5)
    if batch_norm:  # training mode: batch statistics over all edges
        conv.train()
        fast = conv(x, idx)
        torch.testing.assert_close(fast, _edgeconv_reference(conv, x, idx), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("method", ["euler", "midpoint", "rk4"])
@pytest.mark.parametrize("step", [1.0, 0.3])
def test_fixed_grid_matches_torchdiffeq(method, step):
    torch.manual_seed(0)
    field = EdgeConvField(3, (8, 8), out_init_scale=1.0)
    x = torch.randn(2, 40, 3)
    idx = knn_indices(x, 6)
    ours = fixed_grid_odeint(lambda z: field(z, idx), x, method, 1.0, step)
    t = torch.tensor([0.0, 1.0])
    theirs = odeint(lambda _t, z: field(z, idx), x, t, method=method, options={"step_size": step})[-1]
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(ours, x)  # the flow actually moved the state


def test_graph_ode_adaptive_solver_and_feature_field():
    torch.manual_seed(0)
    z0 = torch.randn(1, 30, 16)
    idx = knn_indices(z0, 5)
    fixed = GraphODE(FeatureField(16), ODEConfig("rk4", 1.0, 0.25))
    adaptive = GraphODE(fixed.field, ODEConfig("dopri5", 1.0, 1.0, rtol=1e-6, atol=1e-7))
    zf = fixed(z0, idx)
    assert zf.shape == z0.shape
    torch.testing.assert_close(adaptive(z0, idx), zf, rtol=1e-3, atol=1e-4)


def test_self_attention_hks_term_matches_explicit_formula():
    torch.manual_seed(0)
    block = SelfAttentionHKS(d_model=32, heads=4, hks_dim=6, hks_head_dim=3, ffn_hidden=16).eval()
    feat, hks = torch.randn(2, 20, 32), torch.randn(2, 20, 6)
    s_att, s_att_n = block(feat, hks)
    q, k, v = (split_heads(t, 4) for t in block.qkv(block.norm(feat)).chunk(3, -1))
    hq, hk = (split_heads(t, 4) for t in block.hks_qk(block.norm_hks(hks)).chunk(2, -1))
    logits = q @ k.transpose(-1, -2) / math.sqrt(8) + hq @ hk.transpose(-1, -2) / math.sqrt(3)
    expected = block.out(merge_heads(logits.softmax(-1) @ v)) + feat
    torch.testing.assert_close(s_att, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(s_att_n, block.ffn(expected) + expected, rtol=1e-5, atol=1e-5)


def test_attention_correspondences_recover_a_permutation():
    n = 40
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    pts_y = torch.randn(1, n, 3, dtype=torch.float64)
    pts_x = pts_y[:, perm] * 1.0
    feat_y = torch.eye(n, dtype=torch.float64).unsqueeze(0) * 200.0  # very peaked attention
    feat_x = feat_y[:, perm]
    corr = attention_correspondences(feat_x, feat_y, pts_x, pts_y, 0.75)
    assert corr.src.shape == (1, num_selected(n, 0.75), 3) == (1, 30, 3)
    torch.testing.assert_close(corr.ref, corr.src)  # y^x_i is x_i's own point
    assert torch.equal(corr.ref_index[0], perm[corr.src_index[0]])


def _random_problem(seed: int, n: int = 50):
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(2, n, 3, generator=g, dtype=torch.float64) * 5
    rot, trans = _rigid(seed)
    ref = src @ rot.T + trans
    w_c = torch.rand(2, n, generator=g, dtype=torch.float64) + 0.05
    w_m = torch.rand(2, n, generator=g, dtype=torch.float64) + 0.05
    return src, ref, rot, trans, w_c, w_m


def test_svd_recovers_known_transform_exactly():
    src, ref, rot, trans, w_c, w_m = _random_problem(0)
    r, t, valid = weighted_procrustes(src, ref, w_c, w_m)
    assert valid.all()
    torch.testing.assert_close(r, rot.expand_as(r), rtol=0, atol=1e-10)
    torch.testing.assert_close(t, trans.expand_as(t), rtol=0, atol=1e-10)
    r32, t32, _ = weighted_procrustes(src.float(), ref.float(), w_c.float(), w_m.float())
    assert r32.dtype == torch.float32
    torch.testing.assert_close(r32.double(), r, atol=1e-5, rtol=0)


def test_svd_is_equivariant_under_rigid_motion():
    g = torch.Generator().manual_seed(3)
    src = torch.randn(1, 60, 3, generator=g, dtype=torch.float64)
    ref = src + 0.1 * torch.randn(1, 60, 3, generator=g, dtype=torch.float64)  # noisy: no exact answer
    w_c, w_m = torch.rand(1, 60, generator=g, dtype=torch.float64), torch.rand(1, 60, generator=g, dtype=torch.float64)
    r0, t0, _ = weighted_procrustes(src, ref, w_c, w_m)
    a, b = _rigid(7, 70.0)
    # moving the reference: T' = A T
    r1, t1, _ = weighted_procrustes(src, ref @ a.T + b, w_c, w_m)
    torch.testing.assert_close(r1[0], a @ r0[0], atol=1e-10, rtol=0)
    torch.testing.assert_close(t1[0], a @ t0[0] + b, atol=1e-10, rtol=0)
    # moving the source: T' = T A^-1
    r2, t2, _ = weighted_procrustes(src @ a.T + b, ref, w_c, w_m)
    torch.testing.assert_close(r2[0], r0[0] @ a.T, atol=1e-10, rtol=0)
    torch.testing.assert_close(t2[0], t0[0] - r0[0] @ a.T @ b, atol=1e-10, rtol=0)


def test_svd_is_reflection_safe():
    # a mirror image: the best orthogonal map is a reflection; the result must still be a rotation
    g = torch.Generator().manual_seed(1)
    src = torch.randn(1, 30, 3, generator=g, dtype=torch.float64)
    ref = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    w = torch.ones(1, 30, dtype=torch.float64)
    r, _, valid = weighted_procrustes(src, ref, w, w)
    assert valid.all()
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(1, dtype=torch.float64))
    torch.testing.assert_close(r[0] @ r[0].T, torch.eye(3, dtype=torch.float64), atol=1e-12, rtol=0)
    # planar input (rank 2) is still valid and exact
    src, ref, rot, trans, w_c, w_m = _random_problem(4)
    src[..., 2] = 0.0
    ref = src @ rot.T + trans
    r, t, valid = weighted_procrustes(src, ref, w_c, w_m)
    assert valid.all()
    torch.testing.assert_close(r, rot.expand_as(r), atol=1e-10, rtol=0)


@pytest.mark.parametrize("case", ["identical", "collinear", "zero_weights", "nan"])
def test_svd_degenerate_input_is_flagged_without_nan(case):
    g = torch.Generator().manual_seed(2)
    n = 20
    src = torch.randn(2, n, 3, generator=g)
    w_c = torch.rand(2, n, generator=g)
    w_m = torch.rand(2, n, generator=g)
    if case == "identical":
        src[0] = torch.tensor([1.0, 2.0, 3.0])
    elif case == "collinear":
        src[0] = torch.linspace(-5, 5, n)[:, None] * torch.tensor([0.3, -0.5, 0.8])
    elif case == "zero_weights":
        w_c[0] = 0.0
    else:
        src[0, 3, 1] = float("nan")
    ref = src + torch.tensor([0.5, 0.0, 0.0])
    src.requires_grad_(True)
    w_c.requires_grad_(True)
    w_m.requires_grad_(True)
    r, t, valid = weighted_procrustes(src, ref, w_c, w_m)
    assert valid.tolist() == [False, True]
    assert torch.isfinite(r).all() and torch.isfinite(t).all()
    torch.testing.assert_close(r[0], torch.eye(3))
    (r.sum() + t.sum()).backward()
    for grad in (src.grad[1], w_c.grad, w_m.grad):
        assert torch.isfinite(grad).all()
