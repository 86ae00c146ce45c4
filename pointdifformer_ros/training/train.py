"""The training loop: Adam on model + loss weights, schedule, clipping, checkpoints, validation, logs.

Run directory layout (only rank 0 writes)::

    RUN_DIR/config.yaml            the resolved configuration
    RUN_DIR/train_log.csv          one row per logged step and one per validation
    RUN_DIR/checkpoints/last.pt    every ``checkpoint_every`` steps and at every epoch end
    RUN_DIR/checkpoints/epoch_NNN.pt, best.pt
    RUN_DIR/val/epoch_NNN.json     validation metrics, overall and per source
    RUN_DIR/summary.json           steps, wall time, hardware, data, final metrics
    RUN_DIR/cache/                 precomputed samples (unless data.cache_dir says elsewhere)

Reproducibility: the model is initialised from ``seed``; the data a step sees depends only on
(seed, epoch, index) (see ``data.py``); the global torch RNG state travels in the checkpoint, so
a resumed run continues exactly as the uninterrupted one would. Without a progress bar
(``--no-progress``, e.g. a run in the background) every logged step prints its s/step and ETA.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import nn
from torch.utils.data import DataLoader

from pointdifformer_ros.atomic import atomic_write_json
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.training import ddp
from pointdifformer_ros.training.config import AugmentConfig, ScheduleConfig, TrainConfig
from pointdifformer_ros.training.data import (
    CachedSequence,
    EpochSampler,
    PairDataset,
    ScanProcessor,
    build_cache,
    worker_init,
)
from pointdifformer_ros.training.logs import CsvLog, hardware, progress_bar
from pointdifformer_ros.training.validation import VAL_KEYS, IndexedDataset, val_score, validate

# Loss-module logs averaged per logged interval (train_log.csv columns).
PART_KEYS = ("point", "rt", "match", "virtual", "trans_err_m", "rot_err_deg", "valid_frac")
@dataclass
class RunOptions:
    """How to run (not what to train): output, resume, hardware, display."""

    out: Path
    resume: Path | None = None
    device: str = "auto"
    threads: int | None = None
    progress: bool = True
    prepare_only: bool = False
    init: Path | None = None  # start from these weights, a checkpoint or a .pt2 model (not a resume: step 0)
    stop_after: int | None = None  # end the run at this step; the schedule still spans max_steps
    validate_only: bool = False  # validate the --init or --resume weights, write RUN/val/, train nothing
    val_precision: str = "float32"  # validate_only: "int8" runs the int8 programs' linear layers (model/int8.py)


@dataclass
class TrainResult:
    step: int
    epoch: int
    losses: list[float] = field(default_factory=list)  # per optimiser step, this process's loss
    val: dict[str, Any] | None = None
    wall_s: float = 0.0
    module: nn.Module | None = None  # the trained TrainModule (unwrapped from DDP)
    main: bool = True  # rank 0 (the process that wrote the run's files)


# ---------------------------------------------------------------- building blocks


def training_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise UserError("--device cuda: no CUDA device is available (use --device cpu)")
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    if name == "cpu":
        return torch.device("cpu")
    raise UserError(f"--device must be cpu, cuda or auto, got {name!r}")


def model_config(cfg: TrainConfig) -> Any:
    """ModelConfig from the ``model`` section: ``preset`` (default|small) plus field overrides.

    ``num_points`` follows ``preprocess.num_points`` unless set; both set and different is an error.
    """
    from pointdifformer_ros.model.config import ModelConfig

    raw = dict(cfg.model)
    preset = raw.pop("preset", "default")
    n_pre = cfg.preprocess.get("num_points")
    if "num_points" in raw and n_pre is not None and raw["num_points"] != n_pre:
        raise UserError(f"model.num_points ({raw['num_points']}) differs from preprocess.num_points ({n_pre})")
    if preset == "small":
        base = ModelConfig.small().to_dict()
    elif preset == "default":
        base = ModelConfig().to_dict()
    else:
        raise UserError(f"model.preset must be default or small, got {preset!r}")
    for key, value in raw.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            base[key] = {**base[key], **value}
        else:
            base[key] = value
    if n_pre is not None:
        base["num_points"] = n_pre
    return ModelConfig.from_dict(base)


def preprocess_config(cfg: TrainConfig, mcfg: Any) -> Any:
    from pointdifformer_ros.preprocess import PreprocessConfig

    raw = {"num_points": mcfg.num_points, **cfg.preprocess}
    names = {f.name for f in dataclasses.fields(PreprocessConfig)}
    unknown = sorted(set(raw) - names)
    if unknown:
        raise UserError(f"preprocess: unknown field {unknown[0]!r} (known: {', '.join(sorted(names))})")
    return PreprocessConfig(**raw)


class TrainModule(nn.Module):
    """Model and loss in one module, so DDP keeps the learnable loss weights in sync too."""

    def __init__(self, mcfg: Any, correspondence: Any = None):
        super().__init__()
        from pointdifformer_ros.model.loss import PointDifformerLoss
        from pointdifformer_ros.model.pointdifformer import PointDifformer

        self.model = PointDifformer(mcfg)
        self.loss = PointDifformerLoss(mcfg, correspondence)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, Any], dict[str, torch.Tensor]]:
        out = self.model(batch["src_points"], batch["src_hks"], batch["ref_points"], batch["ref_hks"])
        loss, parts = self.loss(out, batch["src_points"], batch["ref_points"], batch["rotation"], batch["translation"])
        return loss, parts, out

    def loss_weights(self) -> dict[str, float]:
        """Current values of the learnable loss weights (γ_t, γ_r, η_p, η_rt), by name."""
        return {name.replace(".", "_"): float(p.detach().reshape(-1)[0]) for name, p in self.loss.named_parameters()
                if p.numel() == 1}


def lr_at(step: int, total: int, base: float, sched: ScheduleConfig) -> float:
    """Learning rate for optimiser step ``step`` (0-based) of ``total``."""
    if sched.warmup_steps and step < sched.warmup_steps:
        return base * (step + 1) / sched.warmup_steps
    k = step - sched.warmup_steps
    if sched.name == "cosine":
        span = max(1, total - sched.warmup_steps)
        return sched.min_lr + 0.5 * (base - sched.min_lr) * (1.0 + math.cos(math.pi * min(k, span) / span))
    if sched.name == "step":
        return base * sched.gamma ** (k // sched.step_size)
    return base


def set_training(module: nn.Module, freeze_batchnorm: bool = False) -> None:
    """Training mode; with ``freeze_batchnorm`` the BatchNorm layers stay in eval mode (running
    statistics used and kept; their affine weights still learn)."""
    module.train()
    if freeze_batchnorm:
        for layer in module.modules():
            if isinstance(layer, nn.modules.batchnorm._BatchNorm):
                layer.eval()


def eta_line(step: int, end: int, first_step: int, elapsed_s: float, loss: float) -> str:
    """Progress for logs without a bar: step, s/step over this process's steps, ETA and finish time (UTC)."""
    per_step = elapsed_s / max(step - first_step, 1)
    left = per_step * (end - step)
    finish = time.strftime("%H:%M", time.gmtime(time.time() + left))
    return (f"step {step}/{end} ({100.0 * step / end:.1f} %), loss {loss:.4f}, {per_step:.2f} s/step, "
            f"ETA {int(left // 3600)}:{int(left % 3600 // 60):02d}:{int(left % 60):02d} (~{finish} UTC)")


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


