"""Two-view initialisation of the classical frontend: essential matrix, cheirality, triangulation, a two-view bundle
adjustment and the parallax test (poses are world-to-camera ``T_cw``, as in :mod:`.geometry`)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .bundle import bundle_adjust
from .geometry import check_triangulated, parallax_deg, triangulate


@dataclass
class TwoViewResult:
    """Relative pose of view 2 (T21: view-1 camera -> view-2 camera, unit-free) and the triangulated points.

    T21: [4, 4]. points: [M, 3] in view-1 camera coordinates, scaled so that their median depth is 1 (the scale of the
    map is fixed by the first pair). index: [M] rows of the input correspondences that became points.
    """

    T21: np.ndarray
    points: np.ndarray
    index: np.ndarray
    median_parallax_deg: float
    inliers: int


def two_view_init(uv1: np.ndarray, uv2: np.ndarray, K: np.ndarray, min_inliers: int, min_parallax_deg: float,
                  ransac_px: float = 1.0, max_err_px: float = 2.0, min_motion_px: float = 0.1) -> TwoViewResult | None:
    """Two-view initialisation from pixel correspondences [N, 2] (undistorted), or None when the pair is not good.

    Essential matrix by RANSAC (five-point), the cheirality-consistent decomposition, triangulation, then the checks
    that keep pure rotation from initialising a bad map: enough points in front of both cameras with a reprojection
    error under ``max_err_px``, and a median triangulation angle of at least ``min_parallax_deg`` (under pure rotation
    the rays of a correspondence stay parallel once the rotation is removed, so this angle is noise-sized).

    A pair in which no correspondence moved ``min_motion_px`` (a still camera, the same frame twice) has no baseline
    and is not tried: OpenCV's five-point solver fails an internal assertion on it. Any other OpenCV failure on a
    degenerate sample (frames of noise) also means "not a good pair".
    """
    if len(uv1) < max(8, min_inliers):
        return None
    moved = np.linalg.norm(np.asarray(uv2, np.float64) - np.asarray(uv1, np.float64), axis=1)
    if not np.isfinite(moved).all() or moved.max() < min_motion_px:
        return None
    try:
        E, mask = cv2.findEssentialMat(uv1, uv2, K, method=cv2.RANSAC, prob=0.999, threshold=ransac_px)
    except cv2.error:
        return None
    if E is None or E.shape != (3, 3) or mask is None:
        return None  # several solutions come stacked when the sample is degenerate; that pair is not good
    inl = mask.ravel().astype(bool)
    if inl.sum() < min_inliers:
        return None
    try:
        _, R, t, _ = cv2.recoverPose(E, uv1[inl], uv2[inl], K)
    except cv2.error:
        return None
    T21 = np.eye(4)
    T21[:3, :3], T21[:3, 3] = R, t.ravel()
    idx = np.flatnonzero(inl)
    X = triangulate(np.eye(4), T21, uv1[idx], uv2[idx], K)
    good = check_triangulated(np.eye(4), T21, X, uv1[idx], uv2[idx], K, max_err_px, 0.0)
    if good.sum() < min_inliers:
        return None
    # refine the pair by a two-view bundle adjustment (RANSAC's minimal-sample model is only a start)
    n = int(good.sum())
    uv_obs = np.concatenate([uv1[idx[good]], uv2[idx[good]]])
    ba = bundle_adjust(np.stack([np.eye(4), T21]), X[good], np.repeat([0, 1], n), np.tile(np.arange(n), 2), uv_obs,
                       K, np.array([True, False]), huber_px=max_err_px, iterations=10, outlier_px=max_err_px)
    T21 = ba.poses[1]
    Xg = ba.points
    keep = ba.inlier[:n] & ba.inlier[n:]
    keep &= check_triangulated(np.eye(4), T21, Xg, uv1[idx[good]], uv2[idx[good]], K, max_err_px, 0.0)
    X = np.zeros_like(X)
    X[good] = Xg
    good[good] = keep
    if good.sum() < min_inliers:
        return None
    par = parallax_deg(np.eye(4), T21, X[good])
    med = float(np.median(par))
    if med < min_parallax_deg:
        return None
    # drop the near-parallel rays (their depth is unreliable) but keep the pair
    good[good] = par >= 0.25 * min_parallax_deg
    scale = 1.0 / float(np.median(X[good, 2]))
    T21 = T21.copy()
    T21[:3, 3] *= scale
    return TwoViewResult(T21, X[good] * scale, idx[good], med, int(inl.sum()))


__all__ = ["TwoViewResult", "two_view_init"]
