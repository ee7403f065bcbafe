"""``--engine ray``: each session's ``SlamSystem`` in a Ray actor, placed by Ray on any node with room.

The front (this server) keeps everything durable: the frame log, the answers and the checkpoints stay in its data
directory, and it alone writes them. An actor holds only the engine's memory. So a node can die at any moment and
cost nothing acknowledged: the front makes a new actor wherever Ray finds room and restores it from the last
checkpoint plus the frames logged after it (the same path as a restore after a server restart).

Checkpoints travel through Ray's object store, not a shared filesystem: ``checkpoint`` on the actor writes the
engine's files into a temporary folder on its node and returns their bytes; the front writes them into the session's
``checkpoints/`` (atomic rename, as for a local engine). A restore sends the bytes the other way. No node but the
front's needs the data directory, and no shared volume has to be set up or trusted for durability. The price is the
checkpoint's size over the network every ``OMGS_CHECKPOINT_EVERY`` frames and on a restore (a CPU-default map is a few
MB; see docs/ray.md).

Frames are decoded and checked on the front (the front owns validation and the wire contract); the actor gets the
decoded ``Frame``.
"""

from __future__ import annotations

import gc
import importlib
import logging
import os
import shutil
import signal
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from omgs_engine.config import OmgsConfig

from .errors import ApiError
from .placement import EngineLost, needs_gpu
from .settings import ServerSettings

log = logging.getLogger("omgs.server.ray")

#: threads of an actor: one engine call that changes it at a time comes from the session's worker, the rest are
#: readers (status, render, query, export, trajectory) that run beside it, as on a local engine
ACTOR_CONCURRENCY = 8


def _read_folder(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _write_folder(d: Path, files: dict[str, bytes]) -> None:
    d.mkdir(parents=True, exist_ok=True)
    for rel, data in files.items():
        p = (d / rel).resolve()
        if d.resolve() not in p.parents:
            raise ValueError(f"checkpoint file {rel!r} escapes its folder")
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)


# the keys of TrackResult.info that the front puts into a pose answer
ANSWER_INFO = ("provisional", "pose_source", "device_pose", "device_pose_reason")


@dataclass
class PushResult:
    """What the front needs of a ``TrackResult`` (which holds the new keyframe, with its locks: not sent back)."""

    index: int
    timestamp: float
    T_wc: np.ndarray | None
    status: Any  # TrackStatus
    is_keyframe: bool
    info: dict = field(default_factory=dict)  # provisional flag, pose source, device prior verdict (picklable)


class EngineActor:
    """Runs on a Ray worker: one session's ``SlamSystem`` (made with ``ray.remote(EngineActor)``)."""

    def __init__(self, cfg: dict, device: str, checkpoint: dict[str, bytes] | None = None):
        from omgs_engine.system import SlamSystem

        config = OmgsConfig.model_validate(cfg)
        if checkpoint is None:
            self.system = SlamSystem(config, device=device)
        else:
            with tempfile.TemporaryDirectory(prefix="omgs-restore-") as tmp:
                _write_folder(Path(tmp), checkpoint)
                self.system = SlamSystem.restore(tmp, config, device=device)
        # as the server does for its own engines (session.py): the engine's modules out of the cyclic collector's
        # reach, or its full collections stop the tracking thread for 100-230 ms
        gc.freeze()

    def ready(self) -> dict[str, Any]:
        import socket

        return {"pid": os.getpid(), "node": socket.gethostname()}

    def call(self, name: str, *args, **kwargs):
        return getattr(self.system, name)(*args, **kwargs)

    def describe(self, name: str) -> tuple[str, Any]:
        """("method", None) or ("value", the attribute's value now): for the front's handle."""
        value = getattr(self.system, name)
        return ("method", None) if callable(value) else ("value", value)

    def push(self, frame) -> PushResult:
        r = self.system.push(frame)
        info = {k: r.info[k] for k in ANSWER_INFO if k in r.info}  # not the keyframes (locks: not picklable)
        return PushResult(r.index, r.timestamp, r.T_wc, r.status, r.is_keyframe, info)

    def checkpoint(self) -> dict[str, bytes]:
        tmp = Path(tempfile.mkdtemp(prefix="omgs-ckpt-"))
        try:
            self.system.checkpoint(tmp / "c")
            return _read_folder(tmp / "c")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def export_ply(self) -> bytes:
        with tempfile.TemporaryDirectory(prefix="omgs-export-") as tmp:
            path = Path(tmp) / "map.ply"
            self.system.export_ply(path)
            return path.read_bytes()


