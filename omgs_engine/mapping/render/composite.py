"""Front-to-back alpha compositing of depth-sorted pixel-Gaussian pairs, with a hand-derived backward.

Per pixel p and depth-ordered Gaussian i (gsplat's rules):
    sigma_i = 0.5 (a dx^2 + c dy^2) + b dx dy,   dx = p_x - u_i (pixel centres at +0.5)
    alpha_i = min(0.999, o_i exp(-sigma_i)), kept only if alpha_i >= 1/255 and sigma_i <= 4.5 (the 3-sigma ellipse)
    T_i = prod_{j<i} (1 - alpha_j); Gaussian i is composited only while T_i (1 - alpha_i) > 1e-4 (early termination:
    the first Gaussian that would push T under 1e-4 and all after it are skipped)
    out_p = sum_i alpha_i T_i f_i,   A_p = 1 - T_final

The pairs (``pairs.build_pairs``) are one flat array, pixel-major, with alpha already evaluated. Every per-pixel scan
is a segment scan of that array: a global cumulative sum (in float64) minus its value at the segment start, so the
transmittance is exp(cumsum log(1 - alpha)). Since T only falls along a segment, early termination is the mask
T_i (1 - alpha_i) > 1e-4. The weighted sums over a pixel's list are a sparse CSR matmul [pixels, Gaussians] x
[Gaussians, C].

Backward (g = dL/dout_p, g_A = dL/dA_p, S_i = sum_{j>i} w_j f_j . g, w_j = alpha_j T_j):
    dL/df_i = sum_p w_i g_p                              (the transposed CSR matrix times g)
    dL/dalpha_i alpha_i = w_i (f_i . g) - (S_i - g_A T_final) alpha_i / (1 - alpha_i)   (= -dL/dsigma_i)
with f_i . g_p sampled at the pairs (``torch.sparse.sampled_addmm``), S_i a segment total minus an inclusive scan, and
on through sigma to the centre and the conic and through alpha = o exp(-sigma) to the opacity: per-Gaussian moments
of -dL/dsigma against [1, dx, dy, dx^2, dx dy, dy^2], one float64 CSR matmul of the transposed matrix against the
pixels' [1, X, Y, X^2, XY, Y^2] shifted to each Gaussian's centre afterwards.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor

from .pairs import ALPHA_MAX, PixelPairs, _take

T_MIN = 1e-4
LOG_T_MIN = math.log(T_MIN)


def _csr(crow: Tensor, col: Tensor, values: Tensor, shape: tuple[int, int]) -> Tensor:
    with warnings.catch_warnings():  # "sparse CSR support is in beta": the matmuls used here are plain and tested
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, values, shape, check_invariants=False)


def _segment_start(cs: Tensor, crow: Tensor, pix: Tensor) -> Tensor:
    """Per pair, the inclusive cumulative sum ``cs`` [M] at the end of the previous segment (0 for the first)."""
    if cs.numel() == 0:
        return cs
    start = crow[:-1]
    prev = _take(cs, (start - 1).clamp_min_(0)).masked_fill_(start == 0, 0.0)
    return _take(prev, pix)


def _segment_end(cs: Tensor, crow: Tensor) -> Tensor:
    """Per segment, the inclusive cumulative sum ``cs`` [M] at its last pair (any value for an empty segment)."""
    return _take(cs, (crow[1:] - 1).clamp_min_(0)) if cs.numel() else cs.new_zeros(crow.numel() - 1)


def _pixel_basis(width: int, height: int, device) -> Tensor:
    """[H*W, 6] float64 [1, X, Y, X^2, XY, Y^2] of the pixel centres, relative to the image centre."""
    x = torch.arange(width, dtype=torch.float64, device=device) + 0.5 - 0.5 * width
    y = torch.arange(height, dtype=torch.float64, device=device) + 0.5 - 0.5 * height
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    xx, yy = xx.reshape(-1), yy.reshape(-1)
    return torch.stack([torch.ones_like(xx), xx, yy, xx * xx, xx * yy, yy * yy], dim=-1)


def _weights(pairs: PixelPairs, ratio: bool) -> tuple[Tensor, Tensor | None]:
    """Weights w_i = alpha_i T_i after early termination and (if ``ratio``) alpha_i / (1 - alpha_i), [M] pixel-major."""
    alpha = pairs.alpha
    log_oma = torch.log1p(-alpha)
    cs = torch.cumsum(log_oma.double(), 0)  # (cumsum's own dtype= cast is ~5x slower than casting first, on CPU)
    log_t_incl = cs.sub_(_segment_start(cs, pairs.crow, pairs.pix)).to(alpha.dtype)
    alpha = alpha * (log_t_incl > LOG_T_MIN)  # (a product with the mask: ~4x faster than masked_fill on CPU)
    w = log_t_incl.sub_(log_oma).exp_().mul_(alpha)
    return w, (alpha / (1.0 - alpha) if ratio else None)


class CompositePairs(torch.autograd.Function):
    """(means2d [N,2], conics [N,3], opacities [N], feats [N,C]) -> (accumulated [H,W,C], alpha [H,W]).

    The pairs' dx, dy and alpha were evaluated from these very tensors (detached); the backward differentiates them.
    """

    @staticmethod
    def forward(ctx, means2d, conics, opacities, feats, pairs: PixelPairs):
        h, w_, ch = pairs.height, pairs.width, feats.shape[1]
        v = pairs.order.numel()
        grad = any(ctx.needs_input_grad[:4])
        w, ratio = _weights(pairs, grad)
        f_rank = _take(feats, pairs.order)
        f_ext = torch.cat([f_rank, f_rank.new_ones(v, 1)], dim=1)  # the last column sums w: A
        out = _csr(pairs.crow, pairs.rank, w, (h * w_, v)) @ f_ext  # [HW, C + 1]
        acc, a_img = out[:, :ch], out[:, ch]
        ctx.pairs = pairs
        if grad:
            # where alpha was clamped at ALPHA_MAX it does not depend on sigma: no gradient through it
            ctx.clamped = pairs.clamped and bool(pairs.n_pairs) and bool(pairs.alpha.max() >= ALPHA_MAX)
            ctx.save_for_backward(means2d, conics, opacities, f_rank, w, ratio, 1.0 - a_img)
        return acc.reshape(h, w_, ch), a_img.reshape(h, w_)

    @staticmethod
    def backward(ctx, g_out, g_alpha):
        means2d, conics, opacities, f_rank, w, ratio, t_final = ctx.saved_tensors
        pairs: PixelPairs = ctx.pairs
        hw, n, ch = pairs.height * pairs.width, pairs.n, f_rank.shape[1]
        v = pairs.order.numel()
        dtype = f_rank.dtype
        g = g_out.reshape(hw, ch).contiguous() if g_out is not None else f_rank.new_zeros(hw, ch)
        g_a = g_alpha.reshape(hw) if g_alpha is not None else f_rank.new_zeros(hw)

        # f_i . g_p at every pair; S_i = sum over the pixel's later pairs of w f.g = (segment total) - (inclusive sum)
        fdotg = torch.sparse.sampled_addmm(_csr(pairs.crow, pairs.rank, w, (hw, v)), g, f_rank.T, beta=0.0).values()
        wf = fdotg.mul_(w)
        cs = torch.cumsum(wf.double(), 0)
        end = _segment_end(cs, pairs.crow).sub_(g_a * t_final)  # per pixel, minus g_A T_final
        after = _take(end, pairs.pix).sub_(cs).to(dtype)  # S_i - g_A T_final
        # dL/dalpha * alpha = w f.g - (S_i - g_A T_final) alpha / (1 - alpha) = -dL/dsigma; 0 where alpha was dropped
        d_a = torch.addcmul(wf, after, ratio, value=-1.0)
        if ctx.clamped:
            d_a.mul_(pairs.alpha < ALPHA_MAX)

        # to Gaussian-major order, where dL/df = W^T g and the moments of -dL/dsigma are CSR matmuls: the moments are
        # taken against the pixel basis [1, X, Y, X^2, XY, Y^2] (image-centred, float64) and then moved to each
        # Gaussian's centre, which cancels nothing that float64 cannot hold
        w_g = torch.empty_like(w).index_copy_(0, pairs.perm, w)
        d_f_rank = _csr(pairs.g_crow, pairs.g_pix, w_g, (v, hw)) @ g
        d_a_g = torch.empty_like(d_a).index_copy_(0, pairs.perm, d_a).double()
        mom = _csr(pairs.g_crow, pairs.g_pix, d_a_g, (v, hw)) @ _pixel_basis(pairs.width, pairs.height, d_a.device)
        m0, mx, my, mxx, mxy, myy = mom.unbind(-1)
        uc, vc = _take(means2d, pairs.order).double().unbind(-1)
        uc, vc = uc - 0.5 * pairs.width, vc - 0.5 * pairs.height  # the basis's origin
        sx, sy = mx - uc * m0, my - vc * m0
        sxx = mxx - 2.0 * uc * mx + uc * uc * m0
        sxy = mxy - uc * my - vc * mx + uc * vc * m0
        syy = myy - 2.0 * vc * my + vc * vc * m0
        s0, sx, sy, sxx, sxy, syy = (t.to(dtype) for t in (m0, sx, sy, sxx, sxy, syy))
        a, b, c = _take(conics, pairs.order).unbind(-1)
        d_m = torch.zeros_like(means2d).index_copy_(0, pairs.order, torch.stack(
            [a * sx + b * sy, b * sx + c * sy], dim=-1))
        d_c = torch.zeros_like(conics).index_copy_(0, pairs.order, torch.stack([-0.5 * sxx, -sxy, -0.5 * syy], dim=-1))
        d_o = torch.zeros_like(opacities).index_copy_(0, pairs.order, s0 / _take(opacities, pairs.order))
        d_f = f_rank.new_zeros(n, ch).index_copy_(0, pairs.order, d_f_rank)
        return d_m, d_c, d_o, d_f, None


def composite(means2d: Tensor, conics: Tensor, opacities: Tensor, feats: Tensor,
              pairs: PixelPairs) -> tuple[Tensor, Tensor]:
    """Accumulated features [H, W, C] and alpha [H, W]; differentiable in the four tensors."""
    return CompositePairs.apply(means2d, conics, opacities, feats, pairs)
