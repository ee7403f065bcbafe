"""Microsoft 7-Scenes reader: ``frame-XXXXXX.color.png``, ``.depth.png`` (uint16 millimetres, 65535 = invalid) and
``.pose.txt`` (4x4 camera-to-world) in one sequence folder (e.g. ``chess/seq-01``).

Intrinsics: ``intrinsics.yaml`` in the folder if present, else the dataset's published default (fx = fy = 585,
principal point at the image centre, 640x480). 7-Scenes depth comes from a separate sensor and is not registered to
the colour camera; it is passed through as is. Timestamps are frame index / 30 s.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from .base import Dataset, RawFrame
from .io import read_image_rgb, read_intrinsics_yaml, read_png_uint16

SEVEN_SCENES_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
_FRAME = re.compile(r"frame-(\d+)\.color\.png$")


def read_matrix(path: Path, shape: tuple[int, int] = (4, 4)) -> np.ndarray:
    """A whitespace-separated matrix text file -> float64 array of ``shape``; errors name the file."""
    if not path.is_file():
        raise FileNotFoundError(f"matrix file not found: {path}")
    try:
        vals = np.array([float(v) for v in path.read_text().split()])
    except ValueError:
        raise ValueError(f"{path}: not a whitespace-separated list of numbers") from None
    if vals.size != shape[0] * shape[1]:
        raise ValueError(f"{path}: expected {shape[0] * shape[1]} numbers, got {vals.size}")
    return vals.reshape(shape)


class SevenScenesDataset(Dataset):
    def __init__(self, root: str | Path, *, size=None, max_frames=None, stride=1, undistort=True, fps: float = 30.0):
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"7-Scenes folder not found: {root}")
        found = sorted((int(m.group(1)), p.name) for p in root.iterdir() if (m := _FRAME.match(p.name)))
        if not found:
            raise FileNotFoundError(f"{root}: no frame-XXXXXX.color.png files")
        self.root = root
        self.name = f"7scenes:{root.parent.name}/{root.name}"
        self.fps = fps
        self._ids = [i for i, _ in found]
        self._stems = [n[: -len(".color.png")] for _, n in found]
        self.has_depth = (root / f"{self._stems[0]}.depth.png").is_file()
        native = (read_intrinsics_yaml(root / "intrinsics.yaml")[0] if (root / "intrinsics.yaml").is_file()
                  else SEVEN_SCENES_INTRINSICS)
        self._poses = [self._read_pose(root / f"{s}.pose.txt") for s in self._stems]
        super().__init__(native, len(self._ids), size=size, max_frames=max_frames, stride=stride, undistort=undistort)

    @staticmethod
    def _read_pose(path: Path) -> np.ndarray | None:
        if not path.is_file():
            return None
        T = read_matrix(path)
        return T if np.all(np.isfinite(T)) else None

    def _raw_timestamp(self, r: int) -> float:
        return self._ids[r] / self.fps

    def _raw_pose(self, r: int) -> np.ndarray | None:
        return self._poses[r]

    def _raw_name(self, r: int) -> str:
        return f"{self._stems[r]}.png"

    def _raw_read(self, r: int) -> RawFrame:
        stem = self._stems[r]
        image = read_image_rgb(self.root / f"{stem}.color.png")
        depth = None
        dpath = self.root / f"{stem}.depth.png"
        if dpath.is_file():
            d = read_png_uint16(dpath)
            depth = np.where(d == 65535, 0, d).astype(np.float32) / 1000.0
            if depth.shape != image.shape[:2]:
                from .base import resize_nearest

                depth = resize_nearest(depth, image.shape[1], image.shape[0])
        return RawFrame(image, depth)
