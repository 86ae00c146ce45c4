"""The scans the model holds and its work on them: each scan sampled and encoded once, when a pair first
needs it or ahead of time, and the pairs registered on fixed thread counts. The executors of
:mod:`pointdifformer_ros.model.worker` answer from a :class:`ScanStore`, in this process or in the model's."""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from pointdifformer_ros.errors import ScanError
from pointdifformer_ros.geometry import make_pose
from pointdifformer_ros.preprocess import PreprocessConfig, preprocess_samplings
from pointdifformer_ros.registration import Registrar, average_registrations, register_passes


@dataclass
class ModelOutcome:
    """A pair through the model: its registration (None when every sampling was invalid), its quality
    and the model's time on it (ms: what it encoded for this pair, and the registration)."""

    relative: np.ndarray | None
    quality: float
    timings_ms: dict[str, float] = field(default_factory=dict)


# A requested registration: call it for its outcome (or its ScanError).
PendingStep = Callable[[], ModelOutcome]


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """torch's intra-op threads set to ``threads`` inside the block (None: unchanged)."""
    if threads is None:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass
class HeldScan:
    """A scan the model holds: its points until they are sampled, then its samplings and encodings."""

    points: np.ndarray | None
    preprocess: PreprocessConfig
    seeds: tuple[int, ...]
    sampled: list[np.ndarray] | None = None
    encoded: list[object] | None = None
    error: Exception | None = None  # what sampling or encoding raised; raised again to whoever asks


class ScanStore:
    """The recent scans of one chain and the model's work on them: at most the newest scan and the one
    the pipeline keeps (its previous accepted scan). Each scan is sampled and encoded once, when a pair
    first needs it or, with ``encode_ahead``, when :meth:`work` finds the model idle. The registrations
    run on ``register_threads`` torch threads (None: as set)."""

    def __init__(self, registrar: Registrar, register_threads: int | None = None, encode_ahead: bool = False):
        self.registrar = registrar
        self.register_threads = register_threads
        self.encode_ahead = encode_ahead
        self.scans: dict[int, HeldScan] = {}

    def add(self, handle: int, points: np.ndarray, preprocess: PreprocessConfig, seeds: Sequence[int],
            keep: int | None) -> None:
        """Hold a new scan; every other scan but ``keep`` is dropped."""
        self.scans = {k: v for k, v in self.scans.items() if k == keep}
        self.scans[handle] = HeldScan(points, preprocess, tuple(seeds))

    def encode(self, handle: int, timings: dict[str, float] | None = None) -> HeldScan:
        """The scan ``handle``, sampled and encoded (now, if it was not yet: its ms added to ``timings``)."""
        held = self.scans.get(handle)
        if held is None:
            raise ScanError(f"the model holds no scan {handle} (dropped or never sent); no model estimate")
        if held.encoded is None and held.error is None:
            t0 = time.perf_counter()
            try:
                held.sampled = preprocess_samplings(held.points, held.preprocess, held.seeds)
                t1 = time.perf_counter()
                held.encoded = [self.registrar.encode(s) for s in held.sampled]
            except Exception as exc:  # kept for the pair that needs this scan, raised there
                held.error = exc
            else:
                if timings is not None:
                    timings["preprocess"] = timings.get("preprocess", 0.0) + (t1 - t0) * 1e3
                    timings["encode"] = timings.get("encode", 0.0) + (time.perf_counter() - t1) * 1e3
            held.points = None
        if held.error is not None:
            raise held.error
        return held

    def work(self) -> bool:
        """With ``encode_ahead``, encode the newest scan not yet encoded, else the kept one; False when
        none waits."""
        for handle in sorted(self.scans, reverse=True) if self.encode_ahead else ():
            held = self.scans[handle]
            if held.encoded is None and held.error is None:
                with contextlib.suppress(Exception):  # kept in the scan for whoever asks
                    self.encode(handle)
                return True
        return False

    def register(self, previous: int, handle: int, passes: int = 1) -> ModelOutcome:
        """The model's registration of scan ``handle`` to scan ``previous`` (``passes`` passes,
        :func:`register_passes`), the K samplings' registrations averaged."""
        timings: dict[str, float] = {}
        before, current = self.encode(previous, timings), self.encode(handle, timings)
        t0 = time.perf_counter()
        with torch_threads(self.register_threads):
            regs = [register_passes(self.registrar, p, c, s, passes)
                    for p, c, s in zip(before.encoded, current.encoded, current.sampled)]  # type: ignore[arg-type]
        timings["register"] = (time.perf_counter() - t0) * 1e3
        good = [r for r in regs if r.valid and np.isfinite(r.rotation).all() and np.isfinite(r.translation).all()]
        if not good:
            return ModelOutcome(None, 0.0, timings)
        quality = sum(float(r.quality) for r in good) / len(regs)  # an invalid sampling counts as quality 0
        return ModelOutcome(average_registrations(good), quality, timings)

    def hypotheses(self, handle: int, previous: int, yaws_deg: Sequence[float],
                   passes: int = 1) -> Iterator[tuple[float, np.ndarray]]:
        """Recovery: the model (``passes`` passes) on scan ``handle``'s first sampling turned by each yaw,
        as relative poses of the unturned scan, one yaw at a time (a caller may refine each while the next
        one is computed)."""
        before, current = self.encode(previous), self.encode(handle)
        sampled = current.sampled[0]  # type: ignore[index]
        with torch_threads(self.register_threads):
            for yaw in yaws_deg:
                turn = make_pose(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), np.zeros(3))
                turned = (sampled @ turn[:3, :3].T).astype(np.float32)
                reg = register_passes(self.registrar, before.encoded[0], self.registrar.encode(turned),  # type: ignore[index]
                                      turned, passes)
                if reg.valid and np.isfinite(reg.rotation).all() and np.isfinite(reg.translation).all():
                    yield float(yaw), make_pose(reg.rotation, reg.translation) @ turn
