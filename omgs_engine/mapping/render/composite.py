"""Front-to-back alpha compositing of tiled, depth-sorted 2D Gaussians, with a hand-derived backward.

Per pixel p and depth-ordered Gaussian i (gsplat's rules):
    sigma_i = 0.5 (a dx^2 + c dy^2) + b dx dy,   dx = p_x - u_i (pixel centres at +0.5)
    alpha_i = min(0.999, o_i exp(-sigma_i)), kept only if alpha_i >= 1/255 and sigma_i <= 4.5 (the 3-sigma ellipse)
    T_i = prod_{j<i} (1 - alpha_j); Gaussian i is composited only while T_i (1 - alpha_i) > 1e-4 (early termination:
    the first Gaussian that would push T under 1e-4 and all after it are skipped)
    out_p = sum_i alpha_i T_i f_i,   A_p = 1 - T_final

Backward (g = dL/dout_p, g_A = dL/dA_p, S_i = sum_{j>i} w_j f_j . g, w_j = alpha_j T_j):
    dL/df_i = w_i g
    dL/dalpha_i = T_i (f_i . g) - (S_i - g_A T_final) / (1 - alpha_i)
and on through alpha = o exp(-sigma) to the opacity, the centre and the conic. ``S_i`` is ``out_p . g`` minus the
running inclusive sum, so the lists can be walked in depth blocks both ways, and tiles whose every pixel has
terminated drop out of the later blocks.

The pixel sums of the centre / conic gradients are moments of dsigma over the tile's pixel grid; they are taken with one
batched matmul against the tile-local basis [1, x, y, x^2, xy, y^2] instead of five broadcasted products.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .projection import ALPHA_MIN, SIGMA_CUT
from .tiles import TileBins

ALPHA_MAX = 0.999
T_MIN = 1e-4
SIGMA_MAX = 0.5 * SIGMA_CUT**2
LOG_255 = math.log(255.0)
SAVE_ELEMENTS = 1 << 25  # keep the forward's per-block alpha / transmittance for backward up to this many entries


def _tile_grid(tile_size: int, dtype, device) -> tuple[Tensor, Tensor]:
    """Tile-local pixel-centre coordinates relative to the tile centre: c [S] and the basis [S*S, 6]."""
    c = torch.arange(tile_size, dtype=dtype, device=device) + 0.5 - 0.5 * tile_size
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    xx, yy = xx.reshape(-1), yy.reshape(-1)
    return c, torch.stack([torch.ones_like(xx), xx, yy, xx * xx, xx * yy, yy * yy], dim=-1)


def _tile_centres(tile_ids: Tensor, bins: TileBins, dtype) -> tuple[Tensor, Tensor]:
    s = bins.tile_size
    tx = (tile_ids % bins.tiles_x).to(dtype) * s + 0.5 * s
    ty = (tile_ids // bins.tiles_x).to(dtype) * s + 0.5 * s
    return tx, ty


def _block_alpha(mx: Tensor, my: Tensor, con: Tensor, op: Tensor, grid: Tensor) -> Tensor:
    """alpha [T, P, L], 0 where a rule drops it. mx, my [T, L] tile-local centres; con [T, L, 3]; op [T, L].

    With s = sigma - ln o, alpha = exp(-s); the 3-sigma and 1/255 rules together read s <= min(4.5 - ln o, ln 255).
    """
    a, b, c = con.unbind(-1)
    log_o = torch.log(op.clamp_min(1e-30))
    dx = grid[None, :, None] - mx[:, None, :]  # [T, S(cols), L]
    dy = grid[None, :, None] - my[:, None, :]  # [T, S(rows), L]
    row = (-0.5 * c[:, None, :]) * dy * dy + log_o[:, None, :]  # -(row part of s)
    col = (-0.5 * a[:, None, :]) * dx * dx
    ns = row[:, :, None, :] + col[:, None, :, :]  # [T, S, S, L] = -s
    ns.addcmul_(dy[:, :, None, :], (-b[:, None, :] * dx)[:, None, :, :])
    t, s, _, l = ns.shape
    ns = ns.reshape(t, s * s, l)
    thr = -torch.clamp(SIGMA_MAX - log_o, max=LOG_255)  # keep where -s >= thr
    drop = ns < thr[:, None, :]
    alpha = ns.exp_().masked_fill_(drop, 0.0)
    if bool((op >= ALPHA_MAX).any()):
        alpha.clamp_(max=ALPHA_MAX)
    return alpha


def _block_weights(alpha: Tensor, T0: Tensor | None, done: Tensor | None):
    """Early-terminated alpha, exclusive transmittance T_i, weights w_i = alpha_i T_i (all [T, P, L]) and the [T, P]
    mask of pixels that terminate in this block (None if none does).

    alpha is modified in place. T0 [T, P] is the transmittance entering the block (None: all ones, the first block);
    done [T, P] pixels are finished.
    """
    if done is not None:
        alpha.masked_fill_(done[:, :, None], 0.0)
    oma = 1.0 - alpha
    t_incl = torch.cumprod(oma, dim=-1)
    if T0 is not None:
        t_incl.mul_(T0[:, :, None])
    term = t_incl[:, :, -1] <= T_MIN
    if bool(term.any()):
        alpha.masked_fill_(t_incl <= T_MIN, 0.0)
        oma = 1.0 - alpha
    else:
        term = None
    t_excl = t_incl.div_(oma)
    return alpha, t_excl, alpha * t_excl, term


def _walk(bins: TileBins, means2d, conics, opac, feats, block: int, backward_state=None, saved=None,
          keep: bool = True):
    """Shared block traversal of forward and backward.

    Forward returns per-tile (accumulated [n_tiles, P, C], T_final [n_tiles, P], saved blocks or None); backward
    returns the gradients of the four inputs. ``saved`` holds each block's (alpha, T_excl, terminated) when memory
    allowed and ``keep`` (a backward will follow) asked for it.
    """
    dtype, device = means2d.dtype, means2d.device
    n = means2d.shape[0]
    ts = bins.tile_size
    p = ts * ts
    ch = feats.shape[1]
    grid, basis = _tile_grid(ts, dtype, device)
    # append the transparent dummy Gaussian (index n) that pads the lists
    m_ext = torch.cat([means2d, means2d.new_zeros(1, 2)])
    c_ext = torch.cat([conics, conics.new_tensor([[1.0, 0.0, 1.0]])])
    o_ext = torch.cat([opac, opac.new_zeros(1)])
    f_ext = torch.cat([feats, feats.new_zeros(1, ch)])

    is_bwd = backward_state is not None
    keep_blocks = keep and not is_bwd and sum(c.gauss.numel() for c in bins.chunks) * p <= SAVE_ELEMENTS
    blocks_out: list | None = [] if keep_blocks else None
    if is_bwd:
        out_t, tfin_t, g_out_t, g_a_t = backward_state
        d_m = torch.zeros_like(m_ext)
        d_c = torch.zeros_like(c_ext)
        d_o = torch.zeros_like(o_ext)
        d_f = torch.zeros_like(f_ext)
        saved_iter = iter(saved) if saved is not None else None
    else:
        saved_iter = None
        out_t = means2d.new_zeros(bins.n_tiles, p, ch)
        tfin_t = means2d.new_ones(bins.n_tiles, p)

    for chunk in bins.chunks:
        nt, length = chunk.gauss.shape
        tcx, tcy = _tile_centres(chunk.tile_ids, bins, dtype)
        T = means2d.new_ones(nt, p)
        done = torch.zeros(nt, p, dtype=torch.bool, device=device)
        any_done = False
        acc = means2d.new_zeros(nt, p, ch)
        if is_bwd:
            g_out = g_out_t[chunk.tile_ids]  # [T, P, C]
            # S_i = out.g - sum_{j<=i} w_j f_j.g ; the alpha term adds g_A T_final
            base = (out_t[chunk.tile_ids] * g_out).sum(-1) - g_a_t[chunk.tile_ids] * tfin_t[chunk.tile_ids]
            run = means2d.new_zeros(nt, p)  # running sum of w f.g
        act = torch.arange(nt, device=device)
        for start in range(0, length, block):
            if start > 0:
                keep = chunk.counts[act] > start
                if any_done:
                    keep &= ~done[act].all(dim=1)
                act = act[keep]
                if act.numel() == 0:
                    break
            gid = chunk.gauss[act, start : start + block]  # [Ta, Lb]
            mx = m_ext[gid, 0] - tcx[act, None]
            my = m_ext[gid, 1] - tcy[act, None]
            con = c_ext[gid]
            op = o_ext[gid]
            fg = f_ext[gid]  # [Ta, Lb, C]
            if is_bwd and saved_iter is not None:
                alpha, t_excl, term = next(saved_iter)
                w = alpha * t_excl
            else:
                alpha = _block_alpha(mx, my, con, op, grid)
                alpha, t_excl, w, term = _block_weights(alpha, T[act] if start > 0 else None,
                                                        done[act] if any_done else None)
            if blocks_out is not None:
                blocks_out.append((alpha, t_excl, term))
            T[act] = T[act] - w.sum(-1)
            if term is not None:
                done[act] |= term
                any_done = True
            if not is_bwd:
                acc[act] += torch.bmm(w, fg)
                continue
            go = g_out[act]
            d_f.index_add_(0, gid.reshape(-1), torch.bmm(w.transpose(1, 2), go).reshape(-1, ch))
            fdotg = torch.bmm(go, fg.transpose(1, 2))  # [Ta, P, Lb]
            incl = torch.cumsum(w.mul_(fdotg), dim=-1)
            if start > 0:
                incl.add_(run[act][:, :, None])
            run[act] = incl[:, :, -1]
            after = torch.sub(base[act][:, :, None], incl, out=incl)  # S_i - g_A T_final
            d_alpha = fdotg.mul_(t_excl).sub_(after.div_(1.0 - alpha))
            d_a = d_alpha.mul_(alpha)  # dL/dalpha * alpha = -dL/dsigma = o dL/do; 0 wherever alpha was dropped
            if bool((op >= ALPHA_MAX).any()):
                d_a.masked_fill_(alpha >= ALPHA_MAX, 0.0)
            mom = torch.matmul(basis.T, d_a)  # [Ta, 6, Lb] moments of -dL/dsigma over the tile's pixels
            s0, sx, sy, sxx, sxy, syy = mom.unbind(1)
            d_o.index_add_(0, gid.reshape(-1), (s0 / op.clamp_min(1e-30)).reshape(-1))
            sdx = sx - mx * s0
            sdy = sy - my * s0
            a, b, c = con.unbind(-1)
            d_m.index_add_(0, gid.reshape(-1), torch.stack([a * sdx + b * sdy, b * sdx + c * sdy], -1).reshape(-1, 2))
            sdxx = sxx - 2 * mx * sx + mx * mx * s0
            sdxy = sxy - mx * sy - my * sx + mx * my * s0
            sdyy = syy - 2 * my * sy + my * my * s0
            d_c.index_add_(0, gid.reshape(-1), torch.stack([-0.5 * sdxx, -sdxy, -0.5 * sdyy], -1).reshape(-1, 3))
        if not is_bwd:
            out_t[chunk.tile_ids] = acc
            tfin_t[chunk.tile_ids] = T
    if is_bwd:
        return d_m[:n], d_c[:n], d_o[:n], d_f[:n]
    return out_t, tfin_t, blocks_out


def _tiles_to_image(x: Tensor, bins: TileBins, width: int, height: int) -> Tensor:
    """[n_tiles, S*S, ...] -> [H, W, ...]."""
    s = bins.tile_size
    rest = x.shape[2:]
    x = x.reshape(bins.tiles_y, bins.tiles_x, s, s, *rest).transpose(1, 2)
    return x.reshape(bins.tiles_y * s, bins.tiles_x * s, *rest)[:height, :width]


def _image_to_tiles(x: Tensor, bins: TileBins) -> Tensor:
    """[H, W, ...] -> [n_tiles, S*S, ...] (zero padded)."""
    s = bins.tile_size
    h, w = x.shape[:2]
    rest = x.shape[2:]
    full = x.new_zeros(bins.tiles_y * s, bins.tiles_x * s, *rest)
    full[:h, :w] = x
    return full.reshape(bins.tiles_y, s, bins.tiles_x, s, *rest).transpose(1, 2).reshape(bins.n_tiles, s * s, *rest)


class CompositeTiles(torch.autograd.Function):
    """(means2d [N,2], conics [N,3], opacities [N], feats [N,C]) -> (accumulated [H,W,C], alpha [H,W])."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, feats, bins: TileBins, width: int, height: int, block: int):
        out_t, tfin_t, blocks = _walk(bins, means2d, conics, opacities, feats, block,
                                      keep=any(ctx.needs_input_grad[:4]))
        ctx.save_for_backward(means2d, conics, opacities, feats, out_t, tfin_t)
        ctx.bins, ctx.block, ctx.blocks = bins, block, blocks
        return _tiles_to_image(out_t, bins, width, height), _tiles_to_image(1.0 - tfin_t, bins, width, height)

    @staticmethod
    def backward(ctx, g_out, g_alpha):
        means2d, conics, opacities, feats, out_t, tfin_t = ctx.saved_tensors
        bins = ctx.bins
        if g_out is None:
            g_out = feats.new_zeros(*g_alpha.shape, feats.shape[1])
        if g_alpha is None:
            g_alpha = feats.new_zeros(g_out.shape[:2])
        state = (out_t, tfin_t, _image_to_tiles(g_out.contiguous(), bins), _image_to_tiles(g_alpha.contiguous(), bins))
        d_m, d_c, d_o, d_f = _walk(bins, means2d, conics, opacities, feats, ctx.block, backward_state=state,
                                   saved=ctx.blocks)
        ctx.blocks = None
        return d_m, d_c, d_o, d_f, None, None, None, None


def composite(means2d: Tensor, conics: Tensor, opacities: Tensor, feats: Tensor, bins: TileBins, width: int,
              height: int, block: int = 128) -> tuple[Tensor, Tensor]:
    """Accumulated features [H, W, C] and alpha [H, W]; differentiable in the four tensors."""
    return CompositeTiles.apply(means2d, conics, opacities, feats, bins, width, height, block)
