"""SemanticReader: a consistent, read-only snapshot of the semantic state for queries and renders.

The mapper keeps training the read-out (W_proj) and the memory bank grows while a session runs; readers (render,
query) take a :class:`SemanticReader` under the system's map lock (a copy of a d x D matrix and the bank: cheap) and
then work without any lock, next to a snapshot of the Gaussian map.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..camera import Intrinsics


@dataclass
class ViewSelection:
    """A 3D selection plus its mask / scores on a view (both None without a view)."""

    indices: np.ndarray
    box_min: np.ndarray | None
    box_max: np.ndarray | None
    centroid: np.ndarray | None
    mask: np.ndarray | None = None  # [H, W] bool
    scores: np.ndarray | None = None  # [H, W] float


def pca_colors(feature: Tensor, basis_features: Tensor, alpha: Tensor) -> np.ndarray:
    """Colour a rendered feature map [H, W, d] by its first three principal components -> uint8 [H, W, 3].

    The basis comes from ``basis_features`` [N, d] (all Gaussians of the map, normalised), so one map gives the same
    colours from every view; the range is that of the Gaussians' projections (1st-99th percentile).
    """
    h, w, d = feature.shape
    g = F.normalize(basis_features.float(), dim=-1, eps=1e-8)
    if g.shape[0] < 3:
        return np.zeros((h, w, 3), np.uint8)
    mean = g.mean(0)
    sample = g[torch.randperm(len(g), generator=torch.Generator().manual_seed(0))[:20000]]
    _, _, V = torch.pca_lowrank(sample - mean, q=min(3, d), center=False)
    proj_g = (sample - mean) @ V
    lo = torch.quantile(proj_g, 0.01, dim=0)
    hi = torch.quantile(proj_g, 0.99, dim=0)
    f = F.normalize(feature.reshape(-1, d).float(), dim=-1, eps=1e-8)
    p = ((f - mean) @ V - lo) / (hi - lo).clamp_min(1e-6)
    rgb = p.clamp(0, 1)
    if rgb.shape[1] < 3:
        rgb = torch.cat([rgb, rgb.new_zeros(len(rgb), 3 - rgb.shape[1])], 1)
    rgb = rgb.reshape(h, w, 3) * (alpha[..., None] > 0.5)
    return (rgb * 255 + 0.5).byte().cpu().numpy()


class SemanticReader:
    """Queries on a snapshot of a :class:`~.module.SemanticModule`: text (needs an encoder), point (needs only the
    features). The learned read-out, the memory bank, the closed-set head and the scale gates are copied; the
    encoder (stateless at inference) and the segmenter are shared."""

    def __init__(self, module):
        snap = copy.copy(module)
        snap.readout = None if module.readout is None else copy.deepcopy(module.readout).eval()
        snap.bank = copy.deepcopy(module.bank)
        snap.closed_head = None if module.closed_head is None else copy.deepcopy(module.closed_head).eval()
        snap.gates = None if getattr(module, "gates", None) is None else copy.deepcopy(module.gates).eval()
        snap.keyframes = {}  # training data: not needed to answer queries
        self.module = snap
        self.cfg = module.cfg

    def _check_text(self) -> None:
        m = self.module
        if m.encoder is None or m.readout is None:
            raise RuntimeError(f"text queries are unavailable: {m.encoder_reason}")
        if self.cfg.use_memory and (m.bank is None or len(m.bank) == 0):
            raise RuntimeError("text queries are not ready: no keyframe has been encoded into the memory bank yet")

    def relevancy_map(self, feature: Tensor, text: str, alpha: Tensor) -> np.ndarray:
        """LERF relevancy [H, W] float32 in [0, 1] of a rendered feature map [H, W, d] to ``text`` (0 where empty)."""
        self._check_text()
        rel = self.module.text_relevancy(feature, [text])[0] * (alpha > 0.5)
        return rel.float().cpu().numpy()

    def text_labels(self, feature: Tensor, texts: list[str], alpha: Tensor) -> np.ndarray:
        """Index into ``texts`` [H, W] int32 of each rendered pixel's most relevant prompt; -1 where empty."""
        self._check_text()
        idx = self.module.text_labels(feature, list(texts))
        return torch.where(alpha > 0.5, idx, torch.full_like(idx, -1)).to(torch.int32).cpu().numpy()

    def query_text(self, gmap, text: str, T_wc=None, intrinsics: Intrinsics | None = None) -> ViewSelection:
        """Per-Gaussian relevancy (the read-out of each Gaussian's own feature) -> 3D selection; with a view, also the
        relevancy map and the mask by the same rule."""
        self._check_text()
        sel = self.module.text_selection(gmap.features.detach(), gmap.means.detach(), text)
        out = ViewSelection(sel.indices, sel.box_min, sel.box_max, sel.centroid)
        if T_wc is not None and intrinsics is not None:
            r = gmap.render(np.asarray(T_wc, np.float64), intrinsics, features=True)
            covered = r.alpha > 0.5
            out.scores = (self.module.text_relevancy(r.feature, [text])[0] * covered).float().cpu().numpy()
            out.mask = (self.module.text_mask(r.feature, text) & covered).cpu().numpy()
        return out

    def query_point(self, gmap, T_wc, intrinsics: Intrinsics, x: int, y: int, scale: int) -> ViewSelection:
        """Gaussians whose features match the rendered feature at pixel (x, y) at scale level ``scale``."""
        r = gmap.render(np.asarray(T_wc, np.float64), intrinsics, features=True)
        if float(r.alpha[int(y), int(x)]) < 0.5:
            raise ValueError(f"pixel ({x}, {y}) shows empty space in this view (no map there)")
        sel, mask = self.module.point_selection(r.feature, int(x), int(y), int(scale), gmap.features.detach(),
                                                gmap.means.detach())
        feat = self.module.gated(r.feature, int(scale))  # the level's gate, as the selection uses
        ref = F.normalize(feat[int(y), int(x)], dim=-1, eps=1e-8)
        scores = (F.normalize(feat, dim=-1, eps=1e-8) @ ref).float().cpu().numpy()
        return ViewSelection(sel.indices, sel.box_min, sel.box_max, sel.centroid,
                             (mask & (r.alpha > 0.5)).cpu().numpy(), scores)
