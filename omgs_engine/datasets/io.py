"""File helpers shared by the readers: images, 16-bit PNGs, intrinsics.yaml, classes.json, timestamp lookup.

Every error names the file (and line, for text lists).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..camera import Intrinsics

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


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


def interpolate_poses(t_ref: np.ndarray, T_ref: np.ndarray, t_query: np.ndarray, max_dt: float) -> list:
    """Poses [4, 4] at the query times from sorted reference poses: rotation by spherical linear interpolation and
    translation linearly between the two samples around each query time when both are within ``max_dt`` of it; the
    nearest sample within ``max_dt`` at the ends of the reference; None where none is that near. -> [Q] list."""
    from scipy.spatial.transform import Rotation, Slerp

    t_ref = np.asarray(t_ref, dtype=np.float64)
    t_query = np.asarray(t_query, dtype=np.float64)
    near = nearest_within(t_ref, t_query, max_dt)
    out: list[np.ndarray | None] = [None if j < 0 else np.array(T_ref[j], dtype=np.float64) for j in near]
    if len(t_ref) < 2:
        return out
    hi = np.searchsorted(t_ref, t_query)
    for q, (t, h) in enumerate(zip(t_query, hi)):
        if h <= 0 or h >= len(t_ref) or t_ref[h] == t_ref[h - 1]:
            continue
        t0, t1 = t_ref[h - 1], t_ref[h]
        if t - t0 > max_dt or t1 - t > max_dt:
            continue
        w = (t - t0) / (t1 - t0)
        rots = Rotation.from_matrix(np.stack([T_ref[h - 1][:3, :3], T_ref[h][:3, :3]]))
        T = np.eye(4)
        T[:3, :3] = Slerp([0.0, 1.0], rots)([w]).as_matrix()[0]
        T[:3, 3] = (1 - w) * T_ref[h - 1][:3, 3] + w * T_ref[h][:3, 3]
        out[q] = T
    return out


def _imread(path: Path, flag: int) -> np.ndarray:
    """cv2.imread with FileNotFoundError / ValueError naming the file."""
    import cv2

    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    img = cv2.imread(str(path), flag)
    if img is None:
        raise ValueError(f"cannot decode image {path}")
    return img


def read_image_rgb(path: Path) -> np.ndarray:
    """[H, W, 3] uint8 RGB from any image file OpenCV reads; FileNotFoundError / ValueError naming the file."""
    import cv2

    return np.ascontiguousarray(_imread(path, cv2.IMREAD_COLOR)[:, :, ::-1])


def read_png_uint16(path: Path) -> np.ndarray:
    """[H, W] uint16 (depth or label PNG)."""
    import cv2

    img = _imread(path, cv2.IMREAD_UNCHANGED)
    return img[:, :, 0] if img.ndim == 3 else img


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


def read_class_names(path: Path) -> list[str] | None:
    """``classes.json`` (a list, or ``{"class_names": [...]}``) -> names by label id; None when absent."""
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


def read_label_png(path: Path) -> np.ndarray:
    """uint16 label PNG -> [H, W] int32 with 65535 -> -1 (unlabelled)."""
    a = read_png_uint16(path).astype(np.int32)
    a[a == 65535] = -1
    return a


def write_label_png(path: Path, labels: np.ndarray) -> None:
    """[H, W] integer ids -> uint16 PNG with negative ids (unlabelled) as 65535: the inverse of read_label_png."""
    import cv2

    a = np.asarray(labels)
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"a label map is a 2-D integer array, got {a.dtype} {a.shape}")
    if a.size and a.max() >= 65535:
        raise ValueError(f"label ids must be below 65535, got {int(a.max())}")
    if not cv2.imwrite(str(path), np.where(a < 0, 65535, a).astype(np.uint16)):
        raise OSError(f"could not write {path}")
