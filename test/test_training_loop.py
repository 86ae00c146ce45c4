"""Training loop: seeded determinism, learning, exact resume, logs/checkpoints, CLI errors."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pointdifformer_ros.cli import main as cli_main
from pointdifformer_ros.model.checkpoint import build_from_checkpoint, load_checkpoint
from pointdifformer_ros.training.config import config_from_dict
from pointdifformer_ros.training.train import RunOptions, lr_at, train
from pointdifformer_ros.training.config import ScheduleConfig

sys.path.insert(0, str(Path(__file__).parent))
from test_training_data import write_synthetic_kitti  # noqa: E402


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("train_data")
    write_synthetic_kitti(root / "train", frames=6, seed=0)
    write_synthetic_kitti(root / "val", frames=4, seed=1)
    return root


def _config(root: Path, cache: Path, **train) -> dict:
    return {
        "seed": 3,
        "model": {"preset": "small"},
        "preprocess": {"num_points": 128},
        "data": {"variants": 2, "gaps": [1, 2], "single_scan": {"ratio": 0.5}, "cache_dir": str(cache),
                 "reverse_prob": 0.5, "pair_yaw_prob": 0.5,
                 "train": [{"path": str(root / "train"), "sequence": "00"}],
                 "val": [{"path": str(root / "val"), "sequence": "00"}]},
        "augment": {"noise": {"prob": 1.0, "sigma": [0.02, 0.05]}},
        "train": {"batch_size": 2, "epochs": 2, "log_every": 1, **train},
        "loss": {"matching_weight": 1.0, "virtual_weight": 1.0},
    }


def _run(root, tmp_path, name, steps=None, resume=None, stop_after=None, **train):
    raw = _config(root, tmp_path / "cache", **train)
    if steps is not None:
        raw["train"]["max_steps"] = steps
    cfg = config_from_dict(raw)
    return train_run(cfg, tmp_path / name, resume, stop_after)


def train_run(cfg, out, resume=None, stop_after=None):
    return train(cfg, RunOptions(out=out, resume=resume, device="cpu", progress=False, stop_after=stop_after))


def _params(module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_same_seed_same_losses_and_weights(data_root, tmp_path):
    a = _run(data_root, tmp_path, "a", steps=5)
    b = _run(data_root, tmp_path, "b", steps=5, num_workers=1)  # workers must not change the data
    assert a.step == b.step == 5
    assert a.losses == b.losses
    pa, pb = _params(a.module), _params(b.module)
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    raw = _config(data_root, tmp_path / "cache")
    raw["seed"], raw["train"]["max_steps"] = 4, 5
    c = train_run(config_from_dict(raw), tmp_path / "c")
    assert c.losses != a.losses


def test_frozen_batchnorm_keeps_its_statistics_through_training_and_validation(data_root, tmp_path):
    """train.freeze_batchnorm: the running statistics stay those the run began with (here the fresh
    ones), while every other weight, BatchNorm's affine ones included, learns; without it they move."""
    runs = {frozen: _run(data_root, tmp_path, f"frozen_{frozen}", steps=4, val_every=2, freeze_batchnorm=frozen)
            for frozen in (True, False)}
    frozen, moving = _params(runs[True].module), _params(runs[False].module)
    # a fresh BatchNorm: running mean 0, running variance 1, affine weight 1
    start = {k: torch.zeros_like(v) if k.endswith("running_mean") else torch.ones_like(v) for k, v in frozen.items()
             if ".bn." in k and k.endswith(("running_mean", "running_var", ".weight"))}
    stats = [k for k in start if not k.endswith(".weight")]
    affine = [k for k in start if k.endswith(".weight")]
    assert stats and affine
    assert all(torch.equal(frozen[k], start[k]) for k in stats)
    assert not all(torch.equal(moving[k], start[k]) for k in stats)
    assert not all(torch.equal(frozen[k], start[k]) for k in affine)
    assert runs[True].losses != runs[False].losses


