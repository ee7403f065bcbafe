"""A mapping session: one SlamSystem, its on-disk store, and the single worker thread that feeds it.

Every engine call that changes the session (restore, push, checkpoint, finish, close) and every durable write of a
frame runs on the session's own worker thread, one at a time, in submission order; the event loop never blocks on
them. Readers (render, query, export, trajectory) run on the default thread pool against the engine's snapshots.

Where the engine runs is the :mod:`~.placement`'s business (this process, or a Ray actor). When the engine's process
dies (``EngineLost``), the session makes a new engine from its last checkpoint plus the frame log, on its worker, as
after a restart: its state is ``restoring`` meanwhile, and frames queued behind are answered in order after it.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from omgs_client import protocol as P
from pydantic import ValidationError

from omgs_engine.camera import Intrinsics
from omgs_engine.config import OmgsConfig
from omgs_engine.frame import Frame

from . import faults
from .images import ImageError, decode_rgb
from .placement import EngineLost, LocalPlacement, Placement
from .priority import LiveFirst
from .settings import ServerSettings
from .store import SessionStore, StorageError

log = logging.getLogger("omgs.server.session")

#: restores tried in a row when the engine keeps dying (each one makes a new engine); then the session fails
RESTORE_TRIES = 3


class FrameError(Exception):
    """A frame is answered with ``ErrorAnswer(code, message)``; the session goes on."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code, self.message = code, message


@dataclass
class Answer:
    """An answer ready to send: its kind, the msgpack bytes, and when its frame arrived (monotonic)."""

    seq: int | None
    kind: str
    data: bytes
    received: float | None = None
    push_seconds: float | None = None  # time inside SlamSystem.push (pose answers)


def pack(msg: P.BaseModel) -> bytes:
    return msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True)


def error_answer(seq: int | None, code: str, message: str) -> Answer:
    return Answer(seq, "error", pack(P.ErrorAnswer(seq=seq, code=code, message=message)))


def storage_error_answer(seq: int | None, exc: BaseException, received: float | None = None) -> Answer:
    """The answer to a frame whose storing failed: not acknowledged, its seq may be sent again."""
    ans = error_answer(seq, "storage_error", f"the server could not store this frame ({exc}); it is not "
                       "acknowledged: send the same seq again later")
    ans.received = received
    return ans


SEQ_MAX = 2**62  # FrameMessage.seq's upper bound
ASPECT_TOLERANCE = 0.02  # a resize that rounds one side (1296x968 -> 320x239) stays well inside


def frame_intrinsics(k: list[float] | None, width: int, height: int, default: P.Intrinsics | None) -> Intrinsics:
    """The intrinsics of a ``width x height`` frame: its own ``[fx, fy, cx, cy]``, else the session's, scaled."""
    if k is not None:
        if len(k) != 4 or not all(isinstance(v, float) and math.isfinite(v) for v in k):
            raise FrameError("invalid_intrinsics", f"intrinsics must be 4 finite numbers [fx, fy, cx, cy], got {k}")
        if not (-0.5 <= k[2] <= width - 0.5 and -0.5 <= k[3] <= height - 0.5):
            raise FrameError("invalid_intrinsics", f"principal point ({k[2]:g}, {k[3]:g}) is outside the "
                             f"{width}x{height} image")
        try:
            return Intrinsics(k[0], k[1], k[2], k[3], width, height)
        except ValueError as exc:
            raise FrameError("invalid_intrinsics", str(exc)) from None
    if default is None:
        raise FrameError("intrinsics_required", "the frame has no intrinsics and the session was created without "
                         "any: send 'intrinsics': [fx, fy, cx, cy] with the frame or at session creation")
    K = Intrinsics(default.fx, default.fy, default.cx, default.cy, default.width, default.height)
    if (K.width, K.height) == (width, height):
        return K
    if abs((width / height) / (K.width / K.height) - 1.0) > ASPECT_TOLERANCE:
        # scaling would stretch fx and fy apart: a cropped or rotated frame is another camera model
        raise FrameError("intrinsics_mismatch", f"image is {width}x{height} but the session's intrinsics are for "
                         f"{K.width}x{K.height}, another aspect ratio: send this frame's own 'intrinsics' (a "
                         "rotated frame, e.g. a JPEG whose EXIF orientation turns it, needs rotated intrinsics)")
    return K.scaled(width, height)



