"""Relocalisation while lost: ORB matches against the keyframes that look most like the guessed view, PnP RANSAC on
the matched map points; the track set restarts from the inliers."""

from __future__ import annotations

import numpy as np

from ....lie import inv_pose
from ..geometry import solve_pnp


class Relocaliser:
    """Mixin of :class:`ClassicalFrontend`: finding the map again after tracking was lost."""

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


__all__ = ["Relocaliser"]
