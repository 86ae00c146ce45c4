"""The model's per-scan step, in this process or in a spawned one beside the map refinement.

On a 2-core CPU the refinement's C++ parts (kiss-icp, small_gicp) hold the GIL, so a model *thread*
beside them was slower than running one after the other; a model *process* runs truly in parallel.
Both executors run the same :func:`model_step`, so their results are the same for the same threads.
Encodings stay where they were made: the pipeline holds an opaque handle to its previous scan's.
Scans reach the model process through shared memory (:class:`PointChannel`).
"""
from __future__ import annotations

import contextlib
import mmap
import os
import socket
import subprocess
import sys
import time
import weakref
from multiprocessing.connection import Connection
from pathlib import Path
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.geometry import make_pose
from pointdifformer_ros.preprocess import PreprocessConfig, preprocess_samplings
from pointdifformer_ros.registration import Registrar, average_registrations, register_passes


@dataclass
class ModelOutcome:
    """One scan through the model: a handle to its encodings, its registration against the previous
    scan (None without a previous scan or when every sampling was invalid) and its quality."""

    handle: Any
    relative: np.ndarray | None
    quality: float
    timings_ms: dict[str, float] = field(default_factory=dict)


# A started model step: call it for its outcome (or its ScanError).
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


def model_step(registrar: Registrar, points: np.ndarray, preprocess: PreprocessConfig, seeds: Sequence[int],
               previous: list[object] | None, passes: int = 1,
               register_threads: int | None = None) -> tuple[list[object], np.ndarray | None, float, dict[str, float]]:
    """Sample, encode and (with a previous scan's encodings) register, ``passes`` times
    (:func:`register_passes`): (encodings, relative, quality, ms). The registration runs on
    ``register_threads`` torch threads (None: as set)."""
    t0 = time.perf_counter()
    sampled = preprocess_samplings(points, preprocess, seeds)
    t1 = time.perf_counter()
    encoded = [registrar.encode(s) for s in sampled]
    t2 = time.perf_counter()
    timings = {"preprocess": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3}
    if previous is None:
        return encoded, None, 0.0, timings
    with torch_threads(register_threads):
        regs = [register_passes(registrar, p, c, s, passes) for p, c, s in zip(previous, encoded, sampled)]
    timings["register"] = (time.perf_counter() - t2) * 1e3
    good = [r for r in regs if r.valid and np.isfinite(r.rotation).all() and np.isfinite(r.translation).all()]
    if not good:
        return encoded, None, 0.0, timings
    quality = sum(float(r.quality) for r in good) / len(regs)  # an invalid sampling counts as quality 0
    return encoded, average_registrations(good), quality, timings


def yaw_hypotheses(registrar: Registrar, points: np.ndarray, preprocess: PreprocessConfig, seed: int,
                   yaws_deg: Sequence[float], previous: list[object],
                   passes: int = 1) -> Iterator[tuple[float, np.ndarray]]:
    """Recovery: the model (``passes`` passes) on the current scan turned by each yaw, as relative poses
    of the unturned scan, one yaw at a time (a caller may refine each while the next one is computed)."""
    sampled = preprocess_samplings(points, preprocess, [seed])[0]
    for yaw in yaws_deg:
        turn = make_pose(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), np.zeros(3))
        turned = (sampled @ turn[:3, :3].T).astype(np.float32)
        reg = register_passes(registrar, previous[0], registrar.encode(turned), turned, passes)
        if reg.valid and np.isfinite(reg.rotation).all() and np.isfinite(reg.translation).all():
            yield float(yaw), make_pose(reg.rotation, reg.translation) @ turn


# from this many points up the model's chain outlasts the refinement's on a float32 CPU (AVX2, 2 cores: ~118
# against ~80 ms at 512 points; at 256, ~70 ms, it finishes first and a second thread slowed the pipeline)
SLOW_MODEL_POINTS = 512


def register_threads(configured: int, device: str, precision: str, num_points: int) -> int:
    """The model process's registration threads: ``configured``, or for 0 two where the refinement waits
    for the model (float32 or int8 attention on a CPU with two cores or more, at least SLOW_MODEL_POINTS points),
    else one. Measured on a 2-core AVX2 CPU (scripts/pipeline_rounds.py; README, Speed): at 512 points two
    took the registration from 45-48 to 30 ms and the pipeline from ~138 to ~125 ms a scan; at 256 points
    two made it 100-103 ms against 86-91 with one; with bf16 attention on a 2-core AVX-512 CPU two slowed
    it too (1.71-1.80x -> 2.04-2.19x KISS-ICP)."""
    if configured:
        return configured
    slow = device == "cpu" and precision in ("float32", "int8") and num_points >= SLOW_MODEL_POINTS
    return 2 if slow and (os.cpu_count() or 1) >= 2 else 1


