"""`pointdifformer bench`: steady-state per-scan latency of the odometry model, by stage.

Per scan = preprocess the raw scan + HKS + the encode program on the new scan + the register program
against the cached previous scan: exactly what the node does for every scan. Each (device, N) runs
in its own subprocess, so peak memory is that configuration's alone.

Without --model (or for an N other than the model's) the architecture is exported with seeded
random weights first and labelled so; latency does not depend on the weight values. The finer split
(backbone / attention / correspondence / svd) times the eager modules of the same architecture.
Wall times on a shared machine are noisy: the CPU time of the process and the load average are
reported alongside.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from pointdifformer_ros.datasets.kitti import check_scan_sizes, read_bin
from pointdifformer_ros.errors import UserError
from pointdifformer_ros.odometry.config import MODEL_SCHEDULES, PipelineConfig


def synthetic_raw_scan(index: int, seed: int = 0) -> np.ndarray:
    """A KITTI-sized raw scan (64 beams x 1800 azimuths) of a street (ground plane between two facades)
    seen from 1.73 m height; the range noise differs per index. Only for timing: sizes and ranges are
    realistic, the geometry (a featureless corridor) is not meant for registration."""
    rng = np.random.default_rng(seed + index)
    elev = np.deg2rad(np.linspace(-24.8, 2.0, 64))[:, None]
    azim = np.linspace(-np.pi, np.pi, 1800, endpoint=False)[None, :]
    dx, dy, dz = np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev) * np.ones_like(azim)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_ground = np.where(dz < -1e-3, -1.73 / dz, np.inf)
        r_wall = np.where(dy > 1e-3, 9.0 / dy, np.where(dy < -1e-3, -7.5 / dy, np.inf))
    r = np.minimum(np.minimum(r_ground, r_wall), 80.0) + rng.normal(0, 0.02, dz.shape)
    pts = np.stack([dx * r, dy * r, dz * r], axis=-1).reshape(-1, 3)
    return pts[r.reshape(-1) < 79.0].astype(np.float32)


def _scan_files(scans: str, count: int) -> list[Path]:
    """The first ``count`` KITTI .bin files of the --scans folder, each checked (readable, whole points)."""
    folder = Path(scans)
    if not folder.is_dir():
        raise UserError(f"--scans {scans}: {'not a folder' if folder.exists() else 'no such folder'}")
    files = sorted(folder.glob("*.bin"))[:count]
    if not files:
        raise UserError(f"--scans {scans}: no KITTI .bin files there")
    check_scan_sizes(files, 4, "float32 x, y, z, reflectance")
    return files


def _load_scans(scans: str | None, count: int) -> tuple[list[np.ndarray], str]:
    if scans is None:
        return [synthetic_raw_scan(i) for i in range(count)], "synthetic street scans"
    out = [read_bin(f, 4)[:, :3] for f in _scan_files(scans, count)]
    return out, f"{len(out)} scans from {scans}"


def _stats(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "mean": statistics.fmean(values),
            "p90": float(np.percentile(values, 90)), "min": min(values)}


def measure(job: dict[str, Any]) -> dict[str, Any]:
    """Worker: time the runtime loop on one (device, N). Runs in a fresh process (see run())."""
    import torch

    from pointdifformer_ros.model.runtime import load_registrar
    from pointdifformer_ros.preprocess import PreprocessConfig, preprocess

    torch.set_num_threads(job["threads"])
    torch.manual_seed(0)
    device, n = job["device"], job["num_points"]
    registrar = load_registrar(job["model"], device, job["precision"])
    pre_cfg = PreprocessConfig(num_points=n)
    raws, source = _load_scans(job["scans"], job["warmup"] + job["repeats"] + 1)
    rss_loaded = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    load_before = os.getloadavg()
    rows: list[dict[str, float]] = []
    previous = None
    for i in range(job["warmup"] + job["repeats"] + 1):
        raw = raws[i % len(raws)]
        c0, t0 = time.process_time(), time.perf_counter()
        pts = preprocess(raw, pre_cfg, seed=0)
        t1 = time.perf_counter()
        current = registrar.encode(pts)
        t2 = time.perf_counter()
        if previous is not None:
            reg = registrar.register(previous, current)
            if not np.isfinite(reg.rotation).all():
                raise RuntimeError("benchmark produced a non-finite pose")
        t3 = time.perf_counter()
        c3 = time.process_time()
        previous = current
        if i > job["warmup"]:
            rows.append({"total": (t3 - t0) * 1e3, "cpu": (c3 - c0) * 1e3, "preprocess": (t1 - t0) * 1e3,
                         "hks": current.timings_ms["hks"], "encode_network": current.timings_ms["network"],
                         "register": (t3 - t2) * 1e3})
    result: dict[str, Any] = {
        "ms_per_scan": statistics.median(r["total"] for r in rows),
        "ms_per_scan_stats": _stats([r["total"] for r in rows]),
        "cpu_ms_per_scan": statistics.median(r["cpu"] for r in rows),
        "stages_ms": {k: statistics.median(r[k] for r in rows)
                      for k in ("preprocess", "hks", "encode_network", "register")},
        "threads": job["threads"],
        "repeats": len(rows),
        "weights": job["weights"],
        "precision": registrar.precision,
        "scans": source,
        "load_avg_1min": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_after_load_mb": rss_loaded,
    }
    if device == "cuda":
        result["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    result["split_ms"] = eager_split(registrar.metadata["config"], n, device, job["repeats"], result["precision"])
    if job.get("pipeline"):
        result.update(measure_pipeline(registrar, raws, job["warmup"], job.get("model_schedule", "on_demand")))
    if job.get("hks"):
        from pointdifformer_ros.model.config import HKSConfig
        from pointdifformer_ros.model.hks import compare_methods

        result["hks_methods"] = compare_methods(preprocess(raws[0], pre_cfg, seed=0),
                                                HKSConfig(**registrar.metadata["config"]["hks"]))
    return result


def eager_split(config: dict[str, Any], n: int, device: str, repeats: int, precision: str) -> dict[str, Any]:
    """Median ms of each part of the architecture (eager modules, seeded random weights, one scan pair)."""
    import torch

    from pointdifformer_ros.model.config import ModelConfig
    from pointdifformer_ros.model.export import with_precision
    from pointdifformer_ros.model.modules.correspondence import attention_correspondences
    from pointdifformer_ros.model.modules.procrustes import weighted_procrustes
    from pointdifformer_ros.model.pointdifformer import PointDifformer

    cfg = ModelConfig.from_dict({**config, "num_points": n})
    model = with_precision(PointDifformer(cfg), precision).to(device)
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(1, n, 3, generator=g) * 60 - 30).to(device)
    hks = torch.rand(1, n, cfg.hks.num_times, generator=g).to(device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def timed(fn) -> tuple[float, Any]:
        times, out = [], None
        for i in range(repeats + 1):
            sync()
            t0 = time.perf_counter()
            out = fn()
            sync()
            if i:
                times.append((time.perf_counter() - t0) * 1e3)
        return statistics.median(times), out

    with torch.inference_mode():
        t_backbone, feat = timed(lambda: model.backbone(pts * cfg.input_scale, model._attention_autocast(pts)))
        t_hks, hks_embed = timed(lambda: model.hks_embedding(hks))
        with model._attention_autocast(feat):
            t_self, (s_att, s_att_n) = timed(lambda: model.self_attention(feat, hks_embed))
            t_proj, (q, k, v) = timed(lambda: model.cross_attention.project(s_att, s_att_n))
            t_cross, sc = timed(lambda: model.cross_attention(s_att.float(), q.float(), k.float(), v.float()))
        f = feat + sc.float()
        t_corr, corr = timed(lambda: attention_correspondences(f, f, pts, pts, cfg.topk_ratio))
        t_w, (wc, wm) = timed(lambda: model.weights(corr))
        t_svd, _ = timed(lambda: weighted_procrustes(corr.src, corr.ref, wc, wm, cfg.svd_rank_tol))
    return {"backbone": t_backbone + t_hks, "attention": t_self + t_proj + 2 * t_cross,
            "correspondence": t_corr + t_w, "svd": t_svd,
            "detail": {"point_diffusion_net": t_backbone, "hks_embedding": t_hks, "self_attention": t_self,
                       "cross_projections": t_proj, "cross_attention_per_direction": t_cross}}


def _random_artifact(config: dict[str, Any] | None, n: int, out_dir: Path, devices: list[str],
                     precision: str) -> Path:
    """Seeded random weights exported with only the programs the workers on ``devices`` will run
    (each precision costs a full export)."""
    import torch

    from pointdifformer_ros.model.artifact import choose_precision
    from pointdifformer_ros.model.config import ModelConfig
    from pointdifformer_ros.model.export import PRECISIONS, export_model
    from pointdifformer_ros.model.pointdifformer import PointDifformer

    path = out_dir / f"random_{n}.pt2"
    needed = tuple({choose_precision({"precisions": list(PRECISIONS)}, path, d, precision) for d in devices})
    torch.manual_seed(0)
    cfg = ModelConfig.from_dict({**config, "num_points": n}) if config else ModelConfig(num_points=n)
    model = PointDifformer(cfg)
    return export_model(model, path, n, weights="random (seeded; latency does not depend on weight values)",
                        precisions=needed)


# the knocked pass of --pipeline: every KNOCK_EVERY-th scan seen from a frame turned and shifted (alternating
# signs), like replay's --knocks 22.5,2.5: the knocked scan and the one after it are abrupt pairs
KNOCK_EVERY = 4
KNOCK_YAW_DEG, KNOCK_SHIFT_M = 20.0, 2.0


def _knock(raw: np.ndarray, index: int) -> np.ndarray:
    """``raw`` seen from a frame turned by +-KNOCK_YAW_DEG and shifted by +-KNOCK_SHIFT_M in x and y."""
    from scipy.spatial.transform import Rotation

    from pointdifformer_ros.geometry import invert, make_pose, transform_points

    sign = 1.0 if (index // KNOCK_EVERY) % 2 else -1.0
    knock = make_pose(Rotation.from_euler("z", sign * KNOCK_YAW_DEG, degrees=True).as_matrix(),
                      [sign * KNOCK_SHIFT_M, -sign * KNOCK_SHIFT_M, 0.0])
    return transform_points(invert(knock), raw).astype(np.float32)


def _pipeline_pass(registrar: Any, raws: list[np.ndarray], warmup: int, schedule: str,
                   knocked: bool) -> dict[str, Any]:
    """One pass of the default pipeline and of KISS-ICP's own loop over ``raws`` (10 Hz stamps), scan by
    scan in turn so that both see the machine in the same state; with ``knocked``, every KNOCK_EVERY-th
    scan knocked. Per timed scan: both wall times, the pipeline's stages, and whether the pair was abrupt."""
    from pointdifformer_ros.evaluation.baselines import ScanToMapOdometry
    from pointdifformer_ros.evaluation.runner import replay_pipeline_config
    from pointdifformer_ros.odometry.pipeline import OdometryPipeline

    pipeline = OdometryPipeline(registrar, replay_pipeline_config(registrar.preprocess, model_schedule=schedule))
    kiss = ScanToMapOdometry("kiss-icp")
    rows = []
    try:
        for i, raw in enumerate(raws):
            hit = knocked and i > warmup and i % KNOCK_EVERY == 0
            scan = _knock(raw, i) if hit else raw
            t0 = time.perf_counter()
            step = pipeline.process(0.1 * i, scan)
            t1 = time.perf_counter()
            kiss.step(scan)
            if i > warmup:
                abrupt = knocked and i % KNOCK_EVERY in (0, 1)  # the knocked scan and the one after it
                rows.append(((t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3, step.timings_ms, abrupt))
    finally:
        pipeline.close()
    return {"rows": rows, "stats": pipeline.stats}


def measure_pipeline(registrar: Any, raws: list[np.ndarray], warmup: int,
                     schedule: str = "on_demand") -> dict[str, Any]:
    """The default odometry pipeline (model + map refinement, ``schedule``) beside KISS-ICP's own loop on the
    same scans: the steady state (per-scan medians and p95, the pipeline's stages), then the same scans with
    every KNOCK_EVERY-th knocked (median and largest cost of an abrupt pair, and of the recoveries)."""
    steady = _pipeline_pass(registrar, raws, warmup, schedule, knocked=False)
    rows = steady["rows"]
    pipe, kiss = [r[0] for r in rows], [r[1] for r in rows]
    keys = sorted({k for r in rows for k in r[2]})
    knocked = _pipeline_pass(registrar, raws, warmup, schedule, knocked=True)
    abrupt = [r for r in knocked["rows"] if r[3]]
    stats = knocked["stats"]
    return {"pipeline_schedule": schedule,
            "pipeline_ms_per_scan": statistics.median(pipe), "pipeline_p95_ms": float(np.percentile(pipe, 95)),
            "pipeline_stages_ms": {k: statistics.median(r[2].get(k, 0.0) for r in rows) for k in keys},
            "pipeline_candidates": dict(steady["stats"].candidates),
            "pipeline_model_pairs": steady["stats"].model_pairs,
            "kiss_icp_ms_per_scan": statistics.median(kiss), "kiss_icp_p95_ms": float(np.percentile(kiss, 95)),
            "knocked": {"pairs": len(abrupt),
                        "pipeline_ms_median": statistics.median(r[0] for r in abrupt) if abrupt else None,
                        "pipeline_ms_max": max((r[0] for r in abrupt), default=None),
                        "kiss_icp_ms_median": statistics.median(r[1] for r in abrupt) if abrupt else None,
                        "kiss_icp_ms_max": max((r[1] for r in abrupt), default=None),
                        "model_pairs": stats.model_pairs, "recoveries": stats.recoveries,
                        "recovery_ms_mean": stats.recovery_ms / stats.recoveries if stats.recoveries else None,
                        "candidates": dict(stats.candidates)}}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help='print {"cpu": {"1024": {"ms_per_scan": ...}}}')
    parser.add_argument("--model", type=Path, default=None,
                        help="model artifact to time (default: the architecture with random weights)")
    parser.add_argument("--num-points", type=int, nargs="+", default=[512, 1024, 2048])
    parser.add_argument("--device", nargs="+", default=None, choices=["cpu", "cuda"],
                        help="default: cpu, plus cuda when available")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=20, help="timed scans per configuration")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--precision", choices=["auto", "float32", "bfloat16", "int8"], default="auto",
                        help="programs to run (auto: bfloat16 attention if the CPU has bf16 units, else int8 "
                             "linear layers, when the model has them)")
    parser.add_argument("--scans", default=None, help="directory of KITTI .bin scans (default: synthetic scans)")
    parser.add_argument("--hks", action="store_true", help="also compare HKS eigen-solver routes (ms, error)")
    parser.add_argument("--pipeline", action="store_true",
                        help="also time the whole default pipeline (model + map refinement) by stage, beside "
                             "KISS-ICP on the same scans (use --scans with real scans: the synthetic ones are a corridor)")
    parser.add_argument("--model-schedule", choices=MODEL_SCHEDULES, default=PipelineConfig.model_schedule,
                        help="--pipeline: when the pipeline runs the model (default %(default)s)")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    import torch

    if args.worker is not None:  # internal: one measurement in this fresh process
        print(json.dumps(measure(json.loads(args.worker))))
        return 0
    devices = args.device or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    if "cuda" in devices and not torch.cuda.is_available():
        raise UserError("--device cuda: torch sees no CUDA device")
    if any(n < 32 for n in args.num_points):
        raise UserError("--num-points: each N must be >= 32")
    if args.repeats < 1 or args.warmup < 0 or args.threads < 1:
        raise UserError("--repeats and --threads must be >= 1, --warmup >= 0")
    if args.scans is not None:  # before any export: a bad folder fails at once, not in a worker
        _scan_files(args.scans, args.warmup + args.repeats + 1)
    model_meta = None
    if args.model is not None:
        from pointdifformer_ros.model.artifact import read_metadata

        model_meta = read_metadata(args.model)
    results: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="pointdifformer-bench-") as tmp:
        for n in args.num_points:
            if model_meta is not None and model_meta["num_points"] == n:
                path, weights = args.model, f"trained ({args.model})"
            else:
                config = model_meta["config"] if model_meta else None
                path = _random_artifact(config, n, Path(tmp), devices, args.precision)
                weights = "random (seeded; architecture of " + (str(args.model) if args.model else "the default config") + ")"
            for device in devices:
                job = {"model": str(path), "device": device, "num_points": n, "threads": args.threads,
                       "repeats": args.repeats, "warmup": args.warmup, "weights": weights, "scans": args.scans,
                       "hks": args.hks, "precision": args.precision, "pipeline": args.pipeline,
                       "model_schedule": args.model_schedule}
                res = _spawn(job)
                results.setdefault(device, {})[str(n)] = res
                if not args.json:
                    _print_row(device, n, res)
    if args.json:
        print(json.dumps(results, indent=1))
    return 0


