"""Data-parallel training: 2 CPU processes (gloo on 127.0.0.1) keep identical replicas, and 2 ranks x
batch 1 train exactly like 1 process x batch 2 (the gradient is the mean over ranks, not the sum)."""
from __future__ import annotations

import csv
import os
import socket
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as tmp_mp

from pointdifformer_ros.training.config import config_from_dict
from pointdifformer_ros.training.train import RunOptions, train

sys.path.insert(0, str(Path(__file__).parent))
from test_training_data import write_synthetic_kitti  # noqa: E402


def _config(root: Path, batch_size: int) -> dict:
    return {
        "seed": 11,
        "model": {"preset": "small"},
        "preprocess": {"num_points": 128},
        "data": {"variants": 2, "gaps": [1], "single_scan": {"ratio": 0.5}, "cache_dir": str(root / "cache"),
                 "train": [{"path": str(root / "train"), "sequence": "00"}],
                 "val": [{"path": str(root / "train"), "sequence": "00", "limit": 3}]},
        "augment": {"noise": {"prob": 1.0, "sigma": [0.02, 0.05]}},
        "train": {"batch_size": batch_size, "max_steps": 4, "epochs": 1, "log_every": 1, "lr": 1e-3},
    }


def _frozen_batch_norm() -> None:
    """BatchNorm normalising with its (fixed) running statistics in training too. Batch statistics
    mix a batch's samples, so a batch of 2 and two batches of 1 could not be compared exactly."""
    class FrozenBatchNorm1d(torch.nn.BatchNorm1d):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.nn.functional.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                                                  False, 0.0, self.eps)

    torch.nn.BatchNorm1d = FrozenBatchNorm1d


def _worker(rank: int, world: int, port: int, root: str, batch: int, out: str, frozen_bn: bool) -> None:
    if world > 1:
        os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                          MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    if frozen_bn:
        _frozen_batch_norm()
    root_p = Path(root)
    result = train(config_from_dict(_config(root_p, batch_size=batch)),
                   RunOptions(out=root_p / out, device="cpu", progress=False))
    state = {k: v.detach().clone() for k, v in result.module.state_dict().items()}
    torch.save({"state": state, "losses": result.losses, "val": result.val["rte_norm_rmse_cm"]},
               root_p / f"{out}_rank{rank}.pt")


def _grad_norms(run: Path) -> list[float]:
    with open(run / "train_log.csv") as f:
        return [float(r["grad_norm"]) for r in csv.DictReader(f) if r["grad_norm"]]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_processes_keep_identical_replicas(tmp_path):
    write_synthetic_kitti(tmp_path / "train", frames=6)
    tmp_mp.spawn(_worker, args=(2, _free_port(), str(tmp_path), 1, "ddp", False), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "ddp_rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "ddp_rank1.pt", weights_only=True)
    assert r0["state"].keys() == r1["state"].keys()
    for k in r0["state"]:
        assert torch.equal(r0["state"][k], r1["state"][k]), k
    assert r0["losses"] == r1["losses"] and len(r0["losses"]) == 4  # the logged loss is the global mean
    assert r0["val"] == r1["val"]  # validation gathered over both ranks
    # rank 0 alone wrote the run's files
    assert (tmp_path / "ddp" / "checkpoints" / "last.pt").is_file()

    # the checkpoint rank 0 wrote is the replicas' state (BatchNorm statistics averaged over ranks)
    from pointdifformer_ros.model.checkpoint import load_checkpoint

    ckpt = load_checkpoint(tmp_path / "ddp" / "checkpoints" / "last.pt")
    for k, v in ckpt["model"].items():
        assert torch.equal(v, r0["state"]["model." + k]), k
    assert ckpt["step"] == 4 and ckpt["extra"]["train_state"]["world_size"] == 2
    # it trained: the weights moved from their seeded initialisation
    torch.manual_seed(11)
    from pointdifformer_ros.training.train import TrainModule, model_config

    init = TrainModule(model_config(config_from_dict(_config(tmp_path, 1)))).state_dict()
    assert any(not torch.equal(init[k], r0["state"][k]) for k in init if init[k].is_floating_point())


def test_two_ranks_of_batch_1_train_like_one_process_of_batch_2(tmp_path):
    """Same pairs per step (the sampler shards each global batch), same update: DDP averages the
    gradients. A summed gradient would show as twice the norm (Adam alone would hide it)."""
    write_synthetic_kitti(tmp_path / "train", frames=6)
    tmp_mp.spawn(_worker, args=(2, _free_port(), str(tmp_path), 1, "ddp", True), nprocs=2, join=True)
    tmp_mp.spawn(_worker, args=(1, 0, str(tmp_path), 2, "single", True), nprocs=1, join=True)
    ddp = torch.load(tmp_path / "ddp_rank0.pt", weights_only=True)
    single = torch.load(tmp_path / "single_rank0.pt", weights_only=True)
    norms_ddp, norms_single = _grad_norms(tmp_path / "ddp"), _grad_norms(tmp_path / "single")
    assert len(norms_ddp) == len(norms_single) == 4
    np.testing.assert_allclose(norms_ddp, norms_single, rtol=1e-4)
    np.testing.assert_allclose(ddp["losses"], single["losses"], rtol=1e-5)
    assert ddp["val"] == pytest.approx(single["val"], rel=1e-4)
    # Adam turns float noise on gradients that are zero in exact arithmetic (attention key biases)
    # into steps of ~1e-5; other data would move the weights by ~lr = 1e-3 per step
    for k, v in single["state"].items():
        torch.testing.assert_close(ddp["state"][k], v, rtol=1e-3, atol=2e-4)
