"""Iterative projective matching of pointmaps (MASt3R-SLAM, Sec. 3.2), vectorised torch (CUDA or CPU).

Given a reference pointmap X_ref [B, H, W, 3] (in the reference camera) and query points X_q [B, H, W, 3] expressed in
the *same* camera, find for every query point the reference pixel whose normalised ray is closest to the query's ray:
``p* = argmin_p || psi(X_ref(p)) - psi(X_q) ||^2`` with ``psi(x) = x / ||x||``. Solved by a few Levenberg-Marquardt
steps on the continuous pixel position, bilinearly interpolating the ray image and its gradients, starting from the
previous match (or the identity). Matches whose 3D distance ``||X_ref(p*) - X_q||`` exceeds a threshold are rejected
(occlusion); the survivors are refined by descriptor similarity in a small window around p*, with a dilation that
shrinks to 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["MatchResult", "iterative_projective_match", "match_pointmaps", "refine_by_descriptors"]


@dataclass
class MatchResult:
    """idx [B, N] linear reference pixel index (row * W + col) for each query pixel; valid [B, N] bool."""

    idx: torch.Tensor
    valid: torch.Tensor


def _ray_image_with_grad(X_ref: torch.Tensor) -> torch.Tensor:
    """[B, H, W, 3] -> [B, 9, H, W]: normalised rays and their central-difference x and y gradients."""
    rays = F.normalize(X_ref, dim=-1).permute(0, 3, 1, 2)
    pad = F.pad(rays, (1, 1, 1, 1), mode="replicate")
    gx = 0.5 * (pad[:, :, 1:-1, 2:] - pad[:, :, 1:-1, :-2])
    gy = 0.5 * (pad[:, :, 2:, 1:-1] - pad[:, :, :-2, 1:-1])
    return torch.cat([rays, gx, gy], dim=1)


def _sample(img: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Bilinear sample img [B, C, H, W] at pixel positions p [B, N, 2] (x, y) -> [B, N, C]."""
    H, W = img.shape[-2:]
    g = torch.stack([2 * p[..., 0] / max(W - 1, 1) - 1, 2 * p[..., 1] / max(H - 1, 1) - 1], -1)
    out = F.grid_sample(img, g[:, :, None], mode="bilinear", padding_mode="border", align_corners=True)
    return out[..., 0].transpose(1, 2)


