"""Device pose priors: a robust online Sim(3) between the frontend's trajectory and a device's own (ARKit, ARCore,
a headset), and the per-frame checks a device pose goes through before it is trusted.

The alignment ``A`` maps the frontend's world into the device's: ``T_dev ~ A T_est`` with ``A = (s, R, t)``. It is
fitted on a window of recent frame pairs (frames that have both a frontend pose and an accepted device pose):

- rotation: the weighted chordal mean of ``R_dev_i R_est_i^T`` (an SVD projection onto SO(3)), re-weighted by a
  Huber loss on each pair's angle residual;
- scale and translation, given the rotation: the closed form of Umeyama's problem (``s = sum w q_d . R q_e /
  sum w |q_e|^2`` on centred positions), re-weighted by a Huber loss on the position residuals, whose threshold is
  a multiple of their robust spread (from the median residual); pairs beyond ``outlier_sigmas`` robust sigmas get weight 0 (outliers).

Orientations fix the rotation even when the camera barely translates (a phone turned on the spot), positions fix the
scale. The device's own drift is followed because only the window counts; a jump of the device's world (a tracker
that relocalises and moves its origin) is detected once ``jump_frames`` consecutive residuals agree on an offset
larger than ``jump_sigmas`` robust sigmas (and ``jump_min_m``): the offset is subtracted from that frame on (a new
segment), so the session's world does not jump with the device's.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..lie import so3_log


def project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _huber_weights(r: np.ndarray, delta: float) -> np.ndarray:
    r = np.abs(r)
    return np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-12))


@dataclass
class Sim3Fit:
    """``T_dev ~ A T_est``: scale ``s``, rotation ``R`` [3, 3], translation ``t`` [3]; residuals of the fit."""

    s: float
    R: np.ndarray
    t: np.ndarray
    scale_std: float  # standard error of s (from the position residuals and the spread of the positions)
    residual_m: float  # robust RMS of the position residuals of the inliers, metres (device units)
    rotation_residual_deg: float  # median angle between R_dev and R R_est
    n_pairs: int
    n_inliers: int
    inlier: np.ndarray = field(repr=False)  # [n] bool

    def matrix(self) -> np.ndarray:
        A = np.eye(4)
        A[:3, :3], A[:3, 3] = self.s * self.R, self.t
        return A

    def apply(self, T_est: np.ndarray) -> np.ndarray:
        """A frontend pose (SE(3), its world) -> the same camera in the device's world (SE(3), metric)."""
        T = np.eye(4)
        T[:3, :3] = project_so3(self.R @ T_est[:3, :3])
        T[:3, 3] = self.s * self.R @ T_est[:3, 3] + self.t
        return T

    def inverse_apply(self, T_dev: np.ndarray) -> np.ndarray:
        """A pose in the device's world -> the frontend's world (SE(3))."""
        T = np.eye(4)
        T[:3, :3] = project_so3(self.R.T @ T_dev[:3, :3])
        T[:3, 3] = self.R.T @ (T_dev[:3, 3] - self.t) / self.s
        return T


