"""Training configuration: a YAML file parsed into dataclasses, with one-line errors.

Layout (every section optional except ``data.train``)::

    seed: 0
    model: {preset: default, <ModelConfig field>: value, ...}
    preprocess: {num_points: 1024, voxel_size: ..., ...}      # PreprocessConfig fields
    data:
      cache_dir: null           # default RUN_DIR/cache; point several runs at one cache to share it
      variants: 4               # precomputed (augmented) samplings per scan
      gaps: [1, 2, 3]           # frame gaps of scan pairs
      single_scan: {ratio: 0.25, ...}
      motion: {ratio: 1.0, max_translation: 10.0, ...}   # synthetic relative motions (MotionConfig)
      train: [SOURCE, ...]
      val: [SOURCE, ...]
    augment: {noise: {...}, crop: {...}, dropout: {...}, rain: {...}}
    train: {batch_size: 4, epochs: 10, lr: 1.0e-4, ...}

A SOURCE is ``{path: DIR_OR_BAG, sequence: "00", start: 0, limit: 100}`` (any reader input) or
``{sim: {preset: urban, sensor: hdl64, trajectory: "kitti:00:0", seed: 1, frames: 100}}``.
A sim source may list ``starts: [0, 500, ...]``: one segment per start on the same
trajectory, seeds ``seed, seed + 1, ...`` — how the release config names many segments compactly.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.model.loss import CorrespondenceLossConfig


@dataclass(frozen=True)
class SourceSpec:
    """One sequence of scans with ground-truth poses."""

    kind: str  # "path" or "sim"
    name: str
    path: str | None = None
    sequence: str | None = None
    start: int = 0
    limit: int | None = None
    points_topic: str | None = None
    gt_topic: str | None = None
    gt_file: str | None = None
    sim: dict[str, Any] = field(default_factory=dict)  # simulator options (preset, sensor, ...)

    def to_dict(self) -> dict[str, Any]:
        """The config-file form of this source (what :func:`config_from_dict` reads back)."""
        if self.kind == "sim":
            return {"name": self.name, "sim": dict(self.sim)}
        d = {k: getattr(self, k) for k in ("name", "path", "sequence", "start", "limit", "points_topic",
                                          "gt_topic", "gt_file")}
        return {k: v for k, v in d.items() if v is not None}

    def key(self) -> dict[str, Any]:
        """What identifies this source's scans (the name is only a label)."""
        d = dataclasses.asdict(self)
        d.pop("name")
        return d


@dataclass(frozen=True)
class SingleScanConfig:
    """The paper's single-scan pairs: a random rigid transform applied to one scan."""

    ratio: float = 0.0  # single-scan pairs per scan (0.25: one for every 4 scans)
    translation: tuple[float, float, float] = (1.0, 2.0, 0.5)  # U[-a, a] per axis, metres
    roll_deg: tuple[float, float] = (0.0, 5.0)
    pitch_deg: tuple[float, float] = (0.0, 5.0)
    yaw_deg: tuple[float, float] = (0.0, 30.0)


@dataclass(frozen=True)
class MotionConfig:
    """Synthetic relative motions of a global registrar: one scan paired with another sampling of itself,
    moved by a random motion that is not centred on zero (vehicles mostly move forward).

    Ground-plane translation: length U[0, max_translation], heading within ±forward_cone_deg of +x with
    probability forward_prob, else any heading; z U[-z, z]; yaw U[-yaw_deg, yaw_deg]; roll and pitch
    U[-roll_pitch_deg, roll_pitch_deg].
    """

    ratio: float = 0.0  # pairs per scan (training); validation: data.val_motion_ratio
    max_translation: float = 10.0
    z: float = 0.5
    yaw_deg: float = 45.0
    roll_pitch_deg: float = 5.0
    forward_prob: float = 0.8
    forward_cone_deg: float = 30.0