def test_resume_continues_exactly(data_root, tmp_path):
    # 9 consecutive + 3 single-scan pairs / batch 2 = 6 steps per epoch: stop mid-epoch 1, resume into epoch 2
    full = _run(data_root, tmp_path, "full", steps=9, checkpoint_every=4)
    part = _run(data_root, tmp_path, "part", steps=4)
    assert part.losses == full.losses[:4]
    resumed = _run(data_root, tmp_path, "part", steps=9, resume=tmp_path / "part" / "checkpoints" / "last.pt")
    assert resumed.losses == full.losses[4:]
    pf, pr = _params(full.module), _params(resumed.module)
    assert all(torch.equal(pf[k], pr[k]) for k in pf)
    with open(tmp_path / "full" / "train_log.csv") as f:
        rows_full = [r for r in csv.DictReader(f)]
    with open(tmp_path / "part" / "train_log.csv") as f:
        rows_part = [r for r in csv.DictReader(f)]
    keep = ("step", "epoch", "loss", "lr", "grad_norm", "gamma_t", "eta_rt", "val_rte_rmse_cm")
    assert [{k: r[k] for k in keep} for r in rows_part if r["loss"] or r["step"] != "4"] == \
        [{k: r[k] for k in keep} for r in rows_full]
    # the mid-epoch checkpoint holds the optimiser, the step and the RNG; the model part loads for export
    ckpt = load_checkpoint(tmp_path / "full" / "checkpoints" / "last.pt")
    assert ckpt["step"] == 9 and ckpt["extra"]["train_state"]["batch"] == 3 and ckpt["optimizer"]["state"]
    model, loss = build_from_checkpoint(ckpt)
    assert loss.eta_p.item() == pytest.approx(resumed.module.loss.eta_p.item())


def test_stop_after_pauses_a_run_without_shortening_its_schedule(data_root, tmp_path):
    full = _run(data_root, tmp_path, "full", steps=9, lr=1e-3, schedule={"name": "cosine"})
    part = _run(data_root, tmp_path, "part", steps=9, stop_after=5, lr=1e-3, schedule={"name": "cosine"})
    assert part.step == 5 and part.losses == full.losses[:5]
    with open(tmp_path / "part" / "train_log.csv") as f:
        lrs = [float(r["lr"]) for r in csv.DictReader(f) if r["loss"]]
    assert lrs[-1] == pytest.approx(lr_at(4, 9, 1e-3, ScheduleConfig("cosine")))  # not the end of a 5-step cosine
    resumed = _run(data_root, tmp_path, "part", steps=9, lr=1e-3, schedule={"name": "cosine"},
                   resume=tmp_path / "part" / "checkpoints" / "last.pt")
    assert resumed.losses == full.losses[5:]


def test_set_overrides_config_values(tmp_path):
    from pointdifformer_ros.errors import UserError
    from pointdifformer_ros.training.config import load_config

    path = tmp_path / "c.yaml"
    path.write_text("train: {lr: 1.0e-4}\ndata: {train: [{path: x}]}\n")
    cfg = load_config(path, ["train.lr=3e-4", "data.src_offset_prob=0.5", "train.schedule.warmup_steps=7"])
    assert cfg.train.lr == 3e-4 and cfg.data.src_offset_prob == 0.5 and cfg.train.schedule.warmup_steps == 7
    with pytest.raises(UserError, match="expected section.key=value"):
        load_config(path, ["train.lr"])
    with pytest.raises(UserError, match="data.src_offset_prob"):
        load_config(path, ["data.src_offset_prob=3"])