def robust_sim3(T_est: np.ndarray, T_dev: np.ndarray, weights: np.ndarray | None = None, *,
                rot_huber_deg: float = 2.0, huber_sigmas: float = 3.0, outlier_sigmas: float = 4.5,
                min_sigma_m: float = 1e-3, iterations: int = 10) -> Sim3Fit:
    """Robust ``T_dev ~ A T_est`` over pairs of SE(3) poses [n, 4, 4] (n >= 3), prior ``weights`` [n] in [0, 1]."""
    T_est = np.asarray(T_est, np.float64)
    T_dev = np.asarray(T_dev, np.float64)
    n = len(T_est)
    if n < 3 or T_dev.shape != T_est.shape:
        raise ValueError(f"robust_sim3 needs >= 3 pose pairs of equal shape, got {T_est.shape} and {T_dev.shape}")
    w0 = np.ones(n) if weights is None else np.clip(np.asarray(weights, np.float64), 0.0, 1.0)
    if w0.sum() <= 0:
        raise ValueError("robust_sim3: every pair has weight 0")
    Re, Rd = T_est[:, :3, :3], T_dev[:, :3, :3]
    pe, pd = T_est[:, :3, 3], T_dev[:, :3, 3]

    # rotation: IRLS on the chordal mean, Huber on the angle
    w = w0.copy()
    for _ in range(iterations):
        R = project_so3(np.einsum("n,nij,nkj->ik", w, Rd, Re))
        cos = (np.einsum("ij,nik,njk->n", R, Rd, Re) - 1.0) / 2.0  # trace(R^T Rd Re^T) = cos of the angle
        ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        w = w0 * _huber_weights(ang, rot_huber_deg)

    # scale and translation given R: IRLS with a Huber loss scaled by the robust spread of the residuals
    q = pe @ R.T  # R p_est
    w = w0.copy()
    inlier = w0 > 0
    sigma = min_sigma_m
    s, t = 1.0, np.zeros(3)
    for _ in range(iterations):
        ws = w.sum()
        mq, md = (w[:, None] * q).sum(0) / ws, (w[:, None] * pd).sum(0) / ws
        qc, dc = q - mq, pd - md
        den = float((w * (qc * qc).sum(1)).sum())
        if den < 1e-18:
            s = 1.0  # the frontend's positions do not spread (yet): scale undetermined
        else:
            s = max(float((w * (qc * dc).sum(1)).sum()) / den, 1e-9)
        t = md - s * mq
        r = np.linalg.norm(pd - (s * q + t), axis=1)
        # per-axis sigma from the median residual norm (1.538 sigma for an isotropic 3D Gaussian)
        sigma = max(float(np.median(r[w0 > 0])) / 1.538, min_sigma_m)
        inlier = (r <= outlier_sigmas * sigma) & (w0 > 0)
        w = w0 * _huber_weights(r, huber_sigmas * sigma) * inlier
        if w.sum() <= 0:
            w, inlier = w0.copy(), w0 > 0
    r = np.linalg.norm(pd - (s * q + t), axis=1)
    ws = w.sum()
    qc = q - (w[:, None] * q).sum(0) / ws
    den = float((w * (qc * qc).sum(1)).sum())
    rms = float(np.sqrt((r[inlier] ** 2).mean())) if inlier.any() else float(np.sqrt((r * r).mean()))
    # per-axis residual sigma over the spread of the positions along the fit: the standard error of s
    scale_std = float(sigma / np.sqrt(den)) if den > 1e-18 else float("inf")
    return Sim3Fit(s=s, R=R, t=t, scale_std=scale_std, residual_m=rms, rotation_residual_deg=float(np.median(ang)),
                   n_pairs=n, n_inliers=int(inlier.sum()), inlier=inlier)


def check_device_motion(T_prev: np.ndarray | None, dt: float, T: np.ndarray, max_speed_mps: float,
                        max_turn_dps: float) -> str | None:
    """Why a device pose is a wild jump from the previous accepted one (None when it is not): a speed or turn rate
    over what a hand-held or head-worn device can do."""
    if T_prev is None:
        return None
    dt = max(float(dt), 1.0 / 120.0)  # timestamps may repeat or run backwards: judge as at 120 Hz at least
    d = float(np.linalg.norm(T[:3, 3] - T_prev[:3, 3]))
    if d / dt > max_speed_mps:
        return f"device pose jumped {d:.3f} m in {dt:.3f} s ({d / dt:.1f} m/s > {max_speed_mps:g} m/s)"
    a = float(np.degrees(np.linalg.norm(so3_log(T_prev[:3, :3].T @ T[:3, :3]))))
    if a / dt > max_turn_dps:
        return f"device pose turned {a:.1f} deg in {dt:.3f} s ({a / dt:.0f} deg/s > {max_turn_dps:g} deg/s)"
    return None


