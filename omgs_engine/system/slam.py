"""SlamSystem, the coordinator: tracking in the caller's thread, jobs to the workers, status and lifecycle.

Its workers (:mod:`.workers`), readers (:mod:`.queries`) and checkpoints (:mod:`.checkpoint`) are mixed in.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Any

import cv2
import numpy as np
import torch

from ..camera import Intrinsics, resize_image
from ..config import OmgsConfig
from ..frame import Frame
from ..tracking import make_frontend
from ..tracking.base import Frontend, Keyframe, TrackResult, TrackStatus
from .checkpoint import Checkpoints
from .device import FocalBuffer, PoseAnswerer
from .preload import preload
from .queries import Readers
from .timing import StageTimer
from .workers import Workers, _MapJob

log = logging.getLogger("omgs.system")


class SlamSystem(Workers, Readers, Checkpoints):
    """One mapping session's engine. Drive it with :meth:`push`, read it with render / query / export / status."""

    def __init__(self, cfg: OmgsConfig | None = None, device: str = "cpu"):
        from ..allocator import tune_allocator
        from ..mapping.gaussians import GaussianMap
        from ..mapping.mapper import Mapper

        tune_allocator()
        self.cfg = cfg or OmgsConfig()
        if self.cfg.tracking.frontend == "mast3r":  # fail here, not on every frame: the frontend is made lazily
            from ..tracking import mast3r_checkpoint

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
        self._held_out: set[int] = set()  # frame indices pushed with train=False: never mapping frames
        self._sem_jobs: collections.deque[Keyframe] = collections.deque()
        self._busy = {"insert": False, "mapping": False, "semantics": False}
        self._to_optimise = 0  # mapping iterations the optimisation thread still owes the views inserted last
        self._inserting = 0  # insertions waiting for (or holding) the map lock: optimisation waits for them
        self._stop = False
        self.worker_errors: list[str] = []
        self.counters = {"frames_received": 0, "frames_tracked": 0, "frames_rejected": 0, "keyframes": 0,
                         "mapping_frames": 0, "mapping_iterations": 0, "mapping_steps_dropped": 0}
        self.dropped = {"mapping_frames": 0, "semantic_keyframes": 0}
        # what the mapping queue's bounds did: frames that waited for room for a keyframe (and how long), keyframes
        # queued past system.keyframe_queue after the longest wait, pose moves merged into the one queued before them
        self.backpressure = {"keyframe_waits": 0, "keyframe_wait_s": 0.0, "keyframe_wait_max_s": 0.0,
                             "keyframe_overflows": 0, "pose_jobs_coalesced": 0}
        # map lag: when each keyframe was made, inserted into the map, and the mapper iteration it was inserted at
        self._kf_made: dict[int, float] = {}
        self._kf_inserted: dict[int, tuple[float, int]] = {}
        self._insert_latency_max = 0.0
        self._last_status: TrackStatus | None = None
        self._frames_since_map = 0
        self._state = "initializing"
        #: progress of the final refinement (iterations done / planned, seconds left), None before finish()
        self.final_refinement: dict[str, Any] | None = None
        self._answers = PoseAnswerer(self.cfg.system.device_prior, provisional=self.cfg.system.provisional_poses)
        self._focal = FocalBuffer(self.cfg.system.focal_frames, self.cfg.system.focal_max_rel_std) \
            if self.cfg.system.estimate_focal else None
        self._threads: list[threading.Thread] = []
        if not self.cfg.system.synchronous:
            self._threads = [threading.Thread(target=self._insert_loop, name="omgs-insert", daemon=True),
                             threading.Thread(target=self._mapping_loop, name="omgs-mapping", daemon=True)]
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
        from ..semantics.encoders import load_encoder
        from ..semantics.module import SemanticModule
        from ..semantics.segmenters import build_segmenter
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
        return Frame(frame.index, frame.timestamp, resize_image(frame.image, tK.width, tK.height), tK,
                     device=frame.device)

    def push(self, frame: Frame, *, train: bool = True) -> TrackResult:
        """Track one frame (in the caller's thread) and queue mapping work. Raises ValueError for a bad frame (and
        for one the tracker failed on inside OpenCV; a frame it merely cannot place is answered, lost or initialising).

        ``train=False``: the frame is tracked (and may become a keyframe) but, if it does not, never becomes a mapping
        frame: an evaluation holds it out of the map (``omgs run`` scores such frames' renders).

        The answer's pose is in the session's world (the device's, once device poses are aligned; see
        :mod:`.device`), with ``info["pose_source"]`` and ``info["provisional"]``."""
        with self._cv:
            self.counters["frames_received"] += 1
        try:
            f = self._prepare(frame)
        except ValueError:
            with self._cv:
                self.counters["frames_rejected"] += 1
            raise
        if not train:
            self._held_out.add(int(f.index))
        if self._focal is not None:  # intrinsics being estimated: frames held back, then tracked with the estimate
            ready = self._focal.add(f)
            if not ready:
                return TrackResult(f.index, float(f.timestamp), None, TrackStatus.INITIALIZING,
                                   info={"intrinsics": "estimating", "pose_source": None, "provisional": False})
            for held in ready[:-1]:
                self._track_one(held)
            f = ready[-1]
        return self._track_one(f)

    def _refine_estimated_focal(self) -> None:
        """An estimated focal length is refined in the frontend's bundle adjustments (``system.focal_refine``), under
        a prior of the estimate and ``focal_prior_rel_std`` of it (at least the estimate's standard error)."""
        info = None if self._focal is None else self._focal.info
        refine = getattr(self._frontend, "refine_focal", None)
        if not (info and info.get("estimated") and self.cfg.system.focal_refine and refine is not None):
            return
        refine(info["f"], max(float(info["std"]), self.cfg.system.focal_prior_rel_std * info["f"]),
               self.cfg.system.focal_principal_sigma_px)

    def _track_one(self, f: Frame) -> TrackResult:
        if self._frontend is None:
            self._frontend = make_frontend(self.cfg, f.intrinsics, device=self.device)
            self._refine_estimated_focal()
        f, verdict = self._answers.screen(f)
        with self.timings.time("tracking"):
            try:
                result = self._frontend.track(f)
            except cv2.error as exc:  # the frontends catch OpenCV's failures on degenerate input where they fit
                # models; one that still escapes means this frame cannot be tracked: refused, the session goes on
                log.warning("frame %d: OpenCV failed in tracking; frame refused", f.index, exc_info=True)
                with self._cv:
                    self.counters["frames_rejected"] += 1
                detail = next((ln for ln in reversed(str(exc).splitlines()) if ln.strip()), "")
                raise ValueError(f"frame {f.index} could not be tracked (OpenCV: {detail.strip()[:200]})") from None
        self._after_track(f, result)
        if self.cfg.system.synchronous:
            self._run_pending_semantics()
            self._run_pending_mapping()
        # bundle adjustment moved keyframes: the alignment's frame pairs take the refined poses (not in a keyframe's
        # own call, where reading the trajectory would wait for that keyframe's background adjustment)
        estimates = {i: T for i, _, T in self._frontend.trajectory()} \
            if self._answers.device_world and result.moved_keyframes and result.new_keyframe is None else None
        return self._answers.answer(f, result, verdict, estimates)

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
            if f.index in self._held_out:  # never trained on: the next frame is the mapping frame instead
                pass
            elif self._frames_since_map >= self.cfg.mapping.mapping_frame_every:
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
                if job.kind == "pose":
                    self._queue_pose_job(job.moved)
                    continue
                if job.kind == "mapping" and self._queued_mapping_frames() >= self.cfg.system.mapping_queue:
                    self.dropped["mapping_frames"] += 1
                    continue
                if job.kind == "keyframe":
                    self._wait_for_keyframe_room()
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

    # ------------------------------------------------------------------------------------------------ status

    def status(self) -> dict[str, Any]:
        with self._cv:
            counters = dict(self.counters)
            queues = {"mapping": len(self._map_jobs), "semantics": len(self._sem_jobs)}
            errors = list(self.worker_errors)
            dropped = dict(self.dropped)
            backpressure = {k: round(v, 3) if isinstance(v, float) else v for k, v in self.backpressure.items()}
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
            "backpressure": backpressure,
            "map_lag": self.map_lag(),
            "map_growth": self._mapper.growth(),
            "worker_errors": errors,
            "backends": self.backends(),
            "text_queries": {"available": reason is None, "reason": reason},
            "semantics": None if self._semantics is None else self._semantics.status(),
            "final_refinement": self.final_refinement,
            "device": self._answers.status(),
            "intrinsics_estimate": self._intrinsics_estimate(),
        }

    def _intrinsics_estimate(self) -> dict[str, Any] | None:
        """The focal estimate (``FocalBuffer.info``) and, once a bundle adjustment refined it, ``refined``: the focal
        length the frontend tracks with now, its standard error and the count of adjustments that refined it."""
        if self._focal is None:
            return None
        out = dict(self._focal.info)
        refined = getattr(self._frontend, "focal_refined", None)
        if refined is not None:
            out["refined"] = dict(refined)
        return out

    def trajectory(self) -> list[tuple[int, float, np.ndarray]]:
        """(frame index, timestamp, T_wc) of every frame the frontend posed, in the session's world."""
        if self._frontend is None:
            return []
        return self._answers.world_trajectory(self._frontend.trajectory())

    def keyframes(self) -> list[Keyframe]:
        return [] if self._frontend is None else self._frontend.keyframes()

    # ------------------------------------------------------------------------------------------------ lifecycle

    def finish(self, iterations: int | None = None) -> dict:
        """Drain the queues, run the final refinement over all keyframes, and return its statistics."""
        self._state = "finalizing"
        flush = getattr(self._frontend, "flush", None)  # background keyframe work of the last frames
        moved = flush() if flush is not None else {}
        if moved:
            with self._cv:
                self._queue_pose_job(moved)
                self._cv.notify_all()
        self.wait_idle()
        self._raise_worker_errors()
        # the mapping frames take the frontend's final poses (its end-of-stream adjustment moved every frame)
        poses = {i: T for i, _, T in self.trajectory()}
        with self._map_lock:
            self._mapper.set_mapping_poses(poses)
        budget = self.cfg.mapping.final_seconds
        t0 = time.monotonic()

        def progress(done: int, planned: int) -> None:  # read by status() while the refinement runs
            elapsed = time.monotonic() - t0
            left = (planned - done) * elapsed / done if done else float("inf")  # no rate yet
            left = left if budget is None or left < budget - elapsed else max(0.0, budget - elapsed)
            self.final_refinement = {"iterations_done": done, "iterations_planned": planned,
                                     "seconds_elapsed": round(elapsed, 3), "seconds_budget": budget,
                                     "seconds_left": round(left, 3) if left != float("inf") else None,
                                     "done": False}

        progress(0, self.cfg.mapping.final_iterations if iterations is None else int(iterations))
        with self._map_lock, self.timings.time("final_refine"):
            stats = self._mapper.final_refine(iterations, seconds=budget, progress=progress)
        self.final_refinement = {**self.final_refinement, "seconds_left": 0.0, "done": True}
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
