"""Live frames first: while a live session's frame is being tracked, upload sessions' frames wait.

A live session answers a camera that does not wait: a frame it cannot track in time is skipped, so every millisecond
an upload frame takes from it is lost to the phone. An upload session's client waits for its window anyway. In one
server process all sessions share the cores and the GIL, and an upload session always has a frame ready, so without
a rule the uploads take most of the CPU (measured with ``scripts/load_test.py --matrix --matrix-live 1 --seconds
30``: 1 live + 2 uploads on 2 cores, the live session tracked 96 of 900 frames at 30 fps; 225 with this rule). The
rule: an upload frame waits while any live frame is in the engine (at most ``max_wait_s``, so uploads always
progress), and while live sessions stream, only one upload frame is tracked at a time.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager


class LiveFirst:
    """The rule above, shared by the sessions of one server (``OMGS_LIVE_FIRST_WAIT_S``; 0 turns it off).
    ``upload_waits`` / ``upload_wait_s``: how often and how long upload frames waited."""

    def __init__(self, max_wait_s: float):
        self.max_wait_s = max_wait_s
        self._cv = threading.Condition()
        self._live = 0  # live frames in the engine now
        self._live_until = 0.0  # live sessions count as streaming until then (1 s after their last frame)
        self._uploads = 0  # upload frames in the engine now (more than one only past a wait's deadline)
        self.upload_waits = 0
        self.upload_wait_s = 0.0

    @contextmanager
    def live_frame(self):
        with self._cv:
            self._live += 1
        try:
            yield
        finally:
            with self._cv:
                self._live -= 1
                self._live_until = time.monotonic() + 1.0
                self._cv.notify_all()

    @contextmanager
    def upload_frame(self):
        if self.max_wait_s <= 0:
            yield
            return
        t0 = time.monotonic()
        deadline = t0 + self.max_wait_s
        with self._cv:
            waited = False
            while (self._live or (self._uploads and time.monotonic() < self._live_until)) \
                    and time.monotonic() < deadline:
                waited = True
                self._cv.wait(timeout=max(0.0, min(0.05, deadline - time.monotonic())))
            if waited:
                self.upload_waits += 1
                self.upload_wait_s += time.monotonic() - t0
            self._uploads += 1
        try:
            yield
        finally:
            with self._cv:
                self._uploads -= 1
                self._cv.notify_all()


__all__ = ["LiveFirst"]
