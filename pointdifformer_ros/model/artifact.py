"""The shipped model file: one PT2 archive with the exported ``encode`` and ``register`` programs
and a JSON metadata record (N, K, config, versions, training data summary).

The float32 pair ("encode", "register") is always present and exact; a second pair
("encode_bfloat16", "register_bfloat16") runs the attention blocks in bfloat16, ~3x faster on CPUs
with AMX/AVX512-BF16, and a third ("encode_int8", "register_int8") their linear layers in dynamic int8
(model/int8.py), ~2.5x faster products on CPUs without bf16 units. ``precision="auto"`` picks
bfloat16 on CPUs with bf16 units, else int8 where torch has the x86 int8 kernels. All programs use the
same float32 parameters, and the file stores each distinct payload once (~1 x the state dict, plus the
graphs); its top folder is always ARCHIVE_ROOT, so an export is byte-for-byte reproducible.

Loading never unpickles: before ``load_pt2`` runs, the archive is opened as a plain zip and rejected
unless every weight and constant is stored as raw tensor bytes (no pickled payloads, no custom or
opaque objects) and the sample-input records are empty (torch would otherwise fall back to
``torch.load(weights_only=False)`` on them). Nothing here imports the model classes.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from torch.export import ExportedProgram

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.model.int8 import int8_supported  # also registers the int8 programs' op

FORMAT = "pointdifformer-model-1"
PRECISIONS = ("float32", "bfloat16", "int8")
METADATA_FILE = "metadata.json"
ARCHIVE_ROOT = "pointdifformer"  # the zip's top folder
PAYLOAD_DIRS = ("data/weights/", "data/constants/")
_WRITER_RECORDS = {".data/version", ".data/serialization_id", "byteorder"}  # written by PyTorchFileWriter itself
ENCODE_OUTPUTS = ("feat", "self_att", "cross_q", "cross_k", "cross_v")
REGISTER_OUTPUTS = ("rotation", "translation", "quality", "valid")


def program_names(precision: str) -> tuple[str, str]:
    """Archive names of the (encode, register) programs of one precision."""
    suffix = "" if precision == "float32" else f"_{precision}"
    return f"encode{suffix}", f"register{suffix}"


def cpu_has_bf16() -> bool:
    """True when the CPU has native bfloat16 matrix units (AMX or AVX512-BF16)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


@dataclass
class ModelArtifact:
    """A loaded artifact: the two callables (graph modules) of one precision, and the metadata."""

    encode: Callable[..., tuple[torch.Tensor, ...]]
    register: Callable[..., tuple[torch.Tensor, ...]]
    metadata: dict[str, Any]
    path: Path
    precision: str


def write_artifact(path: str | Path, programs: dict[str, tuple[ExportedProgram, ExportedProgram]],
                   metadata: dict[str, Any]) -> Path:
    """Package {precision: (encode, register)} and the metadata atomically into ``path`` (.pt2)."""
    from torch.export.pt2_archive._package import package_pt2

    path = Path(path)
    if path.suffix != ".pt2":
        raise UserError(f"model file {path}: the name must end in .pt2")
    if "float32" not in programs or not set(programs) <= set(PRECISIONS):
        raise ValueError(f"write_artifact: need float32 programs, optional {', '.join(PRECISIONS[1:])}; "
                         f"got {sorted(programs)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "encode_outputs": list(ENCODE_OUTPUTS), "register_outputs": list(REGISTER_OUTPUTS),
            "precisions": [p for p in PRECISIONS if p in programs], **metadata}
    named = {}
    for precision, eps in programs.items():
        for name, ep in zip(program_names(precision), eps):
            # example inputs would be stored as a pickle; the loader refuses those
            ep.example_inputs = None
            named[name] = ep
    buffer = io.BytesIO()
    package_pt2(buffer, exported_programs=named, extra_files={METADATA_FILE: json.dumps(meta, indent=1, default=str)})
    # written under a fixed file name so that the zip's top folder (named after the file) is always
    # ARCHIVE_ROOT, whatever the target is called
    with tempfile.TemporaryDirectory(prefix=".pointdifformer-", dir=path.parent) as tmpdir:
        tmp = Path(tmpdir) / f"{ARCHIVE_ROOT}.pt2"
        _write_deduplicated(buffer, tmp)
        os.replace(tmp, path)
    return path


