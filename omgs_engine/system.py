"""SlamSystem: the frontend, the mapper and the semantic worker running together.

Data flows one way: ``push(frame)`` tracks in the caller's thread and returns the pose; keyframes (and every
``mapping_frame_every``-th frame when no keyframe was made) go to the mapping worker; keyframes also go to the semantic
worker (segmentation + image-text encoding), whose results feed the mapper's extra loss. Readers (render, query,
export, status) work on a snapshot of the map taken under a short lock; they never wait for tracking.

Queue policy when the workers fall behind (both queues are bounded by ``system.mapping_queue`` /
``system.semantic_queue``):

- mapping: keyframes are never dropped (they are the map). When the queue is full a new *mapping frame* is dropped and
  counted (``dropped.mapping_frames``); the worker drains every pending job before optimising, so a backlog of
  keyframes shares one optimisation budget instead of blocking tracking.
- semantics: when full, the oldest keyframe waiting for segmentation is skipped and counted
  (``dropped.semantic_keyframes``); its Gaussians still get features through the neighbouring keyframes' losses.

With ``system.synchronous`` the same jobs run inline after each frame (deterministic: used by evaluation and tests).
"""

from __future__ import annotations

import collections
import importlib
import logging
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from .camera import Intrinsics, resize_image
from .config import OmgsConfig
from .frame import Frame
from .state_io import load_state, save_state
from .threads import lower_thread_priority
from .tracking import make_frontend
from .tracking.base import Frontend, Keyframe, TrackResult, TrackStatus

log = logging.getLogger("omgs.system")

_preloaded: set[str] = set()


def preload(cfg: OmgsConfig) -> None:
    """Import, once per process, what the workers would otherwise import in the middle of a stream.

    Imports run Python module code while holding the GIL: torch.optim's first step alone imports torch._dynamo
    (sympy and inductor included, ~1 s), the graph segmenter pulls in scikit-image and SciPy. Left to the first
    mapping iteration and the first semantic keyframe they stalled the tracking thread for 100-250 ms, two to three
    seconds into a live stream (measured: the worst pose latencies of a run). Here they happen before the first frame.
    """
    wanted = {f"frontend:{cfg.tracking.frontend}", "optim"}
    if cfg.semantics.enabled:
        wanted.add(f"segmenter:{cfg.semantics.segmenter}")
    for item in sorted(wanted - _preloaded):
        if item == "optim":
            p = torch.zeros(1, requires_grad=True)
            opt = torch.optim.Adam([p], lr=1e-3)
            p.sum().backward()
            opt.step()  # its first step imports torch._dynamo
        elif item == "frontend:classical":
            from .tracking.classical import frontend  # noqa: F401

            try:
                import threadpoolctl  # noqa: F401
            except ImportError:
                pass
        elif item in ("segmenter:graph", "segmenter:graph_depth"):
            for name in ("scipy.linalg", "skimage.color", "skimage.exposure", "skimage.measure",
                         "skimage.segmentation"):
                importlib.import_module(name)
        _preloaded.add(item)

RenderKind = Literal["rgb", "depth", "features", "relevancy"]


class TextQueryUnavailable(RuntimeError):
    """Raised for text queries / relevancy renders when no image-text model is configured."""


@dataclass
class QueryResult:
    """A 3D selection of Gaussians (and its mask on a view, when a view was given)."""

    count: int
    bbox_min: np.ndarray | None
    bbox_max: np.ndarray | None
    centroid: np.ndarray | None
    gaussian_indices: np.ndarray
    mask: np.ndarray | None = None  # [H, W] bool
    scores: np.ndarray | None = None  # [H, W] float relevancy / similarity, when a view was given

    def to_dict(self) -> dict:
        def arr(a):
            return None if a is None else [float(v) for v in a]

        return {"count": int(self.count), "bbox_min": arr(self.bbox_min), "bbox_max": arr(self.bbox_max),
                "centroid": arr(self.centroid)}