def _spawn(job: dict[str, Any]) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "pointdifformer_ros.cli", "bench", "--worker", json.dumps(job)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1].removeprefix("pointdifformer bench: error: ")
        raise UserError(f"bench worker for {job['device']} N={job['num_points']} failed: {tail}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _print_row(device: str, n: int, r: dict[str, Any]) -> None:
    s, sp = r["stages_ms"], r["split_ms"]
    st = r["ms_per_scan_stats"]
    print(f"{device} N={n}: {r['ms_per_scan']:.1f} ms/scan (median of {r['repeats']}; min {st['min']:.1f}, "
          f"p90 {st['p90']:.1f}; CPU time {r['cpu_ms_per_scan']:.1f} ms; {r['threads']} threads; "
          f"load avg {r['load_avg_1min'][0]}->{r['load_avg_1min'][1]})")
    print(f"  runtime stages: preprocess {s['preprocess']:.1f}  hks {s['hks']:.1f}  encode {s['encode_network']:.1f}"
          f"  register {s['register']:.1f} ms")
    print(f"  architecture split (eager): backbone {sp['backbone']:.1f}  attention {sp['attention']:.1f}"
          f"  correspondence {sp['correspondence']:.1f}  svd {sp['svd']:.2f} ms")
    mem = f"peak RSS {r['peak_rss_mb']:.0f} MB (after load {r['rss_after_load_mb']:.0f} MB)"
    if "peak_cuda_mb" in r:
        mem += f", peak CUDA {r['peak_cuda_mb']:.0f} MB"
    print(f"  {mem}; precision {r['precision']}; weights {r['weights']}")
    if "pipeline_ms_per_scan" in r:
        stages = "  ".join(f"{k} {v:.1f}" for k, v in r["pipeline_stages_ms"].items())
        ratio = r["pipeline_ms_per_scan"] / r["kiss_icp_ms_per_scan"]
        print(f"  pipeline ({r['pipeline_schedule']}): {r['pipeline_ms_per_scan']:.1f} ms/scan (p95 "
              f"{r['pipeline_p95_ms']:.1f}) = {ratio:.2f} x KISS-ICP's {r['kiss_icp_ms_per_scan']:.1f} ms (p95 "
              f"{r['kiss_icp_p95_ms']:.1f}); stages (ms): {stages}")
        k = r["knocked"]
        if k["pairs"]:
            recovery = f", {k['recoveries']} recoveries"
            recovery += f" of {k['recovery_ms_mean']:.0f} ms" if k["recoveries"] else ""
            print(f"  knocked ({KNOCK_YAW_DEG:g} deg, {KNOCK_SHIFT_M:g} m every {KNOCK_EVERY} scans; "
                  f"{k['pairs']} abrupt pairs): pipeline {k['pipeline_ms_median']:.1f} ms median, {k['pipeline_ms_max']:.1f} max; KISS-ICP "
                  f"{k['kiss_icp_ms_median']:.1f} median, {k['kiss_icp_ms_max']:.1f} max{recovery}")
    for route, row in r.get("hks_methods", {}).items():
        err = f", max rel err vs full dense {row['max_rel_err']:.1e}" if "max_rel_err" in row else ""
        print(f"  hks {route}: {row['ms']:.1f} ms{err}")