def _write_deduplicated(packaged: io.BytesIO, dst: Path) -> None:
    """Copy a package_pt2 archive to ``dst``, storing each distinct weight/constant payload once.

    package_pt2 writes every program's full state dict separately, so the four programs (which share
    byte-identical float32 parameters) would hold four copies. Payload files with the same bytes and
    dtype are merged here and the programs' payload configs are pointed at the one copy; load_pt2
    resolves each program's tensors through its config, so nothing else changes.
    """
    from torch.export.pt2_archive._package import PT2ArchiveWriter

    with zipfile.ZipFile(packaged) as zf:
        members = {_strip_root(n): n for n in zf.namelist()}
        configs = {key: json.loads(zf.read(name)) for key, name in members.items()
                   if key.startswith(PAYLOAD_DIRS) and key.endswith("_config.json")}
        dtypes: dict[str, set[str]] = {}
        for key, config in configs.items():
            folder = key.rsplit("/", 1)[0] + "/"
            for fqn, entry in config["config"].items():
                if entry.get("use_pickle") or entry.get("tensor_meta") is None:
                    raise ValueError(f"write_artifact: {key} stores {fqn!r} as a pickle; load_artifact would refuse it")
                dtypes.setdefault(folder + entry["path_name"], set()).add(str(entry["tensor_meta"]["dtype"]))
        renamed: dict[str, str] = {}  # payload member -> the member holding its bytes in dst
        kept: dict[tuple[str, str, tuple[str, ...]], str] = {}
        counts: dict[str, int] = {}
        payloads: list[tuple[str, bytes]] = []
        for key in sorted(dtypes, key=_natural_key):
            data = zf.read(members[key])
            folder, name = key.rsplit("/", 1)
            identity = (folder, hashlib.sha256(data).hexdigest(), tuple(sorted(dtypes[key])))
            if identity not in kept:
                prefix = name.rstrip("0123456789")
                index = counts.get(folder + "/" + prefix, 0)
                counts[folder + "/" + prefix] = index + 1
                kept[identity] = f"{folder}/{prefix}{index}"
                payloads.append((kept[identity], data))
            renamed[key] = kept[identity]
        with PT2ArchiveWriter(os.fspath(dst)) as writer:
            for key, data in payloads:
                writer.write_bytes(key, data)
            for key, name in members.items():
                if key in dtypes or key in _WRITER_RECORDS:
                    continue  # payloads are written above; the zip writer adds its own records
                if key in configs:
                    config = configs[key]
                    folder = key.rsplit("/", 1)[0] + "/"
                    for entry in config["config"].values():
                        entry["path_name"] = renamed[folder + entry["path_name"]].rsplit("/", 1)[1]
                    writer.write_string(key, json.dumps(config))
                else:
                    writer.write_bytes(key, zf.read(name))


def _natural_key(name: str) -> tuple[str, int]:
    """Sort weight_2 before weight_10 (stable payload numbering)."""
    stem = name.rstrip("0123456789")
    return stem, int(name[len(stem):] or -1)


