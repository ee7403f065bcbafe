"""Shared fixtures: the real TUM sequence from ../shared/data, CPU device, deterministic seeds."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "scripts") not in sys.path:  # the tests use the scripts' shared helpers (scripts/script_support.py)
    sys.path.append(str(REPO / "scripts"))
SHARED_DATA = Path(os.environ.get("OMGS_SHARED_DATA", REPO.parent / "shared" / "data"))
TUM_RPY = SHARED_DATA / "tum_fr1_rpy_200"


def _has_cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except Exception:
        return False


def pytest_collection_modifyitems(config, items):
    if _has_cuda():
        return
    skip = pytest.mark.skip(reason="needs CUDA")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


def in_ci() -> bool:
    """True under CI (``CI`` set to true / 1 / yes, as CI services and ``.ci/run`` do)."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def require_shared_data(path: Path = SHARED_DATA, what: str = "the shared data") -> Path:
    """``path`` under ``../shared/data``, or the test stops: it FAILS under CI (where the data is provided, so its
    absence is a broken setup, not a reason to pass), and skips elsewhere. Every test that reads the shared data
    goes through this (directly or through the fixtures below)."""
    if not path.exists():
        msg = f"{what} not found at {path} (set OMGS_SHARED_DATA to the folder holding tum_fr1_rpy_200)"
        if in_ci():
            pytest.fail(f"CI: {msg}", pytrace=False)
        pytest.skip(msg)
    return path


@pytest.fixture
def shared_data() -> Path:
    """The shared data folder (``../shared/data``, or ``$OMGS_SHARED_DATA``); see :func:`require_shared_data`."""
    return require_shared_data()


@pytest.fixture
def tum_rpy_path() -> Path:
    require_shared_data(TUM_RPY / "rgb.txt", "the shared TUM sequence")
    return TUM_RPY


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


# tiny random image-text models in the official transformers format (weights cannot be downloaded here)
TINY_VISION = {"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
               "image_size": 32, "patch_size": 8}


def build_tiny_clip(path: Path) -> Path:
    """A tiny random CLIP (letters as tokens) saved in the transformers format at ``path``."""
    import string

    import torch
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
    CLIPModel(CLIPConfig(text_config=text, vision_config=TINY_VISION, projection_dim=12)).save_pretrained(str(path))
    tok.save_pretrained(str(path))
    return path


def build_tiny_siglip(path: Path) -> Path:
    """A tiny random SigLIP (a small SentencePiece vocabulary) saved in the transformers format at ``path``."""
    pytest.importorskip("sentencepiece")
    import io

    import sentencepiece as spm
    import torch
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
    SiglipModel(SiglipConfig(text_config=text, vision_config=TINY_VISION)).save_pretrained(str(path))
    tok.save_pretrained(str(path))
    return path


@pytest.fixture(scope="session")
def make_tiny_clip():
    return build_tiny_clip


@pytest.fixture
def make_tiny_siglip():
    return build_tiny_siglip
