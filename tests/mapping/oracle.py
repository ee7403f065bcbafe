"""Brute-force reference renderer: every Gaussian against every pixel, no tiles, plain autograd.

Independent of the splatter's code: its own projection (explicit 3x3 matrices) and one global depth sort. Same rules
as gsplat (pixel centres at +0.5, 0.3 px^2 low-pass, alpha = min(0.999, o exp(-sigma)) kept from 1/255, the 3-sigma
ellipse, termination before transmittance falls to 1e-4).
"""

from __future__ import annotations

import torch


def _rotmat(q):
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.empty(q.shape[0], 3, 3, dtype=q.dtype)
    R = torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], dim=1)
    return R


def brute_force_render(means, quats, scales, opacities, colors, features, viewmat, K, width, height,
                       near=0.01, far=100.0, background=None):
    """Returns (color [H,W,3], feature [H,W,d] | None, depth [H,W], alpha [H,W])."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    pc = (R @ means.T).T + t
    z = pc[:, 2]
    keep = (z > near) & (z < far)
    pc, z = pc[keep], z[keep]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = fx * pc[:, 0] / z + cx
    v = fy * pc[:, 1] / z + cy
    limx_p = (width - cx) / fx + 0.3 * 0.5 * width / fx
    limx_n = cx / fx + 0.3 * 0.5 * width / fx
    limy_p = (height - cy) / fy + 0.3 * 0.5 * height / fy
    limy_n = cy / fy + 0.3 * 0.5 * height / fy
    tx = z * torch.clamp(pc[:, 0] / z, -limx_n, limx_p)
    ty = z * torch.clamp(pc[:, 1] / z, -limy_n, limy_p)
    zero = torch.zeros_like(z)
    J = torch.stack([torch.stack([fx / z, zero, -fx * tx / z**2], -1),
                     torch.stack([zero, fy / z, -fy * ty / z**2], -1)], dim=1)  # [M, 2, 3]
    Rq = _rotmat(quats[keep])
    S = torch.diag_embed(scales[keep])
    cov3 = Rq @ S @ S @ Rq.transpose(1, 2)
    cov2 = J @ R @ cov3 @ R.T @ J.transpose(1, 2) + 0.3 * torch.eye(2, dtype=means.dtype)
    conic = torch.linalg.inv(cov2)
    order = torch.argsort(z)
    ch = [colors[keep]] + ([features[keep]] if features is not None else []) + [z[:, None]]
    f = torch.cat(ch, 1)[order]
    u, v, conic, op = u[order], v[order], conic[order], opacities[keep][order]
    ys, xs = torch.meshgrid(torch.arange(height, dtype=means.dtype) + 0.5,
                            torch.arange(width, dtype=means.dtype) + 0.5, indexing="ij")
    dx = xs.reshape(-1, 1) - u[None]
    dy = ys.reshape(-1, 1) - v[None]
    sig = 0.5 * (conic[:, 0, 0] * dx * dx + conic[:, 1, 1] * dy * dy) + conic[:, 0, 1] * dx * dy
    raw = op[None] * torch.exp(-sig)
    ok = (raw >= 1 / 255) & (sig <= 4.5) & (sig >= 0)
    alpha = torch.where(ok, torch.clamp(raw, max=0.999), torch.zeros_like(raw))
    t_incl = torch.cumprod(1 - alpha, dim=1)
    alpha = alpha * (t_incl > 1e-4)
    t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], 1)
    w = alpha * t_excl
    out = (w @ f).reshape(height, width, -1)
    a = w.sum(1).reshape(height, width)
    d = 0 if features is None else features.shape[1]
    color = out[..., :3]
    if background is not None:
        color = color + (1 - a)[..., None] * background
    return color, (out[..., 3:3 + d] if features is not None else None), out[..., 3 + d], a
