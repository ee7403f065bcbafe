"""A keyframe's pointmap: its sparse map points and plane-sweep depth against up to two neighbouring keyframes,
computed from a snapshot (in the background thread, in the geometry of the pending bundle adjustment)."""

from __future__ import annotations

from concurrent.futures import Future
from typing import Any

import numpy as np

from ....lie import inv_pose
from ..geometry import project
from ..map import KeyframeState
from ..pointmap import build_pointmap, dense_depth


class DensePointmaps:
    """Mixin of :class:`ClassicalFrontend`: keyframe pointmaps (dense sweep + sparse points)."""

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


__all__ = ["DensePointmaps"]