def iterative_projective_match(X_ref: torch.Tensor, X_q: torch.Tensor, p_init: torch.Tensor | None = None,
                               iterations: int = 10, lambda_init: float = 1e-8,
                               convergence: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Continuous ray matching.

    X_ref: [B, H, W, 3] reference pointmap. X_q: [B, N, 3] query points in the reference camera. p_init: [B, N, 2]
    starting pixel (x, y) or None for the identity (query pixel n starts at reference pixel n; needs N == H * W).
    Returns p [B, N, 2] float pixel positions and valid [B, N] (finite and inside the image).
    """
    B, H, W, _ = X_ref.shape
    if X_q.ndim != 3 or X_q.shape[0] != B or X_q.shape[-1] != 3:
        raise ValueError(f"query points must be [B, N, 3] with B={B}, got {tuple(X_q.shape)}")
    N = X_q.shape[1]
    dev, dt = X_ref.device, X_ref.dtype
    if p_init is None:
        if N != H * W:
            raise ValueError("identity initialisation needs one query per reference pixel")
        lin = torch.arange(H * W, device=dev)
        p_init = torch.stack([lin % W, lin // W], -1).to(dt)[None].expand(B, -1, -1)
    p = p_init.to(dt).clone()
    img = _ray_image_with_grad(X_ref)
    target = F.normalize(X_q, dim=-1)
    lam = torch.full((B, N), lambda_init, device=dev, dtype=dt)
    s = _sample(img, p)
    r = s[..., :3] - target
    cost = (r * r).sum(-1)
    for _ in range(iterations):
        gx, gy = s[..., 3:6], s[..., 6:9]
        # normal equations of the 2-vector pixel update: (J^T J + lam I) dp = -J^T r, J = [gx gy] (3x2)
        a, b, c = (gx * gx).sum(-1) + lam, (gx * gy).sum(-1), (gy * gy).sum(-1) + lam
        u, v = -(gx * r).sum(-1), -(gy * r).sum(-1)
        det = (a * c - b * b).clamp_min(1e-20)
        dp = torch.stack([(c * u - b * v) / det, (a * v - b * u) / det], -1)
        p_new = p + dp
        p_new[..., 0].clamp_(0, W - 1)
        p_new[..., 1].clamp_(0, H - 1)
        s_new = _sample(img, p_new)
        r_new = s_new[..., :3] - target
        cost_new = (r_new * r_new).sum(-1)
        better = cost_new < cost
        # accept improving steps and relax the damping; otherwise damp harder
        p = torch.where(better[..., None], p_new, p)
        s = torch.where(better[..., None], s_new, s)
        r = torch.where(better[..., None], r_new, r)
        cost = torch.where(better, cost_new, cost)
        lam = torch.where(better, lam * 0.1, lam * 10).clamp(1e-10, 1e10)
        if dp.abs().max() < convergence:
            break
    valid = torch.isfinite(p).all(-1) & torch.isfinite(X_q).all(-1)
    return p, valid


def refine_by_descriptors(D_ref: torch.Tensor, D_q: torch.Tensor, p: torch.Tensor, radius: int = 3,
                          dilation_max: int = 5, chunk: int = 65536) -> torch.Tensor:
    """Move integer matches p [B, N, 2] (x, y) to the best descriptor match in a (2r+1)^2 window.

    D_ref: [B, H, W, D] reference descriptors; D_q: [B, N, D] query descriptors (both unit-norm). The window is
    searched with dilation ``dilation_max, ..., 1``, re-centred after each pass. Returns the refined [B, N, 2] long.
    """
    B, H, W, Dd = D_ref.shape
    if radius <= 0:
        return p.long()
    off = torch.arange(-radius, radius + 1, device=p.device)
    oy, ox = torch.meshgrid(off, off, indexing="ij")
    offsets = torch.stack([ox.reshape(-1), oy.reshape(-1)], -1)  # [K, 2]
    Dall = D_ref.reshape(B * H * W, Dd)
    base = (torch.arange(B, device=p.device) * (H * W))[:, None, None]
    p = p.long().clone()
    for d in range(max(dilation_max, 1), 0, -1):
        for s in range(0, p.shape[1], chunk):
            pc = p[:, s: s + chunk]  # [B, n, 2]
            cand = pc[:, :, None, :] + d * offsets  # [B, n, K, 2]
            inside = (cand[..., 0] >= 0) & (cand[..., 0] < W) & (cand[..., 1] >= 0) & (cand[..., 1] < H)
            lin = (cand[..., 1].clamp(0, H - 1) * W + cand[..., 0].clamp(0, W - 1))  # [B, n, K]
            n, K = lin.shape[1], lin.shape[2]
            dc = Dall.index_select(0, (lin + base).reshape(-1)).view(B, n, K, Dd)
            score = torch.einsum("bnkd,bnd->bnk", dc, D_q[:, s: s + chunk].to(dc.dtype))
            score = score.masked_fill(~inside, float("-inf"))
            best = score.argmax(-1)  # [B, n]
            p[:, s: s + chunk] = torch.gather(cand, 2, best[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]
    return p


def match_pointmaps(X_ref: torch.Tensor, X_q: torch.Tensor, D_ref: torch.Tensor, D_q: torch.Tensor,
                    idx_init: torch.Tensor | None = None, iterations: int = 10, max_dist: float = 0.1,
                    radius: int = 3, dilation_max: int = 5) -> MatchResult:
    """Full matcher: iterative projection, 3D distance check, descriptor refinement.

    X_ref: [B, H, W, 3] reference pointmap; X_q: [B, H, W, 3] query pointmap in the reference camera (the network's
    second-view output); D_ref, D_q: [B, H, W, D] descriptors. idx_init: [B, H*W] previous linear matches or None.
    Returns for every query pixel the linear reference pixel index and whether the match is valid.
    """
    B, H, W, _ = X_ref.shape
    if X_q.shape != X_ref.shape:
        raise ValueError(f"pointmaps must have the same shape, got {tuple(X_ref.shape)} and {tuple(X_q.shape)}")
    q = X_q.reshape(B, H * W, 3)
    p_init = None
    if idx_init is not None:
        p_init = torch.stack([idx_init % W, idx_init // W], -1).to(X_ref.dtype)
    p, valid = iterative_projective_match(X_ref, q, p_init, iterations)
    pi = p.round().long()
    lin = pi[..., 1] * W + pi[..., 0]
    Xm = torch.gather(X_ref.reshape(B, H * W, 3), 1, lin[..., None].expand(-1, -1, 3))
    valid = valid & ((Xm - q).norm(dim=-1) < max_dist)
    if radius > 0:
        pi = refine_by_descriptors(D_ref, D_q.reshape(B, H * W, -1), pi, radius, dilation_max)
        lin = pi[..., 1] * W + pi[..., 0]
    return MatchResult(idx=lin, valid=valid)
