"""A small stand-in that follows SlamSystem's API, for the server's pure HTTP / WebSocket logic tests (in process).

It is not the engine: the integration tests (test_integration.py) run the real omgs-server with the real SlamSystem.
Poses are a pure function of the frame index, so replays after a restore give the same answers.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

from omgs_engine.system import QueryResult, TextQueryUnavailable
from omgs_engine.tracking.base import TrackResult, TrackStatus


class FakeSlamSystem:
    track_seconds = 0.0  # set by a test to make tracking slow
    restored_frames: list[int] = []  # frames in each checkpoint restored (class-wide, for assertions)

    def __init__(self, cfg=None, device: str = "cpu"):
        self.cfg = cfg
        self.frames: list[tuple[int, float]] = []
        self.K = None
        self.state = "initializing"
        self.closed = False
        self._lock = threading.Lock()

    def _pose(self, index: int) -> np.ndarray:
        T = np.eye(4)
        T[0, 3] = 0.01 * index
        return T

    def push(self, frame):
        if self.K is not None and frame.intrinsics != self.K:
            raise ValueError("camera changed mid-session")
        self.K = frame.intrinsics
        if self.track_seconds:
            time.sleep(self.track_seconds)
        with self._lock:
            self.frames.append((frame.index, frame.timestamp))
        if frame.index == 0:
            return TrackResult(frame.index, frame.timestamp, None, TrackStatus.INITIALIZING)
        self.state = "tracking"
        return TrackResult(frame.index, frame.timestamp, self._pose(frame.index), TrackStatus.TRACKING)

    def status(self):
        n = len(self.frames)
        return {"state": self.state, "frames_received": n, "frames_tracked": max(0, n - 1), "keyframes": n // 5,
                "gaussians": 10 * n, "timings_ms": {"tracking": {"count": n, "mean": 1.0, "last": 1.0}},
                "queue_depths": {"mapping": 0, "semantics": 0}, "worker_errors": [],
                "backends": {"geometry": "fake"}, "text_queries": {"available": False, "reason": "fake: no model"}}

    def render(self, T_wc, intrinsics, output="rgb", text=None):
        h, w = intrinsics.height, intrinsics.width
        if output == "rgb" or output == "features":
            return np.full((h, w, 3), 128, np.uint8)
        if output == "depth":
            return np.full((h, w), 1.5, np.float32)
        raise TextQueryUnavailable("fake: no image-text model")

    def query_text(self, text, T_wc=None, intrinsics=None):
        raise TextQueryUnavailable("fake: no image-text model")

    def query_point(self, T_wc, intrinsics, x, y, scale):
        if not (0 <= x < intrinsics.width and 0 <= y < intrinsics.height):
            raise ValueError("pixel outside the view")
        mask = np.zeros((intrinsics.height, intrinsics.width), bool)
        mask[: y + 1, : x + 1] = True
        return QueryResult(3, np.zeros(3), np.ones(3), np.full(3, 0.5), np.arange(3), mask)

    def trajectory(self):
        return [(i, ts, self._pose(i)) for i, ts in self.frames if i > 0]

    def export_ply(self, path):
        Path(path).write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nend_header\n")

    def finish(self, iterations=None):
        self.state = "ready"
        return {}

    def checkpoint(self, directory):
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        (d / "fake.json").write_text(json.dumps({"frames": self.frames, "state": self.state,
                                                 "K": None if self.K is None else self.K.to_dict()}))

    @classmethod
    def restore(cls, directory, cfg=None, device="cpu"):
        from omgs_engine.camera import Intrinsics

        s = cls(cfg, device)
        data = json.loads((Path(directory) / "fake.json").read_text())
        s.frames = [tuple(f) for f in data["frames"]]
        FakeSlamSystem.restored_frames.append(len(s.frames))
        s.state = data["state"]
        s.K = None if data["K"] is None else Intrinsics.from_dict(data["K"])
        return s

    def wait_idle(self, timeout=None):
        return True

    def close(self):
        self.closed = True