class LocalModel:
    """The model step in this process: the handle is the encodings themselves."""

    def __init__(self, registrar: Registrar):
        self.registrar = registrar

    def start(self, points: np.ndarray, preprocess: PreprocessConfig, seeds: Sequence[int],
              previous: Any, passes: int = 1) -> PendingStep:
        """Run the step now; the returned PendingStep gives its outcome (or raises its ScanError)."""
        try:
            outcome = ModelOutcome(*model_step(self.registrar, points, preprocess, seeds, previous, passes))
        except ScanError as exc:
            error = exc
            return lambda: _raise(error)
        return lambda: outcome

    def hypotheses(self, points: np.ndarray, preprocess: PreprocessConfig, seed: int, yaws_deg: Sequence[float],
                   previous: Any, passes: int = 1) -> Iterator[tuple[float, np.ndarray]]:
        return yaw_hypotheses(self.registrar, points, preprocess, seed, yaws_deg, previous, passes)

    def close(self) -> None:
        pass


def _raise(error: Exception) -> Any:
    raise error


class PointChannel:
    """Scans to the model process through shared memory (a memfd both processes map) instead of the
    socket: a 1.5 MB HDL-64E scan through the socket cost the refinement ~2 ms a scan (measured), more
    when the model's core was busy. One scan at a time: the model process copies it out before it answers.
    Where memfd is missing (not Linux) the points go through the socket as before."""

    def __init__(self, fd: int | None):
        self.fd = fd  # None: through the socket
        self._map: mmap.mmap | None = None

    @classmethod
    def create(cls) -> "PointChannel":
        """The sending side: a new memfd (none where the OS has no memfd)."""
        return cls(os.memfd_create("pointdifformer-scan") if hasattr(os, "memfd_create") else None)

    def write(self, points: np.ndarray) -> Any:
        """What to send in place of a scan (N, >= 3): its shape, or float32 x, y, z through the socket.
        A C-contiguous float32 scan is sent whole (one memcpy; picking x, y, z cost ~1 ms more)."""
        points = np.asarray(points)
        if points.ndim != 2 or points.dtype != np.float32 or not points.flags.c_contiguous:
            points = np.ascontiguousarray(points[:, :3], dtype=np.float32)
        if self.fd is None:
            return np.ascontiguousarray(points[:, :3])
        size = max(points.nbytes, 1)
        if self._map is None or len(self._map) < size:
            if self._map is not None:
                self._map.close()
            os.ftruncate(self.fd, size + size // 2)  # room to grow: a denser scan need not remap
            self._map = mmap.mmap(self.fd, size + size // 2)
        self._map[: points.nbytes] = memoryview(points).cast("B")
        return tuple(points.shape)

    def read(self, sent: Any) -> np.ndarray:
        """The points that ``write`` sent as ``sent`` (a copy: the next scan overwrites the memory)."""
        if isinstance(sent, np.ndarray):
            return sent
        size = os.fstat(self.fd).st_size
        if self._map is None or len(self._map) != size:
            if self._map is not None:
                self._map.close()
            self._map = mmap.mmap(self.fd, size)
        count = int(np.prod(sent))
        return np.frombuffer(self._map, dtype=np.float32, count=count).reshape(sent).copy()

    def close(self) -> None:
        if self._map is not None:
            self._map.close()
            self._map = None
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


class ModelProcessError(RuntimeError):
    """The model process has stopped (killed, out of memory, crashed)."""


class ModelProcess:
    """The model step in a child process with its own copy of the artifact (``path``), so that it
    runs on another core while the refinement runs here. ``start`` returns at once. Encodings stay
    in the child; the handle is an integer, and only the handle passed as ``previous`` (and the new
    one) are kept there. The child is a fresh interpreter (``python -m``), not a fork or a
    multiprocessing spawn: neither ROS threads nor the caller's main module are carried into it.

    Threads: the child samples and encodes on ``threads`` torch threads, beside the refinement, and
    registers (recovery's hypotheses too) on ``register_threads`` (two help where the refinement waits
    long for the model; README, Speed). The count is fixed, not chosen by
    whether the refinement already waits: torch's reductions on one and on two threads differ in the
    last bit, and the pose must not depend on timing (same scans, same poses)."""

    def __init__(self, path: str, device: str = "cpu", precision: str = "auto", threads: int = 1,
                 register_threads: int = 1):
        ours, theirs = socket.socketpair()
        self._points = PointChannel.create()
        package_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")])))
        shared = [] if self._points.fd is None else [self._points.fd]
        self._process = subprocess.Popen(
            [sys.executable, "-m", "pointdifformer_ros.model.worker", str(theirs.fileno()), str(path), device,
             precision, str(int(threads)), str(int(register_threads)), str(shared[0] if shared else -1)],
            pass_fds=[theirs.fileno(), *shared], env=env, stdin=subprocess.DEVNULL)
        theirs.close()
        self._conn = Connection(ours.detach())
        self._pending = False
        self._next = 0
        self._closer = weakref.finalize(self, _stop, self._process, self._conn, self._points)
        self._receive()  # the model loaded (or its UserError)

    def start(self, points: np.ndarray, preprocess: PreprocessConfig, seeds: Sequence[int],
              previous: Any, passes: int = 1) -> PendingStep:
        self._finish_pending()
        self._next += 1
        handle = self._next
        xyz = self._points.write(points)
        self._send(("step", handle, xyz, preprocess, list(seeds), previous, int(passes)))
        self._pending = True

        def result() -> ModelOutcome:
            if not self._pending:
                raise RuntimeError("model step result already taken")
            self._pending = False
            relative, quality, timings = self._receive()
            return ModelOutcome(handle, relative, quality, timings)

        return result

    def hypotheses(self, points: np.ndarray, preprocess: PreprocessConfig, seed: int, yaws_deg: Sequence[float],
                   previous: Any, passes: int = 1) -> Iterator[tuple[float, np.ndarray]]:
        """The yaw hypotheses as the model process finds them: each arrives while the next is computed,
        so the caller refines one beside the model's work on the next. Closing the iterator early stops
        the model process after the hypothesis in hand."""
        self._finish_pending()
        xyz = self._points.write(points)
        self._send(("yaws", xyz, preprocess, seed, list(yaws_deg), previous, int(passes)))
        try:
            while (found := self._receive()) is not None:  # an error there ends the stream: it propagates
                yield found
        except GeneratorExit:  # closed early
            self._send(("stop",))
            with contextlib.suppress(ScanError):
                while self._receive() is not None:  # what it found before the stop arrived
                    pass
            raise

    def close(self) -> None:
        self._closer()

    def _finish_pending(self) -> None:
        if self._pending:  # a result never taken (its scan failed early): drain it
            self._pending = False
            try:
                self._receive()
            except ScanError:
                pass

    def _send(self, message: tuple) -> None:
        try:
            self._conn.send(message)
        except OSError:
            raise ModelProcessError(f"the model process has stopped (exit code {self._process.poll()})") from None

    def _receive(self) -> Any:
        try:
            kind, payload = self._conn.recv()
        except (EOFError, OSError):
            raise ModelProcessError(f"the model process has stopped (exit code {self._process.poll()})") from None
        if kind == "ok":
            return payload
        raise {"scan": ScanError, "user": UserError}.get(kind, RuntimeError)(payload)


def _stop(process: subprocess.Popen, conn: Connection, points: PointChannel) -> None:
    try:
        conn.send(("close",))
    except OSError:
        pass
    conn.close()
    try:
        process.wait(timeout=5)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
    points.close()


def _serve(conn: Any, path: str, device: str, precision: str, threads: int,
           register_threads: int, points_fd: int = -1) -> None:
    """The model process: load the artifact, then answer requests until "close" or a closed pipe."""
    import torch

    torch.set_num_threads(threads)
    try:
        from pointdifformer_ros.model.runtime import load_registrar

        registrar = load_registrar(path, device, precision)
    except UserError as exc:
        conn.send(("user", str(exc)))
        return
    except Exception as exc:  # a broken install or file: one line for the caller, not a hang
        conn.send(("user", f"cannot load model {path}: {type(exc).__name__}: {exc}"))
        return
    conn.send(("ok", None))
    channel = PointChannel(points_fd if points_fd >= 0 else None)
    encodings: dict[int, list[object]] = {}
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message[0] == "close":
            return
        if message[0] == "stop":  # the end of a stream of hypotheses (below), which has ended
            continue
        try:
            if message[0] == "step":
                _, handle, sent, preprocess, seeds, previous, passes = message
                points = channel.read(sent)
                encoded, relative, quality, timings = model_step(
                    registrar, points, preprocess, seeds, encodings.get(previous), passes, register_threads)
                encodings = {k: v for k, v in encodings.items() if k == previous}
                encodings[handle] = encoded
                conn.send(("ok", (relative, quality, timings)))
            else:
                _, sent, preprocess, seed, yaws, previous, passes = message
                points = channel.read(sent)
                with torch_threads(register_threads):
                    for found in yaw_hypotheses(registrar, points, preprocess, seed, yaws, encodings[previous], passes):
                        conn.send(("ok", found))
                        if conn.poll():  # "stop" (or "close"): the caller needs no more; read below
                            break
                conn.send(("ok", None))
        except ScanError as exc:
            conn.send(("scan", str(exc)))
        except UserError as exc:
            conn.send(("user", str(exc)))
        except Exception as exc:  # a bug in the model process must reach the caller, not hang it
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent closes this one
    _fd, _path, _device, _precision, _threads, _register_threads, _points_fd = sys.argv[1:8]
    _serve(Connection(int(_fd)), _path, _device, _precision, int(_threads), int(_register_threads), int(_points_fd))
