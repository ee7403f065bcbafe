"""Replica reader, NICE-SLAM layout: ``results/frame%06d.jpg``, ``results/depth%06d.png`` (uint16, metres = value /
6553.5) and ``traj.txt`` (one camera-to-world pose per line, 16 floats, row-major).

Intrinsics: ``intrinsics.yaml`` in the folder if present, else NICE-SLAM's Replica camera (1200x680, fx = fy = 600,
cx = 599.5, cy = 339.5). Optional Semantic-NeRF labels ``semantic_class/semantic_class_<i>.png`` (class ids; resized
by nearest neighbour when their size differs) with names from ``classes.json`` if present, else ``class_<id>``.
Timestamps are frame index / 30 s.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from .base import Dataset, RawFrame, resize_nearest
from .io import read_class_names, read_image_rgb, read_intrinsics_yaml, read_png_uint16

REPLICA_INTRINSICS = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)
REPLICA_DEPTH_SCALE = 6553.5
_FRAME = re.compile(r"frame(\d+)\.(jpg|png)$")


def read_traj_16(path: Path) -> list[np.ndarray]:
    """NICE-SLAM ``traj.txt`` -> list of [4, 4] T_wc; errors name the line."""
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path}")
    poses = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 16:
            raise ValueError(f"{path}:{lineno}: expected 16 numbers (a row-major 4x4 pose), got {len(parts)}")
        try:
            poses.append(np.array([float(v) for v in parts]).reshape(4, 4))
        except ValueError:
            raise ValueError(f"{path}:{lineno}: not a number in {s!r}") from None
    return poses


class ReplicaDataset(Dataset):
    def __init__(self, root: str | Path, *, size=None, max_frames=None, stride=1, undistort=True, fps: float = 30.0):
        root = Path(root)
        results = root / "results"
        if not results.is_dir():
            raise FileNotFoundError(f"Replica folder {root} has no results/ (NICE-SLAM layout)")
        found = sorted((int(m.group(1)), p.name) for p in results.iterdir() if (m := _FRAME.match(p.name)))
        if not found:
            raise FileNotFoundError(f"{results}: no frame*.jpg files")
        self.root = root
        self.name = f"replica:{root.name}"
        self.fps = fps
        self._ids = [i for i, _ in found]
        self._files = [n for _, n in found]
        poses = read_traj_16(root / "traj.txt") if (root / "traj.txt").is_file() else []
        if poses and len(poses) < max(self._ids) + 1:
            raise ValueError(f"{root / 'traj.txt'} has {len(poses)} poses but frames go up to {max(self._ids)}")
        self._poses = poses
        self.has_depth = (results / f"depth{self._ids[0]:06d}.png").is_file()
        self._sem = root / "semantic_class" if (root / "semantic_class").is_dir() else None
        if self._sem is not None:
            self.class_names = read_class_names(root / "classes.json")
            if self.class_names is None:
                self.class_names = [f"class_{i}" for i in range(256)]
                self.class_names_known = False
        native = (read_intrinsics_yaml(root / "intrinsics.yaml")[0] if (root / "intrinsics.yaml").is_file()
                  else REPLICA_INTRINSICS)
        super().__init__(native, len(self._ids), size=size, max_frames=max_frames, stride=stride, undistort=undistort)

    def _raw_timestamp(self, r: int) -> float:
        return self._ids[r] / self.fps

    def _raw_pose(self, r: int) -> np.ndarray | None:
        if not self._poses:
            return None
        T = self._poses[self._ids[r]]
        return T if np.all(np.isfinite(T)) else None

    def _raw_name(self, r: int) -> str:
        return f"frame{self._ids[r]:06d}.png"

    def _raw_read(self, r: int) -> RawFrame:
        i = self._ids[r]
        image = read_image_rgb(self.root / "results" / self._files[r])
        h, w = image.shape[:2]
        depth = labels = None
        dpath = self.root / "results" / f"depth{i:06d}.png"
        if dpath.is_file():
            depth = read_png_uint16(dpath).astype(np.float32) / REPLICA_DEPTH_SCALE
        if self._sem is not None:
            lpath = self._sem / f"semantic_class_{i}.png"
            if lpath.is_file():
                labels = resize_nearest(read_png_uint16(lpath).astype(np.int32), w, h)
        return RawFrame(image, depth, labels)
