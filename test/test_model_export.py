"""Exported artifact: parity with eager, runtime Registrar, CLI, and refusal of corrupt or unsafe files."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from pointdifformer_ros.cli import main as cli_main
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.model import runtime
from pointdifformer_ros.model.artifact import cpu_has_bf16, read_metadata
from pointdifformer_ros.model.checkpoint import save_checkpoint
from pointdifformer_ros.model.config import ModelConfig
from pointdifformer_ros.model.export import export_model, with_precision
from pointdifformer_ros.model.hks import heat_kernel_signature
from pointdifformer_ros.model.int8 import int8_supported
from pointdifformer_ros.model.loss import PointDifformerLoss
from pointdifformer_ros.model.pointdifformer import PointDifformer
from pointdifformer_ros.model.worker import ModelProcess
from pointdifformer_ros.odometry.pipeline import OdometryPipeline, PipelineConfig
from pointdifformer_ros.preprocess import PreprocessConfig, preprocess

N = 128


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    cfg = ModelConfig.small(num_points=N)
    model = PointDifformer(cfg).eval()
    path = export_model(model, tmp_path_factory.mktemp("art") / "small.pt2", training={"pairs": 3})
    return model, path


def _fp32(path):
    return runtime.load_registrar(path, precision="float32")


def _scan(seed: int, n: int = N) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-25, 25, (n, 3)).astype(np.float32)
    pts[:, 2] *= 0.1
    return pts


def _eager(model: PointDifformer, src: np.ndarray, ref: np.ndarray) -> dict[str, torch.Tensor]:
    cfg = model.config
    t = lambda a: torch.from_numpy(a).unsqueeze(0)
    with torch.no_grad():
        return model(t(src), t(heat_kernel_signature(src, cfg)), t(ref), t(heat_kernel_signature(ref, cfg)))


def _assert_parity(model: PointDifformer, registrar, src: np.ndarray, ref: np.ndarray) -> None:
    cfg = model.config
    enc_src, enc_ref = registrar.encode(src), registrar.encode(ref)
    with torch.no_grad():
        eager_enc = model.encode(torch.from_numpy(src)[None], torch.from_numpy(heat_kernel_signature(src, cfg))[None])
    for a, b in zip(enc_src.features, eager_enc):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    reg = registrar.register(enc_ref, enc_src)  # previous = ref, current = src
    out = _eager(model, src, ref)
    np.testing.assert_allclose(reg.rotation, out["rotation"][0].double().numpy(), atol=1e-4)
    np.testing.assert_allclose(reg.translation, out["translation"][0].double().numpy(), atol=1e-4)
    assert abs(reg.quality - float(out["quality"][0])) < 1e-4
    assert reg.valid == bool(out["valid"][0])


def test_parity_on_random_scans(exported):
    model, path = exported
    registrar = _fp32(path)
    assert registrar.precision == "float32" and registrar.metadata["precisions"] == ["float32", "bfloat16", "int8"]
    assert registrar.num_points == N and registrar.metadata["training"] == {"pairs": 3}
    assert registrar.metadata["config"]["num_points"] == N and registrar.metadata["k"] == model.config.k
    for seed in range(3):
        src = _scan(seed)
        ref = (src @ np.array([[0.995, -0.0998, 0], [0.0998, 0.995, 0], [0, 0, 1]]).T + [0.8, 0.1, 0]).astype(np.float32)
        _assert_parity(model, registrar, src, ref)
        _assert_parity(model, registrar, src, _scan(seed + 10))


def test_bfloat16_programs_match_bfloat16_eager(exported):
    model, path = exported
    registrar = runtime.load_registrar(path, precision="bfloat16")
    assert registrar.precision == "bfloat16"
    auto = runtime.load_registrar(path)
    assert auto.precision == ("bfloat16" if cpu_has_bf16() else "int8" if int8_supported() else "float32")
    eager = with_precision(model, "bfloat16")
    assert next(model.self_attention.parameters()).dtype == torch.float32  # the original is untouched
    src = _scan(4)
    _assert_parity(eager, registrar, src, (src + np.array([0.5, -0.2, 0.0])).astype(np.float32))


def test_parity_on_real_kitti_scans_full_size(kitti_root, tmp_path):
    torch.manual_seed(1)
    model = PointDifformer(ModelConfig()).eval()
    path = export_model(model, tmp_path / "full.pt2", precisions=("float32",))
    registrar = _fp32(path)
    scans = []
    for frame in (10, 11):
        raw = np.fromfile(kitti_root / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin", dtype=np.float32)
        scans.append(preprocess(raw.reshape(-1, 4)[:, :3], PreprocessConfig(num_points=1024), seed=0))
    _assert_parity(model, registrar, scans[1], scans[0])


def test_artifact_stores_each_weight_once(exported, tmp_path):
    model, path = exported
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        assert {i.filename.split("/", 1)[0] for i in infos} == {"pointdifformer"}  # not the temp file's name
        payloads = [i for i in infos if "/data/weights/weight_" in i.filename]
        blobs = [zf.read(i) for i in payloads]
    assert len(set(blobs)) == len(blobs)
    # all six programs resolve to one float32 copy of the state dict (bf16 programs cast in-graph, int8
    # ones quantise at load);
    # equal tensors (fresh LayerNorm weights, zero biases) are stored once too
    state = {(t.dtype, t.contiguous().numpy().tobytes()) for t in model.state_dict().values()}
    assert sorted(blobs) == sorted(data for _, data in state)
    again = export_model(model, tmp_path / "again.pt2", training={"pairs": 3})
    assert again.read_bytes() == path.read_bytes()  # deterministic, whatever the file is called


def test_artifact_loads_without_model_classes(exported):
    _, path = exported
    code = ("import sys, numpy as np\n"
            "from pointdifformer_ros.model.runtime import load_registrar\n"
            f"r = load_registrar({str(path)!r})\n"
            f"e = r.encode(np.random.default_rng(0).normal(size=({N}, 3)).astype(np.float32) * 10)\n"
            "reg = r.register(e, e)\n"
            "assert np.isfinite(reg.rotation).all()\n"
            "bad = [m for m in sys.modules if m.startswith('pointdifformer_ros.model.') and m.split('.')[-1] in "
            "('pointdifformer', 'loss', 'checkpoint', 'export') or m.startswith('pointdifformer_ros.model.modules')]\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_registrar_in_the_pipeline(exported):
    _, path = exported
    registrar = runtime.load_registrar(path, load=False)
    assert not registrar.loaded and registrar.num_points == N  # the metadata alone
    pipe = OdometryPipeline(registrar, PipelineConfig(preprocess=PreprocessConfig(num_points=N, min_points=50,
                                                                                   voxel_size=0.0), refinement="none"))
    assert registrar.loaded  # at startup, not on the first scan
    base = _scan(3, 400)
    results = [pipe.process(0.1 * i, base + np.array([0.3 * i, 0, 0], dtype=np.float32)) for i in range(3)]
    assert results[0].first and not results[1].first
    assert all(np.isfinite(r.pose).all() for r in results)
    with pytest.raises(UserError, match="expects"):
        registrar.encode(_scan(0, N + 1))


def test_export_cli_and_bad_checkpoint(tmp_path, capsys):
    cfg = ModelConfig.small(num_points=64)
    ckpt = save_checkpoint(tmp_path / "c.pt", PointDifformer(cfg), PointDifformerLoss(cfg), epoch=2,
                           extra={"data": "sim"})
    out = tmp_path / "m.pt2"
    assert cli_main(["export", "--checkpoint", str(ckpt), "--out", str(out), "--num-points", "96", "--no-bfloat16",
                     "--no-int8"]) == 0
    meta = read_metadata(out)
    assert meta["num_points"] == 96 and meta["training"]["epoch"] == 2 and meta["training"]["data"] == "sim"
    assert meta["precisions"] == ["float32"]
    assert runtime.load_registrar(out).num_points == 96
    with pytest.raises(UserError, match="has no bfloat16 programs"):
        runtime.load_registrar(out, precision="bfloat16")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert cli_main(["export", "--checkpoint", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "x.pt2")]) == 2
    assert "junk.pt" in capsys.readouterr().err
    assert not (tmp_path / "x.pt2").exists()


def _rewrite(src: Path, dst: Path, edit) -> None:
    """Copy a zip, passing each (name, bytes) through edit (return None to drop the member)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as zout:
        for info in zin.infolist():
            data = edit(info.filename, zin.read(info.filename))
            if data is not None:
                zout.writestr(info, data)