def test_loss_and_errors_decrease_on_a_handful_of_pairs(data_root, tmp_path):
    raw = _config(data_root, tmp_path / "cache", max_steps=60, lr=2e-3, batch_size=4, epochs=100)
    raw["data"]["gaps"] = [1]
    raw["data"]["single_scan"] = {"ratio": 0.0}
    raw["data"]["variants"] = 1
    raw["data"]["reverse_prob"] = raw["data"]["pair_yaw_prob"] = 0.0
    raw["data"]["val"] = [{"path": str(data_root / "train"), "sequence": "00"}]  # the same pairs
    result = train_run(config_from_dict(raw), tmp_path / "fit")
    first, last = np.mean(result.losses[:5]), np.mean(result.losses[-5:])
    assert last < 0.6 * first, (first, last)
    with open(tmp_path / "fit" / "train_log.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["loss"]]
    t_err = [float(r["trans_err_m"]) for r in rows]
    assert np.mean(t_err[-5:]) < 0.5 * np.mean(t_err[:5])
    # the learnable loss weights really train
    assert abs(float(rows[-1]["eta_p"])) > 1e-2 and abs(float(rows[-1]["gamma_t"])) > 1e-2
    # validation (eval mode) beats predicting no motion, whose error is the ~0.8 m step itself
    from test_training_data import synthetic_poses
    from pointdifformer_ros.evaluation.metrics import relative_motions

    identity_cm = 100 * np.sqrt(np.mean(np.sum(relative_motions(synthetic_poses(6))[:, :3, 3] ** 2, axis=1)))
    assert result.val["rte_norm_rmse_cm"] < 0.85 * identity_cm and result.val["rr_5deg_2m"] == 1.0


def test_outputs_of_a_run(data_root, tmp_path):
    result = _run(data_root, tmp_path, "run", val_every=4)  # 2 epochs x 6 steps
    out = tmp_path / "run"
    names = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert names == ["best.pt", "epoch_001.pt", "epoch_002.pt", "last.pt"]
    # epoch ends (6, 12) and every 4 steps within an epoch (4, 8)
    assert sorted(p.name for p in (out / "val").iterdir()) == [f"step_{k:07d}.json" for k in (4, 6, 8, 12)]
    with open(out / "train_log.csv") as f:
        rows = list(csv.DictReader(f))
    val_rows = [r for r in rows if r["val_rte_rmse_cm"]]
    assert [r["step"] for r in val_rows] == ["4", "6", "8", "12"]
    for r in val_rows:  # the log carries each validation's own numbers, which are fractions of its 3 pairs
        saved = json.loads((out / "val" / f"step_{int(r['step']):07d}.json").read_text())
        for key in ("rr_5deg_2m", "rte_rmse_cm", "rre_rmse_deg"):
            assert float(r[f"val_{key}"]) == pytest.approx(saved[key], rel=1e-5), key  # 6 digits in the CSV
        assert saved["pairs"] == 3 and saved["rr_5deg_2m"] * 3 == pytest.approx(round(saved["rr_5deg_2m"] * 3))
        assert saved["rte_rmse_cm"] > 0
    assert len([r for r in rows if r["loss"]]) == 12 and result.step == 12
    assert list(result.val["per_source"]) == ["val:00"] and result.val["pairs"] == 3
    assert (out / "summary.json").is_file() and (out / "config.yaml").is_file()
    # refusing to overwrite a run, through the CLI: one line, exit 2
    rc = cli_main(["train", "--config", str(out / "config.yaml"), "--out", str(out), "--no-progress"])
    assert rc == 2


def test_lr_schedules():
    base = 1e-3
    assert lr_at(0, 100, base, ScheduleConfig("constant")) == base
    warm = ScheduleConfig("cosine", warmup_steps=10, min_lr=1e-5)
    assert lr_at(0, 100, base, warm) == pytest.approx(base / 10)
    assert lr_at(9, 100, base, warm) == pytest.approx(base)
    assert lr_at(100, 100, base, warm) == pytest.approx(1e-5)
    assert lr_at(55, 100, base, warm) == pytest.approx(1e-5 + 0.5 * (base - 1e-5))
    step = ScheduleConfig("step", step_size=10, gamma=0.5)
    assert lr_at(25, 100, base, step) == pytest.approx(base / 4)


@pytest.mark.parametrize("text, needle", [
    ("data: {train: []}", "data.train: needs at least one source"),
    ("data: {train: [{path: nowhere}]}", "does not exist"),
    ("train: {batch_size: 0}\ndata: {train: [{path: x}]}", "train.batch_size"),
    ("model: {preset: huge}\ndata: {train: [{path: x}]}", "model.preset"),
    ("model: {widht: 3}\ndata: {train: [{path: x}]}", "widht"),
    ("data: [unclosed", "invalid YAML"),
    ("loss: {matching_sigma: 0}\ndata: {train: [{path: x}]}", "loss.matching_sigma"),
    ("loss: {match_weight: 1}\ndata: {train: [{path: x}]}", "match_weight"),
    ("data: {reverse_prob: 2, train: [{path: x}]}", "data.reverse_prob"),
])
def test_bad_config_is_one_line_exit_2(tmp_path, text, needle):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "pointdifformer_ros.cli", "train", "--config", str(cfg),
                           "--out", str(tmp_path / "run"), "--no-progress"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and lines[0].startswith("pointdifformer train: error:"), lines


def test_resume_from_a_non_training_checkpoint_is_a_user_error(data_root, tmp_path):
    from pointdifformer_ros.errors import UserError

    bogus = tmp_path / "bogus.pt"
    bogus.write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="cannot be read"):
        _run(data_root, tmp_path, "r", steps=1, resume=bogus)


