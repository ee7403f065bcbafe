"""TUM trajectory files and timestamp association.

TUM format: one pose per line, ``timestamp tx ty tz qx qy qz qw`` (camera-to-world), ``#`` comments.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..lie import pose_from_tum, pose_to_tum


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> ([N] timestamps, [N, 4, 4] T_wc), sorted by time. Errors name the file and line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path}")
    ts: list[float] = []
    poses: list[np.ndarray] = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            vals = np.array([float(p) for p in parts])
        except ValueError:
            raise ValueError(f"{path}:{lineno}: not a number in {s!r}") from None
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"{path}:{lineno}: non-finite value in {s!r}")
        if np.linalg.norm(vals[4:]) < 1e-9:
            raise ValueError(f"{path}:{lineno}: zero quaternion")
        ts.append(vals[0])
        poses.append(pose_from_tum(vals[1:4], vals[4:]))
    if not ts:
        raise ValueError(f"{path}: no poses in the file")
    t = np.array(ts)
    order = np.argsort(t, kind="stable")
    return t[order], np.stack(poses)[order]


def write_tum(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> Path:
    """Write ``timestamps`` [N] and ``poses`` [N, 4, 4] (T_wc; a Sim(3) scale is removed from the rotation)."""
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(timestamps):
        raise ValueError(f"need [N] timestamps and [N, 4, 4] poses, got {timestamps.shape} and {poses.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T in zip(timestamps, poses):
        v = pose_to_tum(T)
        lines.append(f"{t:.6f} " + " ".join(f"{x:.9f}" for x in v))
    path.write_text("\n".join(lines) + "\n")
    return path


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one nearest-timestamp association: pairs taken greedily by increasing |t_a - t_b| <= max_dt.

    Returns index arrays (idx_a, idx_b) sorted by idx_a.
    """
    t_a = np.asarray(t_a, dtype=np.float64).reshape(-1)
    t_b = np.asarray(t_b, dtype=np.float64).reshape(-1)
    if len(t_a) == 0 or len(t_b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order_b = np.argsort(t_b, kind="stable")
    sb = t_b[order_b]
    # candidates: for every a, its neighbours in sorted b on both sides (enough for a greedy nearest matching)
    pos = np.searchsorted(sb, t_a)
    cand_a, cand_b, cand_d = [], [], []
    for off in (-2, -1, 0, 1):
        j = pos + off
        ok = (j >= 0) & (j < len(sb))
        ia = np.nonzero(ok)[0]
        jb = j[ok]
        dt = np.abs(t_a[ia] - sb[jb])
        keep = dt <= max_dt
        cand_a.append(ia[keep])
        cand_b.append(order_b[jb[keep]])
        cand_d.append(dt[keep])
    ca, cb, cd = np.concatenate(cand_a), np.concatenate(cand_b), np.concatenate(cand_d)
    order = np.lexsort((ca, cd))
    used_a = np.zeros(len(t_a), bool)
    used_b = np.zeros(len(t_b), bool)
    out_a, out_b = [], []
    for k in order:
        a, b = ca[k], cb[k]
        if not used_a[a] and not used_b[b]:
            used_a[a] = used_b[b] = True
            out_a.append(a)
            out_b.append(b)
    idx_a, idx_b = np.array(out_a, np.int64), np.array(out_b, np.int64)
    s = np.argsort(idx_a)
    return idx_a[s], idx_b[s]


__all__ = ["associate", "read_tum", "write_tum"]