def test_corrupt_and_unsafe_files_are_refused(exported, tmp_path, monkeypatch):
    _, path = exported
    with pytest.raises(UserError, match="no such file"):
        runtime.load_registrar(tmp_path / "missing.pt2")
    truncated = tmp_path / "truncated.pt2"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(UserError, match="truncated.pt2: corrupt"):
        runtime.load_registrar(truncated)

    def meta_edit(key, value):
        def edit(name, data):
            if name.endswith("extra/metadata.json"):
                meta = json.loads(data)
                meta[key] = value
                return json.dumps(meta).encode()
            return data
        return edit

    mismatch = tmp_path / "mismatch.pt2"
    _rewrite(path, mismatch, meta_edit("num_points", 256))
    with pytest.raises(UserError, match="mismatch.pt2: encode program takes"):
        runtime.load_registrar(mismatch)
    lazy = runtime.load_registrar(mismatch, load=False)  # its metadata alone is well formed
    with pytest.raises(UserError, match="mismatch.pt2: encode program takes"):
        lazy.load()
    with pytest.raises(UserError, match="mismatch.pt2: encode program takes"):  # from the model process, one line
        ModelProcess(str(mismatch)).close()
    wrong = tmp_path / "wrong.pt2"
    _rewrite(path, wrong, meta_edit("format", "something-else"))
    with pytest.raises(UserError, match="format 'something-else'"):
        runtime.load_registrar(wrong)

    def pickle_edit(name, data):
        if name.endswith("encode_weights_config.json"):
            cfg = json.loads(data)
            next(iter(cfg["config"].values()))["use_pickle"] = True
            return json.dumps(cfg).encode()
        return data

    pickled = tmp_path / "pickled.pt2"
    _rewrite(path, pickled, pickle_edit)
    with pytest.raises(UserError, match="as a pickle; refusing"):
        runtime.load_registrar(pickled)
    no_register = tmp_path / "noreg.pt2"
    _rewrite(path, no_register, lambda name, data: None if name.endswith("models/register.json") else data)
    with pytest.raises(UserError, match="missing the register program"):
        runtime.load_registrar(no_register)

    monkeypatch.setattr(runtime, "shipped_model_path", lambda: tmp_path / "models" / "pointdifformer.pt2")
    with pytest.raises(UserError, match="no model at .*pointdifformer.pt2; train one"):
        runtime.load_registrar()
    (tmp_path / "models").mkdir()
    shutil.copy(path, tmp_path / "models" / "pointdifformer.pt2")
    assert runtime.load_registrar().num_points == N