def test_init_starts_a_new_run_from_weights_at_another_n(data_root, tmp_path):
    from pointdifformer_ros.errors import UserError

    first = _run(data_root, tmp_path, "first", steps=3)
    ckpt = tmp_path / "first" / "checkpoints" / "last.pt"
    raw = _config(data_root, tmp_path / "cache", max_steps=1, lr=1e-12)
    raw["preprocess"]["num_points"] = 96
    cfg = config_from_dict(raw)
    fine = train(cfg, RunOptions(out=tmp_path / "fine", init=ckpt, device="cpu", progress=False))
    assert fine.step == 1  # a new run, not a resume
    assert fine.module.model.config.num_points == 96
    a, b = first.module.state_dict(), fine.module.state_dict()
    for k in a:
        if a[k].is_floating_point() and "running" not in k:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-8, msg=k)
    raw["model"]["feature_dim"] = 48
    raw["model"]["d_model"] = 96
    with pytest.raises(UserError, match="differs from this config's in .*feature_dim"):
        train(config_from_dict(raw), RunOptions(out=tmp_path / "bad", init=ckpt, device="cpu", progress=False))


SHIPPED = Path(__file__).resolve().parents[1] / "pointdifformer_ros" / "models" / "pointdifformer.pt2"


def test_init_from_the_shipped_model_loads_its_exact_weights(data_root, tmp_path):
    from pointdifformer_ros.model.artifact import load_artifact
    from pointdifformer_ros.model.config import ModelConfig
    from pointdifformer_ros.model.export import example_inputs
    from pointdifformer_ros.model.pointdifformer import PointDifformer
    from pointdifformer_ros.training.train import load_init_weights

    init = load_init_weights(SHIPPED)
    assert init["loss"] is None
    model = PointDifformer(ModelConfig.from_dict(init["config"]))
    model.load_state_dict(init["model"])  # strict: every weight and BatchNorm statistic
    model.eval()
    artifact = load_artifact(SHIPPED, precision="float32")
    pts, hks = example_inputs(model, artifact.metadata["num_points"], seed=3)
    with torch.no_grad():
        ours, theirs = model.encode(pts, hks), artifact.encode(pts, hks)
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    # a run at another N starts from them (the default architecture is the shipped one's)
    raw = _config(data_root, tmp_path / "cache", max_steps=1, lr=1e-12)
    raw["model"] = {"preset": "default"}
    run = train(config_from_dict(raw), RunOptions(out=tmp_path / "warm", init=SHIPPED, device="cpu", progress=False))
    assert run.step == 1 and run.module.model.config.num_points == 128
    key = next(k for k in init["model"] if k.endswith(".weight"))
    torch.testing.assert_close(run.module.model.state_dict()[key], init["model"][key], rtol=0, atol=1e-8)


def test_bf16_autocast_runs_on_cpu_and_resumes_exactly(data_root, tmp_path):
    full = _run(data_root, tmp_path, "amp_full", steps=6, checkpoint_every=3, amp="bf16")
    plain = _run(data_root, tmp_path, "fp32", steps=3)
    assert all(np.isfinite(full.losses)) and full.losses[:3] != plain.losses  # autocast is on
    assert full.module.model.attention_dtype is torch.bfloat16
    part = _run(data_root, tmp_path, "amp_part", steps=6, stop_after=3, amp="bf16")
    resumed = _run(data_root, tmp_path, "amp_part", steps=6, amp="bf16",
                   resume=tmp_path / "amp_part" / "checkpoints" / "last.pt")
    assert part.losses + resumed.losses == full.losses
    pf, pr = _params(full.module), _params(resumed.module)
    assert all(torch.equal(pf[k], pr[k]) for k in pf)


