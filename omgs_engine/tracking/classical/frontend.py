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

import contextlib
import heapq
import json
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from ...camera import Intrinsics, Undistorter
from ...config import ClassicalTrackingConfig
from ...frame import Frame
from ...lie import hat, inv_pose, so3_log
from ...threads import lower_thread_priority
from ...keyframe import Keyframe
from ..base import TrackResult, TrackStatus
from .bundle import bundle_adjust
from .features import KLTTracker, OrbMatcher, detect_corners, to_gray
from .geometry import (
    bearings,
    check_triangulated,
    orthonormalize,
    project,
    refine_pose,
    rotation_between,
    solve_pnp,
    triangulate,
)
from .map import KeyframeState, SparseMap
from .pointmap import build_pointmap, dense_depth
from .twoview import two_view_init


class ClassicalFrontend:
    """Monocular tracker without learned weights; implements :class:`omgs_engine.tracking.base.Frontend`."""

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
        self.klt = KLTTracker(cfg.klt_window, cfg.klt_levels, cfg.klt_fb_threshold_px)
        self.orb = OrbMatcher(cfg.orb_features)
        self._bg_orb = OrbMatcher(cfg.orb_features)  # OpenCV detectors are not shared across threads
        self._blas = _blas_controller() if cfg.blas_threads > 0 else None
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

    # ------------------------------------------------------------------------------------------------ state
    def _reset(self) -> None:
        self._pending_ba = None
        self._pending_moved: dict[int, np.ndarray] = {}
        self.initialized = False
        self.n_frames = 0
        self.init_frames: int | None = None  # frames consumed before the map existed
        self.trk_uv = np.zeros((0, 2), np.float32)
        self.trk_id = np.zeros(0, np.int64)
        self.trk_mp = np.zeros(0, np.int64)
        self.next_track = 0
        self.trk_first_kf: dict[int, tuple[int, float, float]] = {}  # track -> (kf id, u, v) of first keyframe
        self.prev_gray: np.ndarray | None = None
        self.prev_pyr: np.ndarray | None = None
        self.prev_ids: np.ndarray | None = None
        self.prev_uv: np.ndarray | None = None
        # the frame before the previous one (tracks, timestamp) and the previous timestamp: the angular velocity the
        # rolling-shutter correction assumes
        self.prev2_ids: np.ndarray | None = None
        self.prev2_uv: np.ndarray | None = None
        self.prev_ts: float | None = None
        self.prev2_ts: float | None = None
        self.buffer: list[dict[str, Any]] = []  # pre-initialisation frames: index, timestamp, image, ids, uv
        self.ref_buffer_pos = 0
        self.init_candidate: tuple[int, np.ndarray] | None = None
        self.lost_since = -1
        self.map = SparseMap()
        self.kfs: dict[int, KeyframeState] = {}
        self.kf_order: list[int] = []
        self.frames: dict[int, dict[str, Any]] = {}  # index -> timestamp, kf, T_rel [4, 4], rho, source
        # index -> (map point ids [n] int64, pixels [n, 2] float32) the frame's pose was solved from (final refinement)
        self.frame_obs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.refined = False
        self.refined_frames = 0
        self.last_T_wc: np.ndarray | None = None
        self.prev_T_wc: np.ndarray | None = None
        self.last_kf_index = -1
        self.lost = False
        self.ref_kf_tracked = 0

    # ------------------------------------------------------------------------------------------------ protocol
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

    def _final_refinement(self) -> dict[int, np.ndarray]:
        """End of stream: bundle adjustment over every keyframe and map point (the two oldest keyframes hold the
        gauge and the scale), then each tracked frame's pose re-solved from the points it was tracked with
        (motion-only, robust), against the adjusted map -> moved keyframes. Frames with too few surviving points keep
        their keyframe-relative pose."""
        self.refined = True
        problem = self._ba_problem(window=list(self.kf_order), iterations=self.cfg.final_ba_iterations)
        moved = self._ba_apply(problem, self._solve_ba(problem)) if problem is not None else {}
        kf_frames = {self.kfs[k].frame_index for k in self.kf_order}
        n_refined = 0
        for idx, (mps, uv) in self.frame_obs.items():
            if idx in kf_frames or idx not in self.frames:
                continue
            alive = np.array([int(m) in self.map.xyz for m in mps], bool)
            if alive.sum() < self.cfg.min_tracked_points:
                continue
            X, uvs = self.map.points_of(mps[alive]), uv[alive].astype(np.float64)
            T_cw, inl = refine_pose(inv_pose(self._frame_pose(idx)), X, uvs, self.K, self.cfg.huber_px, 10,
                                    self.cfg.pnp_reprojection_px)
            if inl.sum() < self.cfg.min_tracked_points:
                continue
            f = self.frames[idx]
            kf = self.kfs[f["kf"]]
            self._attach(idx, f["timestamp"], kf.id, inv_pose(kf.T_wc) @ inv_pose(T_cw), f["source"])
            n_refined += 1
        self.refined_frames = n_refined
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

    def _blas_limit(self):
        # the matrices here are small: a multi-threaded BLAS only pays its thread start-up (badly on shared cores)
        if self._blas is None:
            return contextlib.nullcontext()
        return self._blas.limit(limits=self.cfg.blas_threads, user_api="blas")

    # ------------------------------------------------------------------------------------------------ background
    def _executor(self, kind: str) -> ThreadPoolExecutor:
        """One single-worker pool per kind ("ba", "pointmap"): an adjustment never queues behind a plane sweep, and
        jobs of one kind run in submission order."""
        if kind not in self._pools:
            nice = self._background_nice if kind == "pointmap" else 0
            self._pools[kind] = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"omgs-keyframe-{kind}",
                                                   initializer=lower_thread_priority, initargs=(nice,))
        return self._pools[kind]

    def _sync(self, block: bool = True) -> None:
        """Apply the background bundle adjustment of the last keyframe, waiting for it if it is still running (or,
        with ``block=False``, leaving it for a later call)."""
        if self._pending_ba is None or (not block and not self._pending_ba[1].done()):
            return
        problem, fut, kid = self._pending_ba
        self._pending_ba = None
        res, uv_orb, desc = fut.result()
        moved = self._ba_apply(problem, res) if res is not None else {}
        kf = self.kfs[kid]
        self._settle_keyframe(kf, uv_orb, desc)
        newest = heapq.nlargest(2, self.frames)
        if newest and newest[0] == kf.frame_index:
            self.last_T_wc = kf.T_wc.copy()  # the motion model continues from the adjusted keyframe pose
        elif newest:  # applied some frames later (wait_for_ba=False): they moved with their keyframe
            self.last_T_wc = self._frame_pose(newest[0])
            if len(newest) > 1:
                self.prev_T_wc = self._frame_pose(newest[1])
        moved[kid] = kf.sim3_T_wc()  # handed out with its PnP pose: always report where it went
        self._pending_moved.update(moved)

    def _background_ba(self, problem: dict[str, Any] | None, gray: np.ndarray):
        self._ba_idle.clear()
        try:
            with self._blas_limit():
                res = self._solve_ba(problem) if problem is not None else None
            uv_orb, desc = self._bg_orb.detect(gray)
        finally:
            self._ba_idle.set()
        return res, uv_orb, desc

    # ------------------------------------------------------------------------------------------------ input
    def _prepare(self, frame: Frame) -> np.ndarray:
        """The frame's image, undistorted when its intrinsics carry distortion (datasets may have done it already)."""
        w, h = self.intrinsics.width, self.intrinsics.height
        if frame.image.shape[:2] != (h, w):
            raise ValueError(f"frame {frame.index} is {frame.image.shape[1]}x{frame.image.shape[0]} but the frontend "
                             f"was built for {w}x{h}")
        image = frame.image
        if frame.intrinsics.has_distortion:
            if self.undistorter is None or self.undistorter.source != frame.intrinsics:
                self.undistorter = Undistorter(frame.intrinsics)
            image = self.undistorter(image)
        if self.cfg.rolling_shutter_readout_s > 0:
            image = self._rolling_shutter_correct(image)
        return image

    def _angular_velocity(self) -> np.ndarray | None:
        """Body-frame angular velocity [3] rad/s between the two previous frames from their shared tracks (trimmed
        Kabsch on the rays: the rotation-only model), or None before there are two frames."""
        if self.prev2_ids is None or self.prev_ids is None or self.prev_ts is None or self.prev2_ts is None:
            return None
        dt = self.prev_ts - self.prev2_ts
        if dt <= 0:
            return None
        R = _track_rotation(self.prev2_ids, self.prev2_uv, self.prev_ids, self.prev_uv, self.K)
        if R is None:
            return None
        # R maps rays of the older camera to the newer one (R_cw(new) R_wc(old)); the body rotation is its inverse
        return -so3_log(R) / dt

    def _rolling_shutter_correct(self, image: np.ndarray) -> np.ndarray:
        """Resample a rolling-shutter image as if every row were exposed at the middle row's time: row v is read
        ``(v - h/2) / h * rolling_shutter_readout_s`` after it, and the camera turns meanwhile at the angular velocity
        of the previous frames (constant-velocity model; the rotation homography K R(v) K^-1 per row, translation
        during the read-out neglected). The corrected image is what every later step (and the keyframe image) uses."""
        import cv2

        omega = self._angular_velocity()
        if omega is None or not np.all(np.isfinite(omega)):
            return image
        h, w = image.shape[:2]
        th = np.linalg.norm(omega)
        if th < 1e-9:
            return image
        rows = np.arange(h, dtype=np.float64)
        ang = -(rows - h / 2) / h * self.cfg.rolling_shutter_readout_s * th  # [h] rotation back to the middle row
        Wn = hat(omega / th)
        R = np.eye(3) + np.sin(ang)[:, None, None] * Wn + (1 - np.cos(ang))[:, None, None] * (Wn @ Wn)  # [h, 3, 3]
        H = self.K @ R @ np.linalg.inv(self.K)  # [h, 3, 3]: corrected pixel of row v -> pixel in the captured image
        u = np.arange(w, dtype=np.float64)[None, :]
        p = [H[:, i, 0:1] * u + (H[:, i, 1] * rows + H[:, i, 2])[:, None] for i in range(3)]
        mx, my = (p[0] / p[2]).astype(np.float32), (p[1] / p[2]).astype(np.float32)
        return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    # ------------------------------------------------------------------------------------------------ tracks
    def _klt_step(self, pyr: list[np.ndarray], guess: np.ndarray | None = None) -> None:
        """Advance all tracks into the current frame and drop the ones KLT lost."""
        if self.prev_pyr is None or len(self.trk_id) == 0:
            return
        uv, ok = self.klt.track(self.prev_pyr, pyr, self.trk_uv, guess)
        self._keep(ok, uv)

    def _keep(self, ok: np.ndarray, uv: np.ndarray | None = None) -> None:
        if uv is not None:
            self.trk_uv = uv.astype(np.float32)
        for t in self.trk_id[~ok]:
            self.trk_first_kf.pop(int(t), None)
        self.trk_uv, self.trk_id, self.trk_mp = self.trk_uv[ok], self.trk_id[ok], self.trk_mp[ok]

    def _top_up(self, gray: np.ndarray, force: bool = False) -> np.ndarray:
        """Detect new corners away from the existing tracks when the set is thin (or ``force``) -> new track ids."""
        n = len(self.trk_id)
        if not force and n >= self.cfg.redetect_ratio * self.cfg.max_features:
            return np.zeros(0, np.int64)
        new = detect_corners(gray, self.cfg.max_features - n, self.cfg.min_feature_distance, self.trk_uv)
        ids = np.arange(self.next_track, self.next_track + len(new), dtype=np.int64)
        self.next_track += len(new)
        self.trk_uv = np.concatenate([self.trk_uv, new]).astype(np.float32)
        self.trk_id = np.concatenate([self.trk_id, ids])
        self.trk_mp = np.concatenate([self.trk_mp, -np.ones(len(new), np.int64)])
        return ids

    # ------------------------------------------------------------------------------------------------ initialising
    def _track_initializing(self, frame: Frame, image: np.ndarray, gray: np.ndarray,
                            pyr: list[np.ndarray]) -> TrackResult:
        self._klt_step(pyr)
        if self.buffer:
            self._reject_by_epipolar(self.buffer[-1])
        self._top_up(gray)
        self.buffer.append({"index": frame.index, "timestamp": float(frame.timestamp), "image": image,
                            "gray": gray, "ids": self.trk_id.copy(), "uv": self.trk_uv.copy()})
        ref = self.buffer[self.ref_buffer_pos]
        common_ref, common_cur = _common(ref["ids"], self.trk_id)
        info: dict[str, Any] = {"init_candidates": len(common_ref)}
        if len(self.buffer) - 1 > self.ref_buffer_pos and len(common_ref) >= self.cfg.init_min_inliers:
            tv = two_view_init(ref["uv"][common_ref].astype(np.float64), self.trk_uv[common_cur].astype(np.float64),
                               self.K, self.cfg.init_min_inliers, self.cfg.init_min_parallax_deg,
                               ransac_px=self.cfg.init_ransac_px)
            if tv is not None:
                info["init_parallax_deg"] = tv.median_parallax_deg
                if self._consistent_candidate(tv):
                    return self._initialize(frame, tv, common_ref, common_cur)
                self.init_candidate = (self.ref_buffer_pos, tv.T21)
            else:
                self.init_candidate = None
        if len(common_ref) < max(self.cfg.init_min_inliers, self.cfg.init_reset_ratio * len(ref["ids"])):
            self.ref_buffer_pos = len(self.buffer) - 1  # the reference lost too many tracks: start the pair again
            info["init_reference_reset"] = True
        return TrackResult(frame.index, float(frame.timestamp), None, TrackStatus.INITIALIZING, info=info)

    def _consistent_candidate(self, tv) -> bool:
        """A two-view solution is accepted only when the previous frame's solution against the same reference points
        the translation the same way (a degenerate, rotation-dominated pair gives an unstable direction)."""
        prev = self.init_candidate
        if prev is None or prev[0] != self.ref_buffer_pos:
            return False
        t0, t1 = prev[1][:3, 3], tv.T21[:3, 3]
        cos = float(t0 @ t1 / max(np.linalg.norm(t0) * np.linalg.norm(t1), 1e-12))
        return cos >= self.cfg.init_consistency_cos

    def _reject_by_epipolar(self, prev: dict[str, Any]) -> None:
        """Drop tracks that break the fundamental-matrix RANSAC model between the previous and the current frame."""
        import cv2

        a, b = _common(prev["ids"], self.trk_id)
        if len(a) < 16:
            return
        _, mask = cv2.findFundamentalMat(prev["uv"][a], self.trk_uv[b], cv2.FM_RANSAC, 1.0, 0.999)
        if mask is None:
            return
        ok = np.ones(len(self.trk_id), bool)
        ok[b[~mask.ravel().astype(bool)]] = False
        self._keep(ok)

    def _initialize(self, frame: Frame, tv, common_ref: np.ndarray, common_cur: np.ndarray) -> TrackResult:
        ref = self.buffer[self.ref_buffer_pos]
        cur = self.buffer[-1]
        kf0 = self._new_keyframe_state(ref["index"], ref["timestamp"], ref["image"], ref["gray"], np.eye(4))
        kf1 = self._new_keyframe_state(frame.index, float(frame.timestamp), cur["image"], cur["gray"],
                                       inv_pose(tv.T21))
        # map points from the pair; tracks keep their association
        pos_cur = {int(t): i for i, t in enumerate(self.trk_id)}
        for row, X in zip(tv.index, tv.points):
            i_ref, i_cur = common_ref[row], common_cur[row]
            u0, u1 = ref["uv"][i_ref].astype(np.float64), self.trk_uv[i_cur].astype(np.float64)
            pid = self.map.add(X, _colour(cur["image"], u1), {kf0.id: u0, kf1.id: u1})
            self.trk_mp[pos_cur[int(ref["ids"][i_ref])]] = pid
        # tracks without a point remember where a keyframe first saw them
        ref_pos = {int(t): i for i, t in enumerate(ref["ids"])}
        for t, uv, mp in zip(self.trk_id, self.trk_uv, self.trk_mp):
            if mp >= 0:
                continue
            if int(t) in ref_pos:
                u0 = ref["uv"][ref_pos[int(t)]]
                self.trk_first_kf[int(t)] = (kf0.id, float(u0[0]), float(u0[1]))
            else:
                self.trk_first_kf[int(t)] = (kf1.id, float(uv[0]), float(uv[1]))
        self.initialized = True
        self.init_frames = len(self.buffer)
        moved = self._local_ba()
        self._attach(ref["index"], ref["timestamp"], kf0.id, np.eye(4), "keyframe")
        self._attach(frame.index, float(frame.timestamp), kf1.id, np.eye(4), "keyframe")
        self._pose_buffered_frames()
        made = [kf0, kf1]
        if self.cfg.init_backward_keyframe:
            kf_b = self._backward_keyframe(kf0, kf1)
            if kf_b is not None:
                made.insert(1, kf_b)
                moved.update(self._local_ba())
        for kf in made:
            self._finish_keyframe(kf)
        self.last_T_wc = self.kfs[kf1.id].T_wc.copy()
        prev = self.buffer[-2]["index"] if len(self.buffer) > 1 else None
        self.prev_T_wc = self._frame_pose(prev) if prev is not None and prev in self.frames else self.last_T_wc
        self.last_kf_index = frame.index
        self.ref_kf_tracked = int((self.trk_mp >= 0).sum())
        self._top_up(cur["gray"], force=True)
        self.buffer = []
        info = {"init_frames": self.init_frames, "init_parallax_deg": tv.median_parallax_deg,
                "init_points": len(tv.points), "new_keyframes": [self._public_keyframe(kf) for kf in made]}
        for kf in made:
            moved.pop(kf.id, None)
        return TrackResult(frame.index, float(frame.timestamp), self.last_T_wc.copy(), TrackStatus.TRACKING,
                           new_keyframe=self._public_keyframe(kf1), moved_keyframes=moved, info=info)

    def _backward_keyframe(self, kf0: KeyframeState, kf1: KeyframeState) -> KeyframeState | None:
        """Map what the camera saw before the initialisation pair: the earliest buffered frame posed by PnP that
        triangulates at least ``min_tracked_points`` new points with the reference keyframe (the tracks the two share,
        checked like any keyframe's) becomes a keyframe. Without it that part of the scene has no map points, and a
        camera that turns back to where it started tracks a thin map there (the frames before the reference only get
        fallback poses). -> the new keyframe, or None."""
        ref = self.buffer[self.ref_buffer_pos]
        track_point = {int(t): int(mp) for t, mp in zip(self.trk_id, self.trk_mp) if mp >= 0}
        pos_cur = {int(t): i for i, t in enumerate(self.trk_id)}
        for pos in range(self.ref_buffer_pos):
            b = self.buffer[pos]
            if self.frames[b["index"]]["source"] != "pnp":
                continue
            ib, ir = _common(b["ids"], ref["ids"])
            new = np.array([track_point.get(int(t), -1) < 0 for t in b["ids"][ib]], bool)
            ib, ir = ib[new], ir[new]
            if len(ib) < self.cfg.min_tracked_points:
                continue
            T_b = self._frame_pose(b["index"])
            Tb_cw = inv_pose(T_b)
            uv_b, uv_r = b["uv"][ib].astype(np.float64), ref["uv"][ir].astype(np.float64)
            X = triangulate(Tb_cw, kf0.T_cw, uv_b, uv_r, self.K)
            ok = check_triangulated(Tb_cw, kf0.T_cw, X, uv_b, uv_r, self.K, self.cfg.triangulation_max_err_px,
                                    self.cfg.triangulation_min_parallax_deg)
            if ok.sum() < self.cfg.min_tracked_points:
                continue
            kf = self._new_keyframe_state(b["index"], b["timestamp"], b["image"], b["gray"], T_b)
            for t, uv in zip(b["ids"], b["uv"]):  # the points of the pair this frame sees
                mp = track_point.get(int(t), -1)
                if mp >= 0 and mp in self.map.obs:
                    self.map.obs[mp][kf.id] = uv.astype(np.float64)
            for j in np.flatnonzero(ok):
                t = int(b["ids"][ib[j]])
                obs = {kf.id: uv_b[j], kf0.id: uv_r[j]}
                i = pos_cur.get(t)
                if i is not None:  # still tracked at the current keyframe: observed there too when it agrees
                    uvp, z = project(kf1.T_cw, X[j:j + 1], self.K)
                    if z[0] > 0 and np.linalg.norm(uvp[0] - self.trk_uv[i]) < self.cfg.triangulation_max_err_px:
                        obs[kf1.id] = self.trk_uv[i].astype(np.float64)
                pid = self.map.add(X[j], _colour(b["image"], uv_b[j]), obs)
                if kf1.id in obs:
                    self.trk_mp[i] = pid
                    self.trk_first_kf.pop(t, None)
            self._attach(b["index"], b["timestamp"], kf.id, np.eye(4), "keyframe")
            return kf
        return None

    def _pose_buffered_frames(self) -> None:
        """Poses for the frames buffered before initialisation: PnP on their tracked map points, walking outwards from
        the reference frame; where too few points are shared the frame gets the rotation-only fallback (the rotation
        from its tracks shared with the neighbour already posed, that neighbour's position)."""
        ref = self.buffer[self.ref_buffer_pos]
        track_point = {int(t): int(mp) for t, mp in zip(self.trk_id, self.trk_mp) if mp >= 0}
        order = list(range(self.ref_buffer_pos + 1, len(self.buffer) - 1)) + \
            list(range(self.ref_buffer_pos - 1, -1, -1))
        posed = {self.ref_buffer_pos: self._frame_pose(ref["index"]), len(self.buffer) - 1:
                 self._frame_pose(self.buffer[-1]["index"])}
        kf_ref = self.kf_order[0]
        for pos in order:
            b = self.buffer[pos]
            nb = pos - 1 if pos > self.ref_buffer_pos else pos + 1
            T_guess = posed[nb]
            mps = np.array([track_point.get(int(t), -1) for t in b["ids"]])
            has = mps >= 0
            T_wc, source = None, "pnp"
            if has.sum() >= max(12, self.cfg.min_tracked_points // 2):
                sol = solve_pnp(self.map.points_of(mps[has]), b["uv"][has].astype(np.float64), self.K,
                                inv_pose(T_guess), self.cfg.pnp_reprojection_px, self.cfg.huber_px)
                if sol is not None and sol[1].sum() >= 12:
                    T_wc = inv_pose(sol[0])
                    self.frame_obs[b["index"]] = (mps[has][sol[1]].copy(), b["uv"][has][sol[1]].astype(np.float32))
            if T_wc is None:
                nbb = self.buffer[nb]
                a, c = _common(nbb["ids"], b["ids"])
                T_wc = T_guess.copy()
                source = "motion_fallback"
                if len(a) >= 8:
                    # b_nb ~ R b_this: R = R_cw(nb) R_wc(this), so R_wc(this) = R_wc(nb) R (pure rotation between them)
                    R = rotation_between(bearings(b["uv"][c].astype(np.float64), self.K),
                                         bearings(nbb["uv"][a].astype(np.float64), self.K))
                    T_wc[:3, :3] = T_guess[:3, :3] @ R
                    source = "rotation_only_fallback"
            posed[pos] = T_wc
            self._attach(b["index"], b["timestamp"], kf_ref, inv_pose(self.kfs[kf_ref].T_wc) @ T_wc, source)

    # ------------------------------------------------------------------------------------------------ tracking
    def _predict(self) -> np.ndarray:
        """Constant-velocity motion model: T_pred = T_last (T_prev^-1 T_last)."""
        if self.prev_T_wc is None:
            return self.last_T_wc.copy()
        return orthonormalize(self.last_T_wc @ (inv_pose(self.prev_T_wc) @ self.last_T_wc))

    def _track_mapped(self, frame: Frame, image: np.ndarray, gray: np.ndarray, pyr: list[np.ndarray]) -> TrackResult:
        T_pred = self._predict()
        info: dict[str, Any] = {}
        status = TrackStatus.TRACKING
        guess = self._klt_guess(T_pred)
        self._klt_step(pyr, guess)
        self._hybrid_used = False
        T_wc, n_inl = self._pose_from_tracks(T_pred)
        if T_wc is None or (self.trk_mp >= 0).sum() < self.cfg.reacquire_below:
            # few map points in view: bring back points of nearby keyframes by projection, then solve again
            T_view = T_wc if T_wc is not None else (self._rotation_only_pose() if self.lost else T_pred)
            if T_view is None:
                T_view = T_pred
            info["reacquired"] = self._reacquire(gray, T_view)
            if info["reacquired"]:
                T_wc, n_inl = self._pose_from_tracks(T_view)
        info["inliers"] = n_inl
        if T_wc is not None and self._hybrid_used:
            info["pose_source"] = "hybrid"
        if T_wc is None:
            if not self.lost:
                self.lost, self.lost_since = True, frame.index
            T_rot = self._rotation_only_pose()
            reloc = None
            if (frame.index - self.lost_since) % self.cfg.reloc_every == 0:
                reloc = self._relocalize(gray, T_rot if T_rot is not None else T_pred)
            if reloc is not None:
                T_wc, n_inl = reloc
                status = TrackStatus.RELOCALIZED
                self.lost = False
                info["inliers"] = n_inl
            else:
                status = TrackStatus.LOST
                if T_rot is not None:
                    T_wc = T_rot
                    info["pose_source"] = "rotation_only_fallback"
                else:
                    T_wc = self.last_T_wc.copy()
                    info["pose_source"] = "hold_fallback"
        elif self.lost:
            status = TrackStatus.RELOCALIZED  # back on the map through the tracks / reacquired points
            self.lost = False
        self.prev_T_wc, self.last_T_wc = self.last_T_wc, T_wc
        if status != TrackStatus.LOST and "pose_source" not in info:
            has = self.trk_mp >= 0
            self.frame_obs[frame.index] = (self.trk_mp[has].astype(np.int64), self.trk_uv[has].astype(np.float32))
        new_kf, moved = None, {}
        if status != TrackStatus.LOST and self._need_keyframe(frame.index, T_wc, status):
            self._sync()  # a new keyframe triangulates and adjusts against the adjusted map
            kf = self._make_keyframe(frame, image, gray, T_wc)
            self._attach(frame.index, float(frame.timestamp), kf.id, np.eye(4), "keyframe")  # follows kf's BA
            if self.cfg.background_keyframes:
                problem = self._ba_problem()
                fut = self._executor("ba").submit(self._background_ba, problem, kf.gray)
                self._pending_ba = (problem, fut, kf.id)
                snap = self._pointmap_snapshot(kf)
                kf.pointmap_future = self._executor("pointmap").submit(self._pointmap_compute, snap, problem, fut)
            else:
                moved = self._local_ba()
                self.last_T_wc = self.kfs[kf.id].T_wc.copy()
                self._finish_keyframe(kf)
                moved.pop(kf.id, None)
            new_kf = self._public_keyframe(kf)
            self._top_up(gray, force=True)
        else:
            kf_id = self.kf_order[-1]
            self._attach(frame.index, float(frame.timestamp), kf_id, inv_pose(self.kfs[kf_id].T_wc) @ T_wc,
                         info.get("pose_source", "pnp"))
            self._top_up(gray)
        return TrackResult(frame.index, float(frame.timestamp), self.last_T_wc.copy(), status, new_keyframe=new_kf,
                           moved_keyframes=moved, info=info)

    def _klt_guess(self, T_pred: np.ndarray) -> np.ndarray | None:
        """Predicted pixel of every track: map points projected with the predicted pose, the others moved by the
        predicted rotation (the infinite homography K R K^-1)."""
        if len(self.trk_id) == 0 or self.last_T_wc is None:
            return None
        T_cw = inv_pose(T_pred)
        R_rel = T_cw[:3, :3] @ self.last_T_wc[:3, :3]  # last camera -> predicted camera
        Hinf = self.K @ R_rel @ np.linalg.inv(self.K)
        x = np.concatenate([self.trk_uv.astype(np.float64), np.ones((len(self.trk_uv), 1))], 1) @ Hinf.T
        guess = x[:, :2] / np.where(np.abs(x[:, 2:]) < 1e-9, 1e-9, x[:, 2:])
        has = self.trk_mp >= 0
        if has.any():
            uv, z = project(T_cw, self.map.points_of(self.trk_mp[has]), self.K)
            good = z > 0
            g = guess[has]
            g[good] = uv[good]
            guess[has] = g
        h, w = self.intrinsics.height, self.intrinsics.width
        bad = ~np.all(np.isfinite(guess), 1) | (guess[:, 0] < -w) | (guess[:, 0] > 2 * w) | (guess[:, 1] < -h) | \
            (guess[:, 1] > 2 * h)
        guess[bad] = self.trk_uv[bad]
        return guess.astype(np.float32)

    def _reacquire(self, gray: np.ndarray, T_wc: np.ndarray) -> int:
        """Local-map tracking: map points of the keyframes that look most like ``T_wc`` which no track follows are
        projected into the frame and searched there by KLT from the keyframe's image (seeded at the projection,
        forward-backward checked, kept within ``reacquire_radius_px`` of it) -> number of points brought back."""
        T_cw = inv_pose(T_wc)
        h, w = self.intrinsics.height, self.intrinsics.width
        z = T_wc[:3, 2]
        order = sorted(self.kf_order, key=lambda k: -float(self.kfs[k].T_wc[:3, 2] @ z))[:self.cfg.reacquire_keyframes]
        tracked = {int(m) for m in self.trk_mp if m >= 0}
        added = 0
        for k in order:
            kf = self.kfs[k]
            pids = np.array([p for p, o in self.map.obs.items() if k in o and p not in tracked], np.int64)
            if len(pids) < 5:
                continue
            X = self.map.points_of(pids)
            uv, zc = project(T_cw, X, self.K)
            inside = (zc > 0) & (uv[:, 0] >= 4) & (uv[:, 0] < w - 4) & (uv[:, 1] >= 4) & (uv[:, 1] < h - 4)
            if inside.sum() < 5:
                continue
            pids, uv = pids[inside], uv[inside]
            uv_kf = np.stack([self.map.obs[int(p)][k] for p in pids]).astype(np.float32)
            found, ok = self.klt.track(kf.gray, gray, uv_kf, uv.astype(np.float32))
            ok &= np.linalg.norm(found - uv, axis=1) < self.cfg.reacquire_radius_px
            if not ok.any():
                continue
            n = int(ok.sum())
            self.trk_uv = np.concatenate([self.trk_uv, found[ok]]).astype(np.float32)
            self.trk_id = np.concatenate([self.trk_id, np.arange(self.next_track, self.next_track + n)])
            self.trk_mp = np.concatenate([self.trk_mp, pids[ok]])
            self.next_track += n
            tracked.update(int(p) for p in pids[ok])
            added += n
        return added

    def _rotation_only_pose(self) -> np.ndarray | None:
        """Fallback pose while lost: the rotation from the previous frame by a trimmed Kabsch fit of the tracks' rays,
        the position held (for a hand-held camera that mostly rotates, the honest guess when no map point is seen)."""
        if self.prev_ids is None:
            return None
        R = _track_rotation(self.prev_ids, self.prev_uv, self.trk_id, self.trk_uv, self.K)  # previous -> current
        if R is None:
            return None
        T = self.last_T_wc.copy()
        T[:3, :3] = self.last_T_wc[:3, :3] @ R.T
        return T

    def _pose_from_tracks(self, T_pred: np.ndarray) -> tuple[np.ndarray | None, int]:
        has = np.flatnonzero(self.trk_mp >= 0)
        alive = np.array([int(self.trk_mp[i]) in self.map.xyz for i in has], bool)
        for i in has[~alive]:
            self.trk_mp[i] = -1
        has = has[alive]
        sol = None
        if len(has) >= self.cfg.min_tracked_points:
            sol = solve_pnp(self.map.points_of(self.trk_mp[has]), self.trk_uv[has].astype(np.float64), self.K,
                            inv_pose(T_pred), self.cfg.pnp_reprojection_px, self.cfg.huber_px)
        if sol is None or sol[1].sum() < self.cfg.min_tracked_points:
            sol = self._hybrid_pose(has, T_pred)
            if sol is None:
                return None, 0 if sol is None else int(sol[1].sum())
        T_cw, inl = sol
        # outlier tracks of map points are dropped (their KLT position is unreliable)
        keep = np.ones(len(self.trk_id), bool)
        keep[has[~inl]] = False
        self._keep(keep)
        return inv_pose(T_cw), int(inl.sum())

    def _hybrid_pose(self, has: np.ndarray, T_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Pose from few map points plus the rays of the tracks without a point (points at infinity, seen in the
        previous frame): the rotation stays measured while the camera turns away from the map. Needs
        ``hybrid_min_points`` map-point inliers and ``hybrid_min_directions`` rays; otherwise None."""
        if len(has) < self.cfg.hybrid_min_points or self.prev_ids is None:
            return None
        free = np.flatnonzero(self.trk_mp < 0)
        a, b = _common(self.prev_ids, self.trk_id[free])
        if len(a) < self.cfg.hybrid_min_directions:
            return None
        d_w = bearings(self.prev_uv[a].astype(np.float64), self.K) @ self.last_T_wc[:3, :3].T
        uv_d = self.trk_uv[free[b]].astype(np.float64)
        X = self.map.points_of(self.trk_mp[has])
        uv = self.trk_uv[has].astype(np.float64)
        T_start = self._rotation_only_pose()
        T_start = inv_pose(T_start if T_start is not None else T_pred)
        T, inl = refine_pose(T_start, X, uv, self.K, self.cfg.huber_px, 10, self.cfg.pnp_reprojection_px * 2, d_w,
                             uv_d, self.cfg.hybrid_direction_weight)
        if inl.sum() < self.cfg.hybrid_min_points:
            return None
        T, _ = refine_pose(T, X[inl], uv[inl], self.K, self.cfg.huber_px, 5, self.cfg.pnp_reprojection_px, d_w, uv_d,
                           self.cfg.hybrid_direction_weight)
        uvp, z = project(T, X, self.K)
        inl = (z > 0) & (np.linalg.norm(uvp - uv, axis=1) < self.cfg.pnp_reprojection_px)
        if inl.sum() < self.cfg.hybrid_min_points:
            return None
        self._hybrid_used = True
        return T, inl

    def _need_keyframe(self, index: int, T_wc: np.ndarray, status: TrackStatus) -> bool:
        if status == TrackStatus.RELOCALIZED:
            return True
        n_tracked = int((self.trk_mp >= 0).sum())
        if n_tracked < self.cfg.keyframe_min_tracked_ratio * max(self.ref_kf_tracked, 1):
            return True
        if index - self.last_kf_index >= self.cfg.keyframe_max_interval:
            return True
        kf = self.kfs[self.kf_order[-1]]
        # translation parallax: baseline over median scene depth, as an angle
        base = np.linalg.norm(T_wc[:3, 3] - kf.T_wc[:3, 3])
        if kf.median_depth > 0:
            ang = np.degrees(np.arctan2(base, kf.median_depth))
            if ang >= self.cfg.keyframe_min_parallax_deg:
                return True
        return False

    def _sparse_median_depth(self, kf: KeyframeState) -> float:
        """Median depth of the keyframe's map points, one per pixel as they land in its pointmap (the last wins)."""
        uv, z = self._sparse_in(kf)
        h, w = self.intrinsics.height, self.intrinsics.width
        ij = np.round(uv).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        if not ok.any():
            return 1.0
        pix, zz = (ij[ok, 1] * w + ij[ok, 0])[::-1], z[ok][::-1]
        _, last = np.unique(pix, return_index=True)
        return float(np.median(zz[last]))

    # ------------------------------------------------------------------------------------------------ keyframes
    def _new_keyframe_state(self, index: int, timestamp: float, image: np.ndarray, gray: np.ndarray,
                            T_wc: np.ndarray) -> KeyframeState:
        kid = len(self.kf_order) and self.kf_order[-1] + 1
        kf = KeyframeState(kid, int(index), float(timestamp), image, gray, T_wc.copy())
        self.kfs[kid] = kf
        self.kf_order.append(kid)
        return kf

    def _make_keyframe(self, frame: Frame, image: np.ndarray, gray: np.ndarray, T_wc: np.ndarray) -> KeyframeState:
        """Record observations of tracked points, triangulate new points against the first keyframe of each track."""
        kf = self._new_keyframe_state(frame.index, float(frame.timestamp), image, gray, T_wc)
        T_cw = inv_pose(T_wc)
        by_kf: dict[int, list[int]] = {}
        for i, (t, uv, mp) in enumerate(zip(self.trk_id, self.trk_uv, self.trk_mp)):
            if mp >= 0 and int(mp) in self.map.obs:
                self.map.obs[int(mp)][kf.id] = uv.astype(np.float64)
            elif int(t) in self.trk_first_kf:
                by_kf.setdefault(self.trk_first_kf[int(t)][0], []).append(i)
            else:
                self.trk_first_kf[int(t)] = (kf.id, float(uv[0]), float(uv[1]))
        for src_id, rows in by_kf.items():
            if src_id not in self.kfs:
                continue
            src = self.kfs[src_id]
            rows = np.array(rows)
            uv0 = np.array([self.trk_first_kf[int(self.trk_id[r])][1:] for r in rows])
            uv1 = self.trk_uv[rows].astype(np.float64)
            X = triangulate(src.T_cw, T_cw, uv0, uv1, self.K)
            ok = check_triangulated(src.T_cw, T_cw, X, uv0, uv1, self.K, self.cfg.triangulation_max_err_px,
                                    self.cfg.triangulation_min_parallax_deg)
            for r, u0, x, good in zip(rows, uv0, X, ok):
                if good:
                    pid = self.map.add(x, _colour(image, self.trk_uv[r]), {src_id: u0, kf.id: self.trk_uv[r]})
                    self.trk_mp[r] = pid
                    self.trk_first_kf.pop(int(self.trk_id[r]), None)
        self.last_kf_index = frame.index
        self.ref_kf_tracked = int((self.trk_mp >= 0).sum())
        return kf

    def _finish_keyframe(self, kf: KeyframeState) -> None:
        """ORB descriptors associated to map points (relocalisation) and the pointmap (dense + sparse): here, or in
        the background thread with ``background_keyframes`` (the map's bundle adjustment is already applied)."""
        self._settle_keyframe(kf, *self.orb.detect(kf.gray))
        snap = self._pointmap_snapshot(kf)
        if self.cfg.background_keyframes:
            kf.pointmap_future = self._executor("pointmap").submit(self._pointmap_compute, snap)
        else:
            kf.points, kf.confidence = self._pointmap_compute(snap)

    def _settle_keyframe(self, kf: KeyframeState, uv_orb: np.ndarray, desc: np.ndarray) -> None:
        """What follows a keyframe's bundle adjustment (applied to the map): its pointmap's scale reference, its
        median depth (parallax test) and its ORB descriptors tied to the map points it observes."""
        kf.rho_pointmap = kf.rho  # its pointmap is built in the adjusted geometry
        kf.median_depth = self._sparse_median_depth(kf)
        self._associate_orb(kf, uv_orb, desc)

    def _associate_orb(self, kf: KeyframeState, uv_orb: np.ndarray, desc: np.ndarray) -> None:
        pids = np.array(self.map.seen_by({kf.id}), np.int64)
        orb_point = -np.ones(len(uv_orb), np.int64)
        if len(pids) and len(uv_orb):
            obs_uv = np.stack([self.map.obs[int(p)][kf.id] for p in pids])
            d = np.linalg.norm(uv_orb[:, None, :] - obs_uv[None, :, :], axis=2)
            j = np.argmin(d, axis=1)
            near = d[np.arange(len(uv_orb)), j] < self.cfg.orb_association_px
            orb_point[near] = pids[j[near]]
        kf.orb_uv, kf.orb_desc, kf.orb_point = uv_orb, desc, orb_point

    def _sparse_in(self, kf: KeyframeState) -> tuple[np.ndarray, np.ndarray]:
        """Pixels [M, 2] and depths [M] of the map points the keyframe observes (projected with the current map)."""
        pids = self.map.seen_by({kf.id})
        if not pids:
            return np.zeros((0, 2)), np.zeros(0)
        uv, z = project(kf.T_cw, self.map.points_of(np.array(pids)), self.K)
        ok = z > 0
        return uv[ok], z[ok]

    def _pointmap_snapshot(self, kf: KeyframeState) -> dict[str, Any]:
        """Copies of what the keyframe's pointmap needs (taken in the tracking thread; the map goes on changing)."""
        pos = self.kf_order.index(kf.id)
        cands = [k for k in self.kf_order[max(0, pos - 6): pos + 3] if k != kf.id]
        pids = np.array(self.map.seen_by({kf.id}), np.int64)
        return {"kf": kf.id, "gray": kf.gray, "cands": cands, "grays": {k: self.kfs[k].gray for k in cands},
                "poses": {k: self.kfs[k].T_wc.copy() for k in [*cands, kf.id]}, "pids": pids,
                "X": self.map.points_of(pids).copy()}

    def _pointmap_compute(self, snap: dict[str, Any], problem: dict[str, Any] | None = None,
                          ba: Future | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The keyframe's pointmap -> (points [H, W, 3], confidence [H, W]): its sparse points, and plane-sweep depth
        against up to two neighbours. With a pending bundle adjustment (``problem``, ``ba``) the geometry is the
        adjusted one: poses and points from its result, outlier observations and points left with fewer than two
        observations dropped, exactly as applying it to the map does."""
        kid, poses, X = snap["kf"], dict(snap["poses"]), snap["X"].copy()
        keep = np.ones(len(X), bool)
        res = ba.result()[0] if ba is not None else None
        if res is not None:
            for c, k in enumerate(problem["cams"]):
                if not problem["fixed"][c] and k in poses:
                    poses[k] = inv_pose(res.poses[c])
            ci, pi, inl = problem["ci"], problem["pi"], np.asarray(res.inlier, bool)
            n_obs = np.bincount(pi[inl], minlength=len(problem["pids"]))
            seen = np.zeros(len(problem["pids"]), bool)
            if kid in problem["cams"]:
                seen[pi[(ci == problem["cams"].index(kid)) & inl]] = True
            row = {int(p): j for j, p in enumerate(problem["pids"])}
            for i, p in enumerate(snap["pids"]):
                j = row.get(int(p))
                if j is not None:
                    X[i] = res.points[j]
                    keep[i] = seen[j] and n_obs[j] >= 2
        h, w = self.intrinsics.height, self.intrinsics.width
        uv, z = project(inv_pose(poses[kid]), X[keep], self.K) if keep.any() else (np.zeros((0, 2)), np.zeros(0))
        ok = z > 0
        uv, z = uv[ok], z[ok]
        depth, conf = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
        if self.cfg.dense and len(z) >= 10:
            nbrs = self._stereo_neighbours(kid, snap["cands"], poses, float(np.median(z)))
            if nbrs:
                T_wk = poses[kid]
                depth, conf = dense_depth(snap["gray"], [(snap["grays"][n], inv_pose(poses[n]) @ T_wk) for n in nbrs],
                                          self.K, z, self.cfg.dense_downscale, self.cfg.dense_depth_planes,
                                          self.cfg.dense_max_side, self._ba_idle.wait)
        return build_pointmap(depth, conf, uv, z, self.K)

    def _stereo_neighbours(self, kid: int, cands: list[int], poses: dict[int, np.ndarray],
                           median_depth: float) -> list[int]:
        """Up to two other keyframes for the plane sweep, best baseline first, among the nearby keyframes whose viewing
        direction stays within ``dense_max_angle_deg`` and whose baseline subtends at least ``dense_min_baseline_deg``."""
        T = poses[kid]
        out = []
        for k in cands:
            o = poses[k]
            ang = np.degrees(np.arccos(np.clip((np.trace(o[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)))
            base = np.degrees(np.arctan2(np.linalg.norm(o[:3, 3] - T[:3, 3]), median_depth))
            if ang <= self.cfg.dense_max_angle_deg and base >= self.cfg.dense_min_baseline_deg:
                out.append((base, k))
        return [k for _, k in sorted(out, reverse=True)[:2]]

    # ------------------------------------------------------------------------------------------------ BA
    def _local_ba(self) -> dict[int, np.ndarray]:
        """Bundle adjustment over the last ``ba_window`` keyframes, here and now -> {keyframe id: new Sim(3) T_wc}."""
        problem = self._ba_problem()
        return {} if problem is None else self._ba_apply(problem, self._solve_ba(problem))

    def _ba_problem(self, window: list[int] | None = None, iterations: int | None = None) -> dict[str, Any] | None:
        """The local bundle adjustment's input, copied out of the map (None when the window sees under 10 points).

        The window is the last ``ba_window`` keyframes; every ``wide_ba_every`` keyframes it widens to the last
        ``wide_ba_window`` (bounded cost; the loop of a hand-held camera looking back at what it saw is closed by the
        shared points). Keyframes outside the window that see its points are held fixed, as is its oldest one."""
        if window is None:
            n = len(self.kf_order)
            size = self.cfg.ba_window
            if self.cfg.wide_ba_every and n % self.cfg.wide_ba_every == 0:
                size = max(size, self.cfg.wide_ba_window)
            window = self.kf_order[-size:]
        wset = set(window)
        pids = np.array(self.map.seen_by(wset), np.int64)
        if len(pids) < 10:
            return None
        others = sorted({k for p in pids for k in self.map.obs[int(p)]} - wset)
        cams = others + window
        fixed = np.array([k in others for k in cams], bool)
        fixed[len(others)] = True  # the oldest keyframe of the window
        if self.cfg.ba_fix_two and len(others) == 0 and len(window) > 2:
            fixed[1] = True  # no outer anchor: hold the scale with the second keyframe too
        cam_pos = {k: i for i, k in enumerate(cams)}
        ci, pi, uvs = [], [], []
        for j, p in enumerate(pids):
            for k, uv in self.map.obs[int(p)].items():
                if k in cam_pos:
                    ci.append(cam_pos[k])
                    pi.append(j)
                    uvs.append(uv)
        return {"cams": cams, "fixed": fixed, "pids": pids, "ci": np.array(ci), "pi": np.array(pi),
                "uv": np.array(uvs), "poses": np.stack([self.kfs[k].T_cw for k in cams]),
                "X0": self.map.points_of(pids), "iterations": iterations or self.cfg.ba_iterations}

    def _solve_ba(self, p: dict[str, Any]):
        """A pure function of the problem (safe in the background thread)."""
        return bundle_adjust(p["poses"], p["X0"], p["ci"], p["pi"], p["uv"], self.K, p["fixed"], self.cfg.huber_px,
                             p["iterations"], self.cfg.ba_outlier_px)

    def _ba_apply(self, p: dict[str, Any], res) -> dict[int, np.ndarray]:
        """Write a bundle adjustment's result into the map -> {keyframe id: new Sim(3) T_wc} of the moved ones."""
        cams, fixed, pids, ci, pi, poses, X0 = p["cams"], p["fixed"], p["pids"], p["ci"], p["pi"], p["poses"], p["X0"]
        # the window's local scale change per keyframe: median ratio of the depths of its points
        moved = {}
        for c, k in enumerate(cams):
            if fixed[c]:
                continue
            kf = self.kfs[k]
            sel = pi[ci == c]
            z_old = (X0[sel] @ poses[c][:3, :3].T + poses[c][:3, 3])[:, 2]
            z_new = (res.points[sel] @ res.poses[c][:3, :3].T + res.poses[c][:3, 3])[:, 2]
            good = (z_old > 0) & (z_new > 0)
            ratio = float(np.median(z_new[good] / z_old[good])) if good.sum() >= 5 else 1.0
            old_T = kf.T_wc
            kf.T_wc = inv_pose(res.poses[c])
            kf.rho *= ratio
            if np.abs(kf.T_wc - old_T).max() > 1e-9 or ratio != 1.0:
                moved[k] = kf.sim3_T_wc()
        for j, pid in enumerate(pids):
            self.map.xyz[int(pid)] = res.points[j]
        # drop outlier observations and points left with fewer than two
        for (c, j), ok in zip(zip(ci, pi), res.inlier):
            if not ok:
                self.map.obs[int(pids[j])].pop(cams[c], None)
        dead = {int(pid) for pid in pids if len(self.map.obs[int(pid)]) < 2}
        for pid in dead:
            self.map.remove(pid)
        if dead:
            self.trk_mp[np.isin(self.trk_mp, list(dead))] = -1
        return moved

    # ------------------------------------------------------------------------------------------------ relocalise
    def _relocalize(self, gray: np.ndarray, T_guess: np.ndarray) -> tuple[np.ndarray, int] | None:
        """Match ORB features of the frame against the keyframes that look the most like the guessed viewing direction,
        PnP RANSAC on the matched map points; on success the track set restarts from the inlier matches."""
        uv_q, d_q = self.orb.detect(gray)
        if len(uv_q) < self.cfg.min_tracked_points:
            return None
        best = None
        z = T_guess[:3, 2]
        order = sorted(self.kf_order, key=lambda k: -float(self.kfs[k].T_wc[:3, 2] @ z))
        for k in order[:self.cfg.reloc_keyframes]:
            kf = self.kfs[k]
            valid = np.flatnonzero((kf.orb_point >= 0) & np.isin(kf.orb_point, list(self.map.xyz)))
            if len(valid) < self.cfg.min_tracked_points:
                continue
            m = self.orb.match(d_q, kf.orb_desc[valid])
            if len(m) < self.cfg.min_tracked_points:
                continue
            pids = kf.orb_point[valid[m[:, 1]]]
            sol = solve_pnp(self.map.points_of(pids), uv_q[m[:, 0]].astype(np.float64), self.K, None,
                            self.cfg.pnp_reprojection_px, self.cfg.huber_px)
            if sol is None:
                continue
            n = int(sol[1].sum())
            if n >= self.cfg.min_tracked_points and (best is None or n > best[0]):
                best = (n, sol[0], uv_q[m[sol[1], 0]], pids[sol[1]])
        if best is None:
            return None
        n, T_cw, uv, pids = best
        _, first = np.unique(pids, return_index=True)
        for t in self.trk_id:
            self.trk_first_kf.pop(int(t), None)
        self.trk_uv = uv[first].astype(np.float32)
        self.trk_mp = pids[first].astype(np.int64)
        self.trk_id = np.arange(self.next_track, self.next_track + len(first), dtype=np.int64)
        self.next_track += len(first)
        self._top_up(gray, force=True)
        return inv_pose(T_cw), n

    # ------------------------------------------------------------------------------------------------ poses
    def _attach(self, index: int, timestamp: float, kf_id: int, T_rel: np.ndarray, source: str) -> None:
        """Store a frame's pose relative to keyframe ``kf_id`` (T_rel [4, 4]: frame camera -> keyframe camera)."""
        self.frames[int(index)] = {"timestamp": float(timestamp), "kf": int(kf_id), "T_rel": T_rel.copy(),
                                   "rho": float(self.kfs[kf_id].rho), "source": source}

    def _frame_pose(self, index: int) -> np.ndarray:
        f = self.frames[index]
        kf = self.kfs[f["kf"]]
        T_rel = f["T_rel"].copy()
        T_rel[:3, 3] *= kf.rho / f["rho"]  # the keyframe's local Sim(3) scale change since the frame was attached
        return orthonormalize(kf.T_wc @ T_rel)

    def _resolve_pointmap(self, kf: KeyframeState) -> None:
        if kf.pointmap_future is not None:
            kf.points, kf.confidence = kf.pointmap_future.result()
            kf.pointmap_future = None

    def _public_keyframe(self, kf: KeyframeState) -> Keyframe:
        if kf.pointmap_future is not None:
            if not kf.pointmap_future.done():
                return Keyframe(kf.id, kf.frame_index, kf.timestamp, kf.image, self.intrinsics, kf.sim3_T_wc(),
                                pointmap=kf.pointmap_future)
            self._resolve_pointmap(kf)
        h, w = self.intrinsics.height, self.intrinsics.width
        pts = kf.points if kf.points is not None else np.zeros((h, w, 3), np.float32)
        conf = kf.confidence if kf.confidence is not None else np.zeros((h, w), np.float32)
        return Keyframe(kf.id, kf.frame_index, kf.timestamp, kf.image, self.intrinsics, kf.sim3_T_wc(), pts, conf)

    # ------------------------------------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        with self._lock:
            return self._state_dict()

    def _state_dict(self) -> dict[str, Any]:
        """Numpy arrays and JSON-able values only: tracks, map, keyframes, frame poses, motion model, init buffer.

        Background keyframe work is finished first, and the moved keyframes it reports are kept for the next answer."""
        self._sync()
        for k in self.kf_order:
            self._resolve_pointmap(self.kfs[k])
        s: dict[str, Any] = {
            "meta": json.dumps({"initialized": self.initialized, "n_frames": self.n_frames,
                                "init_frames": self.init_frames, "next_track": self.next_track,
                                "ref_buffer_pos": self.ref_buffer_pos, "kf_order": self.kf_order,
                                "last_kf_index": self.last_kf_index, "lost": self.lost,
                                "ref_kf_tracked": self.ref_kf_tracked, "lost_since": self.lost_since,
                                "refined": self.refined, "prev_ts": self.prev_ts, "prev2_ts": self.prev2_ts,
                                "intrinsics": self.source_intrinsics.to_dict()}),
            "trk_uv": self.trk_uv, "trk_id": self.trk_id, "trk_mp": self.trk_mp,
            "trk_first_kf": np.array([[t, k, u, v] for t, (k, u, v) in self.trk_first_kf.items()],
                                     np.float64).reshape(-1, 4),
            "prev_gray": self.prev_gray if self.prev_gray is not None else np.zeros((0, 0), np.uint8),
            "prev_ids": self.prev_ids if self.prev_ids is not None else np.zeros(0, np.int64),
            "prev_uv": self.prev_uv if self.prev_uv is not None else np.zeros((0, 2), np.float32),
            "prev2_ids": self.prev2_ids if self.prev2_ids is not None else np.zeros(0, np.int64),
            "prev2_uv": self.prev2_uv if self.prev2_uv is not None else np.zeros((0, 2), np.float32),
            "init_candidate": np.concatenate([[self.init_candidate[0]], self.init_candidate[1].ravel()])
            if self.init_candidate is not None else np.zeros(0),
            "last_T_wc": self.last_T_wc if self.last_T_wc is not None else np.zeros((0, 4)),
            "prev_T_wc": self.prev_T_wc if self.prev_T_wc is not None else np.zeros((0, 4)),
        }
        for k, v in self.map.to_arrays().items():
            s[f"map.{k}"] = v
        for k in self.kf_order:
            kf = self.kfs[k]
            for name in ("image", "gray", "T_wc", "points", "confidence", "orb_uv", "orb_desc", "orb_point"):
                s[f"kf.{k}.{name}"] = getattr(kf, name)
            s[f"kf.{k}.meta"] = json.dumps({"frame_index": kf.frame_index, "timestamp": kf.timestamp, "rho": kf.rho,
                                               "rho_pointmap": kf.rho_pointmap,
                                               "median_depth": kf.median_depth})
        idx = sorted(self.frames)
        s["frames.index"] = np.array(idx, np.int64)
        s["frames.timestamp"] = np.array([self.frames[i]["timestamp"] for i in idx], np.float64)
        s["frames.kf"] = np.array([self.frames[i]["kf"] for i in idx], np.int64)
        s["frames.T_rel"] = np.array([self.frames[i]["T_rel"] for i in idx], np.float64).reshape(-1, 4, 4)
        s["frames.rho"] = np.array([self.frames[i]["rho"] for i in idx], np.float64)
        s["frames.source"] = json.dumps([self.frames[i]["source"] for i in idx])
        obs_idx = sorted(self.frame_obs)
        s["frame_obs.index"] = np.array(obs_idx, np.int64)
        s["frame_obs.count"] = np.array([len(self.frame_obs[i][0]) for i in obs_idx], np.int64)
        s["frame_obs.mp"] = np.concatenate([self.frame_obs[i][0] for i in obs_idx] or [np.zeros(0, np.int64)])
        s["frame_obs.uv"] = np.concatenate([self.frame_obs[i][1] for i in obs_idx] or [np.zeros((0, 2), np.float32)])
        moved = sorted(self._pending_moved)  # adjustments not yet handed out: the next answer after a restore has them
        s["pending_moved.ids"] = np.array(moved, np.int64)
        s["pending_moved.T"] = np.array([self._pending_moved[k] for k in moved], np.float64).reshape(-1, 4, 4)
        s["buffer.meta"] = json.dumps([{"index": b["index"], "timestamp": b["timestamp"]} for b in self.buffer])
        for j, b in enumerate(self.buffer):
            for name in ("image", "gray", "ids", "uv"):
                s[f"buffer.{j}.{name}"] = b[name]
        return s

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with self._lock:
            self._load_state_dict(state)

    def _load_state_dict(self, state: dict[str, Any]) -> None:
        meta = json.loads(state["meta"])
        if Intrinsics.from_dict(meta["intrinsics"]) != self.source_intrinsics:
            raise ValueError("state was saved by a frontend with different intrinsics")
        self._sync()  # a background job still running belongs to the state being replaced
        self._reset()
        self.initialized, self.n_frames, self.init_frames = meta["initialized"], meta["n_frames"], meta["init_frames"]
        self.next_track, self.ref_buffer_pos = meta["next_track"], meta["ref_buffer_pos"]
        self.kf_order, self.last_kf_index = [int(k) for k in meta["kf_order"]], meta["last_kf_index"]
        self.lost, self.ref_kf_tracked = meta["lost"], meta["ref_kf_tracked"]
        self.lost_since = int(meta["lost_since"])
        ic = np.asarray(state["init_candidate"], np.float64)
        self.init_candidate = (int(ic[0]), ic[1:].reshape(4, 4)) if ic.size else None
        self.trk_uv = np.asarray(state["trk_uv"], np.float32)
        self.trk_id = np.asarray(state["trk_id"], np.int64)
        self.trk_mp = np.asarray(state["trk_mp"], np.int64)
        self.trk_first_kf = {int(t): (int(k), float(u), float(v)) for t, k, u, v in state["trk_first_kf"]}
        pg = np.asarray(state["prev_gray"])
        self.prev_gray = pg if pg.size else None
        if pg.size:
            self.prev_ids = np.asarray(state["prev_ids"], np.int64)
            self.prev_uv = np.asarray(state["prev_uv"], np.float32)
        self.prev_pyr = self.klt.pyramid(pg) if pg.size else None
        self.prev_ts, self.prev2_ts = meta.get("prev_ts"), meta.get("prev2_ts")
        if self.prev2_ts is not None and "prev2_ids" in state:
            self.prev2_ids = np.asarray(state["prev2_ids"], np.int64)
            self.prev2_uv = np.asarray(state["prev2_uv"], np.float32)
        lt, pt = np.asarray(state["last_T_wc"]), np.asarray(state["prev_T_wc"])
        self.last_T_wc = lt.copy() if lt.size else None
        self.prev_T_wc = pt.copy() if pt.size else None
        self.map = SparseMap.from_arrays({k[4:]: v for k, v in state.items() if k.startswith("map.")})
        for k in self.kf_order:
            km = json.loads(state[f"kf.{k}.meta"])
            kf = KeyframeState(k, int(km["frame_index"]), float(km["timestamp"]), np.asarray(state[f"kf.{k}.image"]),
                               np.asarray(state[f"kf.{k}.gray"]), np.asarray(state[f"kf.{k}.T_wc"], np.float64),
                               float(km["rho"]), float(km["rho_pointmap"]), float(km.get("median_depth", 1.0)))
            for name in ("points", "confidence", "orb_uv", "orb_desc", "orb_point"):
                setattr(kf, name, np.asarray(state[f"kf.{k}.{name}"]))
            self.kfs[k] = kf
        sources = json.loads(state["frames.source"])
        for j, i in enumerate(state["frames.index"]):
            self.frames[int(i)] = {"timestamp": float(state["frames.timestamp"][j]), "kf": int(state["frames.kf"][j]),
                                   "T_rel": np.asarray(state["frames.T_rel"][j], np.float64),
                                   "rho": float(state["frames.rho"][j]), "source": sources[j]}
        self.refined = bool(meta.get("refined", False))
        if "frame_obs.index" in state:
            ends = np.cumsum(state["frame_obs.count"])
            for i, a, b in zip(state["frame_obs.index"], ends - state["frame_obs.count"], ends):
                self.frame_obs[int(i)] = (np.asarray(state["frame_obs.mp"][a:b], np.int64),
                                          np.asarray(state["frame_obs.uv"][a:b], np.float32))
        if "pending_moved.ids" in state:
            self._pending_moved = {int(k): np.asarray(T, np.float64)
                                   for k, T in zip(state["pending_moved.ids"], state["pending_moved.T"])}
        for j, b in enumerate(json.loads(state["buffer.meta"])):
            self.buffer.append({"index": b["index"], "timestamp": b["timestamp"],
                                **{n: np.asarray(state[f"buffer.{j}.{n}"]) for n in ("image", "gray", "ids", "uv")}})


def _blas_controller():
    """A threadpoolctl controller, or None when threadpoolctl is not installed (BLAS threads then stay as they are)."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:
        return None
    return ThreadpoolController()


def _track_rotation(ids0: np.ndarray, uv0: np.ndarray, ids1: np.ndarray, uv1: np.ndarray,
                    K: np.ndarray) -> np.ndarray | None:
    """Rotation R [3, 3] with rays of frame 1 ~ R rays of frame 0 from the tracks both hold (trimmed Kabsch), or None
    when fewer than 8 agree."""
    a, b = _common(ids0, ids1)
    if len(a) < 8:
        return None
    b0 = bearings(uv0[a].astype(np.float64), K)
    b1 = bearings(uv1[b].astype(np.float64), K)
    keep = np.ones(len(a), bool)
    for _ in range(3):
        R = rotation_between(b0[keep], b1[keep])
        err = np.degrees(np.arccos(np.clip(np.sum((b0 @ R.T) * b1, 1), -1, 1)))
        keep = err < max(3 * np.median(err), 0.2)
        if keep.sum() < 8:
            return None
    return R


def _common(ids_a: np.ndarray, ids_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (in a, in b) of the track ids both arrays hold."""
    _, ia, ib = np.intersect1d(ids_a, ids_b, assume_unique=True, return_indices=True)
    return ia, ib


def _colour(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    x = int(np.clip(round(float(uv[0])), 0, w - 1))
    y = int(np.clip(round(float(uv[1])), 0, h - 1))
    return image[y, x]


__all__ = ["ClassicalFrontend"]
