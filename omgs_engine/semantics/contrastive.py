"""Multi-view contrastive loss on rendered semantic features with a scale gate (OpenMonoGS-SLAM Sec. 3.4 b, after SAGA).

L_corr = 1 / (S |P|^2) * sum_s sum_p1 sum_p2 (1 - 2 Corr_m(s, p1, p2)) * max(Corr_f(s, p1, p2), 0)

The paper defines Corr_f(s, p1, p2) = < F_p1, F_p2 > on the rendered feature F, normalised per pixel, one vector at
every level (``gates=None``, config ``scale_gates: false``). By default the feature is scale-conditioned, as in SAGA
(which the paper cites), by a soft gate g_s in (0, 1)^d over the channels,

    Corr_f(s, p1, p2) = < normalize(g_s * F_p1), normalize(g_s * F_p2) >,

so that "same object" at a coarse level and "different parts" at a fine level act in different channels, and a point
query at level s can compare what that level trained (with one vector, the fine levels' pushes between fragments of
one surface also split it for a coarse query). Pairs that share a mask at level s (Corr_m = 1) are pulled together
(weight -1), the others pushed apart (weight +1) until orthogonal or further.

Gates: ``ScaleGates`` holds logits [S, d], g = sigmoid(logits), learned with the other semantic parameters. Level 0 is
the finest (the levels are sorted ascending), S-1 the coarsest. Initialisation (``block_prior_logits``): level s opens
its own contiguous block of about d/S channels (logit +a) and nearly closes the rest (logit -a), a = 2 by default:
sigmoid(2) = 0.88 against sigmoid(-2) = 0.12, so for channels of equal magnitude 95% of a level's squared norm sits
in its own block (4 * 0.88^2 vs 12 * 0.12^2 for d = 16, S = 4) and the levels start nearly decoupled, while the
sigmoid's slope is the same at +a and -a (0.105), so a closed channel can be recruited as readily as an open one
closed. Why a block and not a nested prior (coarse channels a subset of fine ones): with nesting, the fine level
must push apart parts whose shared coarse channels the coarse level pulls together, the very conflict the gate is
there to remove; disjoint blocks give each level's objective its own channels at the start.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .scales import identity_vectors, mask_correspondence


def block_prior_logits(num_levels: int, dim: int, magnitude: float = 2.0) -> Tensor:
    """Logits [S, d]: +magnitude on level s's own block of channels, -magnitude elsewhere.

    Channel c belongs to level (c * S) // d (contiguous blocks whose sizes differ by at most one); when d < S a level
    without a channel of its own opens channel (s * d) // S."""
    if num_levels < 1 or dim < 1:
        raise ValueError(f"num_levels and dim must be >= 1, got {num_levels}, {dim}")
    owner = (torch.arange(dim) * num_levels) // dim  # [d]
    open_ = owner[None, :] == torch.arange(num_levels)[:, None]  # [S, d]
    for s in range(num_levels):
        if not open_[s].any():
            open_[s, (s * dim) // num_levels] = True
    return torch.where(open_, float(magnitude), -float(magnitude))


class ScaleGates(nn.Module):
    """Soft channel gates g_s = sigmoid(logits[s]) in (0, 1)^d, one per scale level (0 = finest .. S-1 = coarsest)."""

    def __init__(self, num_levels: int, dim: int, prior_magnitude: float = 2.0):
        super().__init__()
        self.logits = nn.Parameter(block_prior_logits(num_levels, dim, prior_magnitude))

    @property
    def num_levels(self) -> int:
        return self.logits.shape[0]

    def forward(self, level: int | None = None) -> Tensor:
        """All gates [S, d], or level ``level``'s gate [d]."""
        g = torch.sigmoid(self.logits)
        if level is None:
            return g
        if not 0 <= level < self.num_levels:
            raise ValueError(f"scale level must be in [0, {self.num_levels - 1}], got {level}")
        return g[level]


def _level_term(features: Tensor, corr: Tensor, gate: Tensor | None) -> Tensor:
    """sum_p1 sum_p2 (1 - 2 Corr_m) max(Corr_f, 0) at one level (features [P, d], corr [P, P], gate [d] or None)."""
    f = features if gate is None else features * gate.to(features)
    f = F.normalize(f, dim=-1, eps=1e-8)
    corr_f = (f @ f.T).clamp_min(0.0)
    return ((1.0 - 2.0 * corr.to(f.dtype)) * corr_f).sum()


def contrastive_loss(features: Tensor, corr: Tensor, gates: Tensor | None = None) -> Tensor:
    """L_corr from sampled features [P, d] and Corr_m [S, P, P] in {0, 1}; gates [S, d] (level s uses row s) or None
    (the same normalised feature at every level). Returns a scalar."""
    if features.ndim != 2:
        raise ValueError(f"features must be [P, d], got {tuple(features.shape)}")
    p, d = features.shape
    if corr.ndim != 3 or corr.shape[1:] != (p, p):
        raise ValueError(f"corr must be [S, {p}, {p}], got {tuple(corr.shape)}")
    s = corr.shape[0]
    if gates is not None and gates.shape != (s, d):
        raise ValueError(f"gates must be [{s}, {d}], got {tuple(gates.shape)}")
    total = sum(_level_term(features, corr[k], None if gates is None else gates[k]) for k in range(s))
    return total / (s * p * p)


def multiscale_correspondence(membership: Tensor, sizes: Tensor, levels: Tensor | list[float]) -> Tensor:
    """Corr_m at every level: membership [P, N] bool, sizes [N], levels [S] -> [S, P, P] float."""
    return torch.stack([mask_correspondence(identity_vectors(membership, sizes, float(s))) for s in levels])


def contrastive_loss_masks(features: Tensor, membership: Tensor, sizes: Tensor, levels: list[float],
                           gates: list[Tensor | None]) -> Tensor:
    """L_corr straight from mask membership [P, N] and sizes [N]: level k has value ``levels[k]`` and gate
    ``gates[k]`` ([d] or None). The same value as :func:`contrastive_loss` on the stacked Corr_m, one [P, P] level at
    a time (Corr_m is built without gradient)."""
    if len(levels) == 0:
        raise ValueError("the contrastive loss needs at least one scale level")
    if len(gates) != len(levels):
        raise ValueError(f"{len(levels)} levels but {len(gates)} gates")
    p = features.shape[0]
    total = features.new_zeros(())
    for level, gate in zip(levels, gates):
        with torch.no_grad():
            corr = mask_correspondence(identity_vectors(membership, sizes, float(level)))
        total = total + _level_term(features, corr, gate)
    return total / (len(levels) * p * p)
