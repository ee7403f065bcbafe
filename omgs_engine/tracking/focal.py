"""The focal length of an uncalibrated camera from its first frames, searched over focal hypotheses.

Corners are tracked by pyramidal KLT through the frames; frame pairs far enough apart (a median image motion of at
least ``min_motion`` of the image width) each give one estimate. Per pair both two-view models are fitted once by
RANSAC (they do not depend on the focal length): the homography ``H`` and the fundamental matrix ``F``. The pair is
rotation-dominated when the homography explains nearly as many tracks as ``F`` (``rotation_ratio``); then for the
right ``K``, ``K^-1 H K`` is a scaled rotation, and the cost of a hypothesis is ``log(s1 / s3)`` of its singular
values (self-calibration of a rotating camera, Hartley 1994). Otherwise ``E = K^T F K`` must be an essential matrix,
whose two non-zero singular values are equal: cost ``(s1 - s2) / (s1 + s2)`` (Mendonca & Cipolla 1999). Square
pixels and the principal point at the image centre are assumed (what a phone's camera has, near enough).

Each pair's cost is evaluated on a log grid of focal lengths (field of view about 15 to 130 degrees) and its
minimum refined by a parabola; pairs whose minimum is at the grid's edge or not clearly below the rest of the
curve carry no information and are dropped. The estimate is the median over the pairs, its uncertainty the robust
spread (1.4826 MAD) over the square root of their number.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class FocalEstimate:
    f: float  # pixels (fx = fy)
    std: float  # standard error, pixels
    pairs: int  # frame pairs that gave an estimate
    models: dict[str, int] = field(default_factory=dict)  # pairs per model: rotation / essential
    per_pair: list[float] = field(default_factory=list)
    cx: float | None = None  # principal point, when the joint refinement estimated it (else the image centre)
    cy: float | None = None

    def to_dict(self) -> dict:
        return {"f": float(self.f), "std": float(self.std), "rel_std": float(self.std / self.f), "pairs": self.pairs,
                "models": dict(self.models), "cx": self.cx, "cy": self.cy}


def _K(f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def homography_cost(H: np.ndarray, f: float, cx: float, cy: float) -> float:
    K = _K(f, cx, cy)
    s = np.linalg.svd(np.linalg.inv(K) @ H @ K, compute_uv=False)
    return float(np.log(s[0] / max(s[2], 1e-12)))


def essential_cost(F: np.ndarray, f: float, cx: float, cy: float) -> float:
    K = _K(f, cx, cy)
    s = np.linalg.svd(K.T @ F @ K, compute_uv=False)
    return float((s[0] - s[1]) / max(s[0] + s[1], 1e-12))


def pair_models(uv1: np.ndarray, uv2: np.ndarray, px: float = 1.5
                ) -> tuple[np.ndarray | None, np.ndarray | None, float, np.ndarray]:
    """(H, F, inliers of H / inliers of F, inlier mask of H [N] bool) of one pair of track sets [N, 2]."""
    import cv2

    uv1, uv2 = np.asarray(uv1, np.float64), np.asarray(uv2, np.float64)
    try:
        H, mh = cv2.findHomography(uv1, uv2, cv2.RANSAC, px, maxIters=2000, confidence=0.999)
    except cv2.error:  # a degenerate pair (frames of noise): no model
        H, mh = None, None
    try:
        F, mf = cv2.findFundamentalMat(uv1, uv2, cv2.FM_RANSAC, px, 0.999)
    except cv2.error:
        F, mf = None, None
    if F is not None and F.shape != (3, 3):
        F = F[:3]
    nh = int(mh.sum()) if mh is not None else 0
    nf = int(mf.sum()) if mf is not None else 0
    mask = mh.ravel().astype(bool) if mh is not None else np.zeros(len(uv1), bool)
    return H, F, nh / max(nf, 1), mask


def focal_grid(width: int, height: int, n: int = 160) -> np.ndarray:
    """Focal hypotheses in pixels: a log grid over fields of view from about 130 to 15 degrees (long side)."""
    side = max(width, height)
    return side / 2.0 / np.tan(np.radians(np.geomspace(130.0, 15.0, n)) / 2.0)


def _refined_min(grid: np.ndarray, cost: np.ndarray, contrast: float) -> float | None:
    k = int(np.argmin(cost))
    if k == 0 or k == len(grid) - 1:
        return None
    if cost[k] > contrast * np.median(cost):
        return None  # a flat curve: this pair does not constrain the focal length
    x = np.log(grid[k - 1:k + 2])
    y = cost[k - 1:k + 2]
    den = (y[0] - 2 * y[1] + y[2])
    dx = 0.5 * (y[0] - y[2]) / den * (x[1] - x[0]) if den > 0 else 0.0
    return float(np.exp(x[1] + dx))


def estimate_focal_from_pairs(pairs: list[tuple[np.ndarray, np.ndarray]], width: int, height: int,
                              rotation_ratio: float = 0.8, contrast: float = 0.5,
                              min_tracks: int = 30) -> FocalEstimate | None:
    """The focal length from pixel correspondences of frame pairs [(uv1 [N, 2], uv2 [N, 2])] -> estimate or None."""
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    grid = focal_grid(width, height)
    est, models = [], {"rotation": 0, "essential": 0}
    rot_pairs = []
    for uv1, uv2 in pairs:
        if len(uv1) < min_tracks:
            continue
        H, F, ratio, mask = pair_models(uv1, uv2)
        if H is not None and mask.mean() >= rotation_ratio:  # the homography explains most tracks: a rotation
            rot_pairs.append((uv1[mask], uv2[mask], H))
            cost = np.array([homography_cost(H, f, cx, cy) for f in grid])
            kind = "rotation"
        elif F is not None:
            cost = np.array([essential_cost(F, f, cx, cy) for f in grid])
            kind = "essential"
        else:
            continue
        f = _refined_min(grid, cost, contrast)
        if f is not None:
            est.append(f)
            models[kind] += 1
    if not est:
        return None
    e = np.array(est)
    med = float(np.median(e))
    spread = 1.4826 * float(np.median(np.abs(e - med)))
    std = spread / np.sqrt(len(e)) if len(e) > 1 else float("inf")
    out = FocalEstimate(f=med, std=std, pairs=len(e), models=models, per_pair=[float(v) for v in e])
    if len(rot_pairs) >= 2:
        refined = refine_rotation_focal(rot_pairs, med, cx, cy)
        if refined is not None and 0.7 * med < refined[0] < 1.4 * med:
            # the pairs' spread stays the uncertainty (it holds the bias of the translation the model ignores),
            # unless the refinement's own is larger
            out.f, out.std = refined[0], max(std, refined[1])
            out.cx, out.cy = refined[2], refined[3]
            out.models["refined_rotation_pairs"] = len(rot_pairs)
    return out


def refine_rotation_focal(pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]], f0: float, cx: float, cy: float,
                          huber_px: float = 1.0, pp_prior_px: float | None = None
                          ) -> tuple[float, float, float, float] | None:
    """Joint refinement of the focal length, the principal point and one rotation per pair under the pure-rotation
    model: minimise the transfer error ``x2 ~ K R K^-1 x1`` (Huber) over all pairs' homography inliers, from ``f0``,
    the image centre ``(cx, cy)`` and each pair's rotation ``K^-1 H K``. The principal point is held near the centre
    by a prior of ``pp_prior_px`` pixels (default 5 % of the image width; a phone's is within a few percent).
    -> (f, its standard error from the Jacobian, cx, cy) or None."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix
    from scipy.spatial.transform import Rotation

    prior = pp_prior_px if pp_prior_px is not None else 0.05 * 2.0 * (cx + 0.5)
    K0 = _K(f0, cx, cy)
    r0 = []
    for _, _, H in pairs:
        M = np.linalg.inv(K0) @ H @ K0
        U, _, Vt = np.linalg.svd(M / np.cbrt(np.linalg.det(M)))
        r0.append(Rotation.from_matrix(U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt).as_rotvec())
    n_obs = sum(2 * len(p[0]) for p in pairs)

    def residuals(x):
        f, px, py = np.exp(x[0]), x[1], x[2]
        out = []
        for j, (uv1, uv2, _) in enumerate(pairs):
            R = Rotation.from_rotvec(x[3 + 3 * j:6 + 3 * j]).as_matrix()
            b = np.c_[(uv1[:, 0] - px) / f, (uv1[:, 1] - py) / f, np.ones(len(uv1))] @ R.T
            z = np.maximum(b[:, 2], 1e-6)
            out.append(np.c_[f * b[:, 0] / z + px - uv2[:, 0], f * b[:, 1] / z + py - uv2[:, 1]].ravel())
        # the prior on the principal point, weighted as many observations as its share of the problem
        out.append(np.sqrt(n_obs / 2.0) * huber_px * np.array([(px - cx) / prior, (py - cy) / prior]))
        return np.concatenate(out)

    x0 = np.r_[np.log(f0), cx, cy, np.concatenate(r0)]
    sparsity = lil_matrix((n_obs + 2, len(x0)), dtype=int)
    row = 0
    for j, (uv1, _, _) in enumerate(pairs):  # pair j's residuals depend on f, the principal point and its rotation
        sparsity[row:row + 2 * len(uv1), 0:3] = 1
        sparsity[row:row + 2 * len(uv1), 3 + 3 * j:6 + 3 * j] = 1
        row += 2 * len(uv1)
    sparsity[row:row + 2, 1:3] = 1
    try:
        sol = least_squares(residuals, x0, loss="huber", f_scale=huber_px, max_nfev=50, jac_sparsity=sparsity,
                            x_scale="jac")
    except (ValueError, np.linalg.LinAlgError):
        return None
    if sol.status < 0 or sol.cost > 0.5 * float(np.sum(np.minimum(residuals(x0) ** 2, 1e12))):
        return None  # failed, or no better than the start
    f = float(np.exp(sol.x[0]))
    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else sol.jac
    r = sol.fun[:-2]
    sigma2 = float(np.median(r * r)) / 0.455  # robust residual variance (median of chi2(1) is 0.455)
    try:
        cov = np.linalg.pinv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        return f, float("inf"), float(sol.x[1]), float(sol.x[2])
    return f, float(f * np.sqrt(max(cov[0, 0], 0.0))), float(sol.x[1]), float(sol.x[2])


def track_pairs(grays: list[np.ndarray], min_motion: float = 0.05, max_corners: int = 400, keep: float = 0.5,
                max_pairs: int = 30) -> list[tuple[np.ndarray, np.ndarray]]:
    """KLT tracks through grayscale frames -> correspondences of frame pairs, as wide as the tracks allow: from an
    anchor frame the tracks are followed until fewer than ``keep`` of them survive (or the frames end), and the
    anchor is paired with the last frame before that, when their median motion is at least ``min_motion`` of the
    image width (a wider rotation constrains the focal length better); the next anchor is that frame. Every frame
    where the motion from the anchor first passes ``min_motion`` also pairs with the anchor, so short sequences give
    several pairs."""
    import cv2

    h, w = grays[0].shape[:2]
    lk = {"winSize": (21, 21), "maxLevel": 3, "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
    pairs: list[tuple[np.ndarray, np.ndarray]] = []

    def seed(g):
        p = cv2.goodFeaturesToTrack(g, max_corners, 0.01, max(w, h) / 50.0)
        return None if p is None else p.astype(np.float32)

    cur = seed(grays[0])
    if cur is None:
        return []
    base, n0, prev_g = cur.reshape(-1, 2).astype(np.float64), len(cur), grays[0]
    last: tuple[np.ndarray, np.ndarray] | None = None
    step = min_motion * w
    for g in grays[1:]:
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev_g, g, cur, None, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(g, prev_g, nxt, None, **lk)
        ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - cur).reshape(-1, 2), axis=1) < 1.0)
        cur, base, prev_g = nxt[ok], base[ok], g
        uv = cur.reshape(-1, 2).astype(np.float64)
        motion = float(np.median(np.linalg.norm(uv - base, axis=1))) if len(base) else 0.0
        if len(base) >= 30 and motion >= step:
            last = (base.copy(), uv.copy())
            if motion >= step * (len(pairs) % 3 + 1) and len(pairs) < max_pairs:  # a few intermediate widths
                pairs.append(last)
        if len(base) < keep * n0:
            if last is not None and (not pairs or last[1] is not pairs[-1][1]):
                pairs.append(last)
            cur = seed(g)
            if cur is None:
                break
            base, n0, last = cur.reshape(-1, 2).astype(np.float64), len(cur), None
        if len(pairs) >= max_pairs:
            break
    if last is not None and (not pairs or last[1] is not pairs[-1][1]):
        pairs.append(last)
    return pairs[:max_pairs]


def estimate_focal(images: list[np.ndarray], **kw) -> FocalEstimate | None:
    """The focal length of RGB or grayscale frames [H, W(, 3)] uint8 -> estimate or None (too little motion)."""
    import cv2

    grays = [im if im.ndim == 2 else cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in images]
    h, w = grays[0].shape[:2]
    return estimate_focal_from_pairs(track_pairs(grays), w, h, **kw)


__all__ = [
    "FocalEstimate",
    "essential_cost",
    "estimate_focal",
    "estimate_focal_from_pairs",
    "focal_grid",
    "homography_cost",
    "pair_models",
    "refine_rotation_focal",
    "track_pairs",
]
