"""Tiny random CLIP and SigLIP written in the official formats and loaded through the real loaders."""

import io
import string

import numpy as np
import pytest
import torch

from omgs_engine.config import SemanticsConfig
from omgs_engine.semantics.encoders import ClipEncoder, ImageTextEncoder, SiglipEncoder, load_encoder, region_crops

VISION = {"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
          "image_size": 32, "patch_size": 8}


def _tiny_clip(path):
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for ch in string.ascii_lowercase:  # single letters, as word pieces and word ends; no merges
        vocab[ch] = len(vocab)
        vocab[ch + "</w>"] = len(vocab)
    tok = CLIPTokenizer(vocab=vocab, merges=[])
    text = {"vocab_size": len(vocab), "hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
            "num_attention_heads": 2, "max_position_embeddings": 32, "bos_token_id": 0, "eos_token_id": 1,
            "pad_token_id": 1}
    torch.manual_seed(0)
    CLIPModel(CLIPConfig(text_config=text, vision_config=VISION, projection_dim=12)).save_pretrained(str(path))
    tok.save_pretrained(str(path))
    return path


def _tiny_siglip(path):
    pytest.importorskip("sentencepiece")
    import sentencepiece as spm
    from transformers import SiglipConfig, SiglipModel, SiglipTokenizer

    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(["a chair on the floor", "the cat sat", "a table and a lamp"] * 20), model_writer=buf,
        vocab_size=24, model_type="unigram", hard_vocab_limit=False, character_coverage=1.0, pad_id=0, eos_id=1,
        unk_id=2, bos_id=-1, minloglevel=2)
    path.mkdir(parents=True)
    (path / "spiece.model").write_bytes(buf.getvalue())
    tok = SiglipTokenizer(vocab_file=str(path / "spiece.model"), model_max_length=8)
    text = {"vocab_size": 32, "hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
            "num_attention_heads": 2, "max_position_embeddings": 8, "bos_token_id": None, "eos_token_id": 1,
            "pad_token_id": 0}
    torch.manual_seed(0)
    SiglipModel(SiglipConfig(text_config=text, vision_config=VISION)).save_pretrained(str(path))
    tok.save_pretrained(str(path))
    return path


def _masks():
    m = np.zeros((3, 30, 40), dtype=bool)
    m[0, :10, :10] = True
    m[1, 5:, 20:] = True
    m[2, 12:14, 3:30] = True
    return m


@pytest.mark.parametrize("kind", ["clip", "siglip"])
def test_tiny_model_through_load_encoder(tmp_path, rng, kind):
    path = (_tiny_clip if kind == "clip" else _tiny_siglip)(tmp_path / kind)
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
