"""Bundle adjustment: the local window's problem copied out of the map, its solution (a pure function, safe in a
thread), writing the result back (local Sim(3) scale per keyframe, outliers dropped), and the final refinement
over every keyframe at the end of a stream."""

from __future__ import annotations

from typing import Any

import numpy as np

from ....lie import inv_pose
from ..bundle import bundle_adjust
from ..geometry import refine_pose


class LocalAdjustment:
    """Mixin of :class:`ClassicalFrontend`: bundle adjustment of the map."""

    def _local_ba(self) -> dict[int, np.ndarray]:
        """Bundle adjustment over the last ``ba_window`` keyframes, here and now -> {keyframe id: new Sim(3) T_wc}."""
        problem = self._ba_problem()
        return {} if problem is None else self._ba_apply(problem, self._solve_ba(problem))

    def _ba_problem(self, window: list[int] | None = None, iterations: int | None = None,
                    final: bool = False) -> dict[str, Any] | None:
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
        if self.cfg.ba_fix_two and len(others) == 0 and len(window) > 2 and not (final and self.focal_prior):
            # no outer anchor: hold the scale with the second keyframe too. Not in the final adjustment while the
            # focal length is free: the two keyframes' relative rotation was found with the first estimate and,
            # held, would hold the focal length near it (the scale is then left to the damping)
            fixed[1] = True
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
                "X0": self.map.points_of(pids), "iterations": iterations or self.cfg.ba_iterations,
                "K": self.K.copy(), "focal_prior": self._focal_prior_for(final),
                "principal_prior": self._principal_prior_for(final)}

    def _focal_prior_for(self, final: bool) -> tuple[float, float] | None:
        """The focal length's prior in one adjustment (None: held). The final adjustment over every keyframe takes
        the estimate's loose prior (``refine_focal``). A local one may only step from the current value: a random
        walk whose standard deviation moves the image corner by half the PnP gate (``pnp_reprojection_px`` / 2 at
        the half diagonal; 0.5 % at 320x240), so the map points outside its window, triangulated with the value
        before, stay trackable (a free step lost tracking on fast rotation)."""
        if self.focal_prior is None:
            return None
        if final:
            return self.focal_prior
        f = float(self.K[0, 0])
        corner = 0.5 * float(np.hypot(self.intrinsics.width, self.intrinsics.height))
        return f, f * 0.5 * self.cfg.pnp_reprojection_px / corner

    def _principal_prior_for(self, final: bool) -> tuple[float, float, float] | None:
        """The same for the principal point (None: held): the final adjustment takes the prior of ``refine_focal``
        (the point it started from, ``focal_principal_sigma_px``), a local one steps from the current point by a
        standard deviation of half the PnP gate in pixels (a shift of the principal point shifts the whole image)."""
        if self.principal_prior is None:
            return None
        if final:
            return self.principal_prior
        sigma = min(0.5 * self.cfg.pnp_reprojection_px, self.principal_prior[2])
        return float(self.K[0, 2]), float(self.K[1, 2]), sigma

    def _solve_ba(self, p: dict[str, Any]):
        """A pure function of the problem (safe in the background thread)."""
        return bundle_adjust(p["poses"], p["X0"], p["ci"], p["pi"], p["uv"], p["K"], p["fixed"], self.cfg.huber_px,
                             p["iterations"], self.cfg.ba_outlier_px, focal_prior=p["focal_prior"],
                             principal_prior=p["principal_prior"])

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
        if res.K is not None:
            self._set_focal(res.K, res.focal_std)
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

    def _final_refinement(self) -> dict[int, np.ndarray]:
        """End of stream: bundle adjustment over every keyframe and map point (the two oldest keyframes hold the
        gauge and the scale), then each tracked frame's pose re-solved from the points it was tracked with
        (motion-only, robust), against the adjusted map -> moved keyframes. Frames with too few surviving points keep
        their keyframe-relative pose."""
        self.refined = True
        problem = self._ba_problem(window=list(self.kf_order), iterations=self.cfg.final_ba_iterations, final=True)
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


__all__ = ["LocalAdjustment"]
