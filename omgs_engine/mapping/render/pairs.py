"""Pixel-Gaussian pairs: every pixel's depth-ordered list of the Gaussians whose footprint ellipse covers it.

A Gaussian can reach a pixel only inside its cut-off ellipse ``sigma <= t``, ``t = min(4.5, ln(255 o))`` (the 3-sigma
and 1/255 rules of ``composite``). The ellipse is cut into pixel rows; each row's exact x-span (the roots of a
quadratic in dx) is expanded into pixels. Visible Gaussians are expanded in depth order, so one stable sort of the
pairs by pixel index gives every pixel its depth-ordered list: a CSR matrix [pixels, Gaussians] whose rows are the
compositing segments. The spans are taken for a slightly enlarged cut-off and then tested with the exact rules; a pair
that fails them stays in the lists with alpha 0 (it changes nothing and gets no gradient), which is cheaper than
compacting the arrays.

The Gaussians are numbered by depth rank (``order``): the matrix columns are ranks. The Gaussian-major order of the
same pairs (before the sort, rows = ranks) is kept as the transposed matrix, for the backward's per-Gaussian sums.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .projection import SIGMA_CUT

ALPHA_MAX = 0.999
SIGMA_MAX = 0.5 * SIGMA_CUT**2
LOG_255 = math.log(255.0)
SPAN_SLACK = 1e-3  # the spans are taken for the cut-off t (1 + slack) + slack and widened by slack px (rounding)


@dataclass
class PixelPairs:
    """The pairs in two orders: Gaussian-major (by depth rank, as generated) and pixel-major (``pix`` non-decreasing,
    depth order within a pixel). Pixel-major pair i is Gaussian-major pair ``perm[i]``."""

    width: int
    height: int
    n: int  # number of Gaussians (visible or not)
    order: Tensor  # [V] long visible Gaussians by depth; rank r is Gaussian order[r]
    # pixel-major
    pix: Tensor  # [M] int32 (int64 for huge inputs) row-major pixel index y * W + x
    rank: Tensor  # [M] int depth rank of the Gaussian
    crow: Tensor  # [H*W + 1] int CSR row pointers of pix
    alpha: Tensor  # [M] min(ALPHA_MAX, o exp(-sigma)), 0 where a rule drops the pair; before early termination
    perm: Tensor  # [M] long
    # Gaussian-major
    g_pix: Tensor  # [M] int
    g_crow: Tensor  # [V + 1] int CSR row pointers of the pairs over ranks
    clamped: bool = True  # False: no opacity is high enough for an alpha to reach ALPHA_MAX

    @property
    def n_pairs(self) -> int:
        return self.pix.numel()


def _take(x: Tensor, idx: Tensor) -> Tensor:
    """x[idx] along dim 0 (index_select: several times faster than advanced indexing on CPU)."""
    return torch.index_select(x, 0, idx)


@torch.no_grad()
def build_pairs(
    means2d: Tensor,  # [N, 2]
    conics: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    radii: Tensor,  # [N] int; 0 = culled
    depths: Tensor,  # [N]
    width: int,
    height: int,
) -> PixelPairs:
    """All (pixel, Gaussian) pairs of the visible Gaussians, pixel-major and depth-ordered within each pixel."""
    dtype, device = means2d.dtype, means2d.device
    n = means2d.shape[0]
    vis = torch.nonzero(radii > 0).squeeze(1)
    order = _take(vis, torch.argsort(_take(depths, vis)))
    u, v = _take(means2d, order).unbind(-1)
    a, b, c = _take(conics, order).unbind(-1)
    op = _take(opacities, order)
    thr = torch.clamp(torch.log(op) + LOG_255, max=SIGMA_MAX)  # keep where sigma <= thr
    t = (thr * (1.0 + SPAN_SLACK) + SPAN_SLACK).clamp_min(0.0)
    det = (a * c - b * b).clamp_min(1e-30)

    # rows: the ellipse sigma = 0.5 d^T Q d <= t spans dy in +-sqrt(2 t a / det)
    ey = torch.sqrt(2.0 * t * a / det) + SPAN_SLACK
    y0 = torch.ceil(v - ey - 0.5).clamp(0, height)
    y1 = torch.floor(v + ey - 0.5).clamp(-1, height - 1)
    ny = (y1 - y0 + 1).clamp_min(0).long()
    r_own = torch.repeat_interleave(ny)  # [R] rank of each row's Gaussian
    r_first = torch.cumsum(ny, 0) - ny
    py = _take(y0.long() - r_first, r_own) + torch.arange(r_own.numel(), device=device)
    u_r, v_r, a_r, b_r, c_r, t_r, op_r = (_take(x, r_own) for x in (u, v, a, b, c, t, op))
    dy_r = (py + 0.5).to(dtype) - v_r
    # x-span of the row: 0.5 a dx^2 + b dy dx + 0.5 c dy^2 <= t
    half = torch.sqrt(torch.clamp(2.0 * a_r * t_r - (a_r * c_r - b_r * b_r) * dy_r * dy_r, min=0.0)) / a_r
    mid = u_r - b_r * dy_r / a_r
    x0 = torch.ceil(mid - half - 0.5 - SPAN_SLACK).clamp(0, width)
    x1 = torch.floor(mid + half - 0.5 + SPAN_SLACK).clamp(-1, width - 1)
    nx = (x1 - x0 + 1).clamp_min(0).long()

    # pairs, Gaussian-major in depth order: only their pixel index, for the sort
    itype = torch.int32 if int(nx.sum()) < 2**31 and width * height < 2**31 else torch.int64
    p_row = torch.repeat_interleave(nx.to(itype))  # [M] the footprint row of each pair
    m = p_row.numel()
    row_pix = (py * width + x0.long()).to(itype)  # pixel index of each row's first pair
    g_pix = _take(row_pix - (torch.cumsum(nx, 0) - nx).to(itype), p_row).add_(torch.arange(m, dtype=itype,
                                                                                        device=device))
    row_ptr = torch.cat([nx.new_zeros(1), torch.cumsum(nx, 0)])
    g_crow = _take(row_ptr, torch.cat([r_first, ny.sum().reshape(1)])).to(itype)

    # pixel-major: one stable sort of the pixel index (the narrowest integer type that holds it) keeps the depth order
    key_type = torch.int16 if width * height <= 2**15 else itype
    key = g_pix.to(key_type)
    pix, perm = torch.sort(key, stable=True)
    counts = torch.bincount(key, minlength=width * height)
    crow = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)]).to(itype)
    pix = pix.to(itype)

    # alpha of the pixel-major pairs, from their rows (1-D gathers of small row tables). With s = sigma - ln o,
    # alpha = exp(-s) and the 3-sigma and 1/255 rules read s <= min(4.5 - ln o, ln 255); along a row
    # -s = ((-A) dx - B) dx - C, two fused multiply-adds
    row = _take(p_row, perm)
    rank = _take(r_own.to(itype), row)
    dx = _take((x0 + 0.5) - u_r, row).add_((pix - _take(row_pix, row)).to(dtype))
    log_o = torch.log(op_r)
    ns = torch.addcmul(_take(-b_r * dy_r, row), _take(-0.5 * a_r, row), dx)
    ns = torch.addcmul(_take(log_o - 0.5 * c_r * dy_r * dy_r, row), ns, dx)
    keep = ns >= _take(-torch.clamp(SIGMA_MAX - log_o, max=LOG_255), row)
    alpha = ns.exp_()
    clamped = bool((op > ALPHA_MAX - 1e-4).any())  # alpha <= o (up to rounding): only then can it reach ALPHA_MAX
    if clamped:
        alpha.clamp_(max=ALPHA_MAX)
    alpha.mul_(keep)  # (a product with the mask: ~4x faster than masked_fill on CPU)
    return PixelPairs(width=width, height=height, n=n, order=order, pix=pix, rank=rank, crow=crow, alpha=alpha,
                      perm=perm, g_pix=g_pix, g_crow=g_crow, clamped=clamped)
