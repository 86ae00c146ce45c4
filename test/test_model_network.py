"""The composed PointDifformer: contracts, invariances, gradients, and learning end to end."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pointdifformer_ros.model.config import ModelConfig
from pointdifformer_ros.model.hks import heat_kernel_signature
from pointdifformer_ros.model.loss import PointDifformerLoss
from pointdifformer_ros.model.pointdifformer import PointDifformer


def _pairs(cfg: ModelConfig, count: int, n: int, seed: int = 0):
    """Synthetic pairs: ref = R src + t exactly (same points, shuffled), small yaw + translation."""
    rng = np.random.default_rng(seed)
    src, ref, rots, trans = [], [], [], []
    for _ in range(count):
        x = rng.uniform(-10, 10, (n, 3)).astype(np.float32)
        x[:, 2] *= 0.2
        r = Rotation.from_euler("zyx", [rng.uniform(-5, 5), rng.uniform(-1, 1), 0], degrees=True).as_matrix()
        t = rng.uniform(-1, 1, 3)
        y = (x @ r.T + t).astype(np.float32)[rng.permutation(n)]
        src.append(x), ref.append(y), rots.append(r), trans.append(t)
    src_t, ref_t = torch.tensor(np.stack(src)), torch.tensor(np.stack(ref))
    hks = lambda pts: torch.tensor(np.stack([heat_kernel_signature(p, cfg) for p in pts.numpy()]))
    return (src_t, hks(src_t), ref_t, hks(ref_t), torch.tensor(np.stack(rots), dtype=torch.float32),
            torch.tensor(np.stack(trans), dtype=torch.float32))


@pytest.fixture(scope="module")
def small():
    torch.manual_seed(0)
    cfg = ModelConfig.small(num_points=64)
    return cfg, PointDifformer(cfg).eval(), _pairs(cfg, 2, 64)


def test_shapes_and_dtypes(small):
    cfg, model, (src, hs, ref, hr, _, _) = small
    with torch.no_grad():
        enc = model.encode(src, hs)
        assert all(t.shape == (2, 64, cfg.d_model) and t.dtype == torch.float32 for t in enc)
        out = model.register(src, enc, ref, model.encode(ref, hr))
    k = round(cfg.topk_ratio * 64)
    assert out["rotation"].shape == (2, 3, 3) and out["rotation"].dtype == torch.float32
    assert out["translation"].shape == (2, 3)
    assert out["quality"].shape == (2,) and ((out["quality"] >= 0) & (out["quality"] <= 1)).all()
    assert out["valid"].dtype == torch.bool and out["valid"].all()
    assert out["src_corr"].shape == out["ref_corr"].shape == (2, k, 3)
    rot = out["rotation"].double()
    torch.testing.assert_close(rot @ rot.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(2, 3, 3),
                               atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(rot), torch.ones(2, dtype=torch.float64), atol=1e-5)


def test_forward_equals_encode_then_register_and_any_n(small):
    cfg, model, (src, hs, ref, hr, _, _) = small
    with torch.no_grad():
        a = model(src, hs, ref, hr)
        b = model.register(src, model.encode(src, hs), ref, model.encode(ref, hr))
        # a different N from the config's works in eager mode
        c = model(src[:, :48], hs[:, :48], ref[:, :40], hr[:, :40])
    torch.testing.assert_close(a["rotation"], b["rotation"], atol=1e-5, rtol=0)
    torch.testing.assert_close(a["translation"], b["translation"], atol=1e-5, rtol=0)
    assert c["src_corr"].shape == (2, 36, 3) and torch.isfinite(c["rotation"]).all()


def test_point_order_invariance_and_eval_determinism(small):
    cfg, model, (src, hs, ref, hr, _, _) = small
    g = torch.Generator().manual_seed(5)
    ps, pr = torch.randperm(64, generator=g), torch.randperm(64, generator=g)
    with torch.no_grad():
        a = model(src, hs, ref, hr)
        again = model(src, hs, ref, hr)
        b = model(src[:, ps], hs[:, ps], ref[:, pr], hr[:, pr])
    for key in ("rotation", "translation", "quality"):
        assert torch.equal(a[key], again[key])
        torch.testing.assert_close(a[key], b[key], atol=1e-4, rtol=1e-4)


def test_degenerate_scan_is_invalid_not_nan(small):
    cfg, model, (src, hs, ref, hr, _, _) = small
    same = torch.ones_like(src) * torch.tensor([2.0, -1.0, 0.5])  # every point identical
    with torch.no_grad():
        out = model(same, torch.ones_like(hs), same, torch.ones_like(hr))
    assert not out["valid"].any()
    for key in ("rotation", "translation", "quality"):
        assert torch.isfinite(out[key]).all()
    assert (out["quality"] == 0).all()


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    cfg = ModelConfig.small(num_points=32)
    model, loss_fn = PointDifformer(cfg).train(), PointDifformerLoss(cfg)
    src, hs, ref, hr, rot, trans = _pairs(cfg, 2, 32, seed=1)
    loss, logs = loss_fn(model(src, hs, ref, hr), src, ref, rot, trans)
    loss.backward()
    assert math.isfinite(logs["loss"]) and logs["valid_frac"] == 1.0
    named = list(model.named_parameters()) + [(f"loss.{n}", p) for n, p in loss_fn.named_parameters()]
    missing = [n for n, p in named if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
    assert not missing, f"no gradient for {missing}"
    assert {n for n, _ in loss_fn.named_parameters()} == {"gamma_t", "gamma_r", "eta_p", "eta_rt"}


def test_small_model_overfits_a_handful_of_pairs():
    """Learning works end to end: < 1 cm and < 0.1 deg on the training pairs, in eval mode."""
    torch.manual_seed(0)
    cfg = ModelConfig.small(num_points=64)
    model, loss_fn = PointDifformer(cfg), PointDifformerLoss(cfg)
    src, hs, ref, hr, rot, trans = _pairs(cfg, 4, 64)
    params = list(model.parameters()) + list(loss_fn.parameters())
    steps = 250
    opt = torch.optim.Adam(params, lr=3e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps, pct_start=0.1)
    before = {n: p.detach().clone() for n, p in loss_fn.named_parameters()}
    model.train()
    for _ in range(steps):
        loss, _ = loss_fn(model(src, hs, ref, hr), src, ref, rot, trans)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    model.eval()
    with torch.no_grad():
        out = model(src, hs, ref, hr)
    t_err = (out["translation"] - trans).norm(dim=-1)
    cos = ((torch.diagonal(rot.transpose(1, 2).double() @ out["rotation"].double(), dim1=1, dim2=2).sum(-1) - 1) / 2)
    r_err = torch.rad2deg(torch.acos(cos.clamp(-1, 1)))
    assert out["valid"].all()
    assert t_err.max() < 0.01, t_err
    assert r_err.max() < 0.1, r_err
    assert all(not torch.equal(before[n], p) for n, p in loss_fn.named_parameters())  # gamma/eta trained
