"""ScanNet reader (exported frames): ``color/<i>.jpg``, ``depth/<i>.png`` (uint16 millimetres), ``pose/<i>.txt``
(4x4 camera-to-world; rows of -inf mark invalid poses) and ``intrinsic/intrinsic_color.txt`` (4x4, K in the top left).

Image size comes from the first colour image. ScanNet depth (640x480) is registered to colour but smaller; it is
resized to the colour size by nearest neighbour. Timestamps are frame index / 30 s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from .base import Dataset, RawFrame, resize_nearest
from .io import read_image_rgb, read_png_uint16
from .sevenscenes import read_matrix


class ScanNetDataset(Dataset):
    def __init__(self, root: str | Path, *, size=None, max_frames=None, stride=1, undistort=True, fps: float = 30.0):
        root = Path(root)
        color = root / "color"
        if not color.is_dir():
            raise FileNotFoundError(f"ScanNet folder {root} has no color/")
        found = []
        for p in color.iterdir():
            if p.suffix.lower() in (".jpg", ".png") and p.stem.isdigit():
                found.append((int(p.stem), p.name))
        if not found:
            raise FileNotFoundError(f"{color}: no <index>.jpg files")
        found.sort()
        self.root = root
        self.name = f"scannet:{root.name}"
        self.fps = fps
        self._ids = [i for i, _ in found]
        self._files = [n for _, n in found]
        K = read_matrix(root / "intrinsic" / "intrinsic_color.txt")
        h, w = read_image_rgb(color / self._files[0]).shape[:2]
        native = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h)
        self.has_depth = (root / "depth" / f"{self._ids[0]}.png").is_file()
        self._poses = []
        for i in self._ids:
            p = root / "pose" / f"{i}.txt"
            T = read_matrix(p) if p.is_file() else None
            self._poses.append(T if T is not None and np.all(np.isfinite(T)) else None)
        super().__init__(native, len(self._ids), size=size, max_frames=max_frames, stride=stride, undistort=undistort)

    def _raw_timestamp(self, r: int) -> float:
        return self._ids[r] / self.fps

    def _raw_pose(self, r: int) -> np.ndarray | None:
        return self._poses[r]

    def _raw_name(self, r: int) -> str:
        return f"{self._ids[r]}.png"

    def _raw_read(self, r: int) -> RawFrame:
        image = read_image_rgb(self.root / "color" / self._files[r])
        depth = None
        dpath = self.root / "depth" / f"{self._ids[r]}.png"
        if dpath.is_file():
            d = read_png_uint16(dpath).astype(np.float32) / 1000.0
            depth = resize_nearest(d, image.shape[1], image.shape[0])
        return RawFrame(image, depth)
