"""The loss: the paper's L_total by default, plus the optional ground-truth correspondence terms."""
from __future__ import annotations

import math

import pytest
import torch

from pointdifformer_ros.model.loss import CorrespondenceLossConfig, PointDifformerLoss


def _case(n: int = 48, seed: int = 0):
    """src, ref = R src + t (same points, shuffled), ground truth, and the permutation."""
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(1, n, 3, generator=g) * 20 - 10
    angle = 0.1
    rot = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0],
                        [0.0, 0.0, 1.0]]).unsqueeze(0)
    trans = torch.tensor([[0.8, -0.3, 0.05]])
    perm = torch.randperm(n, generator=g)
    ref = (src @ rot.transpose(1, 2) + trans.unsqueeze(1))[:, perm]
    return src, ref, rot, trans, perm


def _output(src, ref, rot, trans, logits, ref_corr=None):
    k = src.shape[1]
    return {"rotation": rot, "translation": trans, "valid": torch.ones(1, dtype=torch.bool),
            "src_corr": src, "ref_corr": ref_corr if ref_corr is not None else ref[:, :k], "weight": torch.ones(1, k),
            "logits": logits}


def test_default_is_the_papers_loss():
    src, ref, rot, trans, perm = _case()
    out = _output(src, ref, rot, trans, torch.randn(1, 48, 48))
    base, logs = PointDifformerLoss()(out, src, ref, rot, trans)
    assert "match" not in logs and "virtual" not in logs
    on = PointDifformerLoss(correspondence=CorrespondenceLossConfig(matching_weight=1.0, virtual_weight=1.0))
    total, logs_on = on(out, src, ref, rot, trans)
    assert total.item() == pytest.approx(base.item() + logs_on["match"] + logs_on["virtual"], rel=1e-5)


def test_matching_term_prefers_the_true_correspondences():
    src, ref, rot, trans, perm = _case()
    cfg = CorrespondenceLossConfig(matching_weight=1.0, matching_sigma=0.2)
    loss = PointDifformerLoss(correspondence=cfg)
    inverse = torch.argsort(perm)  # src point i sits at ref index inverse[i]
    right = torch.full((1, 48, 48), -10.0)
    right[0, torch.arange(48), inverse] = 10.0
    wrong = right.roll(1, dims=2)
    _, good = loss(_output(src, ref, rot, trans, right), src, ref, rot, trans)
    _, bad = loss(_output(src, ref, rot, trans, wrong), src, ref, rot, trans)
    assert good["match"] < 0.01 < 5.0 < bad["match"]


def test_matching_term_ignores_points_without_a_counterpart():
    src, ref, rot, trans, perm = _case()
    far = ref.clone()
    far[:, :, 2] += 100.0  # no reference point within matching_radius of any moved source point
    cfg = CorrespondenceLossConfig(matching_weight=1.0)
    _, logs = PointDifformerLoss(correspondence=cfg)(_output(src, far, rot, trans, torch.randn(1, 48, 48)),
                                                     src, far, rot, trans)
    assert logs["match"] == 0.0


def test_virtual_term_is_the_distance_to_the_true_position():
    src, ref, rot, trans, _ = _case()
    exact = src @ rot.transpose(1, 2) + trans.unsqueeze(1)
    cfg = CorrespondenceLossConfig(virtual_weight=2.0)
    loss = PointDifformerLoss(correspondence=cfg)
    _, zero = loss(_output(src, ref, rot, trans, None, ref_corr=exact), src, ref, rot, trans)
    shifted = exact + torch.tensor([0.0, 0.3, 0.4])
    _, half = loss(_output(src, ref, rot, trans, None, ref_corr=shifted), src, ref, rot, trans)
    assert zero["virtual"] == pytest.approx(0.0, abs=1e-5)
    assert half["virtual"] == pytest.approx(2.0 * 0.5, rel=1e-5)


def test_matching_gradient_reaches_the_logits():
    src, ref, rot, trans, _ = _case()
    logits = torch.randn(1, 48, 48, requires_grad=True)
    cfg = CorrespondenceLossConfig(matching_weight=1.0)
    total, _ = PointDifformerLoss(correspondence=cfg)(_output(src, ref, rot, trans, logits), src, ref, rot, trans)
    total.backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