@dataclass(frozen=True)
class DataConfig:
    train: tuple[SourceSpec, ...]
    val: tuple[SourceSpec, ...] = ()
    cache_dir: str | None = None
    variants: int = 4
    gaps: tuple[int, ...] = (1,)
    single_scan: SingleScanConfig = field(default_factory=SingleScanConfig)
    cache_workers: int = 1  # processes that build the cache (HKS is the expensive part)
    cache_seed: int = 0  # seeds the augmented variants; part of the cache key
    # Pair-level augmentation against a learned motion prior (training only): a consecutive pair is
    # used backwards (src = the earlier scan) with probability reverse_prob, and both scans of a pair
    # are turned by one yaw in U[-pair_yaw_deg, pair_yaw_deg] with probability pair_yaw_prob.
    reverse_prob: float = 0.0
    pair_yaw_prob: float = 0.0
    pair_yaw_deg: float = 180.0
    # Against matching by position (a shortcut while motions are small against the point spacing):
    # with probability src_offset_prob the source scan is moved by a random rigid offset, translation
    # U[-a, a] per axis (metres) and yaw U[-src_offset_yaw_deg, src_offset_yaw_deg], ground truth
    # adjusted, as if registration started from a wrong initial guess.
    src_offset_prob: float = 0.0
    src_offset: tuple[float, float, float] = (2.0, 2.0, 0.3)
    src_offset_yaw_deg: float = 5.0
    motion: MotionConfig = field(default_factory=MotionConfig)
    # Scan pairs (i, i + gap) whose true translation is longer than this are left out (null: none),
    # e.g. gaps up to 15 on a highway would otherwise reach 40 m.
    max_pair_translation: float | None = None
    # Validation pairs: these frame gaps (clean variant 0), plus val_motion_ratio synthetic-motion pairs
    # per scan (clean samplings 0 and 1 of one scan, fixed motions drawn from val_motion, else data.motion;
    # give val_motion where a run changes data.motion, so its validation stays the same pairs).
    val_gaps: tuple[int, ...] = (1,)
    val_motion_ratio: float = 0.0
    val_motion: MotionConfig | None = None


@dataclass(frozen=True)
class NoiseAug:
    prob: float = 0.0
    sigma: tuple[float, float] = (0.0, 0.1)  # metres, U[lo, hi] per variant


@dataclass(frozen=True)
class CropAug:
    prob: float = 0.0  # the paper's 25 m x 15 m region removed from the 60 m x 30 m area


@dataclass(frozen=True)
class DropoutAug:
    prob: float = 0.0
    rate: tuple[float, float] = (0.0, 0.3)


@dataclass(frozen=True)
class RainAug:
    prob: float = 0.0
    clutter: tuple[float, float] = (0.005, 0.03)  # spurious near returns, fraction of the scan
    max_range: float = 8.0  # metres; rain returns sit close to the sensor
    dropout: tuple[float, float] = (0.0, 0.1)  # returns lost to rain


@dataclass(frozen=True)
class AugmentConfig:
    noise: NoiseAug = field(default_factory=NoiseAug)
    crop: CropAug = field(default_factory=CropAug)
    dropout: DropoutAug = field(default_factory=DropoutAug)
    rain: RainAug = field(default_factory=RainAug)

    @property
    def active(self) -> bool:
        return any(a.prob > 0 for a in (self.noise, self.crop, self.dropout, self.rain))


@dataclass(frozen=True)
class ScheduleConfig:
    name: str = "constant"  # constant | cosine | step
    warmup_steps: int = 0
    min_lr: float = 0.0  # cosine floor
    step_size: int = 1000  # step schedule: multiply by gamma every step_size steps
    gamma: float = 0.5


@dataclass(frozen=True)
class OptimConfig:
    batch_size: int = 4
    epochs: int = 10
    max_steps: int | None = None
    lr: float = 1.0e-4
    weight_decay: float = 0.0
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    grad_clip: float | None = 1.0  # max global grad norm; null disables
    num_workers: int = 0
    checkpoint_every: int = 0  # steps between mid-epoch checkpoints (0: epoch ends only)
    log_every: int = 10
    val_every: int = 0  # steps between extra mid-epoch validations (0: epoch ends only)
    val_batch_size: int = 8
    val_max_pairs: int | None = None
    val_passes: int = 1  # model passes per validation pair (as the pipeline's model_passes)
    keep_epoch_checkpoints: bool = True
    tf32: bool = True  # CUDA only
    amp: str = "off"  # "bf16": forward and loss under bfloat16 autocast (CUDA or CPU); weights stay float32
    select: str = "rmse"  # best.pt by "rmse" (val_score) or "basin" (share of pairs within 1 m and 5 deg)
    # BatchNorm layers normalise with their running statistics (from --init) in training too, and keep
    # them: fine-tuning on a sensor mix then learns under the normalisation that inference uses
    freeze_batchnorm: bool = False