class StageTimer:
    """Per-stage wall-clock timings: count, mean, last, p50 and p95 over a recent window (milliseconds)."""

    def __init__(self, window: int = 500):
        self._lock = threading.Lock()
        self._count: dict[str, int] = collections.defaultdict(int)
        self._total: dict[str, float] = collections.defaultdict(float)
        self._recent: dict[str, collections.deque] = collections.defaultdict(lambda: collections.deque(maxlen=window))

    def add(self, stage: str, ms: float) -> None:
        with self._lock:
            self._count[stage] += 1
            self._total[stage] += ms
            self._recent[stage].append(ms)

    def time(self, stage: str):
        timer = self

        class _Ctx:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.add(stage, (time.perf_counter() - self.t0) * 1000.0)

        return _Ctx()

    def summary(self) -> dict[str, dict[str, float]]:
        with self._lock:
            out = {}
            for k, n in self._count.items():
                r = np.asarray(self._recent[k])
                out[k] = {"count": n, "mean": self._total[k] / n, "last": float(r[-1]),
                          "p50": float(np.percentile(r, 50)), "p95": float(np.percentile(r, 95))}
            return out


@dataclass
class _MapJob:
    kind: Literal["keyframe", "mapping", "pose"]
    keyframe: Keyframe | None = None
    frame_index: int = -1
    image: np.ndarray | None = None
    T_wc: np.ndarray | None = None
    intrinsics: Intrinsics | None = None
    moved: dict[int, np.ndarray] | None = None


