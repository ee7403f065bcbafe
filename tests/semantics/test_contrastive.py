"""L_corr on two or three pixels, with answers worked out by hand."""

import pytest
import torch

from omgs_engine.semantics.contrastive import contrastive_loss, multiscale_correspondence


def test_same_mask_identical_features_gives_minus_one():
    # all four pairs correspond (weight -1) and have cosine 1: (-4) / (1 * 2^2) = -1
    f = torch.tensor([[1.0, 0.0], [2.0, 0.0]])  # normalised inside: both (1, 0)
    corr = torch.ones(1, 2, 2)
    assert contrastive_loss(f, corr).item() == pytest.approx(-1.0)


def test_different_masks_by_hand():
    # cos(p1, p2) = 0.6. Diagonal pairs correspond: -1 * 1 twice; off-diagonal pairs do not: +1 * 0.6 twice.
    # (-2 + 1.2) / 4 = -0.2
    f = torch.tensor([[1.0, 0.0], [0.6, 0.8]])
    corr = torch.eye(2)[None]
    assert contrastive_loss(f, corr).item() == pytest.approx(-0.2)
    # opposite features: max(<F1, F2>, 0) = 0 for the off-diagonal pairs: -2 / 4
    g = torch.tensor([[1.0, 0.0], [-1.0, 0.0]])
    assert contrastive_loss(g, corr).item() == pytest.approx(-0.5)


def test_levels_are_averaged():
    # level 1 as above (-0.2); level 2 says both pixels correspond: (-2 - 1.2) / 4 = -0.8. Mean over S = 2: -0.5
    f = torch.tensor([[1.0, 0.0], [0.6, 0.8]])
    corr = torch.stack([torch.eye(2), torch.ones(2, 2)])
    assert contrastive_loss(f, corr).item() == pytest.approx(-0.5)


def test_gradient_pulls_corresponding_and_pushes_others():
    f = torch.tensor([[1.0, 0.0], [0.6, 0.8]], requires_grad=True)
    for corr, sign in ((torch.ones(1, 2, 2), +1), (torch.eye(2)[None], -1)):
        f.grad = None
        contrastive_loss(f, corr).backward()
        with torch.no_grad():
            g = f - 0.1 * f.grad
            cos_after = torch.nn.functional.cosine_similarity(g[0], g[1], dim=0)
        assert sign * (cos_after.item() - 0.6) > 0


def test_multiscale_correspondence_stacks_levels():
    membership = torch.tensor([[1, 1], [1, 1], [0, 1]], dtype=torch.bool)  # A = {p0, p1} size 1, B = all, size 3
    corr = multiscale_correspondence(membership, torch.tensor([1.0, 3.0]), [1.0, 3.0])
    assert corr.shape == (2, 3, 3)
    assert corr[0].tolist() == [[1, 1, 0], [1, 1, 0], [0, 0, 1]]
    assert corr[1].tolist() == [[1, 1, 1], [1, 1, 1], [1, 1, 1]]


def test_bad_shapes():
    with pytest.raises(ValueError):
        contrastive_loss(torch.ones(3, 2), torch.ones(1, 2, 2))
