"""Checkpoints of a running system: save the whole state, restore a system that resumes from it."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ..camera import Intrinsics
from ..config import OmgsConfig
from ..state_io import load_state, save_state
from ..tracking import make_frontend
from ..tracking.base import TrackStatus

if TYPE_CHECKING:
    from .slam import SlamSystem


class Checkpoints:
    """:meth:`checkpoint` / :meth:`restore` of :class:`~omgs_engine.system.SlamSystem` (mixed into it)."""

    def checkpoint(self, directory: str | Path) -> None:
        """Save the whole state (map, mapper, semantics, frontend, counters) so :meth:`restore` can resume.

        Waits until the workers are idle so the checkpoint is consistent; writes each file atomically.
        """
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.wait_idle()
        self._raise_worker_errors()
        with self._map_lock:
            meta = {
                "config": self.cfg.model_dump(),
                "counters": self.counters,
                "dropped": self.dropped,
                "backpressure": self.backpressure,
                "state": self._state,
                "frames_since_map": self._frames_since_map,
                "last_status": None if self._last_status is None else self._last_status.value,
                "input_intrinsics": None if self._input_intrinsics is None else self._input_intrinsics.to_dict(),
                "track_intrinsics": None if self._track_intrinsics is None else self._track_intrinsics.to_dict(),
            }
            save_state(d, "system", meta)
            save_state(d, "mapper", self._mapper.state_dict())
            if self._frontend is not None:
                save_state(d, "frontend", self._frontend.state_dict())
            if self._semantics is not None:
                save_state(d, "semantics", self._semantics.state_dict())
            save_state(d, "device", self._answers.state_dict())  # device priors: the alignment to its world

    @classmethod
    def restore(cls, directory: str | Path, cfg: OmgsConfig | None = None, device: str = "cpu") -> SlamSystem:
        d = Path(directory)
        meta = load_state(d, "system")
        cfg = cfg or OmgsConfig.model_validate(meta["config"])
        system = cls(cfg, device=device)
        system.counters.update(meta["counters"])
        system.dropped.update(meta["dropped"])
        system.backpressure.update(meta.get("backpressure", {}))  # absent in checkpoints older than the counters
        system._state = meta["state"]
        system._frames_since_map = meta["frames_since_map"]
        system._last_status = None if meta["last_status"] is None else TrackStatus(meta["last_status"])
        if meta["input_intrinsics"] is not None:
            system._input_intrinsics = Intrinsics.from_dict(meta["input_intrinsics"])
            system._track_intrinsics = Intrinsics.from_dict(meta["track_intrinsics"])
        with system._map_lock:
            system._mapper.load_state_dict(load_state(d, "mapper"))
            if (d / "frontend.json").is_file():
                system._frontend = make_frontend(cfg, system._track_intrinsics, device=system.device)
                system._frontend.load_state_dict(load_state(d, "frontend"))
            if system._semantics is not None and (d / "semantics.json").is_file():
                system._semantics.load_state_dict(load_state(d, "semantics"))
        if (d / "device.json").is_file():  # absent in checkpoints older than device priors' state
            system._answers.load_state_dict(load_state(d, "device"))
        return system
