"""Binning of screen-space footprints into square tiles, per-tile depth order, and grouping of tiles into chunks.

Every Gaussian with a non-zero radius is listed in each tile its footprint box ``[u - ex, u + ex] x [v - ey, v + ey]``
touches (the bounding box of its cut-off ellipse, or of the bounding circle when no extents are given). The
lists are sorted by (tile, depth) with one ``torch.sort`` of a combined integer key. Tiles are then ordered by list
length and cut into chunks whose padded ``[tiles, pixels, list]`` work arrays stay under a memory budget, so a chunk
wastes little padding and no chunk is large.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class TileChunk:
    """Tiles composited together. ``gauss`` is padded with the index N (a transparent dummy Gaussian)."""

    tile_ids: Tensor  # [T] long, row-major tile index
    counts: Tensor  # [T] long, list length of each tile (non-increasing)
    gauss: Tensor  # [T, L] long, depth-sorted Gaussian indices


@dataclass
class TileBins:
    tile_size: int
    tiles_x: int
    tiles_y: int
    chunks: list[TileChunk]
    n_intersections: int

    @property
    def n_tiles(self) -> int:
        return self.tiles_x * self.tiles_y


@torch.no_grad()
def bin_gaussians(
    means2d: Tensor,  # [N, 2]
    radii: Tensor,  # [N] int; 0 = culled
    depths: Tensor,  # [N]
    width: int,
    height: int,
    tile_size: int = 16,
    subtile: int = 8,
    max_elements: int = 1 << 22,
    block: int = 128,
    extents: Tensor | None = None,  # [N, 2] half-sizes of the footprint box; default the radius both ways
) -> TileBins:
    """Per-tile depth-sorted lists of the Gaussians whose footprint touches the tile.

    Binning and depth sort are per ``tile_size`` tile; compositing units are ``subtile`` squares (a divisor of
    ``tile_size``; equal to it for no split). The returned bins describe the compositing units.
    """
    if tile_size % subtile:
        raise ValueError(f"subtile ({subtile}) must divide tile_size ({tile_size})")
    n = means2d.shape[0]
    device = means2d.device
    tx_n = (width + tile_size - 1) // tile_size
    ty_n = (height + tile_size - 1) // tile_size
    ids = torch.nonzero(radii > 0).squeeze(1)
    if ids.numel() == 0:
        k = tile_size // subtile
        return TileBins(subtile, tx_n * k, ty_n * k, [], 0)
    if extents is None:
        rx = ry = radii[ids].to(means2d.dtype)
    else:
        rx, ry = extents[ids, 0].to(means2d.dtype), extents[ids, 1].to(means2d.dtype)
    m = means2d[ids]
    x0 = torch.floor((m[:, 0] - rx) / tile_size).clamp(0, tx_n - 1).long()
    x1 = torch.floor((m[:, 0] + rx) / tile_size).clamp(0, tx_n - 1).long()
    y0 = torch.floor((m[:, 1] - ry) / tile_size).clamp(0, ty_n - 1).long()
    y1 = torch.floor((m[:, 1] + ry) / tile_size).clamp(0, ty_n - 1).long()
    wx = x1 - x0 + 1
    per = wx * (y1 - y0 + 1)  # tiles per Gaussian
    total = int(per.sum())
    owner = torch.repeat_interleave(torch.arange(ids.numel(), device=device), per)  # [I] index into ids
    start = torch.cumsum(per, 0) - per
    k = torch.arange(total, device=device) - start[owner]
    tile = (y0[owner] + k // wx[owner]) * tx_n + (x0[owner] + k % wx[owner])

    depth_rank = torch.empty(ids.numel(), dtype=torch.long, device=device)
    depth_rank[torch.argsort(depths[ids])] = torch.arange(ids.numel(), device=device)
    key = tile * ids.numel() + depth_rank[owner]
    key, order = torch.sort(key)
    owner = owner[order]
    sorted_tile = key // ids.numel()

    # Split every tile's depth-sorted list into the sub-tiles its entries' boxes touch (a stable sort keeps the order).
    k_sub = tile_size // subtile
    sx_n, sy_n = tx_n * k_sub, ty_n * k_sub
    if k_sub > 1:
        lo_x = torch.floor((m[owner, 0] - rx[owner]) / subtile).long()
        hi_x = torch.floor((m[owner, 0] + rx[owner]) / subtile).long()
        lo_y = torch.floor((m[owner, 1] - ry[owner]) / subtile).long()
        hi_y = torch.floor((m[owner, 1] + ry[owner]) / subtile).long()
        base_x = (sorted_tile % tx_n) * k_sub
        base_y = (sorted_tile // tx_n) * k_sub
        q = torch.arange(k_sub, device=device)
        in_x = (base_x[:, None] + q >= lo_x[:, None]) & (base_x[:, None] + q <= hi_x[:, None])  # [I, k]
        in_y = (base_y[:, None] + q >= lo_y[:, None]) & (base_y[:, None] + q <= hi_y[:, None])
        touch = (in_y[:, :, None] & in_x[:, None, :]).reshape(-1, k_sub * k_sub)  # [I, k*k] row-major sub-tiles
        entry, sub = torch.nonzero(touch, as_tuple=True)
        sub_tile = (base_y[entry] + sub // k_sub) * sx_n + base_x[entry] + sub % k_sub
        sub_tile, order = torch.sort(sub_tile, stable=True)
        owner, sorted_tile = owner[entry[order]], sub_tile
    sorted_gauss = ids[owner]
    total = sorted_gauss.numel()
    tile_size, tx_n, ty_n = subtile, sx_n, sy_n

    counts = torch.bincount(sorted_tile, minlength=tx_n * ty_n)
    offsets = torch.cumsum(counts, 0) - counts
    tiles = torch.nonzero(counts).squeeze(1)
    tcounts = counts[tiles]
    by_len = torch.argsort(tcounts, descending=True)
    tiles, tcounts = tiles[by_len], tcounts[by_len]

    pixels = tile_size * tile_size
    chunks: list[TileChunk] = []
    i, n_t = 0, tiles.numel()
    tcounts_list = tcounts.tolist()
    while i < n_t:
        length = tcounts_list[i]
        per_tile = pixels * min(length, block)
        step = max(1, max_elements // per_tile)
        t_ids, t_cnt = tiles[i : i + step], tcounts[i : i + step]
        cols = torch.arange(length, device=device)
        pos = offsets[t_ids][:, None] + cols[None, :]
        valid = cols[None, :] < t_cnt[:, None]
        gauss = torch.where(valid, sorted_gauss[pos.clamp_max(total - 1)], torch.full_like(pos, n))
        chunks.append(TileChunk(tile_ids=t_ids, counts=t_cnt, gauss=gauss))
        i += step
    return TileBins(tile_size, tx_n, ty_n, chunks, total)
