"""Shared fixtures: the real TUM sequence from ../shared/data, CPU device, deterministic seeds."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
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


@pytest.fixture
def tum_rpy_path() -> Path:
    if not (TUM_RPY / "rgb.txt").is_file():
        pytest.skip(f"shared TUM sequence not found at {TUM_RPY}")
    return TUM_RPY


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