def _freeze_startup_objects() -> None:
    """Move every object alive now (the engine's modules: torch, OpenCV, transformers... some 300k) out of the cyclic
    garbage collector's reach. A full collection then scans only what the sessions made since, instead of stopping
    every thread for 100-230 ms (measured: the tail of the live pose latency). Objects stay freed by reference
    counting; only cycles among these startup objects would never be collected."""
    gc.freeze()

class Session:
    """State of one session. Mutated only on its worker thread, read from anywhere."""

    def __init__(self, session_id: str, owner: str, store: SessionStore, settings: ServerSettings,
                 cfg: OmgsConfig, device: str, meta: dict[str, Any],
                 on_answer: Callable[[str, Answer], None] | None = None, placement: Placement | None = None,
                 live_first: LiveFirst | None = None):
        self.id = session_id
        self.live_first = live_first or LiveFirst(0.0)  # the server's, shared by its sessions (see priority.py)
        self.placement: Placement = placement or LocalPlacement()
        self.owner = owner
        self.store = store
        self.settings = settings
        self.cfg = cfg
        self.device = device
        self.name: str | None = meta.get("name")
        self.mode: str = meta.get("mode", "upload")
        self.created_at: float = meta.get("created_at", time.time())
        self.intrinsics = P.Intrinsics(**meta["intrinsics"]) if meta.get("intrinsics") else None
        self.first_size: tuple[int, int] | None = tuple(meta["first_size"]) if meta.get("first_size") else None
        self.state: str = "restoring"
        self.error: str | None = None
        self.system = None  # SlamSystem once created / restored
        c = store.counts()
        self.counts = {"pose": c["pose"], "skipped": c["skipped"], "error": c["error"]}
        self.last_answered = c["last_seq"]  # highest seq with a stored answer
        self.last_seen = c["last_seq"]  # highest seq accepted (answered or in flight)
        self.frames_pushed = c["frames_pushed"]
        self._finalized = meta.get("state") == "ready"
        self._on_answer = on_answer
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"omgs-session-{session_id[:6]}")
        self._checkpointed = 0
        self._ckpt_queued = False
        self._next_ckpt_try = 0
        self.stream_lock = threading.Lock()  # one stream at a time
        self._count_lock = threading.Lock()
        self.deleted = False
        self.websocket = None  # the connected stream, if any
        self.latest_frame: tuple[int, float, bytes, list[float] | None] | None = None  # seq, timestamp, image, T_wc
        # storage faults: the last write error (None: writes work), how many writes failed, the seqs answered
        # storage_error (they may come again), whether the engine holds a frame the store lost (rebuild it)
        self.storage_error: str | None = None
        self.storage_failures = 0
        self.retry_seqs: set[int] = set()
        self._resync = False
        self.recovery: dict[str, Any] | None = store.recovery or meta.get("last_recovery")
        if store.recovery:
            try:
                store.set_meta(last_recovery=store.recovery)
            except StorageError:
                log.warning("session %s: could not store its recovery report", session_id)
        self._restore_queued = False
        self.restores = 0  # engines made again after losing one

    # ------------------------------------------------------------------------------------------------ worker

    def submit(self, fn: Callable, *args) -> Future:
        return self._worker.submit(fn, *args)

    def start(self, restore: bool) -> Future:
        """Create the engine (new session) or restore checkpoint + replay (after a restart), on the worker."""
        return self.submit(self._restore if restore else self._create)

    def _new_engine(self, checkpoint=None):
        engine = self.placement.create(self.id, self.cfg, self.device, checkpoint)
        if hasattr(engine, "on_lost"):
            engine.on_lost = lambda: self._engine_lost(engine)
        return engine

    def _create(self) -> None:
        try:
            self.system = self._new_engine()
            self.state = "active"
        except Exception as exc:
            self._fail(f"engine could not start: {type(exc).__name__}: {exc}")
        _freeze_startup_objects()

    def _rebuild_engine(self) -> tuple[int, int]:
        """The engine from the store: the latest whole checkpoint, then the logged frames after it replayed.
        Returns (frames the checkpoint covered, frames replayed); ``self._restored_final`` says whether that
        checkpoint holds the final refinement."""
        self.system = None
        self._restored_final = False
        start = 0
        ck = self.store.latest_checkpoint(max_frames=self.frames_pushed)
        skipped = list(getattr(self.store, "checkpoint_problems", []))
        if ck is not None:
            try:
                self.system = self._new_engine(ck[1])
                start = ck[0]
                self._restored_final = bool(json.loads((ck[1] / "server.json").read_text()).get("final"))
            except EngineLost:
                raise
            except Exception as exc:  # the frame log is the source of truth: replay it all
                log.exception("session %s: checkpoint %s unusable; replaying every stored frame", self.id,
                              ck[1].name)
                skipped.append(f"checkpoint {ck[1].name} not used: {type(exc).__name__}: {exc}")
        if skipped:  # nothing is lost (the log holds every frame): the restore replays more of it
            self.recovery = {**(self.recovery or {}), "checkpoints_skipped": skipped}
        if self.system is None:
            self.system = self._new_engine()
        replayed = 0
        for idx, seq, raw in self.store.frames_from(start):
            msg = P.FrameMessage.model_validate(msgpack.unpackb(raw, raw=False))
            frame = self._to_frame(msg, idx)
            try:
                self.system.push(frame)
            except ValueError as exc:  # was accepted before; the engine state is unchanged
                log.warning("session %s: replayed frame seq %d rejected: %s", self.id, seq, exc)
            replayed += 1
            faults.point("restore_replay")
        self._checkpointed = start
        return start, replayed

    def _restore(self) -> None:
        for attempt in range(1, RESTORE_TRIES + 1):
            try:
                return self._restore_once()
            except EngineLost as exc:
                self._drop_engine()
                log.warning("session %s: engine lost during restore (try %d of %d): %s", self.id, attempt,
                            RESTORE_TRIES, exc.message)
        self._fail(f"restore failed: the engine was lost {RESTORE_TRIES} times in a row")

    def _restore_once(self) -> None:
        t0 = time.monotonic()
        self.system = None
        try:
            start, replayed = self._rebuild_engine()
            if self._finalized and not self._restored_final:
                # finalize stored 'ready' but its final checkpoint was never written (a crash in between): the
                # refinement is run again, so a 'ready' session always holds a refined map
                log.warning("session %s: finalized, but no checkpoint holds the final refinement: running it again",
                            self.id)
                self.state = "finalizing"
                self.system.finish()
                self._checkpointed = -1
                self.checkpoint(force=True)
            self.state = "ready" if self._finalized else "active"
            log.info("session %s restored: checkpoint at frame %d, %d frames replayed in %.1fs", self.id, start,
                     replayed, time.monotonic() - t0)
            if self.recovery:
                log.warning("session %s: storage recovery: %s", self.id, json.dumps(self.recovery))
            _freeze_startup_objects()  # after a restart too, not only for sessions created by this process
        except EngineLost:
            raise
        except Exception as exc:
            log.exception("session %s: restore failed", self.id)
            self._fail(f"restore failed: {type(exc).__name__}: {exc}")

    def _storage_failed(self, seq: int | None, exc: BaseException, received: float | None,
                        engine_has_frame: bool = False) -> Answer:
        """Worker thread: a write failed. Nothing of the frame is stored or acknowledged; the seq may come again."""
        log.error("session %s: storage error on seq %s: %s", self.id, seq, exc)
        self.storage_error = str(exc)
        self.storage_failures += 1
        if seq is not None:
            self.retry_seqs.add(seq)
        if engine_has_frame:  # the engine took a frame the log does not hold: rebuild it once writes work again
            self._resync = True
        return storage_error_answer(seq, exc, received)

    def _storage_check(self) -> None:
        """Worker thread, while writes were failing: raise StorageError unless they work now; then bring the engine
        back in line with the store (if it holds a frame the store lost) and clear the degraded state."""
        self.store.probe()
        if self._resync:
            old = self.system
            try:
                if old is not None:
                    old.close()
            except Exception:  # noqa: BLE001 - the old engine is dropped either way
                log.exception("session %s: engine close failed", self.id)
            start, replayed = self._rebuild_engine()
            self._resync = False
            log.warning("session %s: engine rebuilt from the store after storage errors (checkpoint %d, %d frames "
                        "replayed)", self.id, start, replayed)
        log.warning("session %s: storage works again (%d writes had failed)", self.id, self.storage_failures)
        self.storage_error = None

    def _fail(self, message: str) -> None:
        self.state, self.error = "failed", message

    def _drop_engine(self) -> None:
        engine, self.system = self.system, None
        if engine is not None:
            try:
                engine.close()
            except Exception:
                log.exception("session %s: closing a lost engine failed", self.id)

    def _recover(self, lost) -> None:
        """Worker thread: the engine ``lost`` died; make a new one from the checkpoint + the frame log (unless that
        was done already: a reader and a frame can both have met the same dead engine)."""
        self._restore_queued = False
        if self.system is not lost or self.state == "failed" or self.deleted:
            if self.state == "restoring" and self.system is not None:  # a reader marked it after it was done
                self.state = "ready" if self._finalized else "active"
            return
        t0 = time.monotonic()
        self.state = "restoring"
        log.warning("session %s: engine lost; restoring it from the checkpoint and the frame log", self.id)
        self._drop_engine()
        self._restore()
        self.restores += 1
        log.info("session %s: engine restored after its loss in %.2fs (state %s)", self.id, time.monotonic() - t0,
                 self.state)

    def _engine_lost(self, engine) -> None:
        """Any thread (a reader met a dead engine): status ``restoring`` now, the restore queued on the worker."""
        with self._count_lock:
            if self.system is not engine or self._restore_queued or self.state == "failed" or self.deleted:
                return
            self._restore_queued = True
            self.state = "restoring"
        self.submit(self._recover, engine)

    def _engine_do(self, fn: Callable):
        """Worker thread: ``fn(engine)``; when the engine is lost, restore it and try again on the new one."""
        for _ in range(RESTORE_TRIES):
            engine = self.system
            try:
                return fn(engine)
            except EngineLost:
                self._recover(engine)
                if self.state == "failed":
                    raise FrameError("session_failed", self.error or "session failed") from None
        raise FrameError("session_failed", f"the engine was lost {RESTORE_TRIES} times in a row")

    # ------------------------------------------------------------------------------------------------ frames

    def _to_frame(self, msg: P.FrameMessage, index: int) -> Frame:
        s = self.settings
        try:
            image = decode_rgb(msg.image, s.max_image_bytes, s.max_image_side, s.max_image_pixels)
        except ImageError as exc:
            raise FrameError(exc.code, str(exc)) from None
        h, w = image.shape[:2]
        if self.first_size is not None and (w, h) != self.first_size:
            raise FrameError("resolution_changed", f"image is {w}x{h} but this session's frames are "
                             f"{self.first_size[0]}x{self.first_size[1]}")
        K = frame_intrinsics(msg.intrinsics, w, h, self.intrinsics)
        from .stream import device_prior

        return Frame(index=index, timestamp=msg.timestamp, image=image, intrinsics=K, device=device_prior(msg))

    def process(self, seq: int, raw: bytes, received: float, msg: P.FrameMessage) -> Answer:
        """Worker thread: validate, decode, track, store durably; the answer to send (always one). A storage failure
        answers ``storage_error`` (nothing kept, not acknowledged)."""
        pushed = [False]
        try:
            if self.storage_error is not None or self._resync:
                self._storage_check()
            return self._process(seq, raw, received, msg, pushed)
        except StorageError as exc:
            return self._storage_failed(seq, exc, received, engine_has_frame=pushed[0])

    def _process(self, seq: int, raw: bytes, received: float, msg: P.FrameMessage, pushed: list) -> Answer:
        try:
            if self.state == "failed":
                raise FrameError("session_failed", self.error or "session failed")
            if self._finalized or self.state in ("finalizing", "ready"):
                raise FrameError("session_finalized", "the session is finalized and takes no more frames")
            assert self.system is not None
            frame = self._to_frame(msg, self.frames_pushed)
            t_push = time.perf_counter()
            try:
                with (self.live_first.live_frame() if self.mode == "live" else self.live_first.upload_frame()):
                    result = self._engine_do(lambda engine: engine.push(frame))
            except ValueError as exc:
                raise FrameError("frame_rejected", str(exc)) from None
            pushed[0] = True
            t_push = time.perf_counter() - t_push
            T = None if result.T_wc is None else [float(v) for v in np.asarray(result.T_wc, np.float64).reshape(-1)]
            extra = {k: result.info.get(k) for k in ("pose_source", "device_pose", "device_pose_reason")}
            ans = Answer(seq, "pose", pack(P.PoseAnswer(seq=seq, timestamp=msg.timestamp, T_wc=T,
                                                        status=result.status.value, keyframe=result.is_keyframe,
                                                        provisional=bool(result.info.get("provisional")), **extra)),
                         received, t_push)
            if self.first_size is None:  # kept in memory only once stored (a storage error leaves it unset)
                k = frame.intrinsics
                first_size = (k.width, k.height)
                meta = {"first_size": list(first_size)}
                intrinsics = self.intrinsics
                if intrinsics is None:
                    intrinsics = P.Intrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height)
                    meta["intrinsics"] = intrinsics.model_dump()
                self.store.set_meta(**meta)
                self.first_size, self.intrinsics = first_size, intrinsics
            self.store.record(seq, "pose", ans.data, frame_index=self.frames_pushed, message=raw)
            self.frames_pushed += 1
            self._answered(seq, "pose")
            self.latest_frame = (seq, msg.timestamp, msg.image, T)  # for the viewer: the image as sent
            if self._on_answer is not None:
                self._on_answer(self.id, ans)
            if (self.frames_pushed - self._checkpointed >= self.settings.checkpoint_every
                    and self.frames_pushed >= self._next_ckpt_try and not self._ckpt_queued):
                self._ckpt_queued = True
                self.submit(self.checkpoint)  # runs after this answer goes out
        except FrameError as exc:
            ans = error_answer(seq, exc.code, exc.message)
            ans.received = received
            self.store.record(seq, "error", ans.data)
            self._answered(seq, "error")
        except StorageError:
            raise
        except Exception as exc:  # an engine bug: answer it, keep the session
            log.exception("session %s: frame seq %d failed", self.id, seq)
            ans = error_answer(seq, "internal_error", f"{type(exc).__name__}: {exc}")
            ans.received = received
            self.store.record(seq, "error", ans.data)
            self._answered(seq, "error")
        return ans

    def _answered(self, seq: int, kind: str) -> None:
        with self._count_lock:
            self.counts[kind] += 1
            self.last_answered = max(self.last_answered, seq)

    def reject(self, seq: int, code: str, message: str, received: float) -> Answer:
        """Store and return an error answer for a message that consumed a new seq but is not a usable frame."""
        ans = error_answer(seq, code, message)
        ans.received = received
        try:
            self.store.record(seq, "error", ans.data)
        except StorageError as exc:
            return self._storage_failed(seq, exc, received)
        self._answered(seq, "error")
        return ans

    def skip(self, seq: int, reason: str, received: float) -> Answer:
        """Store and return a skipped answer (live mode)."""
        ans = Answer(seq, "skipped", pack(P.SkippedAnswer(seq=seq, reason=reason)), received)
        try:
            self.store.record(seq, "skipped", ans.data)
        except StorageError as exc:
            return self._storage_failed(seq, exc, received)
        self._answered(seq, "skipped")
        return ans

    def checkpoint(self, force: bool = False) -> None:
        """Worker thread: engine checkpoint covering every frame pushed so far (atomic rename).

        The engine's checkpoint waits for its mapping queue to drain, which on a CPU can take long; unless ``force``d,
        a checkpoint is postponed while the mapper is busy (tracking must not stall; the frame log already holds
        everything acknowledged, a restore replays what no checkpoint covers)."""
        self._ckpt_queued = False
        if self.system is None or self.state == "failed" or self.deleted or self.frames_pushed == self._checkpointed:
            return
        engine = self.system
        n = self.frames_pushed
        t0 = time.monotonic()
        try:
            if not force and not engine.wait_idle(timeout=0.0):
                self._next_ckpt_try = self.frames_pushed + max(1, self.settings.checkpoint_every // 10)
                return
            self.store.write_checkpoint(n, engine.checkpoint, final=self._finalized)
            self._checkpointed = n
            log.info("session %s: checkpoint at frame %d in %.2fs", self.id, n, time.monotonic() - t0)
        except EngineLost:  # nothing is lost but this checkpoint: the log holds every frame
            self._recover(engine)
        except StorageError as exc:
            self.storage_error = str(exc)
            self.storage_failures += 1
            log.error("session %s: checkpoint not written (frames stay in the log; restore replays them): %s",
                      self.id, exc)
        except Exception:
            log.exception("session %s: checkpoint failed (frames stay in the log; restore replays them)", self.id)

    def finalize(self) -> None:
        """Worker thread: drain the engine, final refinement, state ready, checkpoint."""
        if self.system is None or self.state == "failed":
            raise RuntimeError(self.error or "session has no engine")
        if self.state != "ready":
            self.state = "finalizing"
            try:
                self._engine_do(self._finish)
            except FrameError as exc:
                self._fail(f"finalize failed: {exc.message}")
                raise RuntimeError(exc.message) from None
            except Exception as exc:
                self._fail(f"finalize failed: {type(exc).__name__}: {exc}")
                raise
            faults.point("finalize_finish")
            try:
                self.store.set_meta(state="ready")
            except StorageError as exc:  # not finalized: the caller is told, and may finalize again
                self.state = "active"
                self.storage_error = str(exc)
                self.storage_failures += 1
                raise
            self._finalized = True
            self.state = "ready"
            faults.point("finalize_stored")
        self._checkpointed = -1  # a checkpoint holding the refined map (the engine is idle after finish)
        self.checkpoint(force=True)

    def _finish(self, engine) -> None:
        self.state = "finalizing"  # again, after a restore of a lost engine
        engine.finish()

    def close(self, remove: bool = False) -> None:
        """Stop the engine threads and close the store (on the worker, after queued work)."""

        def _close():
            try:
                if self.system is not None:
                    self.system.close()
            except Exception:
                log.exception("session %s: engine close failed", self.id)
            if remove:
                self.store.remove()
            else:
                self.store.close()

        self.deleted = self.deleted or remove
        self.submit(_close).result()
        self._worker.shutdown(wait=True)

    # ------------------------------------------------------------------------------------------------ readers

    def engine_status(self) -> dict[str, Any]:
        engine = self.system
        if engine is None:
            return {}
        try:
            return engine.status()
        except EngineLost:
            self._engine_lost(engine)
            return {}

    def info(self) -> P.SessionInfo:
        st = self.engine_status()
        timings = {k: P.StageTiming(**{f: v[f] for f in ("count", "mean", "last", "p50", "p95") if f in v})
                   for k, v in st.get("timings_ms", {}).items()}
        return P.SessionInfo(
            session_id=self.id, name=self.name, mode=self.mode, state=self.state, created_at=self.created_at,
            intrinsics=self.intrinsics, window=self.settings.upload_window, next_seq=self.last_answered + 1,
            frames_received=sum(self.counts.values()), frames_tracked=int(st.get("frames_tracked", 0)),
            frames_skipped=self.counts["skipped"], frames_rejected=self.counts["error"],
            keyframes=int(st.get("keyframes", 0)), gaussians=int(st.get("gaussians", 0)), timings_ms=timings,
            queue_depths={k: int(v) for k, v in st.get("queue_depths", {}).items()},
            worker_errors=list(st.get("worker_errors", [])), backends=dict(st.get("backends", {})),
            text_queries=dict(st.get("text_queries", {})), device=st.get("device"), error=self.error,
            final_refinement=st.get("final_refinement"), scale_levels=self.cfg.semantics.scale_levels,
            storage_error=self.storage_error, recovery=self.recovery, map_lag=st.get("map_lag"),
            map_growth=st.get("map_growth"), intrinsics_estimate=st.get("intrinsics_estimate"))

    def done_message(self) -> P.DoneMessage:
        i = self.info()
        return P.DoneMessage(frames_received=i.frames_received, frames_tracked=i.frames_tracked,
                             frames_skipped=i.frames_skipped, frames_rejected=i.frames_rejected,
                             keyframes=i.keyframes, gaussians=i.gaussians, next_seq=i.next_seq)


def parse_frame(obj: Any) -> tuple[P.FrameMessage | None, int | None, str | None]:
    """(message, seq, error) of a decoded client message that claims to be a frame. ``seq`` is set whenever the
    message carries a usable one (so its error can consume it)."""
    seq = obj.get("seq") if isinstance(obj, dict) else None
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= SEQ_MAX:
        seq = None  # above the contract's range it cannot be stored (was a 64-bit overflow in the log)
    try:
        return P.FrameMessage.model_validate(obj), seq, None
    except ValidationError as exc:
        from .errors import validation_message

        return None, seq, validation_message(exc.errors(include_url=False))