@dataclass(frozen=True)
class TrainConfig:
    data: DataConfig
    seed: int = 0
    model: dict[str, Any] = field(default_factory=dict)
    preprocess: dict[str, Any] = field(default_factory=dict)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    train: OptimConfig = field(default_factory=OptimConfig)
    loss: CorrespondenceLossConfig = field(default_factory=CorrespondenceLossConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (YAML/JSON-safe), the inverse of :func:`config_from_dict`."""
        out = _plain(dataclasses.asdict(self))
        out["data"]["train"] = [s.to_dict() for s in self.data.train]
        out["data"]["val"] = [s.to_dict() for s in self.data.val]
        return out


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


# ---------------------------------------------------------------- parsing helpers


def _fail(where: str, msg: str) -> UserError:
    return UserError(f"{where}: {msg}")


def _mapping(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _fail(where, f"expected a mapping, got {type(value).__name__}")
    return value


def _build(cls: type, raw: Any, where: str, nested: dict[str, Any] | None = None) -> Any:
    """Construct a frozen dataclass from a mapping, checking names and scalar types."""
    raw = dict(_mapping(raw, where))
    nested = nested or {}
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise _fail(where, f"unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
    kwargs: dict[str, Any] = {}
    for name, value in raw.items():
        sub = f"{where}.{name}"
        if name in nested:
            kwargs[name] = nested[name](value, sub)
            continue
        kwargs[name] = _coerce(value, known[name], sub)
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a required field missing
        raise _fail(where, str(exc).split(")", 1)[-1].strip() or str(exc)) from None


def _coerce(value: Any, f: dataclasses.Field, where: str) -> Any:
    """Check a scalar/tuple value against the field's declared type (as a string annotation)."""
    t = str(f.type)
    optional = "None" in t
    if value is None:
        if optional:
            return None
        raise _fail(where, "must not be null")
    if t.startswith("tuple"):
        if not isinstance(value, (list, tuple)):
            value = [value] if "..." in t else None
            if value is None:
                raise _fail(where, "expected a list")
        inner = "float" if "float" in t else "int"
        items = [_scalar(v, inner, where) for v in value]
        if "..." not in t:
            n = t.count(inner)
            if len(items) != n:
                raise _fail(where, f"expected {n} values, got {len(items)}")
        return tuple(items)
    for kind in ("bool", "int", "float", "str"):
        if t.startswith(kind) or t == f"{kind} | None":
            return _scalar(value, kind, where)
    if t.startswith("dict"):
        return dict(_mapping(value, where))
    raise _fail(where, f"unsupported type {t}")  # pragma: no cover - a programming error


def _scalar(value: Any, kind: str, where: str) -> Any:
    if kind == "bool":
        if not isinstance(value, bool):
            raise _fail(where, f"expected true/false, got {value!r}")
        return value
    if kind == "str":
        if not isinstance(value, (str, int)) or isinstance(value, bool):
            raise _fail(where, f"expected a string, got {value!r}")
        return str(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(where, f"expected a number, got {value!r}")
    if kind == "int":
        if isinstance(value, float) and not value.is_integer():
            raise _fail(where, f"expected an integer, got {value!r}")
        return int(value)
    if not math.isfinite(float(value)):
        raise _fail(where, f"expected a finite number, got {value!r}")
    return float(value)


_SOURCE_KEYS = {"path", "sequence", "start", "limit", "points_topic", "gt_topic", "gt_file", "name"}


def _sources(raw: Any, where: str, base: Path) -> tuple[SourceSpec, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise _fail(where, "expected a list of sources")
    out: list[SourceSpec] = []
    for i, item in enumerate(raw):
        out.extend(_source(item, f"{where}[{i}]", base))
    return tuple(out)


def _source(item: Any, where: str, base: Path) -> list[SourceSpec]:
    item = dict(_mapping(item, where))
    if "sim" in item:
        extra = sorted(set(item) - {"sim", "name"})
        if extra:
            raise _fail(where, f"unknown key {extra[0]!r} beside 'sim'")
        sim = dict(_mapping(item["sim"], f"{where}.sim"))
        frames = sim.get("frames")
        if not isinstance(frames, int) or isinstance(frames, bool) or frames < 2:
            raise _fail(f"{where}.sim.frames", "needs an integer >= 2")
        seed = sim.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise _fail(f"{where}.sim.seed", f"expected an integer, got {seed!r}")
        starts = sim.pop("starts", None)
        _check_sim(sim, f"{where}.sim")
        label = str(item.get("name") or _sim_label(sim))
        if starts is None:
            return [SourceSpec(kind="sim", name=label, sim=sim)]
        traj = sim.get("trajectory")
        if not isinstance(traj, str) or traj.count(":") != 1:
            raise _fail(f"{where}.sim.starts", "needs trajectory 'kitti:NN' or 'boreas:SEQUENCE' without a start")
        if not isinstance(starts, list) or not starts or not all(isinstance(s, int) and s >= 0 for s in starts):
            raise _fail(f"{where}.sim.starts", "expected a non-empty list of frame indices >= 0")
        return [SourceSpec(kind="sim", name=f"{label}:{s}",
                           sim={**sim, "trajectory": f"{traj}:{s}", "seed": seed + k})
                for k, s in enumerate(starts)]
    if "path" not in item:
        raise _fail(where, "needs 'path' (a reader input) or 'sim' (simulator options)")
    unknown = sorted(set(item) - _SOURCE_KEYS)
    if unknown:
        raise _fail(where, f"unknown key {unknown[0]!r}")
    path = Path(str(item["path"])).expanduser()
    if not path.is_absolute():
        path = (base / path).resolve()
    start = item.get("start", 0)
    limit = item.get("limit")
    if not isinstance(start, int) or start < 0:
        raise _fail(f"{where}.start", "expected an integer >= 0")
    if limit is not None and (not isinstance(limit, int) or limit < 2):
        raise _fail(f"{where}.limit", "expected an integer >= 2")
    opt = {k: (None if item.get(k) is None else str(item[k]))
           for k in ("sequence", "points_topic", "gt_topic", "gt_file")}
    if opt["gt_file"] is not None and not Path(opt["gt_file"]).is_absolute():
        opt["gt_file"] = str((base / opt["gt_file"]).resolve())
    name = str(item.get("name") or f"{path.name}" + (f":{opt['sequence']}" if opt["sequence"] else ""))
    return [SourceSpec(kind="path", name=name, path=str(path), start=start, limit=limit, **opt)]


def _check_sim(sim: dict[str, Any], where: str) -> None:
    """Reject unknown simulator options and bad values now, not after an hour of caching."""
    from pointdifformer_ros.simulator.simulate import SimConfig

    names = {f.name for f in dataclasses.fields(SimConfig)}
    unknown = sorted(set(sim) - names)
    if unknown:
        raise _fail(where, f"unknown simulator option {unknown[0]!r} (known: {', '.join(sorted(names))}, starts)")
    if "trajectory" in sim and not isinstance(sim["trajectory"], str):
        raise _fail(f"{where}.trajectory", f"expected a string, got {sim['trajectory']!r}")
    try:
        SimConfig(**sim).validate()
    except UserError as exc:
        raise _fail(where, str(exc)) from None
    except TypeError as exc:
        raise _fail(where, str(exc)) from None


def _sim_label(sim: dict[str, Any]) -> str:
    parts = [str(sim.get(k)) for k in ("preset", "sensor", "trajectory") if sim.get(k) is not None]
    return "sim:" + ":".join(parts + [f"s{sim.get('seed', 0)}"])


def _positive(value: float | int | None, where: str, allow_zero: bool = False) -> None:
    if value is None:
        return
    if value < 0 or (value == 0 and not allow_zero):
        raise _fail(where, f"must be {'>= 0' if allow_zero else '> 0'}, got {value}")


def _validate(cfg: TrainConfig, source: str) -> None:
    d, t, a = cfg.data, cfg.train, cfg.augment
    if not d.train:
        raise _fail(f"{source}: data.train", "needs at least one source")
    if d.variants < 1:
        raise _fail(f"{source}: data.variants", "must be >= 1")
    if not d.gaps or any(g < 1 for g in d.gaps):
        raise _fail(f"{source}: data.gaps", "must be a non-empty list of frame gaps >= 1")
    if not d.val_gaps or any(g < 1 for g in d.val_gaps):
        raise _fail(f"{source}: data.val_gaps", "must be a non-empty list of frame gaps >= 1")
    for name, value in (("single_scan.ratio", d.single_scan.ratio), ("motion.ratio", d.motion.ratio),
                        ("val_motion_ratio", d.val_motion_ratio)):
        if value < 0:
            raise _fail(f"{source}: data.{name}", "must be >= 0")
    for name, m in (("motion", d.motion), ("val_motion", d.val_motion)):
        if m is not None and (min(m.max_translation, m.z, m.yaw_deg, m.roll_pitch_deg) < 0
                              or not 0 <= m.forward_cone_deg <= 180):
            raise _fail(f"{source}: data.{name}", "ranges must be >= 0 and forward_cone_deg in [0, 180]")
    _positive(d.max_pair_translation, f"{source}: data.max_pair_translation")
    if any(a < 0 for a in d.src_offset) or d.src_offset_yaw_deg < 0:
        raise _fail(f"{source}: data.src_offset", "offsets must be >= 0")
    for name, value in (("reverse_prob", d.reverse_prob), ("pair_yaw_prob", d.pair_yaw_prob),
                        ("src_offset_prob", d.src_offset_prob), ("motion.forward_prob", d.motion.forward_prob)):
        if not 0.0 <= value <= 1.0:
            raise _fail(f"{source}: data.{name}", f"must be in [0, 1], got {value}")
    if not 0.0 <= d.pair_yaw_deg <= 180.0:
        raise _fail(f"{source}: data.pair_yaw_deg", f"must be in [0, 180], got {d.pair_yaw_deg}")
    if d.cache_workers < 1:
        raise _fail(f"{source}: data.cache_workers", "must be >= 1")
    for name, aug in (("noise", a.noise), ("crop", a.crop), ("dropout", a.dropout), ("rain", a.rain)):
        if not 0.0 <= aug.prob <= 1.0:
            raise _fail(f"{source}: augment.{name}.prob", f"must be in [0, 1], got {aug.prob}")
    for name, (lo, hi), top in (("noise.sigma", a.noise.sigma, math.inf), ("dropout.rate", a.dropout.rate, 0.95),
                                ("rain.clutter", a.rain.clutter, 1.0), ("rain.dropout", a.rain.dropout, 0.95)):
        if not 0.0 <= lo <= hi <= top:
            raise _fail(f"{source}: augment.{name}", f"needs 0 <= lo <= hi <= {top}, got [{lo}, {hi}]")
    _positive(t.batch_size, f"{source}: train.batch_size")
    _positive(t.epochs, f"{source}: train.epochs")
    _positive(t.max_steps, f"{source}: train.max_steps")
    _positive(t.lr, f"{source}: train.lr")
    _positive(t.weight_decay, f"{source}: train.weight_decay", allow_zero=True)
    _positive(t.grad_clip, f"{source}: train.grad_clip")
    _positive(t.num_workers, f"{source}: train.num_workers", allow_zero=True)
    _positive(t.checkpoint_every, f"{source}: train.checkpoint_every", allow_zero=True)
    _positive(t.log_every, f"{source}: train.log_every")
    _positive(t.val_every, f"{source}: train.val_every", allow_zero=True)
    _positive(t.val_batch_size, f"{source}: train.val_batch_size")
    _positive(t.val_max_pairs, f"{source}: train.val_max_pairs")
    _positive(t.val_passes, f"{source}: train.val_passes")
    if t.amp not in ("off", "bf16"):
        raise _fail(f"{source}: train.amp", f"must be off or bf16, got {t.amp!r}")
    if t.select not in ("rmse", "basin"):
        raise _fail(f"{source}: train.select", f"must be rmse or basin, got {t.select!r}")
    if t.schedule.name not in ("constant", "cosine", "step"):
        raise _fail(f"{source}: train.schedule.name", f"must be constant, cosine or step, got {t.schedule.name!r}")
    _positive(t.schedule.warmup_steps, f"{source}: train.schedule.warmup_steps", allow_zero=True)
    _positive(t.schedule.step_size, f"{source}: train.schedule.step_size")
    _positive(t.schedule.gamma, f"{source}: train.schedule.gamma")
    _positive(t.schedule.min_lr, f"{source}: train.schedule.min_lr", allow_zero=True)
    for name in ("matching_weight", "virtual_weight"):
        _positive(getattr(cfg.loss, name), f"{source}: loss.{name}", allow_zero=True)
    for name in ("matching_sigma", "matching_radius"):
        _positive(getattr(cfg.loss, name), f"{source}: loss.{name}")


def config_from_dict(raw: Any, source: str = "config", base: Path | None = None) -> TrainConfig:
    """Parse and validate a config mapping; ``source`` names it in errors, ``base`` anchors relative paths."""
    base = base or Path.cwd()
    raw = dict(_mapping(raw, source))
    known = {"seed", "model", "preprocess", "data", "augment", "train", "loss"}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise _fail(source, f"unknown section {unknown[0]!r} (known: {', '.join(sorted(known))})")
    if "data" not in raw:
        raise _fail(source, "missing section 'data' (with a 'train' list of sources)")

    def data(value: Any, where: str) -> DataConfig:
        return _build(DataConfig, value, where, nested={
            "train": lambda v, w: _sources(v, w, base),
            "val": lambda v, w: _sources(v, w, base),
            "single_scan": lambda v, w: _build(SingleScanConfig, v, w),
            "motion": lambda v, w: _build(MotionConfig, v, w),
            "val_motion": lambda v, w: None if v is None else _build(MotionConfig, v, w),
            "cache_dir": lambda v, w: None if v is None else str((base / str(v)).resolve()),
        })

    def augment(value: Any, where: str) -> AugmentConfig:
        return _build(AugmentConfig, value, where, nested={
            "noise": lambda v, w: _build(NoiseAug, v, w), "crop": lambda v, w: _build(CropAug, v, w),
            "dropout": lambda v, w: _build(DropoutAug, v, w), "rain": lambda v, w: _build(RainAug, v, w)})

    def optim(value: Any, where: str) -> OptimConfig:
        return _build(OptimConfig, value, where, nested={"schedule": lambda v, w: _build(ScheduleConfig, v, w)})

    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise _fail(f"{source}: seed", f"expected an integer >= 0, got {seed!r}")
    cfg = TrainConfig(
        data=data(raw["data"], f"{source}: data"),
        seed=seed,
        model=dict(_mapping(raw.get("model"), f"{source}: model")),
        preprocess=dict(_mapping(raw.get("preprocess"), f"{source}: preprocess")),
        augment=augment(raw.get("augment"), f"{source}: augment"),
        train=optim(raw.get("train"), f"{source}: train"),
        loss=_build(CorrespondenceLossConfig, raw.get("loss"), f"{source}: loss"),
    )
    _validate(cfg, source)
    return cfg


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> TrainConfig:
    """Read a training YAML file; relative paths inside resolve against the file's folder.

    ``overrides``: ``section.key=value`` strings (value parsed as YAML) applied before validation,
    e.g. ``data.src_offset_prob=0.5`` or ``train.schedule.warmup_steps=100``.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise UserError(f"{path}: cannot read config ({exc.strerror})") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise UserError(f"{path}:{where} invalid YAML ({getattr(exc, 'problem', None) or exc})") from None
    for item in overrides:
        raw = _apply_override(raw, item)
    return config_from_dict(raw, source=str(path), base=path.resolve().parent)


def _apply_override(raw: Any, item: str) -> dict[str, Any]:
    key, sep, text = item.partition("=")
    parts = key.strip().split(".")
    if not sep or not all(parts):
        raise UserError(f"--set {item!r}: expected section.key=value")
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        raise UserError(f"--set {item!r}: the value is not valid YAML") from None
    if isinstance(value, str):  # YAML 1.1 reads 3e-4 (no dot) as a string
        try:
            value = float(value)
        except ValueError:
            pass
    out = dict(_mapping(raw, "config"))
    node = out
    for name in parts[:-1]:
        child = node.get(name)
        if child is not None and not isinstance(child, dict):
            raise UserError(f"--set {item!r}: {name} is not a section")
        node[name] = dict(child or {})
        node = node[name]
    node[parts[-1]] = value
    return out


def replace(cfg: TrainConfig, **train_overrides: Any) -> TrainConfig:
    """Copy with ``train`` fields overridden (CLI flags); None values are ignored."""
    overrides = {k: v for k, v in train_overrides.items() if v is not None}
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **overrides)) if overrides else cfg
