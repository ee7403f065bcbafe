"""Photometric losses of the mapper: L1, a differentiable SSIM (11x11 Gaussian window) and L_rgb."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

_C1, _C2 = 0.01**2, 0.03**2


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype=torch.float32, device="cpu") -> Tensor:
    """[size, size] normalised Gaussian window."""
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x * x) / (2 * sigma * sigma))
    g = g / g.sum()
    return g[:, None] * g[None, :]


def ssim(a: Tensor, b: Tensor, window: int = 11, sigma: float = 1.5, mask: Tensor | None = None) -> Tensor:
    """Mean SSIM of two [H, W, C] images in [0, 1] (Wang et al. 2004; 'valid' window positions, no padding bias).

    ``mask`` [H, W] bool: average only over window positions whose centre pixel is in the mask."""
    if a.shape != b.shape or a.dim() != 3:
        raise ValueError(f"ssim needs two [H, W, C] images of the same shape, got {list(a.shape)} and {list(b.shape)}")
    c = a.shape[2]
    if min(a.shape[:2]) < window:
        raise ValueError(f"images of {a.shape[1]}x{a.shape[0]} are smaller than the {window}x{window} SSIM window")
    w = gaussian_window(window, sigma, a.dtype, a.device)[None, None].repeat(c, 1, 1, 1)
    x, y = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]
    mu_x = F.conv2d(x, w, groups=c)
    mu_y = F.conv2d(y, w, groups=c)
    sxx = F.conv2d(x * x, w, groups=c) - mu_x * mu_x
    syy = F.conv2d(y * y, w, groups=c) - mu_y * mu_y
    sxy = F.conv2d(x * y, w, groups=c) - mu_x * mu_y
    s = ((2 * mu_x * mu_y + _C1) * (2 * sxy + _C2)) / ((mu_x * mu_x + mu_y * mu_y + _C1) * (sxx + syy + _C2))
    if mask is None:
        return s.mean()
    r = window // 2
    m = mask[r : mask.shape[0] - (window - 1 - r), r : mask.shape[1] - (window - 1 - r)]
    if not bool(m.any()):
        return s.mean()
    return s[0][:, m].mean()


def rgb_loss(render: Tensor, target: Tensor, ssim_lambda: float = 0.2, mask: Tensor | None = None) -> Tensor:
    """L_rgb = (1 - lambda) L1 + lambda (1 - SSIM) on [H, W, 3] images; with ``mask`` [H, W] bool only over the
    pixels the camera saw (e.g. not the black border undistortion leaves)."""
    if mask is not None and bool(mask.any()) and not bool(mask.all()):
        render = torch.where(mask[..., None], render, target)  # no data there: no error, no gradient, in any window
        l1 = (render - target).abs()[mask].mean()
    else:
        mask = None
        l1 = (render - target).abs().mean()
    if ssim_lambda == 0:
        return l1
    return (1.0 - ssim_lambda) * l1 + ssim_lambda * (1.0 - ssim(render, target, mask=mask))


def psnr(a: Tensor, b: Tensor) -> float:
    """PSNR in dB of two images in [0, 1] (a is clamped to [0, 1] first)."""
    mse = float(((a.clamp(0, 1) - b) ** 2).mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def isotropic_loss(scales: Tensor) -> Tensor:
    """Mean |s - mean(s)| over the axes of activated scales [N, 3] (MonoGS's isotropic regulariser)."""
    if scales.shape[0] == 0:
        return scales.sum()
    return (scales - scales.mean(dim=1, keepdim=True)).abs().mean()
