"""Where a session's engine runs: one small interface, two implementations.

A :class:`Placement` makes a session's engine (new, or restored from a checkpoint folder) and can say at create time
whether it ever could (the resources a session's config needs). What it returns follows ``SlamSystem``'s API (push,
status, render, query_*, trajectory, export_ply, checkpoint, wait_idle, finish, close), so :class:`~.session.Session`
does not care where the engine lives.

- :class:`LocalPlacement` (``--engine local``, the default): the ``SlamSystem`` in this server process, driven by
  the session's own worker thread (as before).
- :class:`~.engine_ray.RayPlacement` (``--engine ray``): the ``SlamSystem`` in a Ray actor anywhere on the cluster.
  When the actor or its node dies, every call on it raises :class:`EngineLost`; the session then makes a new engine
  from the last checkpoint plus the frame log (the restore-after-restart path) and carries on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from omgs_engine.config import OmgsConfig

from .errors import ApiError
from .settings import ServerSettings


class EngineLost(ApiError):
    """The process (or node) holding a session's engine is gone; the session restores it. A reader that meets this
    answers 409 ``session_not_ready`` (retry in a moment), as during a restore after a restart."""

    def __init__(self, message: str):
        super().__init__(409, "session_not_ready", f"session is restoring: {message}")


class Placement(Protocol):
    name: str

    def check(self, cfg: OmgsConfig, device: str) -> None:
        """Raise :class:`ApiError` now (fast) when a session with this config cannot get an engine."""

    def create(self, session_id: str, cfg: OmgsConfig, device: str, checkpoint: Path | None = None) -> Any:
        """A new engine, or one restored from ``checkpoint`` (a folder written by its ``checkpoint``)."""

    def close(self) -> None:
        """Release what the placement holds (the Ray connection); engines are closed by their sessions."""


class LocalPlacement:
    """The engine in this process."""

    name = "local"

    def check(self, cfg: OmgsConfig, device: str) -> None:
        return None  # the engine's own construction says what is wrong, as before

    def create(self, session_id: str, cfg: OmgsConfig, device: str, checkpoint: Path | None = None):
        from omgs_engine import system

        if checkpoint is not None:
            return system.SlamSystem.restore(checkpoint, cfg, device=device)
        return system.SlamSystem(cfg, device=device)

    def close(self) -> None:
        return None


def needs_gpu(cfg: OmgsConfig, device: str) -> bool:
    """Whether a session's engine needs a CUDA device: the server's device, or a CUDA-only backend in its config."""
    return device == "cuda" or cfg.mapping.device == "cuda" or cfg.mapping.renderer == "gsplat"


def make_placement(settings: ServerSettings) -> Placement:
    if settings.engine == "ray":
        from .engine_ray import RayPlacement

        return RayPlacement(settings)
    return LocalPlacement()