def test_global_distribution_resumes_exactly_and_validates_bias_per_motion(data_root, tmp_path):
    def run(name, **kw):
        raw = _config(data_root, tmp_path / "cache", max_steps=6, checkpoint_every=3)
        raw["data"].update({"gaps": [1, 2, 3], "reverse_prob": 0.0, "pair_yaw_prob": 0.0, "single_scan": {},
                            "motion": {"ratio": 1.0}, "max_pair_translation": 10.0, "val_gaps": [1, 3],
                            "val_motion_ratio": 1.0})
        raw["train"]["select"] = "basin"
        return train(config_from_dict(raw), RunOptions(out=tmp_path / name, device="cpu", progress=False, **kw))

    full = run("g_full")
    part = run("g_part", stop_after=3)
    resumed = run("g_part", resume=tmp_path / "g_part" / "checkpoints" / "last.pt")
    assert part.losses + resumed.losses == full.losses
    val = full.val
    assert val["pairs"] == 3 + 1 + 4  # gaps 1 and 3 of 4 scans + one synthetic motion per scan
    bins = val["tx_bias_by_motion_cm"]
    assert sum(b["pairs"] for b in bins.values()) == val["pairs"]
    assert 0.0 <= val["rr_5deg_1m"] <= 1.0 and val["tx_bias_cm"] is not None
    two = val["two_scans"]  # the frame-gap pairs only, without the synthetic motions of one scan
    assert two["pairs"] == 3 + 1 and sum(b["pairs"] for b in two["tx_bias_by_motion_cm"].values()) == 4
    assert two["tx_bias_cm"] is not None and two["tx_bias_cm"] != val["tx_bias_cm"]


def test_validate_only_scores_given_weights_and_trains_nothing(data_root, tmp_path):
    """--validate-only: the held-out validation of a checkpoint, the same numbers as at the end of its run."""
    run = _run(data_root, tmp_path, "v_run", steps=2)
    ckpt = tmp_path / "v_run" / "checkpoints" / "last.pt"
    raw = _config(data_root, tmp_path / "cache")
    cfg = config_from_dict(raw)
    again = train(cfg, RunOptions(out=tmp_path / "v_only", resume=ckpt, device="cpu", progress=False,
                                  validate_only=True))
    assert again.step == 2 and not again.losses
    assert again.val["rte_norm_rmse_cm"] == pytest.approx(run.val["rte_norm_rmse_cm"], rel=1e-6)
    written = json.loads((tmp_path / "v_only" / "val" / "step_0000002.json").read_text())
    assert written["weights"] == str(ckpt) and not (tmp_path / "v_only" / "checkpoints" / "last.pt").exists()
    assert written["precision"] == "float32"
    # the int8 programs' arithmetic (model/int8.py): close to float32's, not the same; and only the
    # validation source is cached (a fresh cache: the training source is not simulated for nothing)
    fresh = config_from_dict(_config(data_root, tmp_path / "fresh_cache"))
    fast = train(fresh, RunOptions(out=tmp_path / "v_int8", resume=ckpt, device="cpu", progress=False,
                                   validate_only=True, val_precision="int8"))
    assert len(list((tmp_path / "fresh_cache").iterdir())) == 1
    assert fast.val["rte_norm_rmse_cm"] != again.val["rte_norm_rmse_cm"]
    assert fast.val["rte_norm_rmse_cm"] == pytest.approx(again.val["rte_norm_rmse_cm"], rel=0.25)
    assert json.loads((tmp_path / "v_int8" / "val" / "step_0000002.json").read_text())["precision"] == "int8"
    config = tmp_path / "c.yaml"
    config.write_text(json.dumps(raw))
    assert cli_main(["train", "--config", str(config), "--out", str(tmp_path / "x"), "--validate-only"]) == 2
    assert cli_main(["train", "--config", str(config), "--out", str(tmp_path / "x"), "--val-precision", "int8"]) == 2
