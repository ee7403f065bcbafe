"""Per-stage wall-clock timings of a session (the ``timings_ms`` of its status)."""

from __future__ import annotations

import collections
import threading
import time

import numpy as np


class StageTimer:
    """Per-stage wall-clock timings: count, mean, last, p50 and p95 over a recent window (milliseconds)."""

    def __init__(self, window: int = 500):
        self._lock = threading.Lock()
        self._count: dict[str, int] = collections.defaultdict(int)
        self._total: dict[str, float] = collections.defaultdict(float)
        self._recent: dict[str, collections.deque] = collections.defaultdict(lambda: collections.deque(maxlen=window))

    def add(self, stage: str, ms: float) -> None:
        with self._lock:
            self._count[stage] += 1
            self._total[stage] += ms
            self._recent[stage].append(ms)

    def time(self, stage: str):
        timer = self

        class _Ctx:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.add(stage, (time.perf_counter() - self.t0) * 1000.0)

        return _Ctx()

    def summary(self) -> dict[str, dict[str, float]]:
        with self._lock:
            out = {}
            for k, n in self._count.items():
                r = np.asarray(self._recent[k])
                out[k] = {"count": n, "mean": self._total[k] / n, "last": float(r[-1]),
                          "p50": float(np.percentile(r, 50)), "p95": float(np.percentile(r, 95))}
            return out