def read_metadata(path: str | Path) -> dict[str, Any]:
    """Validate the archive (see module docstring) and return its metadata, without loading programs."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"model file {path}: {'is a folder, not a .pt2 file' if path.is_dir() else 'no such file'}")
    try:
        with zipfile.ZipFile(path) as zf:
            names = {_strip_root(n): n for n in zf.namelist()}
            present = {n[len("models/"):-len(".json")] for n in names if n.startswith("models/") and n.endswith(".json")}
            known = {name for p in PRECISIONS for name in program_names(p)}
            if present - known:
                raise UserError(f"model file {path}: unexpected programs {sorted(present - known)}")
            wanted = set(program_names("float32")) | {n for p in PRECISIONS[1:] for n in program_names(p)
                                                       if set(program_names(p)) & present}
            for prog in sorted(wanted):
                for what, key in (("program", f"models/{prog}.json"),
                                  ("weights", f"data/weights/{prog}_weights_config.json"),
                                  ("constants", f"data/constants/{prog}_constants_config.json")):
                    if key not in names:
                        raise UserError(f"model file {path}: missing the {prog} {what} ({key})")
                _check_payloads(path, prog, json.loads(zf.read(names[f"data/weights/{prog}_weights_config.json"])))
                _check_payloads(path, prog, json.loads(zf.read(names[f"data/constants/{prog}_constants_config.json"])))
                sample = names.get(f"data/sample_inputs/{prog}.pt")
                if sample is not None and zf.getinfo(sample).file_size:
                    raise UserError(f"model file {path}: {prog} carries pickled sample inputs; refusing to load")
            for key in names:
                if key.startswith(("data/aotinductor/", "data/executorch/", "xl_model_weights/")):
                    raise UserError(f"model file {path}: unsupported payload {key}")
            if f"extra/{METADATA_FILE}" not in names:
                raise UserError(f"model file {path}: no {METADATA_FILE}; not a PointDifformer model")
            meta = json.loads(zf.read(names[f"extra/{METADATA_FILE}"]))
    except (zipfile.BadZipFile, OSError, KeyError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"model file {path}: corrupt or not a .pt2 archive ({type(exc).__name__}: {exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise UserError(f"model file {path}: format {found!r}, expected {FORMAT!r}")
    for key in ("num_points", "k", "hks_channels", "config"):
        if key not in meta:
            raise UserError(f"model file {path}: metadata lacks {key!r}")
    if not isinstance(meta["config"], dict) or not isinstance(meta["config"].get("hks"), dict):
        raise UserError(f"model file {path}: metadata lacks 'config.hks' (the HKS settings the model was trained with)")
    return meta


def choose_precision(meta: dict[str, Any], path: Path, device: str, precision: str) -> str:
    """The precision to run (see :func:`load_artifact`); UserError when the file lacks it."""
    available = meta.get("precisions", ["float32"])
    if precision == "auto":
        precision = "float32"
        if device == "cpu" and "bfloat16" in available and cpu_has_bf16():
            precision = "bfloat16"
        elif device == "cpu" and "int8" in available and int8_supported():
            precision = "int8"
    if precision == "int8" and device != "cpu":
        raise UserError(f"model file {path}: int8 programs run on the CPU only (device {device})")
    if precision not in available:
        raise UserError(f"model file {path}: has no {precision} programs (has {', '.join(available)})")
    return precision


def load_artifact(path: str | Path, device: str = "cpu", precision: str = "auto") -> ModelArtifact:
    """Validate, then load the programs of ``precision`` as callables on ``device`` ("cpu" or "cuda").

    precision "auto" on the CPU: bfloat16 when the file has it and the CPU has bf16 units, else int8 when
    the file has it and torch has the x86 int8 kernels, else float32; float32 on CUDA.
    Only that precision's two programs are deserialised (torch's JSON decoding is most of a load).
    """
    from torch.export.pt2_archive._package import load_pt2

    path = Path(path)
    meta = read_metadata(path)
    precision = choose_precision(meta, path, device, precision)
    encode_name, register_name = program_names(precision)
    try:
        contents = load_pt2(_with_programs(path, {encode_name, register_name}))
    except Exception as exc:
        raise UserError(f"model file {path}: cannot be loaded ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
    programs = contents.exported_programs
    if encode_name not in programs or register_name not in programs:
        raise UserError(f"model file {path}: programs {sorted(programs)} lack {encode_name}/{register_name}")
    _check_signature(path, programs[encode_name], meta)
    modules = []
    for name in (encode_name, register_name):
        ep = programs[name]
        if device != "cpu":
            from torch.export.passes import move_to_device_pass

            ep = move_to_device_pass(ep, device)
        modules.append(ep.module())
    return ModelArtifact(modules[0], modules[1], meta, path, precision)


def _with_programs(path: Path, keep: set[str]) -> io.BytesIO:
    """The archive in memory without the records of programs other than ``keep`` (the weight
    payloads are shared, so they all stay)."""
    def other_program(name: str) -> bool:
        rel = _strip_root(name)
        return any(rel in (f"models/{p}.json", f"data/weights/{p}_weights_config.json",
                           f"data/constants/{p}_constants_config.json", f"data/sample_inputs/{p}.pt")
                   for p in {n for p in PRECISIONS for n in program_names(p)} - keep)

    buffer = io.BytesIO()
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            if not other_program(info.filename):
                dst.writestr(info, src.read(info))
    buffer.seek(0)
    return buffer


def _strip_root(name: str) -> str:
    """Zip member name without the archive's top folder (ARCHIVE_ROOT; older files: the file's name)."""
    return name.split("/", 1)[1] if "/" in name else name


def _check_payloads(path: Path, prog: str, config: Any) -> None:
    entries = config.get("config") if isinstance(config, dict) else None
    if not isinstance(entries, dict):
        raise UserError(f"model file {path}: {prog} payload config is malformed")
    for fqn, entry in entries.items():
        if not isinstance(entry, dict) or entry.get("use_pickle", True):
            raise UserError(f"model file {path}: {prog} stores {fqn!r} as a pickle; refusing to load")
        name = str(entry.get("path_name", ""))
        if not name.startswith(("weight_", "tensor_")):
            raise UserError(f"model file {path}: {prog} stores {fqn!r} as {name!r} (only raw tensors are allowed)")


def _check_signature(path: Path, ep: ExportedProgram, meta: dict[str, Any]) -> None:
    """The encode program's input shapes must agree with the metadata (N, HKS channels)."""
    user = [spec.arg.name for spec in ep.graph_signature.input_specs if spec.kind.name == "USER_INPUT"]
    shapes = {node.name: tuple(node.meta["val"].shape) for node in ep.graph.nodes
              if node.op == "placeholder" and node.name in user}
    got = [shapes[n] for n in user]
    want = [(1, meta["num_points"], 3), (1, meta["num_points"], meta["hks_channels"])]
    if got != want:
        raise UserError(f"model file {path}: encode program takes {got}, metadata says {want}")
