"""Model weights registry (placeholder until the registry lands): where omgs looks for weights."""

from __future__ import annotations

import os
from pathlib import Path


def resolve_weights_dir(explicit: str | None = None) -> Path:
    """``explicit`` (``--weights-dir``), else env ``OMGS_WEIGHTS_DIR``, else the config default ``weights_dir``."""
    if explicit:
        return Path(explicit).expanduser()
    env = os.environ.get("OMGS_WEIGHTS_DIR")
    if env:
        return Path(env).expanduser()
    from .config import OmgsConfig

    return Path(OmgsConfig().weights_dir).expanduser()
