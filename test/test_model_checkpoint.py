"""Model config serialisation and training checkpoints (atomic save, safe load, clear errors)."""
from __future__ import annotations

import json

import pytest
import torch

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.model.checkpoint import build_from_checkpoint, load_checkpoint, save_checkpoint
from pointdifformer_ros.model.config import ModelConfig
from pointdifformer_ros.model.loss import PointDifformerLoss
from pointdifformer_ros.model.pointdifformer import PointDifformer


def test_config_json_round_trip_and_validation():
    cfg = ModelConfig.small(num_points=96)
    data = json.loads(json.dumps(cfg.to_dict()))
    assert ModelConfig.from_dict(data) == cfg
    default = ModelConfig()
    assert (default.num_points, default.k, default.heads, default.d_model, default.topk_ratio) == (1024, 20, 4, 512, 0.75)
    assert default.ode_points.fixed_step and default.ode_features.fixed_step
    with pytest.raises(UserError, match="unknown field"):
        ModelConfig.from_dict({**data, "heds": 4})
    with pytest.raises(UserError, match="d_model"):
        ModelConfig(d_model=256)
    with pytest.raises(UserError, match="ode_features.method"):
        ModelConfig.from_dict({**data, "ode_features": {"method": "leapfrog"}})


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = ModelConfig.small(num_points=32)
    model, loss = PointDifformer(cfg), PointDifformerLoss(cfg)
    with torch.no_grad():
        loss.gamma_t.fill_(0.7)
    opt = torch.optim.Adam(list(model.parameters()) + list(loss.parameters()))
    path = save_checkpoint(tmp_path / "sub" / "ckpt.pt", model, loss, opt, epoch=3, step=42,
                           extra={"data": {"sequences": ["sim-00"], "pairs": 10}})
    assert [p.name for p in path.parent.iterdir()] == ["ckpt.pt"]  # no temp file left behind
    ckpt = load_checkpoint(path)
    assert (ckpt["epoch"], ckpt["step"], ckpt["extra"]["data"]["pairs"]) == (3, 42, 10)
    model2, loss2 = build_from_checkpoint(ckpt)
    assert not model2.training and model2.config == cfg
    assert loss2.gamma_t.item() == pytest.approx(0.7)
    model.eval()
    pts, hks = torch.randn(1, 32, 3), torch.rand(1, 32, cfg.hks.num_times)
    with torch.no_grad():
        a, b = model(pts, hks, pts + 0.1, hks), model2(pts, hks, pts + 0.1, hks)
    assert torch.equal(a["rotation"], b["rotation"]) and torch.equal(a["translation"], b["translation"])


def test_bad_checkpoints_give_user_errors(tmp_path):
    with pytest.raises(UserError, match="no such file"):
        load_checkpoint(tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"PK\x03\x04 definitely not a torch zip")
    with pytest.raises(UserError, match="corrupt.pt: cannot be read"):
        load_checkpoint(corrupt)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(UserError, match="not a PointDifformer checkpoint"):
        load_checkpoint(other)
    cfg = ModelConfig.small(num_points=32)
    good = save_checkpoint(tmp_path / "good.pt", PointDifformer(cfg), PointDifformerLoss(cfg))
    ckpt = load_checkpoint(good)
    ckpt["config"]["feature_dim"], ckpt["config"]["d_model"] = 48, 96  # config no longer matches the weights
    with pytest.raises(UserError, match="do not match the config"):
        build_from_checkpoint(ckpt)
