"""The paper's tracking path: the MASt3R network and MASt3R-SLAM's matching, tracking and backend (see README.md)."""

from __future__ import annotations

from .frontend import Mast3rFrontend
from .model import CheckpointMismatchError, Mast3rArchitecture, Mast3rNet, load_mast3r, save_mast3r_checkpoint

__all__ = [
    "CheckpointMismatchError",
    "Mast3rArchitecture",
    "Mast3rFrontend",
    "Mast3rNet",
    "load_mast3r",
    "save_mast3r_checkpoint",
]
