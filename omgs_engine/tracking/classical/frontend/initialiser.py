"""Before the map exists: buffer frames, reject tracks that break the epipolar geometry, try two-view
initialisation against the reference frame (accepted when two consecutive solutions agree), and on success build
the first map and keyframes and pose the buffered frames.

Rotation-dominated starts: each pair (reference, current frame) is first scored under the rotation-only model (the
rotation that best maps the reference's rays onto the current ones); what that model leaves unexplained, the
de-rotated flow, is the parallax a translation makes. A pair whose de-rotated flow is tracking noise
(``init_rotation_only_px``) is a pure rotation: no essential matrix is fitted to it (it could only fit noise) and the
reference is kept (with ``init_rotation_reference_deg`` it moves to the current frame once the camera turned that
far, so that the baseline to come is measured on fresh tracks: tracks followed through a long rotation drift).
When the reference loses too many tracks, the new reference is the earliest buffered frame that still shares enough
of them, not the current frame: the baseline gathered so far is kept instead of starting again from zero. On the
frame where a reference is given up, a solution that passes the parallax test is taken without waiting for a second
one (there is no next frame against that reference)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ....frame import Frame
from ....lie import inv_pose
from ...base import TrackResult, TrackStatus
from ..geometry import bearings, check_triangulated, project, rotation_between, solve_pnp, triangulate
from ..map import KeyframeState
from ..twoview import two_view_init
from .tracks import colour_at, common_ids


class Initialiser:
    """Mixin of :class:`ClassicalFrontend`: the frames before the map exists."""

    def _track_initializing(self, frame: Frame, image: np.ndarray, gray: np.ndarray,
                            pyr: list[np.ndarray]) -> TrackResult:
        self._klt_step(pyr)
        if self.buffer:
            self._reject_by_epipolar(self.buffer[-1])
            self.provisional_R_wc = self.provisional_R_wc @ self._rotation_only(self.buffer[-1]).T
        else:
            self.provisional_R_wc = np.eye(3)
        self._top_up(gray)
        device = None if frame.device is None else np.asarray(frame.device.T_wc, np.float64)
        self.buffer.append({"index": frame.index, "timestamp": float(frame.timestamp), "image": image,
                            "gray": gray, "ids": self.trk_id.copy(), "uv": self.trk_uv.copy(), "device": device})
        ref = self.buffer[self.ref_buffer_pos]
        common_ref, common_cur = common_ids(ref["ids"], self.trk_id)
        info: dict[str, Any] = {"init_candidates": len(common_ref), "provisional_R_wc": self.provisional_R_wc.copy()}
        # with device poses the pair is taken as soon as the device moved far enough (no wait for a second solution)
        device_baseline = None if device is None or ref.get("device") is None else \
            float(np.linalg.norm(device[:3, 3] - ref["device"][:3, 3]))
        by_device = device_baseline is not None and device_baseline >= self.cfg.device_init_baseline_m
        if by_device and self.cfg.device_init_noise_sigmas > 0:
            noise = self._device_noise_m()
            info["init_device_noise_m"] = noise
            # the norm of the difference of two positions with isotropic noise of RMS n has RMS sqrt(2) n
            by_device = noise is not None and device_baseline >= \
                self.cfg.device_init_baseline_m + self.cfg.device_init_noise_sigmas * np.sqrt(2.0) * noise
        # the reference is given up on this frame when it lost too many tracks
        keep_ref = self._shares_enough(ref, len(common_ref))
        if len(self.buffer) - 1 > self.ref_buffer_pos and not by_device:
            rot = derotated_flow(ref["uv"][common_ref], self.trk_uv[common_cur], self.K)
            if rot is not None:
                info["init_derotated_px"], info["init_rotation_deg"] = rot
                if rot[0] < self.cfg.init_rotation_only_px:  # a pure rotation: nothing to triangulate
                    info["init_pure_rotation"] = True
                    self.init_candidate = None
                    turned = 0 < self.cfg.init_rotation_reference_deg <= rot[1]
                    if turned or not keep_ref:
                        self.ref_buffer_pos = len(self.buffer) - 1
                        info["init_reference_reset"] = True
                    return TrackResult(frame.index, float(frame.timestamp), None, TrackStatus.INITIALIZING,
                                       info=info)
        if len(self.buffer) - 1 > self.ref_buffer_pos and len(common_ref) >= self.cfg.init_min_inliers:
            tv = two_view_init(ref["uv"][common_ref].astype(np.float64), self.trk_uv[common_cur].astype(np.float64),
                               self.K, self.cfg.init_min_inliers,
                               self.cfg.device_init_min_parallax_deg if by_device else self.cfg.init_min_parallax_deg,
                               ransac_px=self.cfg.init_ransac_px)
            if tv is not None:
                info["init_parallax_deg"] = tv.median_parallax_deg
                last_chance = not keep_ref and self.cfg.init_accept_before_reset
                if by_device or self._consistent_candidate(tv) or last_chance:
                    if by_device:
                        info["init_by_device_baseline_m"] = device_baseline
                    elif last_chance and not self._consistent_candidate(tv):
                        info["init_before_reset"] = True
                    res = self._initialize(frame, tv, common_ref, common_cur)
                    res.info.update({k: v for k, v in info.items() if k.startswith(("init_by", "init_before"))})
                    return res
                self.init_candidate = (self.ref_buffer_pos, tv.T21)
            else:
                self.init_candidate = None
        if not keep_ref:  # the reference lost too many tracks: the earliest frame that still shares enough
            self.ref_buffer_pos = self._next_reference()
            info["init_reference_reset"] = True
        return TrackResult(frame.index, float(frame.timestamp), None, TrackStatus.INITIALIZING, info=info)

    def _device_noise_m(self, min_samples: int = 3) -> float | None:
        """The device's position noise (RMS over the three axes, metres) from the buffered frames' device poses:
        the median norm of their second differences (consecutive frames). For a hand-held motion sampled at camera
        rates a second difference is mostly noise (its variance six times the positions'), little acceleration.
        None with fewer than ``min_samples`` second differences."""
        p = [b["device"][:3, 3] for b in self.buffer if b.get("device") is not None]
        if len(p) < min_samples + 2:
            return None
        p = np.asarray(p)
        d2 = np.linalg.norm(p[2:] - 2.0 * p[1:-1] + p[:-2], axis=1)
        # the median norm of an isotropic 3D Gaussian is 1.538 per-axis sigmas, i.e. 0.888 of its RMS norm
        return float(np.median(d2) / 0.888 / np.sqrt(6.0))

    def _shares_enough(self, b: dict[str, Any], n_common: int) -> bool:
        """Whether buffered frame ``b`` may stay (or become) the reference: it shares ``n_common`` tracks with the
        current frame, at least ``init_min_inliers`` and ``init_reset_ratio`` of its own."""
        return n_common >= max(self.cfg.init_min_inliers, self.cfg.init_reset_ratio * len(b["ids"]))

    def _next_reference(self) -> int:
        """The new reference when the current one lost too many tracks: the earliest buffered frame after it that
        still shares enough tracks with the current frame (``_shares_enough``), so the baseline built up since then is
        kept; the current frame when none does (or with ``init_reset_keeps_baseline`` off)."""
        if self.cfg.init_reset_keeps_baseline:
            for pos in range(self.ref_buffer_pos + 1, len(self.buffer) - 1):
                b = self.buffer[pos]
                if self._shares_enough(b, len(common_ids(b["ids"], self.trk_id)[0])):
                    return pos
        return len(self.buffer) - 1

    def _rotation_only(self, prev: dict[str, Any]) -> np.ndarray:
        """The rotation R [3, 3] from the previous frame's camera to this one's under the pure-rotation model: the
        homography of the shared tracks (RANSAC), ``K^-1 H K`` brought to SO(3). Identity when too few tracks or no
        homography (a provisional pose, not a tracked one)."""
        import cv2

        a, b = common_ids(prev["ids"], self.trk_id)
        if len(a) < 8:
            return np.eye(3)
        try:
            H, _ = cv2.findHomography(prev["uv"][a], self.trk_uv[b], cv2.RANSAC, 2.0)
        except cv2.error:  # a degenerate set of tracks (frames of noise): no rotation estimate
            H = None
        if H is None:
            return np.eye(3)
        M = np.linalg.inv(self.K) @ H @ self.K
        det = np.linalg.det(M)
        if not np.isfinite(det) or abs(det) < 1e-12:
            return np.eye(3)
        U, _, Vt = np.linalg.svd(M / np.cbrt(det))
        return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt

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

        a, b = common_ids(prev["ids"], self.trk_id)
        if len(a) < 16:
            return
        try:
            _, mask = cv2.findFundamentalMat(prev["uv"][a], self.trk_uv[b], cv2.FM_RANSAC, 1.0, 0.999)
        except cv2.error:  # a degenerate set of tracks: nothing to reject them by
            mask = None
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
            pid = self.map.add(X, colour_at(cur["image"], u1), {kf0.id: u0, kf1.id: u1})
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
            ib, ir = common_ids(b["ids"], ref["ids"])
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
                pid = self.map.add(X[j], colour_at(b["image"], uv_b[j]), obs)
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
                a, c = common_ids(nbb["ids"], b["ids"])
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


def derotated_flow(uv_ref: np.ndarray, uv_cur: np.ndarray, K: np.ndarray) -> tuple[float, float] | None:
    """The rotation-only model of a pair of views from tracked pixels [N, 2] (undistorted): the rotation R that best
    maps the reference rays onto the current ones (Kabsch, refitted twice without the tracks it explains worst: those
    over three times the median residual) -> (median de-rotated flow in pixels, rotation angle in degrees), or None
    under 8 tracks. The de-rotated flow of a track is the angle between its current ray and its reference ray turned
    by R, times the focal length: zero up to tracking noise under a pure rotation, the parallax of the translation
    otherwise (the part a rotation cannot imitate)."""
    if len(uv_ref) < 8:
        return None
    b0 = bearings(np.asarray(uv_ref, np.float64), K)
    b1 = bearings(np.asarray(uv_cur, np.float64), K)
    keep = np.ones(len(b0), bool)
    for _ in range(3):
        R = rotation_between(b0[keep], b1[keep])
        err = np.arccos(np.clip(np.sum((b0 @ R.T) * b1, 1), -1.0, 1.0))
        med = float(np.median(err))
        keep = err <= 3.0 * med if med > 0 else np.ones(len(b0), bool)
        if keep.sum() < 8:
            break
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
    return float(med * 0.5 * (K[0, 0] + K[1, 1])), angle


__all__ = ["Initialiser", "derotated_flow"]
