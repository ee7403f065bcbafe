"""Trajectory metrics: Umeyama alignment, ATE and RPE (the TUM file I/O and the association are
:mod:`omgs_engine.io.tum`'s, re-exported here).

ATE follows the TUM benchmark / evo: associate by timestamp, align the estimated positions to the GT positions
(Umeyama: Sim(3) for monocular, SE(3), or none), then statistics of the position errors. RPE compares relative motions
over ``delta`` frames (after scaling the estimate by the alignment scale).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..choices import Align
from ..io.tum import associate, read_tum, write_tum
from ..lie import inv_pose


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares ``dst ~ s R src + t`` (Umeyama 1991). src, dst [N, 3] -> (s, R [3, 3], t [3])."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama needs two [N, 3] arrays of equal shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"umeyama needs at least 3 point pairs, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = np.mean(np.sum(xs**2, axis=1))
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    if with_scale:
        if var_s < 1e-18:
            raise ValueError("umeyama: source points are all identical; scale is undefined")
        s = float(np.trace(np.diag(D) @ S) / var_s)
    else:
        s = 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


@dataclass
class AteResult:
    """Absolute trajectory error (positions, after alignment)."""

    ate_rmse_m: float
    ate_mean_m: float
    ate_median_m: float
    ate_max_m: float
    ate_std_m: float
    n_matched: int
    scale: float
    align: str
    rotation: np.ndarray = field(repr=False)  # [3, 3] alignment
    translation: np.ndarray = field(repr=False)  # [3]
    timestamps: np.ndarray = field(repr=False)  # [M] matched estimate timestamps
    est_aligned: np.ndarray = field(repr=False)  # [M, 3]
    gt_positions: np.ndarray = field(repr=False)  # [M, 3]
    errors_m: np.ndarray = field(repr=False)  # [M]

    def to_dict(self) -> dict:
        return {"ate_rmse_m": self.ate_rmse_m, "ate_mean_m": self.ate_mean_m, "ate_median_m": self.ate_median_m,
                "ate_max_m": self.ate_max_m, "ate_std_m": self.ate_std_m, "n_matched": self.n_matched,
                "scale": self.scale, "align": self.align}


def _check_traj(t: np.ndarray, T: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) != len(t):
        raise ValueError(f"{what}: need [N] timestamps and [N, 4, 4] poses, got {t.shape} and {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: poses contain NaN or inf")
    return t, T


def _matched(est_t, est_T, gt_t, gt_T, max_dt):
    est_t, est_T = _check_traj(est_t, est_T, "estimate")
    gt_t, gt_T = _check_traj(gt_t, gt_T, "ground truth")
    ie, ig = associate(est_t, gt_t, max_dt)
    return est_t[ie], est_T[ie], gt_T[ig]


def _alignment(est_p: np.ndarray, gt_p: np.ndarray, align: Align) -> tuple[float, np.ndarray, np.ndarray]:
    if align == "none":
        return 1.0, np.eye(3), np.zeros(3)
    if align not in ("sim3", "se3"):
        raise ValueError(f"align must be 'sim3', 'se3' or 'none', got {align!r}")
    return umeyama(est_p, gt_p, with_scale=align == "sim3")


def ate(est_t: np.ndarray, est_T: np.ndarray, gt_t: np.ndarray, gt_T: np.ndarray, align: Align = "sim3",
        max_dt: float = 0.02) -> AteResult:
    """ATE of an estimate (timestamps [N], T_wc [N, 4, 4]) against GT (timestamps [M], [M, 4, 4])."""
    ts, E, G = _matched(est_t, est_T, gt_t, gt_T, max_dt)
    if len(ts) < (3 if align != "none" else 1):
        raise ValueError(f"only {len(ts)} estimated poses match a GT timestamp within {max_dt} s; "
                         "check the timestamps (same clock? seconds?) or --max-dt")
    ep, gp = E[:, :3, 3], G[:, :3, 3]
    s, R, t = _alignment(ep, gp, align)
    aligned = s * ep @ R.T + t
    err = np.linalg.norm(aligned - gp, axis=1)
    return AteResult(float(np.sqrt(np.mean(err**2))), float(err.mean()), float(np.median(err)), float(err.max()),
                     float(err.std()), len(err), float(s), align, R, t, ts, aligned, gp, err)


@dataclass
class RpeResult:
    """Relative pose error over ``delta`` frames (translation in metres after alignment scale, rotation in degrees)."""

    rpe_trans_rmse_m: float
    rpe_trans_mean_m: float
    rpe_rot_rmse_deg: float
    rpe_rot_mean_deg: float
    n_pairs: int
    delta: int
    scale: float

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def rpe(est_t: np.ndarray, est_T: np.ndarray, gt_t: np.ndarray, gt_T: np.ndarray, delta: int = 1,
        align: Align = "sim3", max_dt: float = 0.02) -> RpeResult:
    """RPE between matched pose pairs (i, i + delta): E = inv(inv(G_i) G_j) inv(P_i) P_j, P the scaled estimate."""
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    ts, E, G = _matched(est_t, est_T, gt_t, gt_T, max_dt)
    if len(ts) <= delta:
        raise ValueError(f"only {len(ts)} matched poses; RPE with delta={delta} needs more")
    s = 1.0
    if align == "sim3":
        s = umeyama(E[:, :3, 3], G[:, :3, 3], with_scale=True)[0]
    P = E.copy()
    P[:, :3, 3] *= s
    # rotations of a Sim(3) estimate: remove any scale from the rotation block
    P[:, :3, :3] /= np.cbrt(np.linalg.det(P[:, :3, :3]))[:, None, None]
    trans, rot = [], []
    for i in range(len(ts) - delta):
        j = i + delta
        dg = inv_pose(G[i]) @ G[j]
        de = inv_pose(P[i]) @ P[j]
        err = inv_pose(dg) @ de
        trans.append(np.linalg.norm(err[:3, 3]))
        c = np.clip((np.trace(err[:3, :3]) - 1) / 2, -1.0, 1.0)
        rot.append(np.degrees(np.arccos(c)))
    tr, ro = np.array(trans), np.array(rot)
    return RpeResult(float(np.sqrt(np.mean(tr**2))), float(tr.mean()), float(np.sqrt(np.mean(ro**2))),
                     float(ro.mean()), len(tr), delta, float(s))


__all__ = ["AteResult", "RpeResult", "associate", "ate", "read_tum", "rpe", "umeyama", "write_tum"]
