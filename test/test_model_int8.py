"""The int8 precision: the linear op, the swap, the exported programs and when ``auto`` picks them."""
from __future__ import annotations

import gc

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from pointdifformer_ros.cli import main as cli_main
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.model import artifact, int8, runtime
from pointdifformer_ros.model.artifact import choose_precision, read_metadata
from pointdifformer_ros.model.config import ModelConfig
from pointdifformer_ros.model.export import INT8_BLOCKS, export_model
from pointdifformer_ros.model.pointdifformer import PointDifformer

pytestmark = pytest.mark.skipif(not int8.int8_supported(), reason="this torch build lacks the x86 int8 kernels")
N = 128


def test_linear_int8_is_a_quantised_linear():
    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(2, 300, 256, generator=g), torch.randn(128, 256, generator=g) * 0.05, torch.randn(128, generator=g)
    exact = F.linear(x, w, b)
    out = int8.linear_int8(x, w, b)
    assert out.shape == exact.shape and out.dtype == torch.float32
    error = (out - exact).abs().max() / exact.abs().max()
    assert 1e-5 < error < 0.02  # really int8 arithmetic (not float32), and close to it


def test_packed_weights_follow_the_parameter():
    g = torch.Generator().manual_seed(1)
    lin = nn.Linear(64, 32)
    x = torch.randn(5, 64, generator=g)
    layer = int8.Int8Linear(lin)
    assert layer.weight is lin.weight and layer.bias is lin.bias  # shared, not copied
    with torch.no_grad():
        before = layer(x)
        lin.weight.mul_(2.0)  # changed in place: packed again
        assert torch.allclose(layer(x) - lin.bias, 2 * (before - lin.bias), rtol=0.05, atol=0.05)
        doubled = layer(x)
        lin.bias.add_(1.0)  # the bias too
        assert torch.allclose(layer(x), doubled + 1.0, atol=1e-5)
    key = id(lin.weight)
    assert key in int8._packed
    del layer, lin
    gc.collect()
    assert key not in int8._packed  # dropped with the parameter


def test_quantize_linears_swaps_only_the_named_blocks():
    model = PointDifformer(ModelConfig.small(num_points=N)).eval()
    weight = model.cross_attention.q.weight
    int8.quantize_linears(model, INT8_BLOCKS)
    assert isinstance(model.cross_attention.q, int8.Int8Linear) and model.cross_attention.q.weight is weight
    assert isinstance(model.self_attention.ffn.fc1, int8.Int8Linear)
    assert isinstance(model.weights.mlp[1], nn.Linear) and isinstance(model.hks_embedding.fc, nn.Linear)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    model = PointDifformer(ModelConfig.small(num_points=N)).eval()
    return model, export_model(model, tmp_path_factory.mktemp("int8") / "small.pt2")


def _registration(path, precision, src, ref):
    registrar = runtime.load_registrar(path, precision=precision)
    assert registrar.precision == precision
    return registrar.register(registrar.encode(ref), registrar.encode(src))


def test_int8_programs_compute_the_float32_features(exported):
    _, path = exported
    assert read_metadata(path)["precisions"] == ["float32", "bfloat16", "int8"]
    rng = np.random.default_rng(3)
    scan = rng.uniform(-25, 25, (N, 3)).astype(np.float32)
    scan[:, 2] *= 0.1
    exact = runtime.load_registrar(path, precision="float32").encode(scan).features
    fast = runtime.load_registrar(path, precision="int8").encode(scan).features
    assert torch.equal(fast[0], exact[0])  # the backbone's features stay float32
    for a, b in zip(fast[1:], exact[1:]):  # the attention's: int8 products, close to float32's
        error = float((a - b).norm() / b.norm())
        assert 1e-5 < error < 0.03, error
    assert _registration(path, "int8", scan, scan + np.float32(0.5)).valid


def test_auto_picks_bf16_then_int8_then_float32(exported, monkeypatch, tmp_path):
    _, path = exported
    meta = read_metadata(path)
    monkeypatch.setattr(artifact, "cpu_has_bf16", lambda: True)
    assert choose_precision(meta, path, "cpu", "auto") == "bfloat16"
    monkeypatch.setattr(artifact, "cpu_has_bf16", lambda: False)
    assert choose_precision(meta, path, "cpu", "auto") == "int8"
    assert choose_precision(meta, path, "cuda", "auto") == "float32"
    with pytest.raises(UserError, match="int8 programs run on the CPU only"):
        choose_precision(meta, path, "cuda", "int8")
    monkeypatch.setattr(artifact, "int8_supported", lambda: False)
    assert choose_precision(meta, path, "cpu", "auto") == "float32"
    older = {**meta, "precisions": ["float32", "bfloat16"]}
    monkeypatch.setattr(artifact, "int8_supported", lambda: True)
    assert choose_precision(older, path, "cpu", "auto") == "float32"
    with pytest.raises(UserError, match="has no int8 programs"):
        choose_precision(older, path, "cpu", "int8")


def test_export_again_from_a_model_file_adds_int8(exported, tmp_path, capsys):
    model, _ = exported
    old = export_model(model, tmp_path / "old.pt2", training={"pairs": 7}, precisions=("float32",))
    new = tmp_path / "new.pt2"
    assert cli_main(["export", "--checkpoint", str(old), "--out", str(new)]) == 0
    assert "float32+bfloat16+int8" in capsys.readouterr().out
    meta = read_metadata(new)
    assert meta["training"] == {"pairs": 7} and meta["precisions"] == ["float32", "bfloat16", "int8"]
    rng = np.random.default_rng(4)
    src = rng.uniform(-25, 25, (N, 3)).astype(np.float32)
    ref = (src + np.array([0.3, 0.1, 0.0])).astype(np.float32)
    a, b = _registration(old, "float32", src, ref), _registration(new, "float32", src, ref)
    assert np.array_equal(a.rotation, b.rotation) and np.array_equal(a.translation, b.translation)
