"""Multi-view contrastive loss on rendered semantic features (OpenMonoGS-SLAM Sec. 3.4 b, after SAGA).

L_corr = 1 / (S |P|^2) * sum_s sum_p1 sum_p2 (1 - 2 Corr_m(s, p1, p2)) * max(<F_p1, F_p2>, 0)

with F the rendered feature L2-normalised per pixel, so <F_p1, F_p2> is Corr_f, the cosine similarity. Pairs that share
a mask at level s (Corr_m = 1) are pulled together (weight -1), the others pushed apart (weight +1) until they are
orthogonal or further.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .scales import identity_vectors, mask_correspondence


def contrastive_loss(features: Tensor, corr: Tensor) -> Tensor:
    """L_corr from sampled features [P, d] (normalised here) and Corr_m [S, P, P] in {0, 1}. Returns a scalar."""
    if features.ndim != 2:
        raise ValueError(f"features must be [P, d], got {tuple(features.shape)}")
    p = features.shape[0]
    if corr.ndim != 3 or corr.shape[1:] != (p, p):
        raise ValueError(f"corr must be [S, {p}, {p}], got {tuple(corr.shape)}")
    f = F.normalize(features, dim=-1, eps=1e-8)
    corr_f = (f @ f.T).clamp_min(0.0)  # [P, P] max(<F_p1, F_p2>, 0)
    weight = 1.0 - 2.0 * corr.to(f.dtype)  # [S, P, P]
    s = corr.shape[0]
    return (weight * corr_f[None]).sum() / (s * p * p)


def multiscale_correspondence(membership: Tensor, sizes: Tensor, levels: Tensor | list[float]) -> Tensor:
    """Corr_m at every level: membership [P, N] bool, sizes [N], levels [S] -> [S, P, P] float."""
    return torch.stack([mask_correspondence(identity_vectors(membership, sizes, float(s))) for s in levels])


def pair_weights(membership: Tensor, sizes: Tensor, levels: Tensor | list[float]) -> Tensor:
    """W = 1/S sum_s (1 - 2 Corr_m(s)) [P, P]: the level sum of L_corr done once, without the [S, P, P] stack."""
    if len(levels) == 0:
        raise ValueError("pair_weights needs at least one scale level")
    p = membership.shape[0]
    w = torch.zeros(p, p, device=membership.device)
    for s in levels:
        w += mask_correspondence(identity_vectors(membership, sizes, float(s)))
    return 1.0 - 2.0 * w / len(levels)


def contrastive_loss_weighted(features: Tensor, weights: Tensor) -> Tensor:
    """L_corr from features [P, d] and ``pair_weights`` [P, P]: mean of W * max(<F_p1, F_p2>, 0) (the same value as
    :func:`contrastive_loss` on the stacked Corr_m)."""
    p = features.shape[0]
    if weights.shape != (p, p):
        raise ValueError(f"weights must be [{p}, {p}], got {tuple(weights.shape)}")
    f = F.normalize(features, dim=-1, eps=1e-8)
    return (weights * (f @ f.T).clamp_min(0.0)).sum() / (p * p)
