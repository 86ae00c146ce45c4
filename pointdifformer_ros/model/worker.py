"""The model's side of the pipeline, in this process or in a spawned one beside the map refinement.

On a 2-core CPU the refinement's C++ parts (kiss-icp, small_gicp) hold the GIL, so a model *thread*
beside them was slower than running one after the other; a model *process* runs truly in parallel.
Both executors hold the recent scans in a :class:`~pointdifformer_ros.model.store.ScanStore` and answer
from it, so their results are the same for the same threads. The pipeline hands every scan over at once
(``submit``, which never waits) and asks for a pair's registration only when it needs one; a scan travels
to the model process when a pair needs it, or at once with ``encode_ahead`` (the process then encodes the
newest scan while idle, skipping scans it has no time for). Scans reach the model process each in a memfd
of its own (:class:`ScanChannel`).
"""
from __future__ import annotations

import contextlib
import mmap
import os
import socket
import subprocess
import sys
import weakref
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from pointdifformer_ros.errors import ScanError, UserError
from pointdifformer_ros.model.store import ModelOutcome, PendingStep, ScanStore
from pointdifformer_ros.preprocess import PreprocessConfig
from pointdifformer_ros.registration import Registrar


# from this many points up the model's chain outlasts the refinement's on a float32 CPU (AVX2, 2 cores: ~118
# against ~80 ms at 512 points; at 256, ~70 ms, it finishes first and a second thread slowed the pipeline)
SLOW_MODEL_POINTS = 512


def register_threads(configured: int, device: str, precision: str, num_points: int) -> int:
    """The model process's registration threads: ``configured``, or for 0 two where the refinement waits
    for the model (float32 or int8 attention on a CPU with two cores or more, at least SLOW_MODEL_POINTS points),
    else one. Measured on a 2-core AVX2 CPU (scripts/pipeline_rounds.py; docs/measurements.md): at 512 points
    two took the registration from 45-48 to 30 ms."""
    if configured:
        return configured
    slow = device == "cpu" and precision in ("float32", "int8") and num_points >= SLOW_MODEL_POINTS
    return 2 if slow and (os.cpu_count() or 1) >= 2 else 1


def _answered(compute: Callable[[], ModelOutcome]) -> PendingStep:
    """``compute`` run now; the PendingStep gives its outcome or raises its ScanError."""
    try:
        outcome = compute()
    except ScanError as exc:
        error = exc
        return lambda: _raise(error)
    return lambda: outcome


def _raise(error: Exception) -> Any:
    raise error


class LocalModel:
    """The model in this process: each scan is encoded when a pair first needs it."""

    def __init__(self, registrar: Registrar):
        self.store = ScanStore(registrar)
        self._next = 0

    def submit(self, points: np.ndarray, preprocess: PreprocessConfig, seeds: Sequence[int],
               keep: int | None) -> int:
        """Hold a scan (a copy) for later pairs; returns its handle. ``keep``: the one older scan to keep."""
        self._next += 1
        self.store.add(self._next, np.array(points), preprocess, seeds, keep)
        return self._next

    def request(self, previous: int, handle: int, passes: int = 1) -> PendingStep:
        """The registration of scan ``handle`` to ``previous``, computed now."""
        return _answered(lambda: self.store.register(previous, handle, passes))

    def hypotheses(self, handle: int, previous: int, yaws_deg: Sequence[float],
                   passes: int = 1) -> Iterator[tuple[float, np.ndarray]]:
        return self.store.hypotheses(handle, previous, yaws_deg, passes)

    def close(self) -> None:
        pass


