"""TUM RGB-D reader (also reads what :func:`omgs_engine.datasets.synthetic.write_tum` writes).

Layout: ``rgb.txt`` (``timestamp rgb/NAME.png``), optional ``depth.txt`` and ``groundtruth.txt`` (``timestamp tx ty tz
qx qy qz qw``). Depth and GT are associated to each RGB frame by nearest timestamp within ``max_dt`` (0.02 s; depth
one-to-one). Intrinsics come from ``intrinsics.yaml`` beside the data (keys width, height, fx, fy, cx, cy, distortion
[k1 k2 p1 p2 k3], depth_scale) or else the benchmark's published freiburg1/2/3 calibration chosen by folder name.
Optional ``labels/`` and ``instances/`` (uint16 PNG named like the RGB file, 65535 = unlabelled) and ``classes.json``
(``{"class_names": [...]}`` or a plain list) give semantic labels.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from ..eval.trajectory import associate, read_tum
from .base import Dataset, RawFrame

# Published calibrations of the TUM RGB-D benchmark (640x480, OpenCV k1 k2 p1 p2 k3); depth PNGs are value / 5000 m.
TUM_CALIBRATIONS: dict[str, Intrinsics] = {
    "fr1": Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": Intrinsics(520.9, 521.0, 325.1, 249.7, 640, 480, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480),
}


def nearest_within(t_ref: np.ndarray, t_query: np.ndarray, max_dt: float) -> np.ndarray:
    """For each query time the index of the nearest sorted ``t_ref`` within ``max_dt``, else -1. -> [Q] int."""
    t_ref = np.asarray(t_ref, dtype=np.float64)
    t_query = np.asarray(t_query, dtype=np.float64)
    if len(t_ref) == 0:
        return np.full(len(t_query), -1, np.int64)
    hi = np.clip(np.searchsorted(t_ref, t_query), 0, len(t_ref) - 1)
    lo = np.clip(hi - 1, 0, len(t_ref) - 1)
    j = np.where(np.abs(t_ref[lo] - t_query) <= np.abs(t_ref[hi] - t_query), lo, hi)
    return np.where(np.abs(t_ref[j] - t_query) <= max_dt, j, -1)


def read_image_rgb(path: Path) -> np.ndarray:
    """[H, W, 3] uint8 RGB from any image file OpenCV reads; FileNotFoundError / ValueError naming the file."""
    import cv2

    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot decode image {path}")
    return np.ascontiguousarray(img[:, :, ::-1])


def read_png_uint16(path: Path) -> np.ndarray:
    """[H, W] uint16 (depth or label PNG)."""
    import cv2

    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode image {path}")
    if img.ndim == 3:
        img = img[:, :, 0]
    return img


def read_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """A TUM ``timestamp filename`` list -> ([N] timestamps, [N] relative file names)."""
    if not path.is_file():
        raise FileNotFoundError(f"list file not found: {path}")
    ts, names = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) < 2:
            raise ValueError(f"{path}:{lineno}: expected 'timestamp filename', got {s!r}")
        try:
            ts.append(float(parts[0]))
        except ValueError:
            raise ValueError(f"{path}:{lineno}: bad timestamp {parts[0]!r}") from None
        names.append(parts[1])
    if not ts:
        raise ValueError(f"{path}: no entries")
    return np.array(ts), names


def read_intrinsics_yaml(path: Path) -> tuple[Intrinsics, float | None]:
    """``intrinsics.yaml`` -> (Intrinsics, depth_scale or None)."""
    import yaml

    try:
        d = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a mapping with fx, fy, cx, cy, width, height")
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in d]
    if missing:
        raise ValueError(f"{path}: missing {', '.join(missing)}")
    try:
        k = Intrinsics.from_dict(d)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    scale = d.get("depth_scale")
    return k, None if scale is None else float(scale)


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
            for i, j in enumerate(nearest_within(g_t, self._rgb_t, max_dt)):
                if j >= 0:
                    self._poses[i] = g_T[j]
        self._labels_dir = root / "labels" if (root / "labels").is_dir() else None
        self._instances_dir = root / "instances" if (root / "instances").is_dir() else None
        self.class_names = self._read_classes(root / "classes.json")
        super().__init__(native, n, size=size, max_frames=max_frames, stride=stride, undistort=undistort)

    @staticmethod
    def _read_classes(path: Path) -> list[str] | None:
        if not path.is_file():
            return None
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        names = d.get("class_names") if isinstance(d, dict) else d
        if not isinstance(names, list) or not all(isinstance(x, str) for x in names):
            raise ValueError(f"{path}: expected a list of class names (or {{'class_names': [...]}})")
        return names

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
            labels = _read_label_png(self._labels_dir / stem)
        if self._instances_dir is not None:
            instances = _read_label_png(self._instances_dir / stem)
        return RawFrame(image, depth, labels, instances)


def _read_label_png(path: Path) -> np.ndarray:
    a = read_png_uint16(path).astype(np.int32)
    a[a == 65535] = -1
    return a
