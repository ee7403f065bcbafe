"""EWA projection of 3D Gaussians to screen-space 2D Gaussians (pure PyTorch, differentiable through autograd).

Conventions (gsplat's): ``viewmat`` is world-to-camera, quaternions are wxyz, ``K`` is the pinhole matrix with pixel
``(i, j)`` centred at ``(j + 0.5, i + 0.5)``. The 2D covariance is ``J W Sigma W^T J^T + eps2d I`` with ``J`` the
Jacobian of the pinhole map at the Gaussian's centre (its x/z, y/z clamped to 1.3x the field of view, as gsplat does)
and ``eps2d = 0.3`` px^2 the anti-aliasing low-pass of EWA splatting.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ...lie import quat_wxyz_to_rotmat_t

ALPHA_MIN = 1.0 / 255.0  # a Gaussian contributes to a pixel only where its alpha reaches this
SIGMA_CUT = 3.0  # and only inside its 3-sigma ellipse


@dataclass
class Projection:
    """Screen-space Gaussians. ``radii`` is 0 for culled Gaussians (their other fields are then meaningless)."""

    means2d: Tensor  # [N, 2] pixel coordinates
    conics: Tensor  # [N, 3] inverse 2D covariance (a, b, c) of [[a, b], [b, c]]
    depths: Tensor  # [N] camera-space z
    radii: Tensor  # [N] int32 footprint radius in pixels (of the bounding circle)


def footprint_d2(opacities: Tensor) -> Tensor:
    """[N] squared Mahalanobis radius beyond which a Gaussian cannot reach ``ALPHA_MIN`` nor lie in its 3-sigma ellipse.

    alpha = o exp(-d^2 / 2) >= 1/255 needs d^2 <= 2 ln(255 o); the ellipse needs d^2 <= 9. Negative: never visible.
    """
    return torch.clamp(2.0 * torch.log(opacities.clamp_min(1e-12) / ALPHA_MIN), max=SIGMA_CUT**2)


def project_gaussians(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    viewmat: Tensor,  # [4, 4]
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    near: float = 0.01,
    far: float = 100.0,
    eps2d: float = 0.3,
    cull_rows: tuple[int, int] | None = None,
) -> Projection:
    """Project Gaussians to the image; culls those outside [near, far] or whose footprint misses the image.

    ``cull_rows=(r0, r1)`` culls against image rows r0 .. r1 - 1 only (a band of the image); everything else,
    the Jacobian's frustum clamp included, stays that of the whole image, so a band renders as its part of the whole."""
    R = viewmat[:3, :3]
    p = means @ R.T + viewmat[:3, 3]  # [N, 3] camera frame
    x, y, z = p.unbind(-1)
    in_depth = (z > near) & (z < far)
    z = torch.where(in_depth, z, torch.ones_like(z))  # keeps culled entries finite (and their gradients zero)

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = fx * x / z + cx
    v = fy * y / z + cy

    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = z * torch.clamp(x / z, min=-(cx / fx + 0.3 * tan_x), max=(width - cx) / fx + 0.3 * tan_x)
    ty = z * torch.clamp(y / z, min=-(cy / fy + 0.3 * tan_y), max=(height - cy) / fy + 0.3 * tan_y)

    # W = R_view R_q S: columns are the camera-frame principal axes; then rows of J W.
    W = R @ (quat_wxyz_to_rotmat_t(quats) * scales[:, None, :])  # [N, 3, 3]
    zi = 1.0 / z
    row0 = (fx * zi)[:, None] * W[:, 0] - (fx * tx * zi * zi)[:, None] * W[:, 2]  # [N, 3]
    row1 = (fy * zi)[:, None] * W[:, 1] - (fy * ty * zi * zi)[:, None] * W[:, 2]
    ca = (row0 * row0).sum(-1) + eps2d
    cb = (row0 * row1).sum(-1)
    cc = (row1 * row1).sum(-1) + eps2d
    det = (ca * cc - cb * cb).clamp_min(1e-12)
    conics = torch.stack([cc / det, -cb / det, ca / det], dim=-1)

    with torch.no_grad():
        d2 = footprint_d2(opacities.detach()).clamp_min(0.0)
        half_tr = 0.5 * (ca + cc)
        lambda_max = half_tr + torch.sqrt(torch.clamp(half_tr * half_tr - det, min=0.01))
        r = torch.ceil(torch.sqrt(d2 * lambda_max))
        ext = torch.stack([torch.sqrt(d2 * ca), torch.sqrt(d2 * cc)], dim=-1)  # the ellipse's bounding box
        visible = in_depth & torch.isfinite(lambda_max) & (opacities.detach() >= ALPHA_MIN)
        r0, r1 = cull_rows if cull_rows is not None else (0, height)
        visible &= (u + ext[:, 0] > 0) & (u - ext[:, 0] < width) & (v + ext[:, 1] > r0) & (v - ext[:, 1] < r1)
        radii = torch.where(visible, r, torch.zeros_like(r)).to(torch.int32)
    return Projection(means2d=torch.stack([u, v], dim=-1), conics=conics, depths=z, radii=radii)