class RemoteEngine:
    """The front's handle on an :class:`EngineActor`, with ``SlamSystem``'s API. Every call blocks until the actor
    answers; the engine's own exceptions come back as they were raised (ValueError, TextQueryUnavailable, ...); a dead
    actor or node raises :class:`EngineLost`."""

    def __init__(self, actor, info: dict[str, Any]):
        self.actor = actor
        self.pid: int = info["pid"]
        self.node: str = info["node"]
        self.lost = False
        self.on_lost = None  # set by the session: called (once) when a call finds the actor dead

    def _get(self, ref, timeout: float | None = None):
        import ray
        from ray.exceptions import RayActorError, RayTaskError

        try:
            return ray.get(ref, timeout=timeout)
        except RayActorError as exc:
            first, self.lost = not self.lost, True
            if first and self.on_lost is not None:
                self.on_lost()
            raise EngineLost(f"the engine's Ray actor died ({type(exc).__name__})") from None
        except RayTaskError as exc:  # the engine raised: give the caller the engine's own exception
            cause = getattr(exc, "cause", None)
            if isinstance(cause, Exception):
                raise cause from None
            raise

    def _call(self, name: str, *args, **kwargs):
        return self._get(self.actor.call.remote(name, *args, **kwargs))

    # the SlamSystem API the server uses (anything else goes through __getattr__)
    def push(self, frame) -> PushResult:
        return self._get(self.actor.push.remote(frame))

    def status(self) -> dict[str, Any]:
        return self._call("status")

    def wait_idle(self, timeout: float | None = None) -> bool:
        return self._call("wait_idle", timeout)

    def finish(self, *args, **kwargs):
        return self._call("finish", *args, **kwargs)

    def trajectory(self):
        return self._call("trajectory")

    def checkpoint(self, directory: str | Path) -> None:
        _write_folder(Path(directory), self._get(self.actor.checkpoint.remote()))

    def export_ply(self, path: str | Path) -> None:
        Path(path).write_bytes(self._get(self.actor.export_ply.remote()))

    def __getattr__(self, name: str):
        """Any other attribute of the engine: a method (remembered) or a property's value now."""
        if name.startswith("_") or name in ("actor", "on_lost", "lost", "pid", "node"):
            raise AttributeError(name)
        kind, value = self._get(self.actor.describe.remote(name))  # the engine's AttributeError comes back as is
        if kind == "value":
            return value

        def method(*args, **kwargs):
            return self._call(name, *args, **kwargs)

        self.__dict__[name] = method
        return method

    def close(self) -> None:
        """Stop the engine's threads, then end the actor (its resources go back to the cluster)."""
        try:
            if not self.lost:
                self._get(self.actor.call.remote("close"), timeout=60)
        except Exception as exc:
            log.warning("engine actor close: %s: %s", type(exc).__name__, exc)
        finally:
            self.kill()

    def kill(self) -> None:
        import ray

        try:
            ray.kill(self.actor, no_restart=True)
        except Exception as exc:  # already gone
            log.debug("engine actor kill: %s", exc)


