"""TUM RGB-D reader (also reads what :func:`omgs_engine.datasets.synthetic.write_tum` writes).

Layout: ``rgb.txt`` (``timestamp rgb/NAME.png``), optional ``depth.txt`` and ``groundtruth.txt`` (``timestamp tx ty tz
qx qy qz qw``). Depth is associated to each RGB frame by nearest timestamp within ``max_dt`` (0.02 s, one-to-one);
the GT pose is interpolated to the RGB timestamp between the two GT samples around it (slerp / linear, both within
``max_dt``; the nearest within ``max_dt`` at the ends): the fr1 motion-capture poses come at 100 Hz and a camera turning
fast moves by pixels in the 5 ms the nearest sample can be away. Intrinsics come from ``intrinsics.yaml`` beside the data (keys width, height, fx, fy, cx, cy, distortion
[k1 k2 p1 p2 k3], depth_scale) or else the benchmark's published freiburg1/2/3 calibration chosen by folder name.
Optional ``labels/`` and ``instances/`` (uint16 PNG named like the RGB file, 65535 = unlabelled) and ``classes.json``
(``{"class_names": [...]}`` or a plain list) give semantic labels.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from ..io.tum import associate, read_tum
from .base import Dataset, RawFrame
from .io import (
    interpolate_poses,
    read_class_names,
    read_image_rgb,
    read_intrinsics_yaml,
    read_label_png,
    read_list,
    read_png_uint16,
)

# Published calibrations of the TUM RGB-D benchmark (640x480, OpenCV k1 k2 p1 p2 k3); depth PNGs are value / 5000 m.
TUM_CALIBRATIONS: dict[str, Intrinsics] = {
    "fr1": Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": Intrinsics(520.9, 521.0, 325.1, 249.7, 640, 480, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480),
}


def published_calibration(root: Path) -> Intrinsics | None:
    """The benchmark calibration for a folder named like ``rgbd_dataset_freiburg1_*`` / ``*fr2*`` (None if unknown)."""
    m = re.search(r"(?:freiburg|fr)([123])", root.resolve().name.lower())
    return TUM_CALIBRATIONS[f"fr{m.group(1)}"] if m else None


class TumDataset(Dataset):
    """A TUM RGB-D sequence folder."""

    def __init__(self, root: str | Path, *, size=None, max_frames=None, stride=1, undistort=True, max_dt=0.02):
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"TUM folder not found: {root}")
        self.root = root
        self.name = f"tum:{root.name}"
        self._rgb_t, self._rgb_files = read_list(root / "rgb.txt")
        depth_scale = 5000.0
        yaml_path = root / "intrinsics.yaml"
        if yaml_path.is_file():
            native, scale = read_intrinsics_yaml(yaml_path)
            depth_scale = scale or depth_scale
        else:
            native = published_calibration(root)
            if native is None:
                raise ValueError(f"{root}: no intrinsics.yaml and the folder name names no freiburg1/2/3 camera; "
                                 "write an intrinsics.yaml (fx fy cx cy width height [distortion])")
        self.depth_scale = depth_scale
        n = len(self._rgb_t)
        self._depth_files: list[str | None] = [None] * n
        if (root / "depth.txt").is_file():
            d_t, d_files = read_list(root / "depth.txt")
            ia, ib = associate(self._rgb_t, d_t, max_dt)
            for a, b in zip(ia, ib):
                self._depth_files[a] = d_files[b]
        self.has_depth = any(f is not None for f in self._depth_files)
        self._poses: list[np.ndarray | None] = [None] * n
        if (root / "groundtruth.txt").is_file():
            g_t, g_T = read_tum(root / "groundtruth.txt")
            self._poses = interpolate_poses(g_t, g_T, self._rgb_t, max_dt)
        self._labels_dir = root / "labels" if (root / "labels").is_dir() else None
        self._instances_dir = root / "instances" if (root / "instances").is_dir() else None
        self.class_names = read_class_names(root / "classes.json")
        super().__init__(native, n, size=size, max_frames=max_frames, stride=stride, undistort=undistort)

    def _raw_timestamp(self, r: int) -> float:
        return float(self._rgb_t[r])

    def _raw_pose(self, r: int) -> np.ndarray | None:
        return self._poses[r]

    def _raw_name(self, r: int) -> str:
        return Path(self._rgb_files[r]).stem + ".png"

    def _raw_read(self, r: int) -> RawFrame:
        rgb_rel = self._rgb_files[r]
        image = read_image_rgb(self.root / rgb_rel)
        depth = None
        if self._depth_files[r] is not None:
            depth = read_png_uint16(self.root / self._depth_files[r]).astype(np.float32) / self.depth_scale
        stem = Path(rgb_rel).name
        labels = instances = None
        if self._labels_dir is not None:
            labels = read_label_png(self._labels_dir / stem)
        if self._instances_dir is not None:
            instances = read_label_png(self._instances_dir / stem)
        return RawFrame(image, depth, labels, instances)
