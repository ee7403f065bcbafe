"""Tracking frontends behind one protocol (see :mod:`omgs_engine.tracking.base`)."""

from __future__ import annotations

from pathlib import Path

from ..camera import Intrinsics
from ..config import OmgsConfig
from .base import Frontend, Keyframe, TrackResult, TrackStatus

__all__ = ["Frontend", "Keyframe", "TrackResult", "TrackStatus", "make_frontend", "mast3r_checkpoint"]


def mast3r_checkpoint(cfg: OmgsConfig) -> Path:
    """The MASt3R checkpoint file the config names; ValueError when it names none, FileNotFoundError when absent."""
    ckpt = cfg.resolve_weight(cfg.tracking.mast3r.checkpoint)
    if ckpt is None:
        raise ValueError("tracking.frontend='mast3r' needs tracking.mast3r.checkpoint (the MASt3R .pth file); "
                         "see `omgs weights`")
    if not ckpt.is_file():
        raise FileNotFoundError(f"MASt3R checkpoint not found: {ckpt} (see `omgs weights` for where it goes)")
    return ckpt


def make_frontend(cfg: OmgsConfig, intrinsics: Intrinsics, device: str = "cpu") -> Frontend:
    """Build the frontend selected by ``cfg.tracking.frontend`` for a camera with ``intrinsics``."""
    if cfg.tracking.frontend == "classical":
        from .classical.frontend import ClassicalFrontend

        return ClassicalFrontend(cfg.tracking.classical, intrinsics, background_nice=cfg.system.insert_nice)
    if cfg.tracking.frontend == "mast3r":
        from .mast3r.frontend import Mast3rFrontend

        return Mast3rFrontend(cfg.tracking.mast3r, intrinsics, mast3r_checkpoint(cfg), device=device)
    raise ValueError(f"unknown tracking frontend {cfg.tracking.frontend!r}")
