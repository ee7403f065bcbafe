"""The KLT track set: advancing the tracks (seeded by the motion model), dropping lost ones, topping up with new
corners, and bringing map points of nearby keyframes back into the set (local-map reacquisition)."""

from __future__ import annotations

import numpy as np

from ....lie import inv_pose
from ..features import detect_corners
from ..geometry import bearings, project, rotation_between


class TrackSet:
    """Mixin of :class:`ClassicalFrontend`: the tracks ``trk_uv`` / ``trk_id`` / ``trk_mp`` (pixel, track id, map point)."""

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


def track_rotation(ids0: np.ndarray, uv0: np.ndarray, ids1: np.ndarray, uv1: np.ndarray,
                   K: np.ndarray) -> np.ndarray | None:
    """Rotation R [3, 3] with rays of frame 1 ~ R rays of frame 0 from the tracks both hold (trimmed Kabsch), or None
    when fewer than 8 agree."""
    a, b = common_ids(ids0, ids1)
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


def common_ids(ids_a: np.ndarray, ids_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (in a, in b) of the track ids both arrays hold."""
    _, ia, ib = np.intersect1d(ids_a, ids_b, assume_unique=True, return_indices=True)
    return ia, ib


def colour_at(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The image's colour [3] at the pixel nearest ``uv`` (clamped to the image): a new map point's colour."""
    h, w = image.shape[:2]
    x = int(np.clip(round(float(uv[0])), 0, w - 1))
    y = int(np.clip(round(float(uv[1])), 0, h - 1))
    return image[y, x]


__all__ = ["TrackSet", "colour_at", "common_ids", "track_rotation"]
