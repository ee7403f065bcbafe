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
                  outlier_px: float = 4.0) -> BundleResult:
    """Jointly refine free camera poses and all points.

    poses: [C, 4, 4] view matrices T_cw. points: [P, 3] world. cam_idx, pt_idx: [O] int, one row per observation uv [O, 2].
    fixed: [C] bool, cameras held still (they fix the gauge: the oldest keyframe and the frame of reference of the
    map; with two fixed cameras the scale is fixed too). Points seen by no free camera still move.
    """
    poses = poses.astype(np.float64).copy()
    points = points.astype(np.float64).copy()
    C, P = len(poses), len(points)
    free = ~np.asarray(fixed, bool)
    col = -np.ones(C, int)
    col[free] = np.arange(free.sum())
    nc = int(free.sum())
    fx, fy = K[0, 0], K[1, 1]
    free_idx = np.flatnonzero(free)
    scatter_pt = _Scatter(pt_idx, P)
    obs_free = free[cam_idx]
    ci, pj = col[cam_idx[obs_free]], pt_idx[obs_free]
    scatter_cam = _Scatter(ci, nc)

    def residuals(ps: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R, t = ps[cam_idx, :3, :3], ps[cam_idx, :3, 3]
        p = (R @ X[pt_idx][:, :, None])[..., 0] + t
        z = p[:, 2]
        valid = z > 1e-6
        zs = np.where(valid, z, 1.0)
        r = np.stack([fx * p[:, 0] / zs + K[0, 2], fy * p[:, 1] / zs + K[1, 2]], 1) - uv
        r[~valid] = 0.0
        return r, p, valid

    def cost(ps: np.ndarray, X: np.ndarray) -> float:
        r, _, valid = residuals(ps, X)
        e = np.linalg.norm(r, axis=1)
        return float(huber_cost(e[valid], huber_px).sum() + (~valid).sum() * huber_px * 50.0)

    lam = 1e-3
    c0 = cur = cost(poses, points)
    it = 0
    for it in range(1, iterations + 1):
        r, p, valid = residuals(poses, points)
        e = np.linalg.norm(r, axis=1)
        w = np.where(e <= huber_px, 1.0, huber_px / np.maximum(e, 1e-12)) * valid
        Jp = projection_jacobian_point(np.where(valid[:, None], p, [0, 0, 1.0]), fx, fy) @ poses[cam_idx, :3, :3]
        Jc = projection_jacobian_pose(np.where(valid[:, None], p, [0, 0, 1.0]), fx, fy)
        JpT_w = (Jp * w[:, None, None]).transpose(0, 2, 1)  # [O, 3, 2]
        Hpp = scatter_pt(JpT_w @ Jp)  # [P, 3, 3]
        bp = scatter_pt((JpT_w @ r[:, :, None])[..., 0])  # [P, 3]
        Hcc = np.zeros((6 * nc, 6 * nc))
        bc = np.zeros(6 * nc)
        Hcp = np.zeros((nc, 6, P, 3))
        if nc:
            JcT_w = (Jc[obs_free] * w[obs_free, None, None]).transpose(0, 2, 1)  # [F, 6, 2]
            hcc = scatter_cam(JcT_w @ Jc[obs_free])  # [nc, 6, 6]
            for c in range(nc):
                Hcc[6 * c: 6 * c + 6, 6 * c: 6 * c + 6] = hcc[c]
            bc = scatter_cam((JcT_w @ r[obs_free, :, None])[..., 0]).reshape(-1)
            # one observation per (camera, point) pair, so plain assignment accumulates nothing twice
            Hcp[ci, :, pj] = JcT_w @ Jp[obs_free]
        Hcp_p = Hcp.reshape(6 * nc, P, 3).transpose(1, 0, 2)  # [P, 6C, 3], for the batched products
        Hcp_flat = Hcp.reshape(6 * nc, 3 * P)
        improved = False
        for _ in range(6):
            Hpp_d = Hpp + lam * (np.diagonal(Hpp, axis1=1, axis2=2)[:, :, None] * np.eye(3) + 1e-9 * np.eye(3))
            Hpp_inv = np.linalg.inv(Hpp_d)
            if nc:
                A = Hcc + lam * np.diag(np.diag(Hcc)) + 1e-9 * np.eye(6 * nc)
                W = (Hcp_p @ Hpp_inv).transpose(1, 0, 2).reshape(6 * nc, -1)  # Hcp Hpp^-1, [6C, 3P]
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
                new_poses[free_idx] = orthonormalize(se3_exp_batch(dc.reshape(nc, 6)) @ poses[free_idx])
            new_points = points + dX
            nxt = cost(new_poses, new_points)
            if nxt < cur:
                poses, points = new_poses, new_points
                rel = (cur - nxt) / max(cur, 1e-12)
                cur, improved = nxt, True
                lam = max(lam / 10, 1e-7)
                break
            lam *= 10
        if not improved or rel < 1e-6:
            break
    r, _, valid = residuals(poses, points)
    inlier = valid & (np.linalg.norm(r, axis=1) < outlier_px)
    return BundleResult(poses, points, inlier, c0, cur, it)


__all__ = ["BundleResult", "bundle_adjust", "huber_cost"]
