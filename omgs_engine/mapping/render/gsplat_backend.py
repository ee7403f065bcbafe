"""The CUDA backend: ``gsplat.rasterization`` with colour, feature and depth as plain channels (no SH).

Imported only when the gsplat backend is selected, so nothing else in the package needs CUDA or gsplat to import.
gsplat's "RGB+D" mode gives the alpha-weighted (un-normalised) depth as a last channel, which is exactly
``RenderOutput.depth`` ("RGB+ED" would divide it by alpha).
"""

from __future__ import annotations

import torch
from torch import Tensor


def render_gsplat(means, quats, scales, opacities, colors, features, viewmat, K, width: int, height: int, *,
                  near: float = 0.01, far: float = 100.0, background: Tensor | None = None):
    try:
        from gsplat import rasterization
    except Exception as exc:  # noqa: BLE001 - any import failure means the backend is unavailable
        raise RuntimeError(f"the gsplat backend needs the gsplat package with CUDA ({exc}); "
                           "use backend='torch'") from exc
    from . import RenderOutput

    if not means.is_cuda:
        raise ValueError("the gsplat backend needs CUDA tensors; use backend='torch' on CPU")
    d = 0 if features is None else features.shape[1]
    chans = torch.cat([colors] + ([features] if features is not None else []), dim=1)
    bg = None
    if background is not None:
        bg = torch.cat([background, background.new_zeros(d)])[None]
    out, alpha, meta = rasterization(
        means, quats, scales, opacities, chans, viewmat[None], K[None], int(width), int(height),
        near_plane=near, far_plane=far, sh_degree=None, packed=False, backgrounds=bg, render_mode="RGB+D",
    )
    out, alpha = out[0], alpha[0, ..., 0]
    radii = meta["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5 gives per-axis radii
        radii = radii.max(dim=-1).values
    return RenderOutput(
        color=out[..., :3],
        feature=out[..., 3 : 3 + d] if features is not None else None,
        depth=out[..., 3 + d],
        alpha=alpha,
        means2d=meta["means2d"],  # gsplat's [1, N, 2] tensor: retain_grad() it, then read .grad[0]
        radii=radii,
    )
