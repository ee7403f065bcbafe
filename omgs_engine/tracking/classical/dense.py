"""Dense keyframe depth by plane-sweep stereo against neighbour keyframes with known relative poses.

For each fronto-parallel plane of the reference camera (uniform in inverse depth) every source image is warped into the
reference by the plane's homography and compared with windowed zero-mean normalised cross-correlation (ZNCC, robust to
exposure changes). Costs are averaged over the sources, the best plane is refined to sub-plane precision by a parabola,
and a pixel keeps its depth only when it passes:

- texture: enough local intensity variation in the reference window;
- match quality: aggregated ZNCC above ``min_zncc``;
- distinctiveness: the best cost clearly below the best cost away from it (a flat cost curve is ambiguous);
- geometry: the planes' pixel footprint in the source spans enough disparity that a depth is measurable;
- left-right consistency: the sweep repeated with the first source as reference must put the reprojected point at the
  same depth (within ``lr_tolerance`` relative).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class SweepParams:
    planes: int = 48
    window: int = 7
    min_zncc: float = 0.6
    distinct_ratio: float = 0.85
    min_texture: float = 4.0
    min_disparity_span_px: float = 4.0
    lr_tolerance: float = 0.03


def plane_homography(K: np.ndarray, T_sr: np.ndarray, depth: float) -> np.ndarray:
    """Homography [3, 3] mapping reference pixels to source pixels for the plane z = depth of the reference camera.

    T_sr: [4, 4] reference camera -> source camera. x_s ~ K (R + t n^T / d) K^-1 x_r with n = (0, 0, 1).
    """
    R, t = T_sr[:3, :3], T_sr[:3, 3:4]
    n = np.array([[0.0, 0.0, 1.0]])
    return K @ (R + t @ n / depth) @ np.linalg.inv(K)


def _box(x: np.ndarray, k: int) -> np.ndarray:
    return cv2.boxFilter(x, cv2.CV_32F, (k, k), normalize=True, borderType=cv2.BORDER_REFLECT)


def sweep_costs(ref: np.ndarray, sources: list[tuple[np.ndarray, np.ndarray]], K: np.ndarray, depths: np.ndarray,
                window: int, between_planes: Callable[[], object] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Aggregated cost volume [D, H, W] (1 - ZNCC, averaged over the sources that see the pixel) and coverage [D, H, W].

    ref: [H, W] float32 gray. sources: (gray [H, W] float32, T_sr [4, 4]) pairs. depths: [D] plane depths.
    ``between_planes`` is called before each plane (a background caller can wait there while more urgent work runs).
    """
    h, w = ref.shape
    mr = _box(ref, window)
    vr = np.maximum(_box(ref * ref, window) - mr * mr, 1e-6)
    cost = np.zeros((len(depths), h, w), np.float32)
    count = np.zeros((len(depths), h, w), np.float32)
    ones = np.ones((h, w), np.float32)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for src, T_sr in sources:
        for i, d in enumerate(depths):
            if between_planes is not None:
                between_planes()
            H = plane_homography(K, T_sr, float(d))
            ws = cv2.warpPerspective(src, H, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            valid = cv2.warpPerspective(ones, H, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT,
                                        borderValue=0) > 0.999
            ms = _box(ws, window)
            vs = np.maximum(_box(ws * ws, window) - ms * ms, 1e-6)
            zncc = (_box(ref * ws, window) - mr * ms) / np.sqrt(vr * vs)
            cost[i] += np.where(valid, 1.0 - zncc, 0.0)
            count[i] += valid
    return np.where(count > 0, cost / np.maximum(count, 1), 2.0).astype(np.float32), count


def _winner(cost: np.ndarray, inv_depths: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-plane winner: (inverse depth [H, W], best cost [H, W], best index [H, W])."""
    D = len(inv_depths)
    best = np.argmin(cost, axis=0)
    c0 = np.take_along_axis(cost, best[None], 0)[0]
    lo = np.clip(best - 1, 0, D - 1)
    hi = np.clip(best + 1, 0, D - 1)
    cl = np.take_along_axis(cost, lo[None], 0)[0]
    ch = np.take_along_axis(cost, hi[None], 0)[0]
    denom = cl - 2 * c0 + ch
    off = np.where((denom > 1e-6) & (best > 0) & (best < D - 1), 0.5 * (cl - ch) / np.maximum(denom, 1e-6), 0.0)
    step = inv_depths[1] - inv_depths[0]
    inv = inv_depths[best] + np.clip(off, -0.5, 0.5) * step
    return inv, c0, best


def plane_sweep_depth(ref: np.ndarray, sources: list[tuple[np.ndarray, np.ndarray]], K: np.ndarray, d_min: float,
                      d_max: float, params: SweepParams | None = None,
                      between_planes: Callable[[], object] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Dense depth of the reference view with its checks -> (depth [H, W] float32, confidence [H, W] in [0, 1]).

    ref / sources: [H, W] uint8 or float gray images at the same size as K describes; sources carry T_sr [4, 4]
    (reference camera -> source camera, metric of the map). Pixels that fail a check get depth 0 and confidence 0.
    """
    params = params if params is not None else SweepParams()
    if not sources:
        raise ValueError("plane sweep needs at least one source view")
    if not (0 < d_min < d_max):
        raise ValueError(f"bad depth range [{d_min}, {d_max}]")
    ref_f = ref.astype(np.float32)
    srcs = [(s.astype(np.float32), np.asarray(T, np.float64)) for s, T in sources]
    h, w = ref_f.shape
    inv_depths = np.linspace(1.0 / d_max, 1.0 / d_min, params.planes)
    depths = 1.0 / inv_depths
    cost, count = sweep_costs(ref_f, srcs, K, depths, params.window, between_planes)
    inv, c0, best = _winner(cost, inv_depths)
    depth = (1.0 / inv).astype(np.float32)

    # distinctiveness: best cost outside +-2 planes of the winner
    idx = np.arange(params.planes)[:, None, None]
    far = np.abs(idx - best[None]) > 2
    c_far = np.where(far, cost, np.inf).min(axis=0)
    ok = (c0 < 1.0 - params.min_zncc) & (c0 < params.distinct_ratio * c_far)
    ok &= (best > 0) & (best < params.planes - 1) & (np.take_along_axis(count, best[None], 0)[0] > 0)
    mr = _box(ref_f, params.window)
    ok &= np.sqrt(np.maximum(_box(ref_f * ref_f, params.window) - mr * mr, 0)) >= params.min_texture
    ok &= disparity_span(K, srcs[0][1], h, w, d_min, d_max) >= params.min_disparity_span_px

    # left-right: the first source as reference, the reference as its source
    src0, T_sr0 = srcs[0]
    T_rs0 = np.linalg.inv(T_sr0)
    inv_b_planes = np.linspace(1.0 / (1.25 * d_max), 1.0 / (0.8 * d_min), params.planes)  # a margin for the baseline
    cost_b, _ = sweep_costs(src0, [(ref_f, T_rs0)], K, 1.0 / inv_b_planes, params.window, between_planes)
    inv_b, _, _ = _winner(cost_b, inv_b_planes)
    ok &= lr_consistent(depth, 1.0 / inv_b, K, T_sr0, params.lr_tolerance)

    conf = np.clip((1.0 - c0) * ok, 0.0, 1.0).astype(np.float32)
    return np.where(ok, depth, 0.0).astype(np.float32), conf


def disparity_span(K: np.ndarray, T_sr: np.ndarray, h: int, w: int, d_min: float, d_max: float) -> np.ndarray:
    """[H, W] pixel distance in the source between the reference ray's points at d_min and d_max."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    out = []
    for d in (d_min, d_max):
        p = rays * d @ T_sr[:3, :3].T + T_sr[:3, 3]
        z = np.maximum(p[..., 2], 1e-6)
        out.append(np.stack([K[0, 0] * p[..., 0] / z, K[1, 1] * p[..., 1] / z], -1))
    return np.linalg.norm(out[0] - out[1], axis=-1)


def lr_consistent(depth_r: np.ndarray, depth_s: np.ndarray, K: np.ndarray, T_sr: np.ndarray, tol: float) -> np.ndarray:
    """[H, W] bool: the reference point, moved into the source, lands where the source's own depth agrees within tol."""
    h, w = depth_r.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    p = rays * depth_r[..., None] @ T_sr[:3, :3].T + T_sr[:3, 3]
    z = p[..., 2]
    zs = np.where(z > 1e-6, z, 1.0)
    us = np.round(K[0, 0] * p[..., 0] / zs + K[0, 2]).astype(int)
    vs = np.round(K[1, 1] * p[..., 1] / zs + K[1, 2]).astype(int)
    inside = (z > 1e-6) & (us >= 0) & (us < w) & (vs >= 0) & (vs < h)
    ds = depth_s[np.clip(vs, 0, h - 1), np.clip(us, 0, w - 1)]
    return inside & (np.abs(ds - z) <= tol * z)


__all__ = ["SweepParams", "disparity_span", "lr_consistent", "plane_homography", "plane_sweep_depth", "sweep_costs"]
