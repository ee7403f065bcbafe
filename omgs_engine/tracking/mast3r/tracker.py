"""Frame-to-keyframe Sim(3) tracking on ray + distance residuals (MASt3R-SLAM, Sec. 3.3), in torch.

Residual per matched pixel: ``r = rd(X_k) - rd(T_kf X_f)`` with ``rd(x) = [x / ||x||, ||x||]`` (4-vector), whitened by
``sqrt(q) / sigma`` (``q = sqrt(Q_f Q_k)``, ``sigma_ray`` for the ray, ``sigma_dist`` for the distance), robustified by
Huber (k = 1.345) as iteratively re-weighted least squares, and solved by Gauss-Newton on the left-perturbed Sim(3)
``T <- exp(xi) T``, ``xi = [rho, phi, sigma]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...lie import sim3_exp_t

__all__ = [
    "Sim3Solution",
    "constrain_to_rays",
    "fuse_pointmap",
    "huber_weight",
    "match_fractions",
    "pixel_rays",
    "ray_dist",
    "solve_sim3_ray_dist",
    "transform_points",
]


def transform_points(T: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """T [4, 4] (SE3 or Sim3), X [..., 3] -> [..., 3]."""
    return X @ T[:3, :3].T + T[:3, 3]


def ray_dist(X: torch.Tensor, jacobian: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
    """X [..., 3] -> rd [..., 4] = (unit ray, distance) and, if asked, d rd / d X [..., 4, 3]."""
    d = X.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    r = X / d
    rd = torch.cat([r, d], -1)
    if not jacobian:
        return rd, None
    eye = torch.eye(3, dtype=X.dtype, device=X.device)
    dr = (eye - r[..., :, None] * r[..., None, :]) / d[..., :, None]  # [..., 3, 3]
    return rd, torch.cat([dr, r[..., None, :]], -2)


def point_jacobian(p: torch.Tensor) -> torch.Tensor:
    """d(exp(xi) p)/d xi at xi = 0 for p [..., 3] -> [..., 3, 7] = [I, -[p]x, p]."""
    J = p.new_zeros(p.shape[:-1] + (3, 7))
    J[..., 0, 0] = J[..., 1, 1] = J[..., 2, 2] = 1
    x, y, z = p.unbind(-1)
    # -[p]x
    J[..., 0, 4], J[..., 0, 5] = z, -y
    J[..., 1, 3], J[..., 1, 5] = -z, x
    J[..., 2, 3], J[..., 2, 4] = y, -x
    J[..., :, 6] = p
    return J


def huber_weight(r: torch.Tensor, k: float) -> torch.Tensor:
    """IRLS weight of the Huber loss for whitened residuals r."""
    a = r.abs()
    return torch.where(a <= k, torch.ones_like(a), k / a.clamp_min(1e-12))


@dataclass
class Sim3Solution:
    T: torch.Tensor  # [4, 4] float64
    cost: float
    iterations: int
    converged: bool


def solve_sim3_ray_dist(X_f: torch.Tensor, X_k: torch.Tensor, q: torch.Tensor, valid: torch.Tensor,
                        T_init: torch.Tensor, sigma_ray: float = 0.003, sigma_dist: float = 10.0,
                        huber: float = 1.345, iterations: int = 50, use_distance: bool = True,
                        rel_tol: float = 1e-3, step_tol: float = 1e-3) -> Sim3Solution:
    """Find T_kf (Sim(3), frame -> keyframe camera) minimising the robust ray(+distance) error.

    X_f: [N, 3] frame points (matched to keyframe pixels). X_k: [N, 3] keyframe points. q: [N] match confidences.
    valid: [N] bool. T_init: [4, 4]. Computation in float64.
    """
    dt = torch.float64
    X_f, X_k, q = X_f.to(dt), X_k.to(dt), q.to(dt)
    T = T_init.to(dtype=dt, device=X_f.device).clone()
    m = valid.to(dt) * q.clamp_min(0).sqrt()
    sqrt_info = torch.stack([m / sigma_ray] * 3 + [m / sigma_dist * float(use_distance)], -1)  # [N, 4]
    keep = valid.nonzero().squeeze(-1)
    X_f, X_k, sqrt_info = X_f[keep], X_k[keep], sqrt_info[keep]
    if X_f.shape[0] < 4:
        raise ValueError(f"too few valid matches for Sim(3) tracking: {X_f.shape[0]}")
    rd_k, _ = ray_dist(X_k)
    old_cost, cost, it, converged = float("inf"), float("inf"), 0, False
    for it in range(1, iterations + 1):
        p = transform_points(T, X_f)
        rd_p, drd = ray_dist(p, jacobian=True)
        r = rd_k - rd_p  # [M, 4]
        J = -drd @ point_jacobian(p)  # [M, 4, 7]
        wr = sqrt_info * r
        w = sqrt_info * huber_weight(wr, huber).sqrt()
        A = (w[..., None] * J).reshape(-1, 7)
        b = (w * r).reshape(-1)
        H = A.T @ A
        g = A.T @ b
        cost = 0.5 * float((b * b).sum())
        H = H + 1e-9 * torch.eye(7, dtype=dt, device=H.device) * (1 + H.diagonal().mean())
        xi = -torch.linalg.solve(H, g)
        T = sim3_exp_t(xi) @ T
        if (abs(old_cost - cost) / max(cost, 1e-12) < rel_tol) or float(xi.norm()) < step_tol:
            converged = True
            break
        old_cost = cost
    if not bool(torch.isfinite(T).all()):
        raise FloatingPointError("Sim(3) tracking diverged")
    return Sim3Solution(T=T, cost=cost, iterations=it, converged=converged)


def match_fractions(idx: torch.Tensor, valid: torch.Tensor) -> tuple[float, float]:
    """(match fraction, unique fraction) of one frame->keyframe association; idx, valid [N]."""
    n = idx.numel()
    match = float(valid.sum()) / n
    unique = float(torch.unique(idx[valid]).numel()) / n
    return match, unique


def fuse_pointmap(X: torch.Tensor, C: torch.Tensor, X_new: torch.Tensor, C_new: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Confidence-weighted running average of a keyframe's canonical pointmap: X [N, 3], C [N] (summed weights)."""
    C_sum = C + C_new
    return (C[:, None] * X + C_new[:, None] * X_new) / C_sum[:, None].clamp_min(1e-12), C_sum


def pixel_rays(K: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Calibrated rays K^-1 [u, v, 1] of every pixel (row-major) -> [h * w, 3] with z = 1."""
    v, u = torch.meshgrid(torch.arange(h, dtype=K.dtype, device=K.device),
                          torch.arange(w, dtype=K.dtype, device=K.device), indexing="ij")
    x = (u.reshape(-1) - K[0, 2]) / K[0, 0]
    y = (v.reshape(-1) - K[1, 2]) / K[1, 1]
    return torch.stack([x, y, torch.ones_like(x)], -1)


def constrain_to_rays(X: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    """Keep each point's depth, move it onto its pixel's calibrated ray: X [N, 3], rays [N, 3] (z = 1)."""
    return rays.to(X.dtype) * X[:, 2:3]
