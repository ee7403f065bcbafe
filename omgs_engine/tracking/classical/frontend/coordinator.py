"""The classical monocular frontend: KLT tracks, two-view initialisation, PnP tracking, keyframes, local BA, relocalisation.

Per frame (``track``):

1. undistort when the camera carries distortion; track the feature set from the previous frame with pyramidal KLT
   seeded by the motion model's prediction (map points are projected, other tracks follow the predicted rotation);
2. before the map exists: buffer the frame and try two-view initialisation against the reference frame (essential
   matrix, cheirality, parallax); the reference moves forward when too few of its tracks survive;
3. afterwards: robust pose from the tracked map points (motion-model start, PnP RANSAC when that fails), status
   ``tracking``; under ``min_tracked_points`` inliers the frame is ``lost`` (pose from the motion model) and each
   following frame tries ORB relocalisation against the keyframes until one succeeds (``relocalized``);
4. a keyframe when the tracked ratio against the reference keyframe falls, the parallax grows or too many frames
   passed: observations are recorded, new points triangulated against the keyframe where each track was first seen,
   local bundle adjustment runs over the window, and the keyframe's pointmap is built (plane sweep + sparse points).
   With ``background_keyframes`` (the default) the bundle adjustment, the ORB descriptors and the pointmap run in a
   background thread: the keyframe's own call returns with its PnP pose, the adjustment is applied at the start of
   the next call (so the next frame is tracked against the adjusted map exactly as without the thread, and the moved
   keyframes, the new one included, come in that call's ``moved_keyframes``), and the pointmap is handed out as a
   pending result the mapper waits for. Nothing depends on thread timing: the results equal a synchronous run's.

Frames are stored relative to their reference keyframe with the keyframe's Sim(3) scale at that time, so bundle
adjustment corrections (including a change of local scale) reach every pose in ``trajectory()``.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Any

import numpy as np

from ....camera import Intrinsics, Undistorter
from ....config import ClassicalTrackingConfig
from ....frame import Frame
from ....keyframe import Keyframe
from ...base import TrackResult
from ..features import KLTTracker, OrbMatcher, to_gray
from .adjustment import LocalAdjustment
from .background import BackgroundWork, blas_controller
from .frame_tracker import FrameTracker
from .initialiser import Initialiser
from .keyframes import KeyframePolicy
from .persistence import StatePersistence
from .pointmaps import DensePointmaps
from .preprocess import ImageInput
from .relocaliser import Relocaliser
from .state import FrontendState
from .tracks import TrackSet


class ClassicalFrontend(FrontendState, ImageInput, TrackSet, Initialiser, FrameTracker, KeyframePolicy, DensePointmaps,
                        LocalAdjustment, BackgroundWork, Relocaliser, StatePersistence):
    """Monocular tracker without learned weights; implements :class:`omgs_engine.tracking.base.Frontend`.

    This class holds the per-frame method and the protocol; each step lives in the mixin of its module (see the
    package docstring)."""

    def __init__(self, cfg: ClassicalTrackingConfig, intrinsics: Intrinsics, background_nice: int = 0):
        """``background_nice``: the pointmap thread runs this much nicer than the process (the adjustment thread,
        which the next keyframe waits for, keeps the process priority)."""
        if not isinstance(intrinsics, Intrinsics):
            raise ValueError(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")  # noqa: TRY004
        self.cfg = cfg
        self.source_intrinsics = intrinsics
        self.undistorter = Undistorter(intrinsics) if intrinsics.has_distortion else None
        self.intrinsics = intrinsics.undistorted()
        self.K = self.intrinsics.K
        # (f0, sigma) once refine_focal() is called: the focal length then moves in the bundle adjustments
        self.focal_prior: tuple[float, float] | None = None
        self.principal_prior: tuple[float, float, float] | None = None  # (cx0, cy0, sigma) when it is free too
        self.focal_refined: dict[str, Any] | None = None  # the last adjustment's focal length, its std, their count
        self.klt = KLTTracker(cfg.klt_window, cfg.klt_levels, cfg.klt_fb_threshold_px)
        self.orb = OrbMatcher(cfg.orb_features)
        self._bg_orb = OrbMatcher(cfg.orb_features)  # OpenCV detectors are not shared across threads
        self._blas = blas_controller() if cfg.blas_threads > 0 else None
        self._pools: dict[str, ThreadPoolExecutor] = {}
        self._background_nice = int(background_nice)
        # track() runs in the caller's thread while readers (trajectory, keyframes, checkpoints) may come from others
        self._lock = threading.RLock()
        self._pending_ba: tuple[dict[str, Any] | None, Future, int] | None = None
        # set while no bundle adjustment runs: the plane sweep waits on it between planes, so the adjustment that the
        # next frame waits for has the cores (the sweep's results do not change, only when it computes them)
        self._ba_idle = threading.Event()
        self._ba_idle.set()
        self._reset()

    def refine_focal(self, f0: float, sigma: float, principal_sigma: float | None = None) -> None:
        """The intrinsics are an estimate (an uncalibrated camera): from now on every bundle adjustment also refines
        the focal length (square pixels), under a Gaussian prior of mean ``f0`` and standard deviation ``sigma``
        pixels, and with ``principal_sigma`` the principal point too (prior: the current one, that standard
        deviation in pixels; else it is held); frames and keyframes that follow use the refined values."""
        ok = np.isfinite(f0) and f0 > 0 and np.isfinite(sigma) and sigma > 0
        if not ok or (principal_sigma is not None and not (np.isfinite(principal_sigma) and principal_sigma > 0)):
            raise ValueError(f"focal prior must be positive and finite, got f0={f0!r}, sigma={sigma!r}, "
                             f"principal_sigma={principal_sigma!r}")
        with self._lock:
            self.focal_prior = (float(f0), float(sigma))
            self.principal_prior = None if principal_sigma is None else \
                (float(self.K[0, 2]), float(self.K[1, 2]), float(principal_sigma))

    def _use_camera(self, K: np.ndarray) -> None:
        """The pinhole ``K`` [3, 3] becomes the frontend's camera (``K`` and ``intrinsics``)."""
        self.K = np.array(K, np.float64)
        self.intrinsics = replace(self.intrinsics, fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
                                  cy=float(K[1, 2]))

    def _set_focal(self, K: np.ndarray, std: float | None) -> None:
        """A bundle adjustment refined the focal length: the frontend's camera from now on, counted."""
        self._use_camera(K)
        n = (self.focal_refined or {}).get("adjustments", 0) + 1
        self.focal_refined = {"f": float(K[0, 0]), "std": std, "adjustments": n, "cx": float(K[0, 2]),
                              "cy": float(K[1, 2])}

    def track(self, frame: Frame) -> TrackResult:
        """Track one frame (frames must come in order) -> its TrackResult."""
        with self._lock:
            return self._track(frame)

    def _track(self, frame: Frame) -> TrackResult:
        t0 = time.perf_counter()
        image = self._prepare(frame)
        gray = to_gray(image)
        pyr = self.klt.pyramid(gray)
        # the matrices here are small: a multi-threaded BLAS only pays its thread start-up (badly on shared cores)
        with self._blas_limit():
            self._sync(block=self.cfg.wait_for_ba)
            if not self.initialized:
                res = self._track_initializing(frame, image, gray, pyr)
            else:
                res = self._track_mapped(frame, image, gray, pyr)
        if self._pending_moved:  # adjustments applied since the last answer come first, this call's own after them
            res.moved_keyframes = {**self._pending_moved, **res.moved_keyframes}
            self._pending_moved = {}
        self.prev_gray, self.prev_pyr = gray, pyr
        self.prev2_ids, self.prev2_uv, self.prev2_ts = self.prev_ids, self.prev_uv, self.prev_ts
        self.prev_ids, self.prev_uv, self.prev_ts = self.trk_id.copy(), self.trk_uv.copy(), float(frame.timestamp)
        self.n_frames += 1
        res.info["time_s"] = time.perf_counter() - t0
        res.info["tracks"] = len(self.trk_id)
        res.info["map_points"] = len(self.map)
        return res

    def trajectory(self) -> list[tuple[int, float, np.ndarray]]:
        """(frame index, timestamp, T_wc [4, 4] SE(3)) for every frame with a pose, with the latest corrections."""
        with self._lock:
            self._sync()
            return [(i, self.frames[i]["timestamp"], self._frame_pose(i)) for i in sorted(self.frames)]

    def keyframes(self) -> list[Keyframe]:
        with self._lock:
            self._sync()
            return [self._public_keyframe(self.kfs[k]) for k in self.kf_order]

    def flush(self) -> dict[int, np.ndarray]:
        """Finish the background keyframe work now (end of stream) -> {keyframe id: T_wc} moved since the last
        ``track`` answer, which a caller that stops streaming would otherwise never hear of."""
        with self._lock:
            self._sync()
            if self.cfg.final_refinement and self.initialized and not self.refined:
                self._pending_moved.update(self._final_refinement())
            moved, self._pending_moved = self._pending_moved, {}
            return moved

    def close(self) -> None:
        """Finish the background work and stop its thread (a later ``track`` starts a new one). Idempotent."""
        with self._lock:
            self._sync()
            for k in self.kf_order:
                self._resolve_pointmap(self.kfs[k])
            for pool in self._pools.values():
                pool.shutdown(wait=True)
            self._pools = {}

    def state_dict(self) -> dict[str, Any]:
        with self._lock:
            return self._state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with self._lock:
            self._load_state_dict(state)


__all__ = ["ClassicalFrontend"]
