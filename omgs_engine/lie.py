"""SO(3), SE(3) and Sim(3) in numpy (float64) and torch (any dtype), plus quaternion conversions.

Conventions:
- Poses are 4x4 matrices. ``T_wc`` maps camera coordinates to world coordinates (camera-to-world, as TUM writes them);
  ``T_cw = inv(T_wc)`` is the world-to-camera view matrix (as gsplat takes it).
- A Sim(3) element is stored as the 4x4 matrix ``[[s R, t], [0, 1]]``.
- Tangent vectors: se(3) ``[rho (3), phi (3)]``; sim(3) ``[rho (3), phi (3), sigma (1)]`` with ``s = exp(sigma)``.
- Quaternions in this project are **wxyz** (gsplat's convention); the TUM file format writes ``qx qy qz qw``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# ------------------------------------------------------------------------------------------------------------ numpy


def hat(w: np.ndarray) -> np.ndarray:
    """[3] -> [3, 3] skew-symmetric matrix."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def hat_batch(w: np.ndarray) -> np.ndarray:
    """[N, 3] -> [N, 3, 3] skew-symmetric matrices."""
    out = np.zeros((len(w), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -w[:, 2], w[:, 1]
    out[:, 1, 0], out[:, 1, 2] = w[:, 2], -w[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -w[:, 1], w[:, 0]
    return out


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: [3] axis-angle -> [3, 3] rotation."""
    w = np.asarray(w, dtype=np.float64)
    th = math.sqrt(float(w @ w))
    W = hat(w)
    if th < 1e-8:
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + math.sin(th) / th * W + (1 - math.cos(th)) / th**2 * W @ W


def so3_log(R: np.ndarray) -> np.ndarray:
    """[3, 3] rotation -> [3] axis-angle (robust near 0 and pi)."""
    q = rotmat_to_quat_wxyz(R)
    w, v = q[0], q[1:]
    n = np.linalg.norm(v)
    if n < 1e-12:
        return 2.0 * v / max(w, 1e-12)
    angle = 2.0 * np.arctan2(n, w)
    if angle > np.pi:
        angle -= 2 * np.pi
    return angle * v / n


def rotmat_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """[3, 3] -> [4] unit quaternion wxyz with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_wxyz_to_rotmat(q: np.ndarray) -> np.ndarray:
    """[4] wxyz (any norm > 0) -> [3, 3]."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion must be finite and non-zero, got {q}")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def make_pose(R: np.ndarray, t: np.ndarray, s: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = s * np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def pose_from_tum(t_xyz: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """TUM ``tx ty tz qx qy qz qw`` -> 4x4 T_wc."""
    qx, qy, qz, qw = q_xyzw
    return make_pose(quat_wxyz_to_rotmat(np.array([qw, qx, qy, qz])), t_xyz)


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """4x4 SE(3) (or Sim(3), scale removed from the rotation) -> [7] ``tx ty tz qx qy qz qw``."""
    T = np.asarray(T, dtype=np.float64)
    s = np.cbrt(np.linalg.det(T[:3, :3]))
    q = rotmat_to_quat_wxyz(T[:3, :3] / s)
    return np.array([T[0, 3], T[1, 3], T[2, 3], q[1], q[2], q[3], q[0]])


def inv_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of an SE(3) or Sim(3) 4x4 matrix."""
    T = np.asarray(T, dtype=np.float64)
    sR = T[:3, :3]
    s2 = np.cbrt(np.linalg.det(sR)) ** 2
    Rinv_s = sR.T / s2  # (sR)^-1 = R^T / s
    out = np.eye(4)
    out[:3, :3] = Rinv_s
    out[:3, 3] = -Rinv_s @ T[:3, 3]
    return out


def sim3_scale(T: np.ndarray) -> float:
    return float(np.cbrt(np.linalg.det(np.asarray(T)[:3, :3])))


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """[6] (rho, phi) -> 4x4 (scalar arithmetic on the angle: this runs in every Gauss-Newton step)."""
    xi = np.asarray(xi, dtype=np.float64)
    rho, phi = xi[:3], xi[3:6]
    th = math.sqrt(float(phi @ phi))
    W = hat(phi)
    WW = W @ W
    if th < 1e-8:
        a, b, c = 1.0, 0.5, 0.0
    else:
        a, b, c = math.sin(th) / th, (1 - math.cos(th)) / th**2, (th - math.sin(th)) / th**3
    T = np.eye(4)
    T[:3, :3] += a * W + b * WW
    T[:3, 3] = rho + (b * W + c * WW) @ rho
    return T


def se3_exp_batch(xi: np.ndarray) -> np.ndarray:
    """[N, 6] (rho, phi) -> [N, 4, 4]; ``se3_exp`` row by row in one pass (series expansions below 1e-8 rad)."""
    xi = np.asarray(xi, dtype=np.float64).reshape(-1, 6)
    rho, phi = xi[:, :3], xi[:, 3:]
    th = np.linalg.norm(phi, axis=1)
    small = th < 1e-8
    ts = np.where(small, 1.0, th)
    W = hat_batch(phi)
    WW = W @ W
    a = np.where(small, 1.0, np.sin(ts) / ts)[:, None, None]
    b = np.where(small, 0.5, (1 - np.cos(ts)) / ts**2)[:, None, None]
    c = np.where(small, 0.0, (ts - np.sin(ts)) / ts**3)[:, None, None]
    eye = np.eye(3)
    out = np.zeros((len(xi), 4, 4))
    out[:, :3, :3] = eye + a * W + b * WW
    out[:, :3, 3] = ((eye + b * W + c * WW) @ rho[:, :, None])[..., 0]
    out[:, 3, 3] = 1.0
    return out


def is_valid_pose(T: np.ndarray, tol: float = 1e-3) -> bool:
    """Finite 4x4 whose upper-left block is a (scaled) rotation."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        return False
    sR = T[:3, :3]
    det = np.linalg.det(sR)
    if det <= 0:
        return False
    R = sR / np.cbrt(det)
    return bool(np.allclose(R @ R.T, np.eye(3), atol=tol))


# ------------------------------------------------------------------------------------------------------------ torch


def hat_t(w: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3]."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([
        torch.stack([z, -w[..., 2], w[..., 1]], -1),
        torch.stack([w[..., 2], z, -w[..., 0]], -1),
        torch.stack([-w[..., 1], w[..., 0], z], -1),
    ], -2)


def so3_exp_t(w: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3], differentiable (Taylor expansion near zero)."""
    th2 = (w * w).sum(-1, keepdim=True).unsqueeze(-1)
    th = th2.clamp_min(1e-12).sqrt()
    small = th2 < 1e-8
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2.clamp_min(1e-12))
    W = hat_t(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(W)
    return eye + a * W + b * (W @ W)


def quat_wxyz_to_rotmat_t(q: torch.Tensor) -> torch.Tensor:
    """[..., 4] wxyz (normalised here) -> [..., 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat_wxyz_t(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 4] wxyz (w >= 0), via numpy-equivalent branchless formula."""
    m = R
    t = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack([
        torch.stack([1 + t, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                     m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                     1 + m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                     1 + m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1]], -1),
    ], -2)  # [..., 4, 4]
    diag = torch.stack([1 + t, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        1 + m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2], 1 + m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1]], -1)
    idx = diag.argmax(-1)
    q = torch.gather(cands, -2, idx[..., None, None].expand(idx.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[..., :1] < 0, -q, q)


def se3_exp_t(xi: torch.Tensor) -> torch.Tensor:
    """[..., 6] (rho, phi) -> [..., 4, 4], differentiable."""
    rho, phi = xi[..., :3], xi[..., 3:6]
    R = so3_exp_t(phi)
    th2 = (phi * phi).sum(-1, keepdim=True).unsqueeze(-1)
    th = th2.clamp_min(1e-12).sqrt()
    small = th2 < 1e-8
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2.clamp_min(1e-12))
    c = torch.where(small, 1.0 / 6 - th2 / 120, (th - torch.sin(th)) / (th2 * th).clamp_min(1e-12))
    W = hat_t(phi)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(W)
    V = eye + b * W + c * (W @ W)
    t = (V @ rho.unsqueeze(-1)).squeeze(-1)
    T = torch.zeros(xi.shape[:-1] + (4, 4), dtype=xi.dtype, device=xi.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def sim3_exp_t(xi: torch.Tensor) -> torch.Tensor:
    """[..., 7] (rho, phi, sigma) -> [..., 4, 4] Sim(3).

    Uses the first-order-exact left-Jacobian-free form ``[[e^sigma R, V rho], [0, 1]]`` with the SE(3) V; this is a
    valid retraction (smooth, identity at 0, derivative identity at 0), which is all Gauss-Newton needs.
    """
    T = se3_exp_t(xi[..., :6])
    s = torch.exp(xi[..., 6])[..., None, None]
    out = T.clone()
    out[..., :3, :3] = s * T[..., :3, :3]
    return out
