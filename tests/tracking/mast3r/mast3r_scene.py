"""Analytic pointmaps for the tests: the synthetic scene's GT depth lifted with known poses."""

from __future__ import annotations

import numpy as np
import torch

from omgs_engine.datasets.synthetic import render_sequence


def pointmap(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[H, W] depth -> [H, W, 3] camera-frame points."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], -1)


def world_descriptors(Xw: np.ndarray, dim: int = 24, seed: int = 0) -> np.ndarray:
    """View-independent unit descriptors from world positions (random Fourier features)."""
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(3, dim)) * 6.0
    ph = rng.uniform(0, 2 * np.pi, dim)
    d = np.sin(Xw @ B + ph)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def two_views(seed: int = 3, i: int = 0, j: int = 4, width: int = 64, height: int = 48):
    seq = render_sequence(seed, frames=max(i, j) + 1, width=width, height=height)
    frames = list(seq)
    fi, fj = frames[i], frames[j]
    K = fi.intrinsics.K
    Xi, Xj = pointmap(fi.depth.astype(np.float64), K), pointmap(fj.depth.astype(np.float64), K)
    return fi, fj, Xi, Xj, K


def to_t(a: np.ndarray, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)
