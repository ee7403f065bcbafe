"""A keyframe with its pointmap: what a tracking frontend hands to the mapper (and the mapper keeps)."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from .camera import Intrinsics


class Keyframe:
    """A keyframe with its pointmap, in the keyframe's camera frame.

    image: [H, W, 3] uint8 at the tracking resolution. points: [H, W, 3] float32 camera-frame 3D points.
    confidence: [H, W] float32, 0 where the pixel has no point. T_wc: [4, 4] camera-to-world (may carry a Sim(3)
    scale on the MASt3R path; the scale is folded into the points when lifting to the world).

    The pointmap may still be in the making when the keyframe is handed out: a frontend then passes ``pointmap``, an
    object with ``result() -> (points, confidence)`` (a ``concurrent.futures.Future``), instead of the arrays, and the
    first reader of ``points`` / ``confidence`` waits for it (``pointmap_ready`` says whether that would wait). The
    classical frontend does this so that dense stereo runs off the tracking path.
    """

    def __init__(self, id: int, frame_index: int, timestamp: float, image: np.ndarray, intrinsics: Intrinsics,
                 T_wc: np.ndarray, points: np.ndarray | None = None, confidence: np.ndarray | None = None, *,
                 pointmap: Any = None):
        if (points is None or confidence is None) and pointmap is None:
            raise ValueError("a keyframe needs points and confidence, or a pending pointmap")
        self.id, self.frame_index, self.timestamp = id, frame_index, timestamp
        self.image, self.intrinsics, self.T_wc = image, intrinsics, T_wc
        self._points, self._confidence = points, confidence
        self._pending = pointmap if points is None or confidence is None else None
        self._lock = threading.Lock()

    def _resolve(self) -> None:
        with self._lock:
            if self._pending is not None:
                self._points, self._confidence = self._pending.result()
                self._pending = None

    @property
    def points(self) -> np.ndarray:
        if self._pending is not None:
            self._resolve()
        return self._points

    @property
    def confidence(self) -> np.ndarray:
        if self._pending is not None:
            self._resolve()
        return self._confidence

    @property
    def pointmap_ready(self) -> bool:
        p = self._pending
        return p is None or (hasattr(p, "done") and p.done())

    def __repr__(self) -> str:
        return (f"Keyframe(id={self.id}, frame_index={self.frame_index}, timestamp={self.timestamp}, "
                f"{self.intrinsics.width}x{self.intrinsics.height}, pointmap_ready={self.pointmap_ready})")

    def world_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points_w [M, 3], colours [M, 3] float in [0, 1], confidence [M]) of the pixels that have a point."""
        valid = self.confidence > 0
        p = self.points[valid].astype(np.float64)
        pw = p @ self.T_wc[:3, :3].T + self.T_wc[:3, 3]
        return pw.astype(np.float32), self.image[valid].astype(np.float32) / 255.0, self.confidence[valid]


__all__ = ["Keyframe"]