class DeviceAlignment:
    """The online alignment of a session: frame pairs (a frontend pose and an accepted device pose) in, the current
    :class:`Sim3Fit` and poses in the device's world out.

    Device-world jumps and single bad device poses are told apart on the frame-to-frame steps: the device's step
    against the frontend's (scaled and rotated by the fit). A step residual over ``step_sigmas`` times its robust
    spread (and over ``jump_min_m``) is judged on the next pair: when skipping the frame makes the residual small it
    was one bad pose (weight 0); when the next step is normal again the device's world jumped (its offset is then
    subtracted from that frame on). A jump the device's noise hides in one step (5 cm under 1 cm of noise is inside
    six sigmas of a step) is found a few pairs later as the change point of the residuals: the split of the last
    ``2 jump_window`` pairs whose mean residuals before and after differ most, in standard errors, over
    ``window_sigmas`` of them (and over ``jump_min_m``), where the device's own step is larger than the frontend's.
    A jump while no step can be checked (the frontend lost) is found later on the absolute residuals
    (``jump_frames`` consecutive ones agreeing on an offset over ``jump_sigmas`` times the fit's residual). A jump's
    offset, first measured on the pairs that found it, becomes the mean residual of the ``jump_window`` pairs after
    it minus that of the ones before, once they are in (local, so the frontend's own slow error cancels).

    The poses answered in the device's world are the frontend's mapped by the fit, plus the mean (Huber) residual of
    the ``smooth`` nearest pairs: the device's low-frequency agreement corrects the frontend's slow drift, the
    frontend smooths the device's frame-to-frame noise.
    """

    def __init__(self, window: int = 300, min_pairs: int = 8, max_scale_rel_std: float = 0.05, smooth: int = 15,
                 step_sigmas: float = 6.0, jump_frames: int = 3, jump_sigmas: float = 3.0, jump_min_m: float = 0.02,
                 jump_window: int = 10, window_sigmas: float = 6.0):
        self.window, self.min_pairs, self.max_scale_rel_std, self.smooth = window, min_pairs, max_scale_rel_std, smooth
        self.step_sigmas, self.jump_frames, self.jump_sigmas, self.jump_min_m = \
            step_sigmas, jump_frames, jump_sigmas, jump_min_m
        self.jump_window, self.window_sigmas = jump_window, window_sigmas
        self.offset = np.zeros(3)  # subtracted from raw device positions (the sum of the jumps found)
        self.jumps: list[dict[str, Any]] = []
        self.outliers: list[int] = []  # frames whose device pose was found to be a single bad one
        # frame index -> [T_est, T_dev raw, weight, offset in force] of the frames in the fit's window, in order
        self.pairs: collections.OrderedDict[int, list] = collections.OrderedDict()
        self.history: dict[int, list] = {}  # every pair (the same lists), for the whole trajectory
        self.device_only: dict[int, list] = {}  # accepted device poses of frames without a frontend pose (yet)
        self.fit_result: Sim3Fit | None = None
        self.correction = np.zeros(3)  # mean residual of the latest pairs under the fit
        self._step_norms: collections.deque[float] = collections.deque(maxlen=60)
        self._dev_step_norms: collections.deque[float] = collections.deque(maxlen=60)
        self._pending: tuple[int, int, np.ndarray] | None = None  # (frame, previous frame, its step residual)
        self._refine: int | None = None  # the frame of the latest jump, while its offset awaits refinement
        self._recent_residuals: collections.deque[tuple[int, np.ndarray]] = collections.deque(maxlen=jump_frames)

    @classmethod
    def from_config(cls, cfg) -> "DeviceAlignment":
        """The alignment with a session's settings (:class:`~omgs_engine.config.DevicePriorConfig`)."""
        return cls(window=cfg.window, min_pairs=cfg.min_pairs, smooth=cfg.smooth,
                   max_scale_rel_std=cfg.max_scale_rel_std)

    def state_dict(self) -> dict[str, Any]:
        """Everything :meth:`load_state_dict` needs to go on as if never stopped (the fit is recomputed from the
        pairs, which is what :meth:`refit` does after every pair anyway)."""
        keys = lambda d: [str(k) for k in d]

        def entry(v):  # [T_est (None: not posed yet), T_dev raw, weight, offset in force]
            return [None if v[0] is None else np.asarray(v[0]), np.asarray(v[1]), float(v[2]), np.asarray(v[3])]

        return {
            "offset": self.offset.copy(), "jumps": [dict(j) for j in self.jumps], "outliers": list(self.outliers),
            "history_frames": keys(self.history),
            "history": [entry(v) for v in self.history.values()],
            "pair_frames": keys(self.pairs),
            "device_only": {str(k): entry(v) for k, v in self.device_only.items()},
            "step_norms": list(self._step_norms), "dev_step_norms": list(self._dev_step_norms),
            "pending": None if self._pending is None else [int(self._pending[0]), int(self._pending[1]),
                                                           np.asarray(self._pending[2])],
            "refine": self._refine,
            "recent_residuals": [[int(i), np.asarray(r)] for i, r in self._recent_residuals],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.offset = np.asarray(state["offset"], np.float64)
        self.jumps = [dict(j) for j in state["jumps"]]
        self.outliers = [int(i) for i in state["outliers"]]
        entry = lambda v: [None if v[0] is None else np.asarray(v[0]), np.asarray(v[1]), float(v[2]),
                           np.asarray(v[3])]
        self.history = {int(k): entry(v) for k, v in zip(state["history_frames"], state["history"])}
        self.pairs = collections.OrderedDict((int(k), self.history[int(k)]) for k in state["pair_frames"])
        self.device_only = {int(k): entry(v) for k, v in state["device_only"].items()}
        self._step_norms.clear()
        self._step_norms.extend(float(x) for x in state["step_norms"])
        self._dev_step_norms.clear()
        self._dev_step_norms.extend(float(x) for x in state["dev_step_norms"])
        p = state["pending"]
        self._pending = None if p is None else (int(p[0]), int(p[1]), np.asarray(p[2]))
        self._refine = state["refine"]
        self._recent_residuals.clear()
        self._recent_residuals.extend((int(i), np.asarray(r)) for i, r in state["recent_residuals"])
        self.fit_result, self.correction = None, np.zeros(3)
        self.refit()

    def corrected(self, T_dev_raw: np.ndarray, offset: np.ndarray | None = None) -> np.ndarray:
        T = np.array(T_dev_raw, np.float64)
        T[:3, 3] -= self.offset if offset is None else offset
        return T

    @property
    def aligned(self) -> bool:
        f = self.fit_result
        return f is not None and f.n_inliers >= self.min_pairs and f.scale_std <= self.max_scale_rel_std * f.s

    def _step(self, a: int, b: int) -> np.ndarray:
        """The device's step from pair a to pair b minus the frontend's, in the device's world (metres)."""
        f = self.fit_result
        ea, da, _, oa = self.history[a]
        eb, db, _, ob = self.history[b]
        dev = (db[:3, 3] - ob) - (da[:3, 3] - oa)
        return dev - f.s * f.R @ (eb[:3, 3] - ea[:3, 3])

    def _step_threshold(self, norms=None) -> float:
        norms = self._step_norms if norms is None else norms
        sigma = float(np.median(norms)) / 1.538 if len(norms) >= 5 else np.inf
        return max(self.step_sigmas * sigma, self.jump_min_m)

    def _device_step(self, a: int, b: int) -> float:
        _, da, _, oa = self.history[a]
        _, db, _, ob = self.history[b]
        return float(np.linalg.norm((db[:3, 3] - ob) - (da[:3, 3] - oa)))

    def _set_offset(self, frames, offset: np.ndarray) -> None:
        """``offset`` in force for ``frames``: those with a pair and those the device alone posed."""
        for i in frames:
            entry = self.history.get(i) or self.device_only.get(i)
            if entry is not None:
                entry[3] = offset.copy()

    def add_pair(self, index: int, T_est: np.ndarray, T_dev_raw: np.ndarray, weight: float) -> dict[str, Any] | None:
        """Record a frame with both poses and refit; -> a jump record when this frame confirmed a device-world jump
        (its offset is then in force), else None."""
        index = int(index)
        prev = next(reversed(self.pairs)) if self.pairs else None
        entry = [np.array(T_est, np.float64), np.array(T_dev_raw, np.float64), float(weight), self.offset.copy()]
        self.pairs[index] = self.history[index] = entry
        jump = None
        f = self.fit_result
        stepped = f is not None and f.n_inliers >= self.min_pairs and prev is not None
        if stepped:
            jump = self._check_steps(index, prev)
            self._refine_jump()
        elif f is not None and self.aligned:
            jump = self._check_absolute(index)
        while len(self.pairs) > self.window:
            self.pairs.popitem(last=False)
        self.refit()
        if stepped and jump is None:
            jump = self._check_window()
            if jump is not None:
                self._refine = jump["frame"]
                self.refit()
        return jump

    def _check_steps(self, index: int, prev: int) -> dict[str, Any] | None:
        thr = self._step_threshold()
        e = self._step(prev, index)
        jump = None
        if self._pending is not None:
            k, before, e_k = self._pending
            self._pending = None
            skip = self._step(before, index) if before in self.history else e
            if np.linalg.norm(skip) < thr:  # frame k alone was off: a bad device pose
                self.history[k][2] = 0.0
                self.outliers.append(k)
                if before in self.history:  # this frame's step is taken from the one before the bad pose
                    prev, e = before, skip
            else:  # the device's world moved at frame k and stayed: a jump
                self.offset = self.offset + e_k
                self._set_offset([k, index], self.offset)
                jump = {"frame": k, "offset_m": [float(v) for v in e_k], "size_m": float(np.linalg.norm(e_k))}
                self.jumps.append(jump)
                self._refine = k
                e = self._step(prev, index)
        # an anomalous step is the device's only when the device's own step is anomalous too (the frontend's
        # tracking may jump as well: then the device's step is ordinary)
        dev_step = self._device_step(prev, index)
        if np.linalg.norm(e) > thr and dev_step > self._step_threshold(self._dev_step_norms):
            self._pending = (index, prev, e)
        else:
            self._step_norms.append(float(np.linalg.norm(e)))
            self._dev_step_norms.append(dev_step)
        return jump

    def _check_window(self) -> dict[str, Any] | None:
        """A jump inside the last ``2 jump_window`` pairs, found as the split of their residuals (under the current
        fit) into a before and an after whose mean residuals differ most in standard errors (the maximum-likelihood
        change point of a step in a mean); -> its record when one is found (its offset is then in force)."""
        m, f = self.jump_window, self.fit_result
        idx = [i for i in self.pairs if self.pairs[i][2] > 0][-2 * m:]  # single bad poses (weight 0) left out
        if f is None or len(idx) < 2 * m or self._pending is not None:
            return None
        if any(idx[0] <= jp["frame"] <= idx[-1] for jp in self.jumps):
            return None
        r = self._residuals(f, idx)
        n = len(idx)
        csum = np.cumsum(r, axis=0)
        best, p_best, d_best = 0.0, None, None
        for p in range(3, n - 2):  # at least three pairs on each side
            d = (csum[-1] - csum[p - 1]) / (n - p) - csum[p - 1] / p
            z = float(np.linalg.norm(d)) * np.sqrt(p * (n - p) / n)
            if z > best:
                best, p_best, d_best = z, p, d
        if p_best is None or p_best > n - 4:  # a split at the edge may still move: wait for one more pair
            return None
        # per-axis sigma of the residuals; the norm of a 3D standard normal is about 1.6 of it
        sigma = max(f.residual_m / np.sqrt(3.0), 1e-4)
        size = float(np.linalg.norm(d_best))
        if best <= self.window_sigmas * 1.6 * sigma or size <= self.jump_min_m:
            return None
        a, k = idx[p_best - 1], idx[p_best]
        # the device's, not the frontend's: the device's own step into frame k is the larger one
        est_step = float(np.linalg.norm(f.s * f.R @ (self.history[k][0][:3, 3] - self.history[a][0][:3, 3])))
        if self._device_step(a, k) <= est_step:
            return None
        self.offset = self.offset + d_best
        # every frame from k on: the bad single poses and the frames the device alone posed too
        self._set_offset([i for i in (*self.history, *self.device_only) if i >= k], self.offset)
        jump = {"frame": int(k), "offset_m": [float(v) for v in d_best], "size_m": size, "found_on": n}
        self.jumps.append(jump)
        return jump

    def _refine_jump(self) -> None:
        """``jump_window`` pairs after a jump: its offset, first measured on one step (one frame's noise) or on the
        pairs that found it, becomes the mean residual of those pairs after it minus that of as many before (local,
        so the frontend's own slow error cancels)."""
        k, m = self._refine, self.jump_window
        if k is None:
            return
        idx = sorted(self.history)
        j = idx.index(k)
        if len(idx) - j < m:
            return
        self._refine = None
        before, after = idx[max(0, j - m):j], idx[j:j + m]
        if not before:
            return
        fit = self.fit_result
        delta = self._mean_residual(fit, after) - self._mean_residual(fit, before)
        self.offset = self.offset + delta
        self._set_offset([i for i in idx[j:]], self.offset)
        jump = self.jumps[-1]
        v = np.asarray(jump["offset_m"]) + delta
        jump.update({"offset_m": [float(x) for x in v], "size_m": float(np.linalg.norm(v)), "refined_on": 2 * m})

    def _check_absolute(self, index: int) -> dict[str, Any] | None:
        f = self.fit_result
        T_est, T_dev, _, _ = self.history[index]
        r = self.corrected(T_dev)[:3, 3] - (f.s * f.R @ T_est[:3, 3] + f.t)
        threshold = max(self.jump_sigmas * f.residual_m, self.jump_min_m)
        if np.linalg.norm(r) > threshold:
            self._recent_residuals.append((index, r))
        else:
            self._recent_residuals.clear()
        if len(self._recent_residuals) < self.jump_frames:
            return None
        rs = np.array([v for _, v in self._recent_residuals])
        med = np.median(rs, axis=0)
        if not np.all(np.linalg.norm(rs - med, axis=1) < threshold):
            return None
        first = self._recent_residuals[0][0]
        self.offset = self.offset + med
        self._set_offset([i for i, _ in self._recent_residuals], self.offset)
        self._recent_residuals.clear()
        jump = {"frame": first, "offset_m": [float(v) for v in med], "size_m": float(np.linalg.norm(med))}
        self.jumps.append(jump)
        return jump

    def add_device_only(self, index: int, T_dev_raw: np.ndarray, weight: float) -> None:
        """A device pose of a frame the frontend did not pose when it came (initialising, lost): it joins the
        whole-trajectory alignment once the frontend's trajectory has a pose for it."""
        self.device_only[int(index)] = [None, np.array(T_dev_raw, np.float64), float(weight), self.offset.copy()]

    def update_estimates(self, poses: dict[int, np.ndarray]) -> None:
        """Replace the frontend poses of recorded frames (after bundle adjustment moved them)."""
        for i, T in poses.items():
            if i in self.history:
                self.history[i][0] = np.array(T, np.float64)

    def _arrays(self, idx: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        T_est = np.stack([self.history[i][0] for i in idx])
        T_dev = np.stack([self.corrected(self.history[i][1], self.history[i][3]) for i in idx])
        return T_est, T_dev, np.array([self.history[i][2] for i in idx])

    def _residuals(self, fit: Sim3Fit, idx: list[int]) -> np.ndarray:
        """The device positions minus the fit's image of the frontend's, [n, 3] metres."""
        T_est, T_dev, _ = self._arrays(idx)
        return T_dev[:, :3, 3] - (fit.s * T_est[:, :3, 3] @ fit.R.T + fit.t)

    def _mean_residual(self, fit: Sim3Fit, idx: list[int]) -> np.ndarray:
        if not idx:
            return np.zeros(3)
        r = self._residuals(fit, idx)
        w = np.array([self.history[i][2] for i in idx])
        n = np.linalg.norm(r, axis=1)
        delta = max(3.0 * float(np.median(n)) / 1.538, 1e-3)
        w = w * _huber_weights(n, delta)
        return (w[:, None] * r).sum(0) / w.sum() if w.sum() > 0 else np.zeros(3)

    def refit(self) -> Sim3Fit | None:
        idx = list(self.pairs)
        if len(idx) < 3:
            return None
        T_est, T_dev, w = self._arrays(idx)
        if w.sum() <= 0:
            return None
        self.fit_result = robust_sim3(T_est, T_dev, w)
        self.correction = self._mean_residual(self.fit_result, idx[-self.smooth:])
        return self.fit_result

    def to_device(self, T_est: np.ndarray) -> np.ndarray:
        """A frontend pose of the latest frames -> the device's world (the fit and the recent correction)."""
        T = self.fit_result.apply(T_est)
        T[:3, 3] += self.correction
        return T

    def world_poses(self, est: dict[int, np.ndarray], stride: int = 10) -> dict[int, np.ndarray]:
        """Offline, for a whole trajectory: frame index -> its pose in the device's world, with the frontend's latest
        poses ``est``: mapped by the fit on the ``window`` pairs centred on the frame (refitted every ``stride``
        pairs, each frame taking the nearest) plus the mean residual of its ``smooth`` nearest pairs. A frame is
        aligned by the device poses around it, not only by those of the session's last seconds."""
        for i, e in self.device_only.items():
            if i in est and i not in self.history:
                self.history[i] = e
        idx = sorted(i for i in self.history if i in est)
        if len(idx) < 3:
            return {}
        for i in idx:
            self.history[i][0] = np.array(est[i], np.float64)
        half = self.window // 2
        centres = list(range(0, len(idx), stride))
        fits = []
        for c in centres:
            lo = max(0, min(c - half, len(idx) - self.window))
            T_est, T_dev, w = self._arrays(idx[lo:lo + self.window])
            fits.append(robust_sim3(T_est, T_dev, w) if w.sum() > 0 else self.fit_result)
        pos = np.array([idx[c] for c in centres])
        sorted_idx = np.array(idx)
        out = {}
        for i, T in est.items():
            fit = fits[int(np.argmin(np.abs(pos - i)))]
            if fit is None:
                continue
            j = int(np.searchsorted(sorted_idx, i))
            lo = max(0, min(j - self.smooth // 2, len(idx) - self.smooth))
            W = fit.apply(T)
            W[:3, 3] += self._mean_residual(fit, idx[lo:lo + self.smooth])
            out[i] = W
        return out

    def status(self) -> dict[str, Any]:
        f = self.fit_result
        out: dict[str, Any] = {"aligned": self.aligned, "pairs": len(self.pairs), "jumps": list(self.jumps),
                               "outliers": len(self.outliers), "offset_m": [float(v) for v in self.offset]}
        if f is not None:
            out.update({"scale": f.s, "scale_std": f.scale_std, "residual_m": f.residual_m,
                        "rotation_residual_deg": f.rotation_residual_deg, "inliers": f.n_inliers})
        return out


__all__ = ["DeviceAlignment", "Sim3Fit", "check_device_motion", "project_so3", "robust_sim3"]
