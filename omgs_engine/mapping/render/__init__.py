"""Differentiable Gaussian rendering: one function, gsplat's conventions, two backends.

``render`` takes activated Gaussian parameters and a camera and returns colour, semantic feature, expected depth and
alpha, differentiable in every Gaussian parameter and in the view matrix.

Conventions (those of ``gsplat.rasterization``): ``viewmat`` is world-to-camera; quaternions are wxyz (any norm);
``scales`` are positive (not log) and ``opacities`` in [0, 1] (not logit); ``K`` is the pinhole matrix with pixel
``(i, j)`` centred at ``(j + 0.5, i + 0.5)``. (``Intrinsics`` in ``omgs_engine.camera`` puts pixel centres at integer
coordinates, OpenCV style; ``gsplat_K`` converts.)

Backends: ``torch`` is the pure-PyTorch EWA splatter of this package (CPU or any device); ``gsplat`` is the CUDA
rasteriser, imported only when asked for; ``auto`` picks gsplat for CUDA tensors when it is installed, torch otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ...choices import Renderer, names
from ...lie import quat_wxyz_to_rotmat_t as quat_to_rotmat  # the one quaternion -> matrix, under its old name
from .composite import composite
from .pairs import build_pairs
from .projection import project_gaussians

__all__ = ["RenderOutput", "render", "gsplat_K", "quat_to_rotmat"]

Backend = Renderer


@dataclass
class RenderOutput:
    color: Tensor  # [H, W, 3]
    feature: Tensor | None  # [H, W, d]
    depth: Tensor  # [H, W] alpha-weighted z (divide by alpha for the mean depth)
    alpha: Tensor  # [H, W]
    means2d: Tensor | None = None  # [N, 2] projected centres; call .retain_grad() before backward for density control
    radii: Tensor | None = None  # [N] pixel radius, 0 = culled

    def mean_depth(self, eps: float = 1e-6) -> Tensor:
        """[H, W] depth / alpha (0 where nothing was rendered)."""
        return torch.where(self.alpha > eps, self.depth / self.alpha.clamp_min(eps), torch.zeros_like(self.depth))


def gsplat_K(K_opencv: np.ndarray | Tensor) -> np.ndarray | Tensor:
    """OpenCV K (pixel centres at integers) -> gsplat K (pixel centres at +0.5): shifts the principal point by 0.5."""
    K = K_opencv.clone() if isinstance(K_opencv, Tensor) else np.array(K_opencv, dtype=np.float64, copy=True)
    K[0, 2] = K[0, 2] + 0.5
    K[1, 2] = K[1, 2] + 0.5
    return K


def _check(name: str, t: Tensor, shape: tuple) -> None:
    if not isinstance(t, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and t.shape[i] != s for i, s in enumerate(shape)):
        want = "[" + ", ".join("N" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name} must have shape {want}, got {list(t.shape)}")
    # a NaN or inf entry makes the sum non-finite: one reduction instead of isfinite's five elementwise passes; only a
    # non-finite sum (a bad entry, or finite values overflowing it) looks at every entry
    with torch.no_grad():
        if not bool(torch.isfinite(t.sum())) and not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} contains NaN or inf")


def _validate(means, quats, scales, opacities, colors, features, viewmat, K, width, height, near, far, background):
    n = means.shape[0] if isinstance(means, Tensor) and means.dim() == 2 else None
    _check("means", means, (None, 3))
    _check("quats", quats, (n, 4))
    _check("scales", scales, (n, 3))
    _check("opacities", opacities, (n,))
    _check("colors", colors, (n, 3))
    if features is not None:
        _check("features", features, (n, None))
    _check("viewmat", viewmat, (4, 4))
    _check("K", K, (3, 3))
    if background is not None:
        _check("background", background, (3,))
    if (scales < 0).any():
        raise ValueError("scales must be activated (non-negative); pass exp(log_scales)")
    if ((opacities < 0) | (opacities > 1)).any():
        raise ValueError("opacities must be activated, in [0, 1]; pass sigmoid(logits)")
    if (quats.norm(dim=-1) == 0).any():
        raise ValueError("quats must be non-zero")
    if float(K[0, 0]) <= 0 or float(K[1, 1]) <= 0:
        raise ValueError(f"K must have positive focal lengths, got fx={float(K[0, 0])} fy={float(K[1, 1])}")
    if int(width) != width or int(height) != height or width <= 0 or height <= 0:
        raise ValueError(f"width and height must be positive integers, got {width}x{height}")
    if not 0 < near < far:
        raise ValueError(f"need 0 < near < far, got near={near} far={far}")


def render(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] wxyz
    scales: Tensor,  # [N, 3] activated
    opacities: Tensor,  # [N] activated
    colors: Tensor,  # [N, 3]
    features: Tensor | None,  # [N, d]
    viewmat: Tensor,  # [4, 4] world-to-camera
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    *,
    near: float = 0.01,
    far: float = 100.0,
    background: Tensor | None = None,  # [3]
    backend: Backend = "auto",
) -> RenderOutput:
    """Render colour [H,W,3], feature [H,W,d], expected depth [H,W] and alpha [H,W] of the Gaussians."""
    _validate(means, quats, scales, opacities, colors, features, viewmat, K, width, height, near, far, background)
    if backend not in names(Renderer):
        raise ValueError(f"backend must be one of {', '.join(names(Renderer))}, got {backend!r}")
    if backend == "gsplat" or (backend == "auto" and means.is_cuda and _gsplat_available()):
        from .gsplat_backend import render_gsplat

        return render_gsplat(means, quats, scales, opacities, colors, features, viewmat, K, width, height,
                             near=near, far=far, background=background)
    needs_grad = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (means, quats, scales, opacities, colors, features, viewmat))
    if not needs_grad and width * height > BAND_PIXELS:
        return _render_torch_banded(means, quats, scales, opacities, colors, features, viewmat, K, width, height,
                                    near=near, far=far, background=background)
    return render_torch(means, quats, scales, opacities, colors, features, viewmat, K, width, height,
                        near=near, far=far, background=background)


# A render without gradients (evaluation, the server's views) over more pixels than this goes in bands of rows: the
# pixel-Gaussian pairs of a 640x480 view of a 430k-Gaussian map are 32M (2.1 GB); a band holds a fraction of them.
# Pixels are independent, so the bands give the same image.
BAND_PIXELS = 320 * 240


def _render_torch_banded(means, quats, scales, opacities, colors, features, viewmat, K, width: int, height: int, *,
                         near: float, far: float, background: Tensor | None) -> RenderOutput:
    step = max(1, BAND_PIXELS // int(width))
    outs = []
    for y0 in range(0, int(height), step):
        outs.append(render_torch(means, quats, scales, opacities, colors, features, viewmat, K, width, height,
                                 near=near, far=far, background=background, rows=(y0, min(y0 + step, int(height)))))
    radii = torch.stack([o.radii for o in outs]).amax(0) if outs[0].radii is not None else None
    return RenderOutput(
        color=torch.cat([o.color for o in outs]),
        feature=torch.cat([o.feature for o in outs]) if features is not None else None,
        depth=torch.cat([o.depth for o in outs]),
        alpha=torch.cat([o.alpha for o in outs]),
        means2d=None,
        radii=radii,
    )


def render_torch(means, quats, scales, opacities, colors, features, viewmat, K, width: int, height: int, *,
                 near: float = 0.01, far: float = 100.0, background: Tensor | None = None,
                 rows: tuple[int, int] | None = None) -> RenderOutput:
    """The pure-PyTorch EWA splatter (inputs as ``render``, unvalidated). ``rows=(r0, r1)``: only those image rows
    (outputs [r1 - r0, W, ...]), exactly as they are in the whole image."""
    width, height = int(width), int(height)
    proj = project_gaussians(means, quats, scales, opacities, viewmat, K, width, height, near=near, far=far,
                             cull_rows=rows)
    if rows is not None:
        proj.means2d = proj.means2d - proj.means2d.new_tensor([0.0, float(rows[0])])
        height = rows[1] - rows[0]
    pairs = build_pairs(proj.means2d.detach(), proj.conics.detach(), opacities.detach(), proj.radii,
                        proj.depths.detach(), width, height)
    d = 0 if features is None else features.shape[1]
    parts = [colors] + ([features] if features is not None else []) + [proj.depths[:, None]]
    feats = torch.cat(parts, dim=1)
    acc, alpha = composite(proj.means2d, proj.conics, opacities, feats, pairs)
    color = acc[..., :3]
    if background is not None:
        color = color + (1.0 - alpha)[..., None] * background
    return RenderOutput(
        color=color,
        feature=acc[..., 3 : 3 + d] if features is not None else None,
        depth=acc[..., 3 + d],
        alpha=alpha,
        means2d=proj.means2d,
        radii=proj.radii,
    )


def _gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True