class SlamSystem:
    """One mapping session's engine. Drive it with :meth:`push`, read it with render / query / export / status."""

    def __init__(self, cfg: OmgsConfig | None = None, device: str = "cpu"):
        from .allocator import tune_allocator
        from .mapping.gaussians import GaussianMap
        from .mapping.mapper import Mapper

        tune_allocator()
        self.cfg = cfg or OmgsConfig()
        if self.cfg.tracking.frontend == "mast3r":  # fail here, not on every frame: the frontend is made lazily
            from .tracking import mast3r_checkpoint

            mast3r_checkpoint(self.cfg)
        preload(self.cfg)
        self.device = self._resolve_device(device)
        if self.cfg.system.threads:
            torch.set_num_threads(self.cfg.system.threads)
        torch.manual_seed(self.cfg.seed)
        self.timings = StageTimer()
        self._frontend: Frontend | None = None
        self._input_intrinsics: Intrinsics | None = None
        self._track_intrinsics: Intrinsics | None = None
        feature_dim = self.cfg.semantics.feature_dim
        self._mapper = Mapper(self.cfg.mapping, GaussianMap(feature_dim=feature_dim, device=self.device),
                              device=self.device, feature_dim=feature_dim,
                              densify=self.cfg.tracking.frontend == "classical", seed=self.cfg.seed)
        self._semantics = self._make_semantics()
        if self._semantics is not None:
            self._mapper.add_loss(self._semantics)

        self._map_lock = threading.RLock()  # guards the map, the mapper and the semantic module
        self._cv = threading.Condition()  # guards the two job queues and the counters below
        self._map_jobs: collections.deque[_MapJob] = collections.deque()
        self._sem_jobs: collections.deque[Keyframe] = collections.deque()
        self._busy = {"mapping": False, "semantics": False}
        self._stop = False
        self.worker_errors: list[str] = []
        self.counters = {"frames_received": 0, "frames_tracked": 0, "frames_rejected": 0, "keyframes": 0,
                         "mapping_frames": 0, "mapping_iterations": 0}
        self.dropped = {"mapping_frames": 0, "semantic_keyframes": 0}
        # map lag: when each keyframe was made, inserted into the map, and the mapper iteration it was inserted at
        self._kf_made: dict[int, float] = {}
        self._kf_inserted: dict[int, tuple[float, int]] = {}
        self._insert_latency_max = 0.0
        self._last_status: TrackStatus | None = None
        self._frames_since_map = 0
        self._state = "initializing"
        self._threads: list[threading.Thread] = []
        if not self.cfg.system.synchronous:
            self._threads = [threading.Thread(target=self._mapping_loop, name="omgs-mapping", daemon=True)]
            if self._semantics is not None:
                self._threads.append(threading.Thread(target=self._semantic_loop, name="omgs-semantics", daemon=True))
            for t in self._threads:
                t.start()

    # ------------------------------------------------------------------------------------------------ construction

    @staticmethod
    def _resolve_device(device: str) -> str:
        if device == "auto":
            return "cuda" if torch.cuda.is_available() else "cpu"
        if device == "cuda" and not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but torch sees no CUDA device")
        if device not in ("cpu", "cuda"):
            raise ValueError(f"device must be cpu, cuda or auto, got {device!r}")
        return device

    def _make_semantics(self):
        if not self.cfg.semantics.enabled:
            return None
        from .semantics.encoders import load_encoder
        from .semantics.module import SemanticModule
        from .semantics.segmenters import build_segmenter
        root = self.cfg.weights_root()
        encoder, reason = load_encoder(self.cfg.semantics, root, device=self.device)
        return SemanticModule(self.cfg.semantics, segmenter=build_segmenter(self.cfg.semantics, root),
                              encoder=encoder, encoder_reason=reason, device=self.device, seed=self.cfg.seed)

    @property
    def text_query_unavailable_reason(self) -> str | None:
        if self._semantics is None:
            return "semantics are disabled in this session's config (semantics.enabled=false)"
        if self._semantics.encoder is None:
            return self._semantics.encoder_reason
        return None

    def backends(self) -> dict[str, str]:
        renderer = self.cfg.mapping.renderer
        if renderer == "auto":
            renderer = "gsplat" if self.device == "cuda" else "torch"
        sem = self.cfg.semantics
        masks = ("SAM (" + str(sem.sam_path) + ")") if sem.segmenter == "sam" else \
            "graph (multi-scale graph segmentation: CPU stand-in for SAM)"
        image_text = "none (text queries unavailable: no image-text model configured)" if sem.encoder == "none" \
            else f"{sem.encoder} ({sem.encoder_path})"
        geometry = "classical (CPU monocular frontend, no learned weights)" \
            if self.cfg.tracking.frontend == "classical" else f"mast3r ({self.cfg.tracking.mast3r.checkpoint})"
        if not self.cfg.semantics.enabled:
            masks = image_text = "disabled"
        return {"geometry": geometry, "renderer": f"{renderer} splatter" if renderer == "torch" else renderer,
                "masks": masks, "image_text": image_text}

    @property
    def _gmap(self):
        return self._mapper.gmap  # the mapper owns the map (a restore may replace it)

    # ------------------------------------------------------------------------------------------------ tracking

    def _prepare(self, frame: Frame) -> Frame:
        """Validate a frame against the session camera and downscale it to the tracking resolution."""
        if self._input_intrinsics is None:
            K = frame.intrinsics
            # the MASt3R frontend resizes to its network input itself; the classical one tracks at track_long_side
            long_side = self.cfg.system.track_long_side if self.cfg.tracking.frontend == "classical" else None
            track_K = K.fit_long_side(long_side) if long_side and max(K.width, K.height) > long_side else K
            self._input_intrinsics, self._track_intrinsics = K, track_K
        elif frame.intrinsics != self._input_intrinsics:
            raise ValueError(f"frame {frame.index}: camera changed mid-session "
                             f"({frame.intrinsics.width}x{frame.intrinsics.height} vs "
                             f"{self._input_intrinsics.width}x{self._input_intrinsics.height} / other intrinsics)")
        tK = self._track_intrinsics
        assert tK is not None
        if (tK.width, tK.height) == (frame.intrinsics.width, frame.intrinsics.height):
            return frame
        return Frame(frame.index, frame.timestamp, resize_image(frame.image, tK.width, tK.height), tK)

    def push(self, frame: Frame) -> TrackResult:
        """Track one frame (in the caller's thread) and queue mapping work. Raises ValueError for a bad frame."""
        with self._cv:
            self.counters["frames_received"] += 1
        try:
            f = self._prepare(frame)
        except ValueError:
            with self._cv:
                self.counters["frames_rejected"] += 1
            raise
        if self._frontend is None:
            self._frontend = make_frontend(self.cfg, f.intrinsics, device=self.device)
        with self.timings.time("tracking"):
            result = self._frontend.track(f)
        self._after_track(f, result)
        if self.cfg.system.synchronous:
            self._run_pending_semantics()
            self._run_pending_mapping()
        return result

    def _after_track(self, f: Frame, result: TrackResult) -> None:
        self._last_status = result.status
        jobs: list[_MapJob] = []
        if result.moved_keyframes:
            jobs.append(_MapJob("pose", moved=dict(result.moved_keyframes)))
        if result.new_keyframe is not None:
            # a frontend may make several keyframes in one call (the classical one makes both views of its
            # two-view initialisation): they come in order in info["new_keyframes"]
            for kf in result.info.get("new_keyframes") or [result.new_keyframe]:
                jobs.append(_MapJob("keyframe", keyframe=kf))
            self._frames_since_map = 0
        elif result.T_wc is not None:
            self._frames_since_map += 1
            if self._frames_since_map >= self.cfg.mapping.mapping_frame_every:
                self._frames_since_map = 0
                jobs.append(_MapJob("mapping", frame_index=f.index, image=f.image, T_wc=result.T_wc,
                                    intrinsics=f.intrinsics))
        with self._cv:
            if result.T_wc is not None:
                self.counters["frames_tracked"] += 1
            if result.status in (TrackStatus.TRACKING, TrackStatus.RELOCALIZED):
                self._state = "tracking"
            elif result.status == TrackStatus.LOST:
                self._state = "lost"
            for job in jobs:
                if job.kind == "mapping" and self._queued_mapping_frames() >= self.cfg.system.mapping_queue:
                    self.dropped["mapping_frames"] += 1
                    continue
                self._map_jobs.append(job)
                if job.kind == "keyframe":
                    self.counters["keyframes"] += 1
                    self._kf_made[job.keyframe.id] = time.monotonic()
                    if self._semantics is not None:
                        if len(self._sem_jobs) >= self.cfg.system.semantic_queue:
                            self._sem_jobs.popleft()
                            self.dropped["semantic_keyframes"] += 1
                        self._sem_jobs.append(job.keyframe)
            self._cv.notify_all()

    def _queued_mapping_frames(self) -> int:
        return sum(1 for j in self._map_jobs if j.kind != "pose")

    # ------------------------------------------------------------------------------------------------ workers

    def _take(self, which: str) -> list:
        """Block until jobs arrive (or stop); return all pending jobs of a queue and mark the worker busy."""
        q = self._map_jobs if which == "mapping" else self._sem_jobs
        with self._cv:
            while not q and not self._stop:
                self._cv.wait(timeout=0.5)
            jobs = list(q)
            q.clear()
            self._busy[which] = bool(jobs)
            return jobs

    def _done(self, which: str) -> None:
        with self._cv:
            self._busy[which] = False
            self._cv.notify_all()

    def _apply_map_jobs(self, jobs: list[_MapJob], block: bool = True) -> int:
        """Insert keyframes / mapping frames and move keyframes, in order; return how many new views arrived.

        With ``block=False`` the jobs from the first keyframe whose pointmap is still being built onwards go back to
        the front of the queue (the worker optimises meanwhile and inserts it as soon as it is ready)."""
        if not block:
            for i, job in enumerate(jobs):
                if job.kind == "keyframe" and not job.keyframe.pointmap_ready:
                    with self._cv:
                        self._map_jobs.extendleft(reversed(jobs[i:]))
                    jobs = jobs[:i]
                    break
        new_views = 0
        for job in jobs:  # a pointmap still being built by the frontend is waited for here, not under the lock
            if job.kind == "keyframe":
                with self.timings.time("pointmap_wait"):
                    _ = job.keyframe.points
        with self._map_lock:
            for job in jobs:
                if job.kind == "pose":
                    for kf_id, T in job.moved.items():
                        self._mapper.update_pose(kf_id, T)
                elif job.kind == "keyframe":
                    with self.timings.time("map_insert"):
                        self._mapper.add_keyframe(job.keyframe)
                    now = time.monotonic()
                    with self._cv:
                        self._kf_inserted[job.keyframe.id] = (now, self._mapper.iteration)
                        made = self._kf_made.get(job.keyframe.id, now)
                        self._insert_latency_max = max(self._insert_latency_max, now - made)
                    new_views += 1
                else:
                    self._mapper.add_mapping_frame(job.frame_index, job.image, job.T_wc, job.intrinsics)
                    with self._cv:
                        self.counters["mapping_frames"] += 1
                    new_views += 1
        return new_views

    def _insert_pending(self) -> int:
        """Between mapping iterations: insert what arrived meanwhile (keyframes whose pointmap is ready)."""
        with self._cv:
            if not self._map_jobs:
                return 0
            jobs = list(self._map_jobs)
            self._map_jobs.clear()
        return self._apply_map_jobs(jobs, block=False)

    def map_lag(self) -> dict[str, Any]:
        """How far the map is behind the frontend: keyframes made / inserted (their Gaussians are in the map) /
        optimised (``iterations_per_keyframe`` mapping iterations since insertion), seconds since the oldest keyframe
        not yet in the map was made (0 when all are in), and the largest insertion delay so far."""
        with self._cv:
            now = time.monotonic()
            waiting = [t for k, t in self._kf_made.items() if k not in self._kf_inserted]
            it, need = self._mapper.iteration, self.cfg.mapping.iterations_per_keyframe
            return {"keyframes_made": len(self._kf_made), "keyframes_inserted": len(self._kf_inserted),
                    "keyframes_optimised": sum(1 for _, i in self._kf_inserted.values() if it - i >= need),
                    "seconds_behind": round(now - min(waiting), 3) if waiting else 0.0,
                    "max_insert_delay_s": round(self._insert_latency_max, 3)}

    def _optimize(self, iterations: int) -> None:
        """Run mapping iterations one at a time so readers can take snapshots in between."""
        for _ in range(iterations):
            if self._stop:
                return
            if not self.cfg.system.synchronous:
                self._insert_pending()  # a keyframe made meanwhile enters the map now, not after this batch
            with self._map_lock, self.timings.time("mapping_iteration"):
                self._mapper.optimize(1)
            with self._cv:
                self.counters["mapping_iterations"] += 1

    def _run_pending_mapping(self) -> None:
        with self._cv:
            jobs = list(self._map_jobs)
            self._map_jobs.clear()
        if jobs:
            n = self._apply_map_jobs(jobs)
            if n:
                self._optimize(self.cfg.mapping.iterations_per_keyframe)

    def _run_pending_semantics(self) -> None:
        with self._cv:
            kfs = list(self._sem_jobs)
            self._sem_jobs.clear()
        for kf in kfs:
            self._process_semantic_keyframe(kf)

    def _process_semantic_keyframe(self, kf: Keyframe) -> None:
        assert self._semantics is not None
        with self.timings.time("semantics_keyframe"):
            prepared = self._semantics.prepare_keyframe_from(kf)  # segmentation + encoding: heavy, no lock
            with self._map_lock:
                self._semantics.commit_keyframe(prepared)  # memory bank, scale levels: under the lock

    def _worker(self, which: str, body) -> None:
        lower_thread_priority(self.cfg.system.worker_nice)
        while True:
            jobs = self._take(which)
            if not jobs:
                if self._stop:
                    return
                continue
            try:
                body(jobs)
            except Exception as exc:  # noqa: BLE001  reported in status, re-raised by finish(); the worker stops
                msg = f"{which} worker failed: {type(exc).__name__}: {exc}"
                log.error("%s\n%s", msg, traceback.format_exc())
                with self._cv:
                    self.worker_errors.append(msg)
                    self._busy[which] = False
                    self._cv.notify_all()
                return
            finally:
                self._done(which)

    def _mapping_loop(self) -> None:
        def body(jobs):
            # block on a pending pointmap only when there is nothing to optimise meanwhile
            n = self._apply_map_jobs(jobs, block=len(self._gmap) == 0)
            if n or len(self._gmap):
                self._optimize(self.cfg.mapping.iterations_per_keyframe)

        self._worker("mapping", body)

    def _semantic_loop(self) -> None:
        def body(kfs):
            for kf in kfs:
                self._process_semantic_keyframe(kf)

        self._worker("semantics", body)

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until both queues are empty and no worker is busy (or a worker failed). True when idle."""
        deadline = None if timeout is None else time.monotonic() + timeout
        if self.cfg.system.synchronous:
            self._run_pending_semantics()
            self._run_pending_mapping()
            return True
        with self._cv:
            while (self._map_jobs or self._sem_jobs or any(self._busy.values())) and not self.worker_errors:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self._cv.wait(timeout=0.2 if remaining is None else min(0.2, remaining))
        return not self.worker_errors

    def _raise_worker_errors(self) -> None:
        if self.worker_errors:
            raise RuntimeError("; ".join(self.worker_errors))

    # ------------------------------------------------------------------------------------------------ readers

    def snapshot(self):
        """A detached copy of the map (and the semantic readout state) for readers."""
        from .semantics.reader import SemanticReader

        with self._map_lock:
            gmap = self._gmap.snapshot()
            sem = SemanticReader(self._semantics) if self._semantics is not None else None
        return gmap, sem

    @property
    def num_gaussians(self) -> int:
        return len(self._gmap)

    def status(self) -> dict[str, Any]:
        with self._cv:
            counters = dict(self.counters)
            queues = {"mapping": len(self._map_jobs), "semantics": len(self._sem_jobs)}
            errors = list(self.worker_errors)
            dropped = dict(self.dropped)
            state = "failed" if errors else self._state
        reason = self.text_query_unavailable_reason
        return {
            "state": state,
            **counters,
            "gaussians": self.num_gaussians,
            "tracking_status": None if self._last_status is None else self._last_status.value,
            "timings_ms": self.timings.summary(),
            "queue_depths": queues,
            "dropped": dropped,
            "map_lag": self.map_lag(),
            "worker_errors": errors,
            "backends": self.backends(),
            "text_queries": {"available": reason is None, "reason": reason},
            "semantics": None if self._semantics is None else self._semantics.status(),
        }

    def render(self, T_wc: np.ndarray, intrinsics: Intrinsics, output: RenderKind = "rgb",
               text: str | None = None) -> np.ndarray:
        """Render the map from a camera. rgb: uint8 [H,W,3]; depth: float32 [H,W] metres (0 = empty);
        features: uint8 [H,W,3] PCA colouring; relevancy: float32 [H,W] in [0, 1] for ``text``."""
        T_wc = self._checked_pose(T_wc)
        if output == "relevancy":
            if not text:
                raise ValueError("relevancy renders need a text")
            self._require_text()
        gmap, sem = self.snapshot()
        with torch.no_grad(), self.timings.time(f"render_{output}"):
            out = gmap.render(T_wc, intrinsics, features=output in ("features", "relevancy"))
            if output == "rgb":
                return (out.color.clamp(0, 1) * 255 + 0.5).byte().cpu().numpy()
            if output == "depth":
                a = out.alpha
                d = torch.where(a > 0.5, out.depth / a.clamp_min(1e-6), torch.zeros_like(a))
                return d.float().cpu().numpy()
            if output == "features":
                from .semantics.reader import pca_colors

                return pca_colors(out.feature, gmap.features.detach(), out.alpha)
            try:
                return sem.relevancy_map(out.feature, text, out.alpha)
            except RuntimeError as exc:
                raise TextQueryUnavailable(str(exc)) from None

    @staticmethod
    def _checked_pose(T_wc) -> np.ndarray:
        """A view pose as float64 [4, 4]; ValueError unless it is a finite rigid (or similarity) transform."""
        from .lie import is_valid_pose

        T_wc = np.asarray(T_wc, dtype=np.float64)
        if not is_valid_pose(T_wc):
            raise ValueError("T_wc must be a finite 4x4 rigid (or similarity) transform")
        return T_wc

    def _require_text(self) -> None:
        reason = self.text_query_unavailable_reason
        if reason is not None:
            raise TextQueryUnavailable(reason)

    def query_text(self, text: str, T_wc: np.ndarray | None = None,
                   intrinsics: Intrinsics | None = None) -> QueryResult:
        if not text or not text.strip():
            raise ValueError("query text is empty")
        self._require_text()
        if (T_wc is None) != (intrinsics is None):
            raise ValueError("a query view needs both T_wc and intrinsics")
        gmap, sem = self.snapshot()
        with torch.no_grad(), self.timings.time("query_text"):
            try:
                sel = sem.query_text(gmap, text, T_wc, intrinsics)
            except RuntimeError as exc:
                raise TextQueryUnavailable(str(exc)) from None
        return self._result(sel)

    def text_labels(self, T_wc: np.ndarray, intrinsics: Intrinsics, texts: list[str]) -> np.ndarray:
        """Open-set segmentation of a view: int32 [H, W] index into ``texts`` of each rendered pixel's most relevant
        prompt (LERF relevancy of its read-out), -1 where the map does not cover the pixel (alpha <= 0.5)."""
        if not texts or any(not t or not t.strip() for t in texts):
            raise ValueError("text labels need a non-empty list of non-empty prompts")
        T_wc = self._checked_pose(T_wc)
        self._require_text()
        gmap, sem = self.snapshot()
        with torch.no_grad(), self.timings.time("text_labels"):
            out = gmap.render(T_wc, intrinsics, features=True)
            try:
                return sem.text_labels(out.feature, list(texts), out.alpha)
            except RuntimeError as exc:
                raise TextQueryUnavailable(str(exc)) from None

    def query_point(self, T_wc: np.ndarray, intrinsics: Intrinsics, x: int, y: int, scale: int) -> QueryResult:
        if not (0 <= x < intrinsics.width and 0 <= y < intrinsics.height):
            raise ValueError(f"pixel ({x}, {y}) outside the {intrinsics.width}x{intrinsics.height} view")
        if not 0 <= scale < self.cfg.semantics.scale_levels:
            raise ValueError(f"scale must be in [0, {self.cfg.semantics.scale_levels - 1}], got {scale}")
        if self._semantics is None:
            raise ValueError("semantics are disabled in this session's config")
        gmap, sem = self.snapshot()
        with torch.no_grad(), self.timings.time("query_point"):
            return self._result(sem.query_point(gmap, np.asarray(T_wc, np.float64), intrinsics, x, y, scale))

    @staticmethod
    def _result(sel) -> QueryResult:
        return QueryResult(len(sel.indices), sel.box_min, sel.box_max, sel.centroid, sel.indices, sel.mask, sel.scores)

    def trajectory(self) -> list[tuple[int, float, np.ndarray]]:
        if self._frontend is None:
            return []
        return self._frontend.trajectory()

    def keyframes(self) -> list[Keyframe]:
        return [] if self._frontend is None else self._frontend.keyframes()

    def export_ply(self, path: str | Path) -> None:
        from .export.ply import write_ply

        gmap, _ = self.snapshot()
        write_ply(gmap, path)

    # ------------------------------------------------------------------------------------------------ lifecycle

    def finish(self, iterations: int | None = None) -> dict:
        """Drain the queues, run the final refinement over all keyframes, and return its statistics."""
        self._state = "finalizing"
        flush = getattr(self._frontend, "flush", None)  # background keyframe work of the last frames
        moved = flush() if flush is not None else {}
        if moved:
            with self._cv:
                self._map_jobs.append(_MapJob("pose", moved=dict(moved)))
                self._cv.notify_all()
        self.wait_idle()
        self._raise_worker_errors()
        # the mapping frames take the frontend's final poses (its end-of-stream adjustment moved every frame)
        poses = {i: T for i, _, T in self.trajectory()}
        with self._map_lock:
            self._mapper.set_mapping_poses(poses)
        with self._map_lock, self.timings.time("final_refine"):
            stats = self._mapper.final_refine(iterations)
        self._state = "ready"
        return stats or {}

    def close(self) -> None:
        """Stop the worker threads (pending jobs are abandoned). Idempotent."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        for t in self._threads:
            t.join(timeout=30)
        close = getattr(self._frontend, "close", None)  # a frontend's own background thread
        if close is not None:
            close()
        alive = [t.name for t in self._threads if t.is_alive()]
        self._threads = []
        if alive:
            raise RuntimeError(f"worker threads did not stop: {alive}")

    def __enter__(self) -> SlamSystem:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------------ checkpoints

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

    @classmethod
    def restore(cls, directory: str | Path, cfg: OmgsConfig | None = None, device: str = "cpu") -> SlamSystem:
        d = Path(directory)
        meta = load_state(d, "system")
        cfg = cfg or OmgsConfig.model_validate(meta["config"])
        system = cls(cfg, device=device)
        system.counters.update(meta["counters"])
        system.dropped.update(meta["dropped"])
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
        return system
