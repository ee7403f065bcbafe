"""Multi-view geometry of the classical frontend: projection, triangulation, pose refinement (two-view
initialisation is :mod:`.twoview`, above :mod:`.bundle`).

Poses inside this module are world-to-camera ``T_cw`` [4, 4] (the view matrix), since that is what projection uses;
the frontend converts to the project's camera-to-world convention at its boundary.
"""

from __future__ import annotations

import cv2
import numpy as np

from ...lie import hat, se3_exp


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """The nearest SE(3) [..., 4, 4] to T (rotation block projected onto SO(3) by SVD); stops round-off from
    compounding."""
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    D = np.ones(U.shape[:-1])
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    out = np.zeros(T.shape)
    out[..., :3, :3] = (U * D[..., None, :]) @ Vt
    out[..., :3, 3] = T[..., :3, 3]
    out[..., 3, 3] = 1.0
    return out


def project(T_cw: np.ndarray, X: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points X [N, 3] with view matrix T_cw [4, 4] -> (pixels [N, 2], depth [N])."""
    p = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = p[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = np.stack([K[0, 0] * p[:, 0] / zs + K[0, 2], K[1, 1] * p[:, 1] / zs + K[1, 2]], axis=1)
    return uv, z


def bearings(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels [N, 2] -> unit rays [N, 3] in the camera frame."""
    x = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], axis=1)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def triangulate(T1_cw: np.ndarray, T2_cw: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of pixel pairs [N, 2] seen by two views -> world points [N, 3]."""
    if len(uv1) == 0:
        return np.zeros((0, 3))
    P1, P2 = K @ T1_cw[:3], K @ T2_cw[:3]
    # rows of the 4x4 DLT system per point: u * P[2] - P[0], v * P[2] - P[1] for both views
    A = np.stack([
        uv1[:, :1] * P1[2] - P1[0], uv1[:, 1:2] * P1[2] - P1[1],
        uv2[:, :1] * P2[2] - P2[0], uv2[:, 1:2] * P2[2] - P2[1],
    ], axis=1)  # [N, 4, 4]
    _, _, vt = np.linalg.svd(A)
    Xh = vt[:, -1]
    w = Xh[:, 3:4]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return Xh[:, :3] / w


def parallax_deg(T1_cw: np.ndarray, T2_cw: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Angle in degrees at each world point X [N, 3] between the rays to the two camera centres."""
    c1 = -T1_cw[:3, :3].T @ T1_cw[:3, 3]
    c2 = -T2_cw[:3, :3].T @ T2_cw[:3, 3]
    a, b = X - c1, X - c2
    cos = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def check_triangulated(T1_cw: np.ndarray, T2_cw: np.ndarray, X: np.ndarray, uv1: np.ndarray, uv2: np.ndarray,
                       K: np.ndarray, max_err_px: float, min_parallax_deg: float) -> np.ndarray:
    """[N] bool: in front of both cameras (cheirality), reprojects within ``max_err_px`` in both, enough parallax."""
    ok = np.all(np.isfinite(X), axis=1)
    for T, uv in ((T1_cw, uv1), (T2_cw, uv2)):
        proj, z = project(T, X, K)
        ok &= (z > 0) & (np.linalg.norm(proj - uv, axis=1) < max_err_px)
    return ok & (parallax_deg(T1_cw, T2_cw, X) >= min_parallax_deg)


def refine_pose(T_cw: np.ndarray, X: np.ndarray, uv: np.ndarray, K: np.ndarray, huber_px: float = 2.0,
                iterations: int = 10, inlier_px: float = 3.0, directions: np.ndarray | None = None,
                uv_directions: np.ndarray | None = None,
                direction_weight: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Robust (Huber IRLS) Gauss-Newton on the reprojection error of a single pose, points fixed.

    T_cw: [4, 4] start. X: [N, 3] world points. uv: [N, 2] observed pixels. Returns (T_cw, inlier mask [N]) where the
    inliers are the points in front of the camera that reproject within ``inlier_px`` at the end. The pose update is
    a left perturbation ``exp(delta) T_cw`` with delta = (rho, phi).

    ``directions`` [M, 3] (world unit rays) observed at ``uv_directions`` [M, 2] add points at infinity: they
    constrain the rotation only (weight ``direction_weight``), which keeps a pose determined when few map points are
    in view but many features are tracked (a hand-held camera turning towards unmapped space).
    """
    T = T_cw.copy()
    fx, fy = K[0, 0], K[1, 1]
    has_dir = directions is not None and len(directions) > 0
    for _ in range(iterations):
        p = X @ T[:3, :3].T + T[:3, 3]
        z = p[:, 2]
        front = z > 1e-6
        if front.sum() < (4 if not has_dir else 1):
            break
        p, uvo = p[front], uv[front]
        iz = 1.0 / p[:, 2]
        r = np.stack([fx * p[:, 0] * iz + K[0, 2], fy * p[:, 1] * iz + K[1, 2]], 1) - uvo
        J = projection_jacobian_pose(p, fx, fy)  # [M, 2, 6]
        e = np.linalg.norm(r, axis=1)
        w = np.where(e <= huber_px, 1.0, huber_px / np.maximum(e, 1e-12))
        if has_dir:
            q = directions @ T[:3, :3].T
            fd = q[:, 2] > 1e-3
            q, uvd = q[fd], uv_directions[fd]
            Jd = projection_jacobian_pose(q, fx, fy)
            Jd[:, :, :3] = 0.0  # a point at infinity does not see the translation
            rd = np.stack([fx * q[:, 0] / q[:, 2] + K[0, 2], fy * q[:, 1] / q[:, 2] + K[1, 2]], 1) - uvd
            ed = np.linalg.norm(rd, axis=1)
            wd = direction_weight * np.where(ed <= huber_px, 1.0, huber_px / np.maximum(ed, 1e-12))
            J, r, w = np.concatenate([J, Jd]), np.concatenate([r, rd]), np.concatenate([w, wd])
        Jw = (J * w[:, None, None]).reshape(-1, 6)
        H = Jw.T @ J.reshape(-1, 6)
        g = Jw.T @ r.reshape(-1)
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        T = se3_exp(delta) @ T
        if np.linalg.norm(delta) < 1e-7:
            break
    T = orthonormalize(T)
    uvp, z = project(T, X, K)
    inl = (z > 0) & (np.linalg.norm(uvp - uv, axis=1) < inlier_px)
    return T, inl


def projection_jacobian_pose(p: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """d(pixel)/d(delta) [N, 2, 6] at camera-frame points p [N, 3] for the left perturbation exp(delta) T_cw.

    The product d(pi)/d(p) [I | -hat(p)] written out entry by entry."""
    x, y, iz = p[:, 0], p[:, 1], 1.0 / p[:, 2]
    xz, yz = x * iz, y * iz
    J = np.empty((len(p), 2, 6))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = fx * iz, 0.0, -fx * xz * iz
    J[:, 0, 3], J[:, 0, 4], J[:, 0, 5] = -fx * xz * yz, fx * (1.0 + xz * xz), -fx * yz
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = 0.0, fy * iz, -fy * yz * iz
    J[:, 1, 3], J[:, 1, 4], J[:, 1, 5] = -fy * (1.0 + yz * yz), fy * xz * yz, fy * xz
    return J


def projection_jacobian_point(p: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """d(pixel)/d(p) [N, 2, 3] of the pinhole projection at camera-frame points p [N, 3]."""
    iz = 1.0 / p[:, 2]
    J = np.zeros((len(p), 2, 3))
    J[:, 0, 0] = fx * iz
    J[:, 0, 2] = -fx * p[:, 0] * iz * iz
    J[:, 1, 1] = fy * iz
    J[:, 1, 2] = -fy * p[:, 1] * iz * iz
    return J


def solve_pnp(X: np.ndarray, uv: np.ndarray, K: np.ndarray, T_guess: np.ndarray | None, reprojection_px: float,
              huber_px: float = 2.0) -> tuple[np.ndarray, np.ndarray] | None:
    """PnP with RANSAC (EPnP minimal sets in OpenCV) then robust refinement -> (T_cw, inliers [N]) or None.

    With ``T_guess`` the robust refinement is tried first from it and RANSAC only runs when that leaves under half of
    the correspondences as inliers (the motion model is usually right, and this is far cheaper).
    """
    n = len(X)
    if n < 6:
        return None
    if T_guess is not None:
        T, inl = refine_pose(T_guess, X, uv, K, huber_px, 8, reprojection_px * 2)
        if inl.sum() >= 0.5 * n and inl.sum() >= 6:
            T, inl = refine_pose(T, X[inl], uv[inl], K, huber_px, 5, reprojection_px)
            _, full = _inliers(T, X, uv, K, reprojection_px)
            return T, full
    try:
        ok, rvec, tvec, idx = cv2.solvePnPRansac(X.astype(np.float64), uv.astype(np.float64), K, None,
                                                 iterationsCount=200, reprojectionError=reprojection_px,
                                                 confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:  # a degenerate correspondence set: no pose, as when RANSAC finds none
        return None
    if not ok or idx is None or len(idx) < 6:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    inl = np.zeros(n, bool)
    inl[idx.ravel()] = True
    T, _ = refine_pose(T, X[inl], uv[inl], K, huber_px, 8, reprojection_px)
    _, full = _inliers(T, X, uv, K, reprojection_px)
    return T, full


def _inliers(T: np.ndarray, X: np.ndarray, uv: np.ndarray, K: np.ndarray, px: float) -> tuple[np.ndarray, np.ndarray]:
    proj, z = project(T, X, K)
    err = np.linalg.norm(proj - uv, axis=1)
    return err, (z > 0) & (err < px)


def rotation_between(b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """Rotation R [3, 3] with b2 ~ R b1 for unit rays [N, 3] (Kabsch); the pure-rotation model of two views."""
    H = b1.T @ b2
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


__all__ = [
    "bearings",
    "check_triangulated",
    "hat",
    "orthonormalize",
    "parallax_deg",
    "project",
    "refine_pose",
    "rotation_between",
    "solve_pnp",
    "triangulate",
]
