"""Tiny random CLIP and SigLIP written in the official formats (``make_tiny_clip`` / ``make_tiny_siglip`` in the
tests' conftest) and loaded through the real loaders."""

import numpy as np
import pytest
import torch

from omgs_engine.config import SemanticsConfig
from omgs_engine.semantics.encoders import ClipEncoder, ImageTextEncoder, SiglipEncoder, load_encoder, region_crops


def _masks():
    m = np.zeros((3, 30, 40), dtype=bool)
    m[0, :10, :10] = True
    m[1, 5:, 20:] = True
    m[2, 12:14, 3:30] = True
    return m


@pytest.mark.parametrize("kind", ["clip", "siglip"])
def test_tiny_model_through_load_encoder(tmp_path, rng, kind, make_tiny_clip, make_tiny_siglip):
    path = (make_tiny_clip if kind == "clip" else make_tiny_siglip)(tmp_path / kind)
    enc, reason = load_encoder(SemanticsConfig(encoder=kind, encoder_path=str(path)))
    assert isinstance(enc, ClipEncoder if kind == "clip" else SiglipEncoder)
    assert isinstance(enc, ImageTextEncoder) and kind in reason
    image = (rng.random((30, 40, 3)) * 255).astype(np.uint8)
    emb = enc.encode_image_regions(image, _masks())
    assert emb.shape == (3, enc.dim)
    assert torch.allclose(emb.norm(dim=-1), torch.ones(3), atol=1e-5)
    assert not torch.allclose(emb[0], emb[1])  # different regions, different embeddings
    txt = enc.encode_text(["chair", "a table"])
    assert txt.shape == (2, enc.dim) and torch.allclose(txt.norm(dim=-1), torch.ones(2), atol=1e-5)
    # the same text twice gives the same embedding (padding does not leak in)
    assert torch.allclose(enc.encode_text(["chair"])[0], txt[0], atol=1e-5)
    # relative paths resolve against the weights folder
    enc2, _ = load_encoder(SemanticsConfig(encoder=kind, encoder_path=kind), weights_root=tmp_path)
    assert enc2.dim == enc.dim


def test_no_encoder_gives_a_reason_and_missing_folder_raises(tmp_path):
    enc, reason = load_encoder(SemanticsConfig())
    assert enc is None and "encoder" in reason and "text queries" in reason
    with pytest.raises(FileNotFoundError):
        load_encoder(SemanticsConfig(encoder="clip", encoder_path=str(tmp_path / "nothing")))


def test_region_crops_mask_out_the_background():
    image = np.full((10, 10, 3), 255, dtype=np.uint8)
    m = np.zeros((1, 10, 10), dtype=bool)
    m[0, 2:4, 2:8] = True  # a 2 x 6 strip: padded to 6 x 6 with the fill colour
    crops = region_crops(image, m, size=6, mean=(0.0, 0.0, 0.0), margin=0.0)
    assert crops.shape == (1, 3, 6, 6)
    assert torch.allclose(crops[0, :, 2:4, :], torch.ones(3, 2, 6), atol=1e-5)
    assert torch.allclose(crops[0, :, :2, :], torch.zeros(3, 2, 6))