# ---------------------------------------------------------------- checkpoints


def load_checkpoint(path: Path) -> dict[str, Any]:
    from pointdifformer_ros.model.checkpoint import load_checkpoint as _load

    return _load(path)


def save_training_checkpoint(path: Path, module: TrainModule, optimizer: torch.optim.Optimizer,
                             state: dict[str, Any], cfg: TrainConfig) -> None:
    """Atomically write everything needed to resume (and what ``pointdifformer export`` reads)."""
    from pointdifformer_ros.model.checkpoint import save_checkpoint

    extra = {
        "train_state": dict(state),
        "rng": {"torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else []},
        "train_config": json.dumps(cfg.to_dict()),
    }
    save_checkpoint(path, module.model, module.loss, optimizer, epoch=state["epoch"], step=state["step"],
                    extra=extra)


def _check_init_config(ckpt: dict[str, Any], mcfg: Any, path: Path) -> None:
    """--init needs the same network; only num_points (what export specialises to) may differ."""
    theirs = type(mcfg).from_dict(ckpt["config"]).to_dict()
    ours = mcfg.to_dict()
    theirs.pop("num_points")
    ours.pop("num_points")
    diff = sorted(k for k in ours if ours[k] != theirs.get(k))
    if diff:
        raise UserError(f"--init {path}: the checkpoint's model differs from this config's in {', '.join(diff)}")


def load_init_weights(path: Path) -> dict[str, Any]:
    """Weights to start a run from: a checkpoint, or an exported model (``.pt2``, e.g. the shipped one).

    A ``.pt2`` is read by ``model.export.artifact_weights`` (no unpickling). It carries no loss weights
    ("loss" None: fresh ones).
    """
    if path.suffix != ".pt2":
        return load_checkpoint(path)
    from pointdifformer_ros.model.export import artifact_weights

    found = artifact_weights(path)
    return {"config": found["config"], "model": found["model"], "loss": None}


def load_training_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint written by :func:`save_training_checkpoint` (UserError otherwise)."""
    ckpt = load_checkpoint(path)
    extra = ckpt.get("extra") or {}
    if "train_state" not in extra or ckpt.get("optimizer") is None:
        raise UserError(f"--resume {path}: not a training checkpoint (no optimiser/step state)")
    return ckpt


# ---------------------------------------------------------------- data


def prepare_sequences(cfg: TrainConfig, opts: RunOptions, mcfg: Any, pcfg: Any,
                      info: ddp.DistInfo) -> tuple[list[CachedSequence], list[CachedSequence]]:
    """Build (rank 0) or wait for (other ranks) the caches of the train and val sources (with
    ``validate_only`` the val sources only: simulating the training segments would be most of its time)."""
    root = Path(cfg.data.cache_dir) if cfg.data.cache_dir else opts.out / "cache"
    train_proc = ScanProcessor(pcfg, mcfg.hks, cfg.augment, cfg.data.variants, cfg.data.cache_seed)
    # validation: the clean seed-0 sampling, and a clean seed-1 one for synthetic-motion pairs
    val_proc = dataclasses.replace(train_proc, variants=2 if cfg.data.val_motion_ratio > 0 else 1,
                                   augment=AugmentConfig())

    def build(progress: bool) -> tuple[list[CachedSequence], list[CachedSequence]]:
        root.mkdir(parents=True, exist_ok=True)
        kw = dict(workers=cfg.data.cache_workers, progress=progress)
        train = [] if opts.validate_only else cfg.data.train
        return ([build_cache(s, train_proc, root, **kw) for s in train],
                [build_cache(s, val_proc, root, **kw) for s in cfg.data.val])

    if info.is_main:
        error = None
        try:
            result = build(opts.progress)
        except UserError as exc:  # tell the waiting ranks, then fail everywhere with the same message
            error = str(exc)
        ddp.broadcast_object(error, info)
        if error:
            raise UserError(error)
        return result
    error = ddp.broadcast_object(None, info)
    if error:
        raise UserError(error)
    return build(False)  # every entry is finished now: this only memory-maps


def _data_summary(train: list[CachedSequence], val: list[CachedSequence], ds: PairDataset) -> dict[str, Any]:
    return {"train_sources": [s.name for s in train], "train_frames": int(sum(len(s) for s in train)),
            "train_pairs": len(ds), "val_sources": [s.name for s in val],
            "val_frames": int(sum(len(s) for s in val)),
            "variants": int(train[0].points.shape[1]) if train else 0}


# ---------------------------------------------------------------- the loop


def train(cfg: TrainConfig, opts: RunOptions) -> TrainResult:
    """Train (or resume) according to ``cfg``; see the module docstring for what is written."""
    device = training_device(opts.device, int(os.environ.get("LOCAL_RANK", "0") or 0))
    if opts.threads:
        torch.set_num_threads(opts.threads)
    if device.type == "cuda" and cfg.train.tf32:
        torch.set_float32_matmul_precision("high")  # TF32 matmuls
    info = ddp.init_distributed(device)
    try:
        return _train(cfg, opts, device, info)
    finally:
        ddp.shutdown(info)


def _train(cfg: TrainConfig, opts: RunOptions, device: torch.device, info: ddp.DistInfo) -> TrainResult:
    out = opts.out
    ckpt_dir = out / "checkpoints"
    if opts.resume and opts.init:
        raise UserError("--resume continues a run and --init starts one from weights: give only one")
    resume = load_training_checkpoint(opts.resume) if opts.resume else None
    init = load_init_weights(opts.init) if opts.init else None
    error = None
    if info.is_main:
        if resume is None and (ckpt_dir / "last.pt").exists() and not (opts.prepare_only or opts.validate_only):
            error = f"{out} already holds a run; pass --resume {ckpt_dir / 'last.pt'} or choose another --out"
        else:
            for d in (out, ckpt_dir, out / "val"):
                d.mkdir(parents=True, exist_ok=True)
    error = ddp.broadcast_object(error, info)  # rank 0 decides; every rank fails alike
    if error:
        raise UserError(error)
    mcfg = model_config(cfg)
    if resume is not None and type(mcfg).from_dict(resume["config"]).to_dict() != mcfg.to_dict():
        raise UserError(f"--resume {opts.resume}: the checkpoint's model config differs from this config's")
    if init is not None:
        _check_init_config(init, mcfg, opts.init)
    pcfg = preprocess_config(cfg, mcfg)
    train_seqs, val_seqs = prepare_sequences(cfg, opts, mcfg, pcfg, info)
    if opts.prepare_only:
        return TrainResult(step=0, epoch=0, main=info.is_main)

    t = cfg.train
    d = cfg.data
    ds = PairDataset(train_seqs, gaps=d.gaps, single_scan=d.single_scan, seed=cfg.seed, train=True,
                     reverse_prob=d.reverse_prob, pair_yaw_prob=d.pair_yaw_prob, pair_yaw_deg=d.pair_yaw_deg,
                     src_offset_prob=d.src_offset_prob, src_offset=d.src_offset,
                     src_offset_yaw_deg=d.src_offset_yaw_deg, motion=d.motion,
                     max_translation=d.max_pair_translation)
    sampler = EpochSampler(len(ds), t.batch_size, seed=cfg.seed, rank=info.rank, world_size=info.world_size)
    per_epoch = sampler.batches_per_epoch
    if per_epoch == 0 and not opts.validate_only:
        raise UserError(f"data: {len(ds)} training pairs are fewer than batch_size x processes "
                        f"({t.batch_size} x {info.world_size})")
    total = t.epochs * per_epoch if t.max_steps is None else t.max_steps  # max_steps wins over epochs
    end = total if opts.stop_after is None else min(total, opts.stop_after)
    loader_gen = torch.Generator()
    loader = DataLoader(ds, batch_size=t.batch_size, sampler=sampler, num_workers=t.num_workers,
                        worker_init_fn=worker_init, generator=loader_gen, drop_last=True,
                        pin_memory=device.type == "cuda", persistent_workers=False)
    val_loader = None
    pair_source = np.zeros(0, dtype=int)
    if val_seqs:
        vds = PairDataset(val_seqs, gaps=d.val_gaps, seed=cfg.seed, train=False, max_pairs=t.val_max_pairs,
                          motion=dataclasses.replace(d.val_motion or d.motion, ratio=d.val_motion_ratio),
                          max_translation=d.max_pair_translation)
        pair_source = vds.source_of_items()
        vsampler = EpochSampler(len(vds), t.val_batch_size, shuffle=False, rank=info.rank,
                                world_size=info.world_size, drop_last=False)
        val_loader = DataLoader(IndexedDataset(vds), batch_size=t.val_batch_size, sampler=vsampler,
                                num_workers=min(t.num_workers, 1), worker_init_fn=worker_init,
                                generator=torch.Generator().manual_seed(cfg.seed))  # not the global RNG

    torch.manual_seed(cfg.seed)
    module = TrainModule(mcfg, cfg.loss).to(device)
    optimizer = torch.optim.Adam(module.parameters(), lr=t.lr, weight_decay=t.weight_decay)
    state = {"step": 0, "epoch": 0, "batch": 0, "wall_s": 0.0, "best_score": None,
             "data": _data_summary(train_seqs, val_seqs, ds), "device": str(device),
             "hardware": hardware(device), "world_size": info.world_size}
    if t.amp == "bf16":  # the attention blocks and feature flow, as in the exported bfloat16 programs
        module.model.attention_dtype = torch.bfloat16
    if init is not None:  # weights only: a new run (fresh optimiser, step 0), e.g. fine-tuning at another N
        module.model.load_state_dict(init["model"])
        if init["loss"] is not None:
            module.loss.load_state_dict(init["loss"])
        state["init"] = str(opts.init)
    if resume is not None:
        module.model.load_state_dict(resume["model"])
        module.loss.load_state_dict(resume["loss"])
        optimizer.load_state_dict(resume["optimizer"])
        state.update({k: resume["extra"]["train_state"][k] for k in ("step", "epoch", "batch", "wall_s", "best_score")})
        torch.set_rng_state(resume["extra"]["rng"]["torch"])
        if device.type == "cuda" and resume["extra"]["rng"]["cuda"]:
            torch.cuda.set_rng_state_all(resume["extra"]["rng"]["cuda"])
        if per_epoch and state["batch"] >= per_epoch:  # the checkpoint closed an epoch
            state["epoch"], state["batch"] = state["epoch"] + 1, 0
    if opts.validate_only:
        if val_loader is None:
            raise UserError("--validate-only: the config has no data.val")
        if opts.val_precision == "int8":
            from pointdifformer_ros.model.export import INT8_BLOCKS
            from pointdifformer_ros.model.int8 import quantize_linears

            quantize_linears(module.model, INT8_BLOCKS)
        val = validate(module, val_loader, device, info, [s.name for s in val_seqs], pair_source,
                       progress=opts.progress and info.is_main, passes=t.val_passes)
        if info.is_main:
            atomic_write_json(out / "val" / f"step_{state['step']:07d}.json",
                              {"step": state["step"], "weights": str(opts.init or opts.resume),
                               "precision": opts.val_precision, **val})
        return TrainResult(step=state["step"], epoch=state["epoch"], val=val, main=info.is_main)
    train_module: nn.Module = module
    if info.enabled:
        train_module = nn.parallel.DistributedDataParallel(
            module, device_ids=[device.index] if device.type == "cuda" else None, **ddp.no_forward_buffer_sync())

    weight_names = list(module.loss_weights())
    val_cols = ["val_loss"] + [f"val_{k}" for k in VAL_KEYS]
    columns = (["step", "epoch", "loss", *PART_KEYS, "lr", "grad_norm"] + weight_names
               + ["pairs_per_s", "wall_s"] + val_cols)
    log = None
    if info.is_main:
        (out / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
        log = CsvLog(out / "train_log.csv", columns, state["step"] if resume is not None else None)

    result = TrainResult(step=state["step"], epoch=state["epoch"], module=module, main=info.is_main)
    first_step = state["step"]
    bar = progress_bar(opts.progress and info.is_main, total, state["step"])
    pairs_per_step = t.batch_size * info.world_size
    interval: list[dict[str, float]] = []
    interval_start = time.perf_counter()
    run_start = time.perf_counter() - state["wall_s"]
    loop_start = time.perf_counter()

    def checkpoint(name: str, sync: bool = True) -> None:
        """Save on rank 0; with ``sync`` every rank must call it (buffers are averaged first)."""
        if sync:
            ddp.average_buffers(module, info)
        if not info.is_main:
            return
        state["wall_s"] = time.perf_counter() - run_start
        save_training_checkpoint(ckpt_dir / name, module, optimizer, state, cfg)

    def run_validation() -> dict[str, Any] | None:
        if val_loader is None:
            return None
        ddp.average_buffers(module, info)
        val = validate(module, val_loader, device, info, [s.name for s in val_seqs], pair_source,
                       progress=opts.progress and info.is_main, passes=t.val_passes)
        if info.is_main:
            atomic_write_json(out / "val" / f"step_{state['step']:07d}.json",
                        {"step": state["step"], "epoch": state["epoch"] + 1, **val})
            log.write({"step": state["step"], "epoch": state["epoch"] + 1, "val_loss": val["loss"],
                       "wall_s": time.perf_counter() - run_start, **{f"val_{k}": val.get(k) for k in VAL_KEYS}})
            score = val_score(val, t.select)
            if math.isfinite(score) and (state["best_score"] is None or score < state["best_score"]):
                state["best_score"] = score
                checkpoint("best.pt", sync=False)
        return val

    set_training(module, t.freeze_batchnorm)
    try:
        while state["step"] < end:
            epoch = state["epoch"]
            sampler.set_epoch(epoch, state["batch"])
            loader_gen.manual_seed(cfg.seed * 7919 + epoch)
            for batch in loader:
                batch = _to(batch, device)
                for group in optimizer.param_groups:
                    group["lr"] = lr_at(state["step"], total, t.lr, t.schedule)
                loss, parts, _ = train_module(batch)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                params = [p for p in module.parameters() if p.grad is not None]
                norm = torch.nn.utils.clip_grad_norm_(params, t.grad_clip if t.grad_clip else math.inf)
                # after DDP's all-reduce every rank sees the same norm, so they all skip together
                finite = bool(torch.isfinite(norm))
                if finite:
                    optimizer.step()
                state["step"] += 1
                state["batch"] += 1
                logged = torch.tensor([float(loss.detach())] + [float(parts.get(k, math.nan)) for k in PART_KEYS],
                                      dtype=torch.float64)
                logged = ddp.mean_over_ranks(logged, info, device)  # the logs show the global batch
                value = float(logged[0])
                result.losses.append(value)
                interval.append({"loss": value, **dict(zip(PART_KEYS, logged[1:].tolist()))})
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(epoch=epoch + 1, loss=f"{value:.4f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}")
                if info.is_main and (state["step"] % t.log_every == 0 or state["step"] in (total, end)):
                    now = time.perf_counter()
                    means = {k: float(np.nanmean([r[k] for r in interval])) if any(
                        math.isfinite(r[k]) for r in interval) else None for k in interval[0]}
                    log.write({"step": state["step"], "epoch": epoch + 1, **means,
                               "lr": optimizer.param_groups[0]["lr"], "grad_norm": float(norm),
                               **module.loss_weights(),
                               "pairs_per_s": len(interval) * pairs_per_step / max(now - interval_start, 1e-9),
                               "wall_s": now - run_start})
                    interval, interval_start = [], now
                    if bar is None:
                        print(eta_line(state["step"], end, first_step, now - loop_start, value), flush=True)
                if not finite and info.is_main:
                    print(f"step {state['step']}: non-finite gradient norm, update skipped", flush=True)
                if state["step"] >= end:
                    break
                if t.checkpoint_every and state["step"] % t.checkpoint_every == 0:
                    checkpoint("last.pt")
                if t.val_every and state["step"] % t.val_every == 0 and state["batch"] < per_epoch:
                    result.val = run_validation()  # extra points on the learning curve (epoch ends validate anyway)
            epoch_done = state["batch"] >= per_epoch
            result.val = run_validation() if (epoch_done or state["step"] >= end) else result.val
            checkpoint("last.pt")
            if epoch_done:
                if info.is_main and t.keep_epoch_checkpoints:
                    checkpoint(f"epoch_{epoch + 1:03d}.pt", sync=False)
                state["epoch"], state["batch"] = epoch + 1, 0
    finally:
        if bar is not None:
            bar.close()
        if log is not None:
            log.close()
    state["wall_s"] = time.perf_counter() - run_start
    result.step, result.epoch, result.wall_s = state["step"], state["epoch"], state["wall_s"]
    if info.is_main and (state["step"] > first_step or not (out / "summary.json").exists()):
        atomic_write_json(out / "summary.json", {
            "steps": state["step"], "epochs_completed": state["epoch"], "wall_s": state["wall_s"],
            "batch_size": t.batch_size, "world_size": info.world_size, "device": str(device),
            "hardware": hardware(device), "threads": torch.get_num_threads(),
            "data": state["data"], "model": mcfg.to_dict(), "final_val": result.val,
            "loss_weights": module.loss_weights()})
    return result
