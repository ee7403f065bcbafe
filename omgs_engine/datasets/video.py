"""A video file (anything OpenCV's FFmpeg backend decodes) as a sequence, without ground truth.

Frames are decoded sequentially; random access re-opens the file and skips forward (sequential iteration is cheap).
The frame count is established once by grabbing every frame. Timestamps are frame index / fps (fps from the container,
30 when it reports none). Intrinsics: ``<video>.yaml`` or ``intrinsics.yaml`` beside the file, else a 60 degree field
of view guess (``intrinsics_guessed``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from .base import Dataset, RawFrame
from .images import GUESS_HFOV_DEG
from .io import read_intrinsics_yaml


class VideoDataset(Dataset):
    def __init__(self, path: str | Path, *, size=None, max_frames=None, stride=1, undistort=True):
        import cv2

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"video file not found: {path}")
        self.path = path
        self.name = f"video:{path.name}"
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise ValueError(f"OpenCV cannot open the video {path}")
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else 30.0
        ok, first = cap.read()  # the decoded size, not the container's claim
        if not ok:
            cap.release()
            raise ValueError(f"{path}: no decodable frames")
        h, w = first.shape[:2]
        n = 1
        while cap.grab():
            n += 1
        cap.release()
        yaml_path = next((p for p in (path.with_suffix(".yaml"), path.parent / "intrinsics.yaml") if p.is_file()), None)
        if yaml_path is not None:
            native = read_intrinsics_yaml(yaml_path)[0]
            self.intrinsics_guessed = False
            self.intrinsics_note = f"from {yaml_path}"
        else:
            native = Intrinsics.from_fov(w, h, GUESS_HFOV_DEG)
            self.intrinsics_guessed = True
            self.intrinsics_note = f"guessed from a {GUESS_HFOV_DEG:.0f} degree horizontal field of view"
        self._cap = None
        self._next = 0
        super().__init__(native, n, size=size, max_frames=max_frames, stride=stride, undistort=undistort)

    def _raw_timestamp(self, r: int) -> float:
        return r / self.fps

    def _raw_name(self, r: int) -> str:
        return f"{r:06d}.png"

    def _raw_read(self, r: int) -> RawFrame:
        import cv2

        if self._cap is None or r < self._next:
            if self._cap is not None:
                self._cap.release()
            self._cap = cv2.VideoCapture(str(self.path))
            self._next = 0
        while self._next < r:
            if not self._cap.grab():
                raise ValueError(f"{self.path}: cannot decode frame {self._next}")
            self._next += 1
        ok, bgr = self._cap.read()
        if not ok:
            raise ValueError(f"{self.path}: cannot decode frame {r}")
        self._next = r + 1
        return RawFrame(np.ascontiguousarray(bgr[:, :, ::-1]))

    def __del__(self):
        cap = getattr(self, "_cap", None)
        if cap is not None:
            cap.release()
