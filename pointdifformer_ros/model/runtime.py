"""Run an exported model in the odometry pipeline: ``load_registrar(path) -> ModelRegistrar``.

Only the artifact (programs + metadata) and the numpy HKS are needed; the model classes are not
imported. Each scan is encoded once (HKS + encode program) and the result cached by the caller.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.model.artifact import PRECISIONS, choose_precision, load_artifact, read_metadata
from pointdifformer_ros.model.config import HKSConfig
from pointdifformer_ros.model.hks import heat_kernel_signature
from pointdifformer_ros.preprocess import PreprocessConfig
from pointdifformer_ros.registration import Registration


def preprocess_from_metadata(metadata: dict[str, Any]) -> PreprocessConfig:
    """The preprocessing an artifact expects: its metadata's ``preprocess`` (or the training run's),
    with ``num_points`` the N the artifact is specialised to. The model owns its preprocessing."""
    raw = metadata.get("preprocess") or (metadata.get("training") or {}).get("preprocess") or {}
    names = {f.name for f in dataclasses.fields(PreprocessConfig)}
    kwargs = {k: v for k, v in raw.items() if k in names} if isinstance(raw, dict) else {}
    kwargs["num_points"] = int(metadata["num_points"])
    return PreprocessConfig(**kwargs)


def shipped_model_path() -> Path:
    """Where the package's trained model lives (pointdifformer_ros/models/pointdifformer.pt2)."""
    return Path(__file__).resolve().parents[1] / "models" / "pointdifformer.pt2"


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda"):
        raise UserError(f"device {device!r}: expected cpu, cuda or auto")
    if device == "cuda" and not torch.cuda.is_available():
        raise UserError("device cuda requested but torch sees no CUDA device")
    return device


@dataclass
class EncodedScan:
    """A scan's cached encoding: its points and the encode program's outputs (batch 1)."""

    points: torch.Tensor
    features: tuple[torch.Tensor, ...]
    timings_ms: dict[str, float] = field(default_factory=dict)


class ModelRegistrar:
    """pipeline.Registrar backed by an exported PointDifformer artifact. The metadata is read and
    checked at once; the programs load on first use or :meth:`load` (a process that hands the
    model to a model process never needs them)."""

    def __init__(self, path: str | Path, device: str = "cpu", precision: str = "auto", load: bool = True):
        self.device = resolve_device(device)
        self.path = Path(path)
        self.metadata: dict[str, Any] = read_metadata(self.path)
        self.precision = choose_precision(self.metadata, self.path, self.device, precision)
        self.num_points: int = int(self.metadata["num_points"])
        self.preprocess: PreprocessConfig = preprocess_from_metadata(self.metadata)
        try:
            self.hks_config = HKSConfig(**self.metadata["config"]["hks"])
        except (TypeError, ValueError) as exc:
            raise UserError(f"model file {self.path}: metadata 'config.hks' is not valid ({exc})") from None
        self._programs: tuple[Any, Any] | None = None
        self.last_timings_ms: dict[str, float] = {}
        if load:
            self.load()

    def load(self) -> None:
        """Load the encode and register programs (once; UserError when they cannot be)."""
        if self._programs is None:
            artifact = load_artifact(self.path, self.device, self.precision)
            self._programs = (artifact.encode, artifact.register)

    @property
    def loaded(self) -> bool:
        return self._programs is not None

    def encode(self, points: np.ndarray) -> EncodedScan:
        """HKS + encode program for one preprocessed scan (num_points, 3) float32."""
        points = np.asarray(points)
        if points.shape != (self.num_points, 3):
            raise UserError(f"model {self.path.name} expects ({self.num_points}, 3) points, got {points.shape}; "
                            f"set preprocess.num_points to {self.num_points}")
        if not np.isfinite(points).all():
            raise ScanError("scan has non-finite coordinates after preprocessing")
        points = np.ascontiguousarray(points, dtype=np.float32)
        t0 = time.perf_counter()
        hks = heat_kernel_signature(points, self.hks_config)
        t1 = time.perf_counter()
        pts = torch.from_numpy(points).unsqueeze(0).to(self.device)
        with torch.inference_mode():
            feats = tuple(self._program(0)(pts, torch.from_numpy(hks).unsqueeze(0).to(self.device)))
        self._sync()
        t2 = time.perf_counter()
        timings = {"hks": (t1 - t0) * 1e3, "network": (t2 - t1) * 1e3}
        self.last_timings_ms = dict(timings)
        return EncodedScan(pts, feats, timings)

    def register(self, previous: EncodedScan, current: EncodedScan) -> Registration:
        """Pose of the current scan in the previous scan's frame (p_prev = R p_cur + t)."""
        t0 = time.perf_counter()
        with torch.inference_mode():
            rot, trans, quality, valid = self._program(1)(current.points, *current.features,
                                                          previous.points, *previous.features)
        rot = rot[0].double().cpu().numpy()
        trans = trans[0].double().cpu().numpy()
        q = float(quality[0])
        ok = bool(valid[0]) and np.isfinite(rot).all() and np.isfinite(trans).all() and np.isfinite(q)
        self.last_timings_ms = {"register": (time.perf_counter() - t0) * 1e3}
        if not ok:
            return Registration(np.eye(3), np.zeros(3), 0.0, False)
        return Registration(rot, trans, float(np.clip(q, 0.0, 1.0)), True)

    def _program(self, index: int) -> Any:
        self.load()
        assert self._programs is not None
        return self._programs[index]

    def _sync(self) -> None:
        if self.device == "cuda":
            torch.cuda.synchronize()


def load_registrar(path: str | Path | None = None, device: str = "cpu", precision: str = "auto",
                   load: bool = True) -> ModelRegistrar:
    """A Registrar for the artifact at ``path`` (None: the shipped model).

    device: "cpu", "cuda" or "auto". precision: "auto" (on the CPU bfloat16 attention where the CPU has
    bf16 units, else int8 linear layers, when the file has them; else float32), "float32" (exact),
    "bfloat16" or "int8". load False: the programs load
    on first use (the pipeline loads them unless its model runs in a model process).
    """
    if precision not in ("auto", *PRECISIONS):
        raise UserError(f"precision {precision!r}: expected auto, {', '.join(PRECISIONS)}")
    if path is None:
        path = shipped_model_path()
        if not path.is_file():
            raise UserError(f"no model at {path}; train one with `pointdifformer train` or pass --model")
    return ModelRegistrar(path, device, precision, load)
