"""Data-parallel training: 2 CPU processes (gloo on 127.0.0.1) keep identical replicas."""
from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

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


def _worker(rank: int, world: int, port: int, root: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    root_p = Path(root)
    result = train(config_from_dict(_config(root_p, batch_size=1)),
                   RunOptions(out=root_p / "ddp", device="cpu", progress=False))
    state = {k: v.detach().clone() for k, v in result.module.state_dict().items()}
    torch.save({"state": state, "losses": result.losses, "val": result.val["rte_norm_rmse_cm"]},
               root_p / f"rank{rank}.pt")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_processes_keep_identical_replicas(tmp_path):
    write_synthetic_kitti(tmp_path / "train", frames=6)
    tmp_mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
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
