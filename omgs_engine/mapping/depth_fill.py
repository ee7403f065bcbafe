"""Hole filling of sparse keyframe pointmaps by push-pull interpolation of depth.

The classical frontend's pointmaps cover only the pixels where plane-sweep stereo passed its checks (about a tenth of
a TUM frame) plus triangulated corners. Gaussians placed only there leave the rest of each view empty, and density
control cannot grow into regions that hold no Gaussian at all. So, optionally (``mapping.fill_holes``), the depth of
pixels without a point is interpolated from the pixels that have one by a push-pull pyramid (Gortler et al. 1996:
confidence-weighted averages pushed down to coarse levels, then pulled back up into the holes), and those pixels get
Gaussians with a low confidence; the photometric loss then refines or prunes them. Pixels farther than
``max_hole_px`` from any real point stay empty.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import distance_transform_edt

from ..camera import Intrinsics


def push_pull_fill(depth: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Fill depth [H, W] where weight [H, W] == 0 from the weighted neighbourhood (push-pull pyramid). Returns [H, W]."""
    levels_d, levels_w = [depth.astype(np.float64) * weight], [weight.astype(np.float64)]
    while min(levels_d[-1].shape) > 1:
        d, w = levels_d[-1], levels_w[-1]
        h2, w2 = (d.shape[0] + 1) // 2, (d.shape[1] + 1) // 2
        pd = np.zeros((h2 * 2, w2 * 2))
        pw = np.zeros_like(pd)
        pd[: d.shape[0], : d.shape[1]] = d
        pw[: w.shape[0], : w.shape[1]] = w
        levels_d.append(pd.reshape(h2, 2, w2, 2).sum((1, 3)))
        levels_w.append(pw.reshape(h2, 2, w2, 2).sum((1, 3)))
    # pull: from coarse to fine, fill each level's empty pixels from the level above
    est = levels_d[-1] / np.maximum(levels_w[-1], 1e-12)
    for d, w in zip(reversed(levels_d[:-1]), reversed(levels_w[:-1])):
        up = np.repeat(np.repeat(est, 2, 0), 2, 1)[: d.shape[0], : d.shape[1]]
        alpha = np.minimum(w, 1.0)
        est = alpha * (d / np.maximum(w, 1e-12)) + (1 - alpha) * up
    return est.astype(np.float32)


def fill_pointmap(points: np.ndarray, confidence: np.ndarray, intrinsics: Intrinsics, *, fill_confidence: float = 0.05,
                  max_hole_px: float = 24.0) -> tuple[np.ndarray, np.ndarray]:
    """A copy of a camera-frame pointmap [H, W, 3] / confidence [H, W] with holes filled (see the module docstring).

    Filled pixels lie on their pixel's ray at the interpolated depth, with confidence ``fill_confidence``.
    """
    valid = (confidence > 0) & np.isfinite(points).all(-1) & (points[..., 2] > 0)
    if valid.sum() < 16:
        return points, confidence
    z = np.where(valid, points[..., 2], 0.0)
    filled = push_pull_fill(z, valid.astype(np.float64))
    dist = distance_transform_edt(~valid)
    hole = (~valid) & (dist <= max_hole_px) & (filled > 0) & np.isfinite(filled)
    h, w = z.shape
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u, float)], -1)
    out_p = points.copy()
    out_c = confidence.copy()
    out_p[hole] = (rays[hole] * filled[hole, None]).astype(points.dtype)
    out_c[hole] = fill_confidence
    return out_p, out_c
