"""Local bundle adjustment: Levenberg-Marquardt on reprojection errors with a Huber loss and the Schur complement.

The camera block is small (a sliding window of keyframes, 6 parameters each) and the point block is block-diagonal
(3x3 per point), so every iteration eliminates the points in closed form and solves only the reduced camera system.
This is the sparse structure scipy's ``least_squares(jac_sparsity=...)`` would exploit, written out so that one BA of
a window costs milliseconds on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...lie import se3_exp_batch
from .geometry import orthonormalize, projection_jacobian_point, projection_jacobian_pose


@dataclass
class BundleResult:
    """poses: [C, 4, 4] T_cw after BA. points: [P, 3]. inlier: [O] observations within the final outlier threshold."""

    poses: np.ndarray
    points: np.ndarray
    inlier: np.ndarray
    initial_cost: float
    final_cost: float
    iterations: int
    K: np.ndarray | None = None  # the refined intrinsics, when the focal length was free (``focal_prior``)
    focal_std: float | None = None  # its standard error from the final normal equations, pixels


def huber_cost(r: np.ndarray, delta: float) -> np.ndarray:
    """Huber rho of residual norms [N] (quadratic inside ``delta``)."""
    return np.where(r <= delta, 0.5 * r * r, delta * (r - 0.5 * delta))


class _Scatter:
    """Sums rows of values [O, ...] into [n, ...] by a fixed index [O] (the same index every iteration, so the
    grouping is sorted out once: one ``np.add.reduceat`` per call instead of a bincount per column)."""

    def __init__(self, index: np.ndarray, n: int):
        self.order = np.argsort(index, kind="stable")
        self.rows, self.starts = np.unique(index[self.order], return_index=True)
        self.n = n

    def __call__(self, values: np.ndarray) -> np.ndarray:
        out = np.zeros((self.n,) + values.shape[1:])
        if len(self.rows):
            out[self.rows] = np.add.reduceat(values[self.order], self.starts, axis=0)
        return out


def bundle_adjust(poses: np.ndarray, points: np.ndarray, cam_idx: np.ndarray, pt_idx: np.ndarray, uv: np.ndarray,
                  K: np.ndarray, fixed: np.ndarray, huber_px: float = 2.0, iterations: int = 10,
                  outlier_px: float = 4.0, focal_prior: tuple[float, float] | None = None,
                  principal_prior: tuple[float, float, float] | None = None) -> BundleResult:
    """Jointly refine free camera poses and all points (and the focal length with ``focal_prior``).

    poses: [C, 4, 4] view matrices T_cw. points: [P, 3] world. cam_idx, pt_idx: [O] int, one row per observation uv [O, 2].
    fixed: [C] bool, cameras held still (they fix the gauge: the oldest keyframe and the frame of reference of the
    map; with two fixed cameras the scale is fixed too). Points seen by no free camera still move.
    focal_prior: (f0, sigma) pixels: the focal length shared by all cameras is one more unknown (fx free, fy / fx
    kept, the principal point held), with a Gaussian prior of mean f0 and standard deviation sigma (an estimate and
    its uncertainty; the residuals count in pixels, so sigma weighs the prior against one pixel of reprojection
    error). It enters the reduced camera system as a last row and column coupled to every camera and point; the
    result's ``K`` and ``focal_std`` carry it. principal_prior: (cx0, cy0, sigma) pixels, with ``focal_prior``: the
    principal point is free too, under a Gaussian prior (a phone's is near the image centre).
    """
    poses = poses.astype(np.float64).copy()
    points = points.astype(np.float64).copy()
    C, P = len(poses), len(points)
    free = ~np.asarray(fixed, bool)
    col = -np.ones(C, int)
    col[free] = np.arange(free.sum())
    nc = int(free.sum())
    fx, fy = float(K[0, 0]), float(K[1, 1])
    aspect = fy / fx
    nf = 0 if focal_prior is None else (3 if principal_prior is not None else 1)  # f, then cx, cy
    n = 6 * nc + nf  # the reduced system: free cameras, then the intrinsics
    mean, sig = np.zeros(0), np.zeros(0)
    if nf:
        pp = principal_prior if principal_prior is not None else (0.0, 0.0, 1.0)
        mean = np.array([focal_prior[0], pp[0], pp[1]])[:nf]
        sig = np.array([focal_prior[1], pp[2], pp[2]])[:nf]
    free_idx = np.flatnonzero(free)
    scatter_pt = _Scatter(pt_idx, P)
    obs_free = free[cam_idx]
    ci, pj = col[cam_idx[obs_free]], pt_idx[obs_free]
    scatter_cam = _Scatter(ci, nc)

    def residuals(ps: np.ndarray, X: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R, t = ps[cam_idx, :3, :3], ps[cam_idx, :3, 3]
        p = (R @ X[pt_idx][:, :, None])[..., 0] + t
        z = p[:, 2]
        valid = z > 1e-6
        zs = np.where(valid, z, 1.0)
        r = np.stack([q[0] * p[:, 0] / zs + q[1], q[0] * aspect * p[:, 1] / zs + q[2]], 1) - uv
        r[~valid] = 0.0
        return r, p, valid

    def cost(ps: np.ndarray, X: np.ndarray, q: np.ndarray) -> float:
        r, _, valid = residuals(ps, X, q)
        e = np.linalg.norm(r, axis=1)
        prior = 0.5 * float((((q[:nf] - mean) / sig) ** 2).sum())
        return float(huber_cost(e[valid], huber_px).sum() + (~valid).sum() * huber_px * 50.0 + prior)

    lam = 1e-3
    q = np.array([fx, K[0, 2], K[1, 2]], np.float64)  # the intrinsics: f (fx; fy = aspect f), cx, cy
    c0 = cur = cost(poses, points, q)
    it = 0
    S = None
    for it in range(1, iterations + 1):
        r, p, valid = residuals(poses, points, q)
        f = q[0]
        e = np.linalg.norm(r, axis=1)
        w = np.where(e <= huber_px, 1.0, huber_px / np.maximum(e, 1e-12)) * valid
        p_ok = np.where(valid[:, None], p, [0, 0, 1.0])
        Jp = projection_jacobian_point(p_ok, f, f * aspect) @ poses[cam_idx, :3, :3]
        Jc = projection_jacobian_pose(p_ok, f, f * aspect)
        JpT_w = (Jp * w[:, None, None]).transpose(0, 2, 1)  # [O, 3, 2]
        Hpp = scatter_pt(JpT_w @ Jp)  # [P, 3, 3]
        bp = scatter_pt((JpT_w @ r[:, :, None])[..., 0])  # [P, 3]
        Hcc = np.zeros((n, n))
        bc = np.zeros(n)
        Hcp = np.zeros((n, P, 3))
        if nc:
            JcT_w = (Jc[obs_free] * w[obs_free, None, None]).transpose(0, 2, 1)  # [F, 6, 2]
            hcc = scatter_cam(JcT_w @ Jc[obs_free])  # [nc, 6, 6]
            for c in range(nc):
                Hcc[6 * c: 6 * c + 6, 6 * c: 6 * c + 6] = hcc[c]
            bc[:6 * nc] = scatter_cam((JcT_w @ r[obs_free, :, None])[..., 0]).reshape(-1)
            # one observation per (camera, point) pair, so plain assignment accumulates nothing twice
            hcp = np.zeros((nc, 6, P, 3))
            hcp[ci, :, pj] = JcT_w @ Jp[obs_free]
            Hcp[:6 * nc] = hcp.reshape(6 * nc, P, 3)
        if nf:
            Ji = np.zeros((len(uv), 2, 3))  # d residual / d (f, cx, cy)
            Ji[:, 0, 0], Ji[:, 1, 0] = p_ok[:, 0] / p_ok[:, 2], aspect * p_ok[:, 1] / p_ok[:, 2]
            Ji[:, 0, 1] = Ji[:, 1, 2] = 1.0
            Ji = Ji[:, :, :nf] * valid[:, None, None]
            JiT_w = (Ji * w[:, None, None]).transpose(0, 2, 1)  # [O, nf, 2]
            Hcc[6 * nc:, 6 * nc:] = (JiT_w @ Ji).sum(0) + np.diag(1.0 / sig ** 2)
            bc[6 * nc:] = (JiT_w @ r[:, :, None])[..., 0].sum(0) + (q[:nf] - mean) / sig ** 2
            if nc:
                hci = scatter_cam(JcT_w @ Ji[obs_free]).reshape(6 * nc, nf)  # [6 nc, nf]
                Hcc[:6 * nc, 6 * nc:] = hci
                Hcc[6 * nc:, :6 * nc] = hci.T
            Hcp[6 * nc:] = scatter_pt(Jp.transpose(0, 2, 1) @ (Ji * w[:, None, None])).transpose(2, 0, 1)  # [nf, P, 3]
        Hcp_p = Hcp.transpose(1, 0, 2)  # [P, n, 3], for the batched products
        Hcp_flat = Hcp.reshape(n, 3 * P)
        improved = False
        for _ in range(6):
            Hpp_d = Hpp + lam * (np.diagonal(Hpp, axis1=1, axis2=2)[:, :, None] * np.eye(3) + 1e-9 * np.eye(3))
            Hpp_inv = np.linalg.inv(Hpp_d)
            if n:
                A = Hcc + lam * np.diag(np.diag(Hcc)) + 1e-9 * np.eye(n)
                W = (Hcp_p @ Hpp_inv).transpose(1, 0, 2).reshape(n, -1)  # Hcp Hpp^-1, [n, 3P]
                S = A - W @ Hcp_flat.T
                g = bc - W @ bp.reshape(-1)
                try:
                    dc = -np.linalg.solve(S, g)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                dX = -(Hpp_inv @ (bp + (dc @ Hcp_flat).reshape(P, 3))[:, :, None])[..., 0]
            else:
                dc = np.zeros(0)
                dX = -(Hpp_inv @ bp[:, :, None])[..., 0]
            new_poses = poses.copy()
            if nc:
                new_poses[free_idx] = orthonormalize(se3_exp_batch(dc[:6 * nc].reshape(nc, 6)) @ poses[free_idx])
            new_points = points + dX
            new_q = q.copy()
            new_q[:nf] += dc[6 * nc:]
            nxt = cost(new_poses, new_points, new_q) if new_q[0] > 0 else np.inf
            if nxt < cur:
                poses, points, q = new_poses, new_points, new_q
                rel = (cur - nxt) / max(cur, 1e-12)
                cur, improved = nxt, True
                lam = max(lam / 10, 1e-7)
                break
            lam *= 10
        if not improved or rel < 1e-6:
            break
    r, _, valid = residuals(poses, points, q)
    inlier = valid & (np.linalg.norm(r, axis=1) < outlier_px)
    K_out, f_std = None, None
    if nf:
        K_out = np.array(K, np.float64).copy()
        K_out[0, 0], K_out[1, 1], K_out[0, 2], K_out[1, 2] = q[0], q[0] * aspect, q[1], q[2]
        if S is not None:
            try:  # the marginal variance of f: its diagonal entry of the inverse reduced system
                f_std = float(np.sqrt(max(np.linalg.inv(S)[6 * nc, 6 * nc], 0.0)))
            except np.linalg.LinAlgError:
                f_std = None
    return BundleResult(poses, points, inlier, c0, cur, it, K_out, f_std)


__all__ = ["BundleResult", "bundle_adjust", "huber_cost"]
