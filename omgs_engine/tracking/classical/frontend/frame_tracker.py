"""A frame against the map: the constant-velocity prediction, the pose from the tracked map points (PnP, the
hybrid points-and-rays pose, the rotation-only fallback while lost), then a keyframe or a pose relative to the
last one."""

from __future__ import annotations

import collections
from typing import Any

import numpy as np

from ....frame import Frame
from ....lie import inv_pose, so3_exp, so3_log
from ...base import TrackResult, TrackStatus
from ..geometry import bearings, orthonormalize, project, refine_pose, solve_pnp
from .tracks import common_ids, track_rotation


class FrameTracker:
    """Mixin of :class:`ClassicalFrontend`: tracking once the map exists."""

    def _track_mapped(self, frame: Frame, image: np.ndarray, gray: np.ndarray, pyr: list[np.ndarray]) -> TrackResult:
        """A frame against the map: tracks advanced from the motion model's prediction, the pose (``_locate``), then
        a new keyframe or the pose kept relative to the last one."""
        T_pred = self._predict(float(frame.timestamp))
        info: dict[str, Any] = {}
        guess = self._klt_guess(T_pred)
        self._klt_step(pyr, guess)
        T_wc, status = self._locate(frame, gray, T_pred, info)
        self.prev_T_wc, self.last_T_wc = self.last_T_wc, T_wc
        if status != TrackStatus.LOST and "pose_source" not in info:
            has = self.trk_mp >= 0
            self.frame_obs[frame.index] = (self.trk_mp[has].astype(np.int64), self.trk_uv[has].astype(np.float32))
        new_kf, moved = None, {}
        reason = None if status == TrackStatus.LOST else self._keyframe_reason(frame.index, T_wc, status)
        if reason is not None:
            info["keyframe_reason"] = reason
            new_kf, moved = self._insert_keyframe(frame, image, gray, T_wc)
        else:
            kf_id = self.kf_order[-1]
            self._attach(frame.index, float(frame.timestamp), kf_id, inv_pose(self.kfs[kf_id].T_wc) @ T_wc,
                         info.get("pose_source", "pnp"))
            self._top_up(gray)
        return TrackResult(frame.index, float(frame.timestamp), self.last_T_wc.copy(), status, new_keyframe=new_kf,
                           moved_keyframes=moved, info=info)

    def _locate(self, frame: Frame, gray: np.ndarray, T_pred: np.ndarray,
                info: dict[str, Any]) -> tuple[np.ndarray, TrackStatus]:
        """The frame's pose from the tracked map points (map points of nearby keyframes reacquired when few are
        tracked), else relocalisation every ``reloc_every`` lost frames, else a fallback -> (T_wc, status); what was
        used goes into ``info``."""
        status = TrackStatus.TRACKING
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
        return T_wc, status

    def _predict(self, timestamp: float | None = None) -> np.ndarray:
        """Constant-velocity motion model: T_pred = T_last (T_prev^-1 T_last)^r. r is the number of frame periods
        since the last frame over the number between the last two, each gap rounded to whole periods of the stream
        (the median of its recent gaps): 1 for a stream without skips, whatever the timestamps' jitter (TUM's vary by
        up to 46 % from frame to frame), and 3 for a gap of three frames after one of one in a live stream that
        skipped frames. The step is scaled on its rotation vector and its translation; r is kept within [0, 4]."""
        if self.prev_T_wc is None:
            return self.last_T_wc.copy()
        step = inv_pose(self.prev_T_wc) @ self.last_T_wc
        r = 1.0
        if timestamp is not None and self.prev_ts is not None and self.prev2_ts is not None:
            dt_last, dt_now = self.prev_ts - self.prev2_ts, float(timestamp) - self.prev_ts
            gaps = getattr(self, "_recent_gaps", None)
            if gaps is None:
                gaps = self._recent_gaps = collections.deque(maxlen=31)
            if dt_now > 0:
                gaps.append(dt_now)
            period = float(np.median(gaps)) if gaps else 0.0
            if period > 1e-6 and dt_last > 0 and dt_now > 0:
                n_last, n_now = max(round(dt_last / period), 1), max(round(dt_now / period), 1)
                r = float(np.clip(n_now / n_last, 0.0, 4.0))
        if r != 1.0:
            scaled = np.eye(4)
            scaled[:3, :3] = so3_exp(r * so3_log(orthonormalize(step)[:3, :3]))
            scaled[:3, 3] = r * step[:3, 3]
            step = scaled
        return orthonormalize(self.last_T_wc @ step)

    def _rotation_only_pose(self) -> np.ndarray | None:
        """Fallback pose while lost: the rotation from the previous frame by a trimmed Kabsch fit of the tracks' rays,
        the position held (for a hand-held camera that mostly rotates, the honest guess when no map point is seen)."""
        if self.prev_ids is None:
            return None
        R = track_rotation(self.prev_ids, self.prev_uv, self.trk_id, self.trk_uv, self.K)  # previous -> current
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
        a, b = common_ids(self.prev_ids, self.trk_id[free])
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


__all__ = ["FrameTracker"]