class RayPlacement:
    """Engines as Ray actors on the cluster at ``settings.ray_address``."""

    name = "ray"

    def __init__(self, settings: ServerSettings):
        import ray

        self.settings = settings
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"namespace": "omgs", "ignore_reinit_error": True, "log_to_driver": True}
            if settings.ray_address:
                kwargs["address"] = settings.ray_address
            else:  # a Ray instance of this server's own, on this machine (one node: for trying it out)
                kwargs.update(address="local", include_dashboard=False)
            handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
            ray.init(**kwargs)
            if threading.current_thread() is threading.main_thread():
                # ray.init puts its own SIGTERM handler (exit at once) over the server's graceful shutdown, which
                # closes the sessions (their engines, their stores): give the server's back
                for sig, h in handlers.items():
                    if h is not None:
                        signal.signal(sig, h)
        self._actor_cls = ray.remote(EngineActor)
        # the front's routes use the engine's error types and pose helpers (omgs_engine.system, .lie: torch):
        # imported now, not by the first request after a start (seconds, on a busy machine)
        for module in ("omgs_engine.lie", "omgs_engine.system"):
            importlib.import_module(module)
        total = ray.cluster_resources()
        log.info("engine placement: Ray cluster %s, resources %s", ray.get_runtime_context().gcs_address,
                 {k: v for k, v in total.items() if k in ("CPU", "GPU", "memory")})

    def resources(self, cfg: OmgsConfig, device: str) -> dict[str, float]:
        """What an actor of a session with this config asks Ray for."""
        s = self.settings
        gpus = s.ray_num_gpus if s.ray_num_gpus is not None else (1.0 if needs_gpu(cfg, device) else 0.0)
        return {"CPU": s.ray_num_cpus, "GPU": gpus}

    def check(self, cfg: OmgsConfig, device: str) -> None:
        """Fast refusal of what the cluster cannot give: never (its total lacks it) or not now (all taken)."""
        import ray

        need = {k: v for k, v in self.resources(cfg, device).items() if v > 0}
        total, free = ray.cluster_resources(), ray.available_resources()
        short = {k: v for k, v in need.items() if total.get(k, 0.0) < v}
        if short:
            what = ", ".join(f"{v:g} {k}" for k, v in short.items())
            have = ", ".join(f"{k} {total.get(k, 0.0):g}" for k in need)
            raise ApiError(422, "invalid_config", f"this session's engine needs {what} but the Ray cluster has "
                           f"none that large (cluster total: {have}); "
                           + ("run the session on CPU (device cpu, mapping.renderer torch) or add a GPU node"
                              if "GPU" in short else "lower OMGS_RAY_NUM_CPUS or add a bigger node"))
        busy = {k: v for k, v in need.items() if free.get(k, 0.0) < v}
        if busy:
            have = ", ".join(f"{k} {free.get(k, 0.0):g} of {total.get(k, 0.0):g}" for k in busy)
            raise ApiError(503, "too_many_sessions", f"the Ray cluster has no room for another engine now (free: "
                           f"{have}); delete a session, add a node or retry later", headers={"Retry-After": "30"})

    def create(self, session_id: str, cfg: OmgsConfig, device: str, checkpoint: Path | None = None) -> RemoteEngine:
        import ray
        from ray.exceptions import GetTimeoutError

        res = self.resources(cfg, device)
        files = _read_folder(checkpoint) if checkpoint is not None else None
        actor = self._actor_cls.options(num_cpus=res["CPU"], num_gpus=res["GPU"], max_restarts=0,
                                        max_concurrency=ACTOR_CONCURRENCY,
                                        name=f"omgs-engine-{session_id[:16]}-{os.urandom(3).hex()}").remote(
            cfg.model_dump(mode="json"), "cuda" if res["GPU"] > 0 and device == "auto" else device, files)
        try:
            info = ray.get(actor.ready.remote(), timeout=self.settings.ray_start_timeout)
        except GetTimeoutError:
            ray.kill(actor, no_restart=True)
            raise RuntimeError(f"no Ray worker took the engine within {self.settings.ray_start_timeout:g} s "
                               f"(asked for {res}); see `ray status`") from None
        except ray.exceptions.RayActorError as exc:
            cause = getattr(exc, "cause", None) or getattr(exc, "error_msg", "") or exc
            if isinstance(cause, ray.exceptions.RayTaskError):
                cause = cause.cause
            if isinstance(cause, Exception) and not isinstance(cause, ray.exceptions.RayError):
                raise cause from None  # the engine's constructor raised (a bad checkpoint, a bad config)
            raise EngineLost(f"the engine's Ray actor died while starting ({type(exc).__name__})") from None
        log.info("session %s: engine actor pid %s on %s (%s)", session_id, info["pid"], info["node"], res)
        return RemoteEngine(actor, info)

    def close(self) -> None:
        return None  # the Ray connection ends with the process; actors are owned by it and end with it
