"""Keyframe pointmaps: dense plane-sweep depth where it passes its checks, the triangulated sparse points everywhere."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from .dense import SweepParams, plane_sweep_depth

SPARSE_CONFIDENCE = 1.0  # triangulated, bundle-adjusted points
DENSE_CONFIDENCE_SCALE = 0.5  # dense pixels carry 0.5 * ZNCC, below any sparse point


def unproject_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth [H, W] -> camera-frame points [H, W, 3] float32 (0 depth -> the zero point)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], -1).astype(np.float32)


def dense_depth(gray: np.ndarray, neighbours: list[tuple[np.ndarray, np.ndarray]], K: np.ndarray,
                sparse_depth: np.ndarray, downscale: float, planes: int,
                max_side: int | None = None,
                between_planes: Callable[[], object] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Plane-sweep depth of a keyframe at full tracking resolution -> (depth [H, W], confidence [H, W]).

    gray: [H, W] uint8 keyframe image. neighbours: (gray [H, W] uint8, T_nk [4, 4] keyframe camera -> neighbour camera)
    in the map's metric. sparse_depth: [M] depths of the keyframe's map points (they bound the sweep range). The sweep
    runs at 1/downscale, or smaller where that leaves the long side above ``max_side`` pixels, and its depth is
    brought back with nearest-neighbour upsampling.
    """
    h, w = gray.shape
    if max_side is not None:
        downscale = max(downscale, max(h, w) / max_side)
    if len(sparse_depth) < 10 or not neighbours:
        return np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    d_lo, d_hi = np.percentile(sparse_depth, [2, 98])
    d_min, d_max = 0.7 * max(d_lo, 1e-3), 1.4 * d_hi
    s = 1.0 / downscale
    ws, hs = max(8, round(w * s)), max(8, round(h * s))
    Ks = K.copy()
    Ks[0] *= ws / w
    Ks[1] *= hs / h
    Ks[0, 2] = (K[0, 2] + 0.5) * ws / w - 0.5
    Ks[1, 2] = (K[1, 2] + 0.5) * hs / h - 0.5
    small = lambda g: cv2.resize(g, (ws, hs), interpolation=cv2.INTER_AREA)
    depth, conf = plane_sweep_depth(small(gray), [(small(g), T) for g, T in neighbours], Ks, d_min, d_max,
                                    SweepParams(planes=planes), between_planes)
    depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
    conf = cv2.resize(conf, (w, h), interpolation=cv2.INTER_NEAREST)
    return depth, conf * DENSE_CONFIDENCE_SCALE


def build_pointmap(depth: np.ndarray, confidence: np.ndarray, sparse_uv: np.ndarray, sparse_depth: np.ndarray,
                   K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge dense depth with sparse points -> (points [H, W, 3] float32 camera frame, confidence [H, W] float32).

    The sparse points (sparse_uv [M, 2], sparse_depth [M]) overwrite the dense pixel they fall on with confidence 1.
    """
    h, w = depth.shape
    depth = depth.astype(np.float32).copy()
    conf = confidence.astype(np.float32).copy()
    if len(sparse_uv):
        ij = np.round(sparse_uv).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h) & (sparse_depth > 0)
        depth[ij[ok, 1], ij[ok, 0]] = sparse_depth[ok]
        conf[ij[ok, 1], ij[ok, 0]] = SPARSE_CONFIDENCE
    conf[depth <= 0] = 0.0
    return unproject_depth(depth, K), conf


__all__ = ["DENSE_CONFIDENCE_SCALE", "SPARSE_CONFIDENCE", "build_pointmap", "dense_depth", "unproject_depth"]