class ScanChannel:
    """Scans to the model process, each in a memfd of its own whose descriptor goes over the socket
    (SCM_RIGHTS): the sender never waits for the model process, which may still be encoding an earlier
    scan, and no later scan overwrites one not yet read. A 1.5 MB HDL-64E scan through the socket itself
    cost ~2 ms a scan (measured) and blocked while the model process was busy. Where memfd is missing (not
    Linux) the points go through the socket."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.shared = hasattr(os, "memfd_create")

    def send(self, conn: Connection, message: tuple, points: np.ndarray) -> None:
        """``message`` with the scan's float32 x, y, z (N, >= 3) appended: its shape, the points through the
        descriptor that follows; or the points themselves."""
        points = np.asarray(points)
        if points.ndim != 2 or points.dtype != np.float32 or not points.flags.c_contiguous:
            points = np.ascontiguousarray(points[:, :3], dtype=np.float32)
        if not self.shared:
            conn.send((*message, np.ascontiguousarray(points[:, :3])))
            return
        fd = os.memfd_create("pointdifformer-scan", os.MFD_CLOEXEC)
        try:
            if points.nbytes:
                os.ftruncate(fd, points.nbytes)
                with mmap.mmap(fd, points.nbytes) as memory:
                    memory[:] = points.reshape(-1).view(np.uint8)
            conn.send((*message, tuple(points.shape)))
            socket.send_fds(self.sock, [b"s"], [fd])
        finally:
            os.close(fd)

    def receive(self, sent: Any) -> np.ndarray:
        """The points of a message whose last item is ``sent`` (read from the descriptor that follows it)."""
        if isinstance(sent, np.ndarray):
            return sent
        _, fds, _, _ = socket.recv_fds(self.sock, 1, 1)
        try:
            count = int(np.prod(sent))
            if count == 0:
                return np.zeros(sent, dtype=np.float32)
            with mmap.mmap(fds[0], count * 4, prot=mmap.PROT_READ) as memory:
                points = np.frombuffer(memory, dtype=np.float32, count=count).reshape(sent).copy()
            return points[:, :3]
        finally:
            for fd in fds:
                os.close(fd)


class ModelProcessError(RuntimeError):
    """The model process has stopped (killed, out of memory, crashed)."""


class ModelProcess:
    """The model in a child process with its own copy of the artifact (``path``), so that it runs on
    another core while the refinement runs here. :meth:`submit` returns at once. Encodings stay in the
    child; a handle is an integer. The child is a fresh interpreter (``python -m``), not a fork or a multiprocessing spawn: neither ROS threads nor the
    caller's main module are carried into it.

    Threads: the child samples and encodes on ``threads`` torch threads and registers (recovery's
    hypotheses too) on ``register_threads``. The counts are fixed for a run, not chosen by whether the
    refinement waits: torch's reductions on one and on two threads differ in the last bit, and the pose
    must not depend on timing. ``encode_ahead``: encode each new scan while idle (see ScanStore)."""

    def __init__(self, path: str, device: str = "cpu", precision: str = "auto", threads: int = 1,
                 register_threads: int = 1, encode_ahead: bool = False):
        ours, theirs = socket.socketpair()
        package_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")])))
        self._process = subprocess.Popen(
            [sys.executable, "-m", "pointdifformer_ros.model.worker", str(theirs.fileno()), str(path), device,
             precision, str(int(threads)), str(int(register_threads)), str(int(encode_ahead))],
            pass_fds=[theirs.fileno()], env=env, stdin=subprocess.DEVNULL)
        theirs.close()
        self._channel = ScanChannel(socket.socket(fileno=os.dup(ours.fileno())))
        self._conn = Connection(ours.detach())
        self._pending = False
        self._next = 0
        self._encode_ahead = encode_ahead
        # scans not sent yet (without encode_ahead a scan travels only when a pair needs it): handle -> message
        self._unsent: dict[int, tuple[np.ndarray, PreprocessConfig, list[int]]] = {}
        self._closer = weakref.finalize(self, _stop, self._process, self._conn, self._channel)
        self._receive()  # the model loaded (or its UserError)

    def submit(self, points: np.ndarray, preprocess: PreprocessConfig, seeds: Sequence[int],
               keep: int | None) -> int:
        """Hand a scan over without waiting; returns its handle. ``keep``: the one older scan to keep. With
        ``encode_ahead`` the scan travels now; else a copy waits here until a pair needs it."""
        self._next += 1
        self._unsent = {k: v for k, v in self._unsent.items() if k == keep}
        self._unsent[self._next] = (np.array(np.asarray(points)[:, :3], dtype=np.float32), preprocess, list(seeds))
        if self._encode_ahead:
            self._deliver(self._next, keep)
        return self._next

    def _deliver(self, handle: int, keep: int | None) -> None:
        """Send scan ``handle`` if it has not travelled yet (the model process then keeps it and ``keep``)."""
        held = self._unsent.pop(handle, None)
        if held is None:
            return
        points, preprocess, seeds = held
        try:
            self._channel.send(self._conn, ("scan", handle, preprocess, seeds, keep), points)
        except OSError:
            raise ModelProcessError(f"the model process has stopped (exit code {self._process.poll()})") from None

    def request(self, previous: int, handle: int, passes: int = 1) -> PendingStep:
        """Ask for the registration of scan ``handle`` to ``previous``; returns at once."""
        self._finish_pending()
        self._deliver(previous, None)
        self._deliver(handle, previous)
        self._send(("register", previous, handle, int(passes)))
        self._pending = True

        def result() -> ModelOutcome:
            if not self._pending:
                raise RuntimeError("model registration already taken")
            self._pending = False
            return ModelOutcome(*self._receive())

        return result

    def hypotheses(self, handle: int, previous: int, yaws_deg: Sequence[float],
                   passes: int = 1) -> "HypothesisStream":
        """The yaw hypotheses as the model process finds them, requested now: the model process works on
        them while the caller does something else first, and each arrives while the next is computed.
        Closing the stream early stops the model process after the hypothesis in hand."""
        self._finish_pending()
        self._deliver(previous, None)
        self._deliver(handle, previous)
        self._send(("yaws", handle, previous, list(yaws_deg), int(passes)))
        return HypothesisStream(self)

    def close(self) -> None:
        self._closer()

    def _finish_pending(self) -> None:
        if self._pending:  # a result never taken (its scan failed early): drain it
            self._pending = False
            with contextlib.suppress(ScanError):
                self._receive()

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


class HypothesisStream:
    """The yaw hypotheses streaming from a model process: an iterator of (yaw, relative pose) that ends
    where the process ends the stream (or raises its ScanError); ``close`` ends it early, draining what
    the process sent before its stop, so that the next request is answered in step."""

    def __init__(self, process: ModelProcess):
        self._process = process
        self._open = True

    def __iter__(self) -> "HypothesisStream":
        return self

    def __next__(self) -> tuple[float, np.ndarray]:
        if not self._open:
            raise StopIteration
        try:
            found = self._process._receive()
        except BaseException:  # the stream ended with an error (a ScanError, a stopped process)
            self._open = False
            raise
        if found is None:
            self._open = False
            raise StopIteration
        return found

    def close(self) -> None:
        if self._open:
            self._open = False
            self._process._send(("stop",))
            with contextlib.suppress(ScanError):
                while self._process._receive() is not None:  # what it found before the stop arrived
                    pass


def _stop(process: subprocess.Popen, conn: Connection, channel: ScanChannel) -> None:
    with contextlib.suppress(OSError):
        conn.send(("close",))
    conn.close()
    channel.sock.close()
    try:
        process.wait(timeout=5)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def _serve(conn: Connection, sock: socket.socket, path: str, device: str, precision: str, threads: int,
           register_threads: int, encode_ahead: bool) -> None:
    """The model process: load the artifact, then answer requests until "close" or a closed pipe,
    encoding the newest scan whenever no request waits."""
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
    channel, store = ScanChannel(sock), ScanStore(registrar, register_threads, encode_ahead)
    while True:
        if not conn.poll() and store.work():  # idle: encode ahead
            continue
        message = conn.recv()
        kind = message[0]
        if kind == "close":
            return
        if kind == "stop":  # the end of a stream of hypotheses (below), which has ended
            continue
        try:
            if kind == "scan":  # no answer: the sender does not wait
                _, handle, preprocess, seeds, keep, sent = message
                store.add(handle, channel.receive(sent), preprocess, seeds, keep)
            elif kind == "register":
                _, previous, handle, passes = message
                outcome = store.register(previous, handle, passes)
                conn.send(("ok", (outcome.relative, outcome.quality, outcome.timings_ms)))
            else:
                _, handle, previous, yaws, passes = message
                for found in store.hypotheses(handle, previous, yaws, passes):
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


def main(argv: list[str]) -> None:
    """The model process's entry point; it ends quietly when its parent goes (a closed pipe, Ctrl-C)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent closes this one
    fd, path, device, precision, threads, register, ahead = argv[:7]
    conn = Connection(int(fd))
    try:
        _serve(conn, socket.socket(fileno=os.dup(int(fd))), path, device, precision, int(threads), int(register),
               ahead == "1")
    except (EOFError, OSError):  # the parent has gone (BrokenPipeError, a reset): nothing left to answer
        pass


if __name__ == "__main__":
    main(sys.argv[1:])
