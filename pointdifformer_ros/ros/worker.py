"""The node's worker-side utilities: the bounded latest-first queue between the subscription
callback and the worker thread, the per-kind warning rate limiter and the counters."""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

WARN_PERIOD_S = 5.0  # at most one warning per fault kind per this many seconds


class LatestQueue:
    """Bounded FIFO that keeps the newest items: putting into a full queue drops the oldest."""

    def __init__(self, maxlen: int):
        self._items: deque[Any] = deque()
        self._maxlen = maxlen
        self._cv = threading.Condition()
        self._closed = False
        self.dropped = 0

    def put(self, item: Any) -> bool:
        """Enqueue; returns False when an older item was dropped to make room."""
        with self._cv:
            dropped = len(self._items) >= self._maxlen
            if dropped:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cv.notify()
            return not dropped

    def get(self, timeout: float) -> Any | None:
        """Oldest item, or None after ``timeout`` seconds or once closed."""
        with self._cv:
            if not self._items and not self._closed:
                self._cv.wait(timeout)
            return self._items.popleft() if self._items and not self._closed else None

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def __len__(self) -> int:
        with self._cv:
            return len(self._items)


@dataclass
class NodeCounters:
    """The node's scan counts since start and this diagnostics window's timings."""

    received: int = 0
    published: int = 0
    skipped: int = 0
    resets: int = 0
    latency_ms: list[float] = field(default_factory=list)  # callback -> published, this window
    processing_ms: list[float] = field(default_factory=list)  # worker start -> published, this window


class _WarnLimiter:
    """At most one warning per key per period; the next one says how many were suppressed."""

    def __init__(self, logger: Any, period: float = WARN_PERIOD_S, clock: Any = time.monotonic):
        self._logger = logger
        self._period = period
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warn(self, key: str, message: str) -> None:
        now = self._clock()
        with self._lock:
            if now - self._last.get(key, -math.inf) < self._period:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last[key] = now
            count = self._suppressed.pop(key, 0)
        suffix = f" ({count} similar warning(s) suppressed)" if count else ""
        self._logger.warning(message + suffix)


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile, 0 for no values."""
    return float(np.percentile(values, q)) if values else 0.0
