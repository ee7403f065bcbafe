"""Keyframes: when a frame becomes one (tracked ratio, parallax, interval, relocalisation), what it adds to the map
(observations, new points triangulated against the keyframe where each track was first seen), what follows its
bundle adjustment (median depth, ORB descriptors tied to map points) and the public :class:`Keyframe` handed out."""

from __future__ import annotations

import numpy as np

from ....frame import Frame
from ....keyframe import Keyframe
from ....lie import inv_pose
from ...base import TrackStatus
from ..geometry import check_triangulated, project, refine_pose, triangulate
from ..map import KeyframeState
from .tracks import colour_at


class KeyframePolicy:
    """Mixin of :class:`ClassicalFrontend`: the keyframes ``kfs`` / ``kf_order``."""

    def _keyframe_reason(self, index: int, T_wc: np.ndarray, status: TrackStatus) -> str | None:
        """Why the frame at ``T_wc`` becomes a keyframe (``relocalized``, ``tracked_ratio``: too few of the reference
        keyframe's points tracked, ``parallax``, ``interval``), or None when it does not; the reason goes into the
        frame's ``TrackResult.info["keyframe_reason"]``."""
        if status == TrackStatus.RELOCALIZED:
            return "relocalized"
        n_tracked = int((self.trk_mp >= 0).sum())
        if n_tracked < self.cfg.keyframe_min_tracked_ratio * max(self.ref_kf_tracked, 1):
            return "tracked_ratio"
        interval = index - self.last_kf_index >= self.cfg.keyframe_max_interval
        kf = self.kfs[self.kf_order[-1]]
        # translation parallax: baseline over median scene depth, as an angle
        base = np.linalg.norm(T_wc[:3, 3] - kf.T_wc[:3, 3])
        parallax = kf.median_depth > 0 and np.degrees(np.arctan2(base, kf.median_depth)) >= \
            self.cfg.keyframe_min_parallax_deg
        if not (interval or parallax):
            return None
        if self.cfg.keyframe_revisit_angle_deg > 0 and self._covering_keyframe(T_wc) is not None:
            return None
        return "parallax" if parallax else "interval"

    def _covering_keyframe(self, T_wc: np.ndarray) -> int | None:
        """The keyframe that already sees what a frame at ``T_wc`` sees, if any: its baseline to the frame subtends
        less than ``keyframe_min_parallax_deg`` (over its own median depth) and its rotation to the frame is under
        ``keyframe_revisit_angle_deg``. A revisit or a camera that stands still is then covered, and the
        parallax and interval rules add no keyframe (the tracked-ratio and relocalisation rules still do); the map,
        the semantics and their memory grow with the places seen, not with time. -> the keyframe id, or None."""
        pending = self._pending_ba[2] if self._pending_ba is not None else None  # its pose and depth not yet settled
        ids = [k for k in self.kf_order if k != pending and self.kfs[k].median_depth > 0]
        if not ids:
            return None
        T = np.stack([self.kfs[k].T_wc for k in ids])
        base = np.linalg.norm(T[:, :3, 3] - T_wc[:3, 3], axis=1)
        depth = np.array([self.kfs[k].median_depth for k in ids])
        near = np.degrees(np.arctan2(base, depth)) < self.cfg.keyframe_min_parallax_deg
        # the whole rotation between the two cameras (a roll about the optical axis counts too)
        cos = (np.einsum("kij,ij->k", T[:, :3, :3], T_wc[:3, :3]) - 1.0) / 2.0
        aligned = cos > np.cos(np.radians(self.cfg.keyframe_revisit_angle_deg))
        hit = np.flatnonzero(near & aligned)
        return int(ids[hit[np.argmin(base[hit])]]) if len(hit) else None

    def _insert_keyframe(self, frame: Frame, image: np.ndarray, gray: np.ndarray,
                         T_wc: np.ndarray) -> tuple[Keyframe, dict[int, np.ndarray]]:
        """Make the frame a keyframe: new points, then the local bundle adjustment and the keyframe's pointmap, in the
        background (``background_keyframes``) or here -> (the public keyframe, keyframes moved by this call)."""
        moved: dict[int, np.ndarray] = {}
        if self._pending_ba is not None:
            T_wc = self._pose_on_adjusted_map(frame, T_wc)
        else:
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
        return new_kf, moved

    def _pose_on_adjusted_map(self, frame: Frame, T_wc: np.ndarray) -> np.ndarray:
        """A keyframe chosen while the previous keyframe's bundle adjustment is still pending (``wait_for_ba`` off):
        its pose ``T_wc`` was found against the map as it was before that adjustment, which the keyframe must not
        triangulate against. The pose is carried with the last keyframe through the adjustment (as every frame
        attached to it is), then refined on the adjusted map points it tracks -> the pose in the adjusted map (also
        the motion model's ``last_T_wc``)."""
        kf_id = self.kf_order[-1]
        self._attach(frame.index, float(frame.timestamp), kf_id, inv_pose(self.kfs[kf_id].T_wc) @ T_wc, "pnp")
        self._sync()
        T_wc = self._frame_pose(frame.index)
        has = np.flatnonzero(self.trk_mp >= 0)
        has = has[np.array([int(self.trk_mp[i]) in self.map.xyz for i in has], bool)]
        if len(has) >= self.cfg.min_tracked_points:
            X, uv = self.map.points_of(self.trk_mp[has]), self.trk_uv[has].astype(np.float64)
            T_cw, inl = refine_pose(inv_pose(T_wc), X, uv, self.K, self.cfg.huber_px, 8, self.cfg.pnp_reprojection_px)
            if inl.sum() >= self.cfg.min_tracked_points:
                T_wc = inv_pose(T_cw)
        self.last_T_wc = T_wc.copy()
        return T_wc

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
                    pid = self.map.add(x, colour_at(image, self.trk_uv[r]), {src_id: u0, kf.id: self.trk_uv[r]})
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


__all__ = ["KeyframePolicy"]
