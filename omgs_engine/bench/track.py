"""``omgs bench track``: tracking only (no mapping) on a dataset -> trajectory, fps, ATE and pointmap depth error.

Prints figures and asserts nothing. Timing covers ``frontend.track`` calls only (reading and decoding frames excluded).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def pointmap_depth_error(keyframes, depth_of: dict[int, np.ndarray], scale: float) -> dict[str, float]:
    """Median relative depth error of keyframe pointmaps against GT depth after scale alignment.

    keyframes: Keyframe list. depth_of: frame index -> GT depth [H, W] (0 = missing). scale: the Sim(3) scale that maps
    the estimate to metres (from the trajectory alignment). Reports the dense pixels (confidence < 1) and the sparse
    ones (confidence 1) apart, plus their coverage of the image.
    """
    from ..tracking.classical.pointmap import SPARSE_CONFIDENCE

    errs = {"dense": [], "sparse": []}
    coverage = {"dense": [], "sparse": []}
    per_kf_scale_errs = []
    for kf in keyframes:
        gt = depth_of.get(kf.frame_index)
        if gt is None:
            continue
        s_kf = scale * float(np.cbrt(np.linalg.det(kf.T_wc[:3, :3])))  # the keyframe's Sim(3) scale folded in
        z = kf.points[..., 2] * s_kf
        for name, sel in (("dense", (kf.confidence > 0) & (kf.confidence < SPARSE_CONFIDENCE)),
                          ("sparse", kf.confidence >= SPARSE_CONFIDENCE)):
            v = sel & (gt > 0) & (z > 0)
            coverage[name].append(float(sel.mean()))
            if v.any():
                errs[name].append(np.abs(z[v] - gt[v]) / gt[v])
        v = (kf.confidence > 0) & (gt > 0) & (z > 0)
        if v.sum() >= 10:  # per-keyframe median scale (independent of the trajectory alignment)
            zz = kf.points[..., 2][v]
            s = np.median(gt[v] / zz)
            per_kf_scale_errs.append(np.abs(zz * s - gt[v]) / gt[v])
    out: dict[str, float] = {}
    for name in ("dense", "sparse"):
        e = np.concatenate(errs[name]) if errs[name] else np.zeros(0)
        out[f"{name}_depth_median_rel_error"] = float(np.median(e)) if len(e) else float("nan")
        out[f"{name}_pixels"] = int(len(e))
        out[f"{name}_coverage"] = float(np.mean(coverage[name])) if coverage[name] else 0.0
    e = np.concatenate(per_kf_scale_errs) if per_kf_scale_errs else np.zeros(0)
    out["pointmap_depth_median_rel_error_per_kf_scale"] = float(np.median(e)) if len(e) else float("nan")
    return out


def run_tracking(frames, frontend) -> dict:
    """Feed every frame to ``frontend``; -> results list, total tracking seconds and per-status counts."""
    results, t_total, status = [], 0.0, {}
    init_frames = None
    for fr in frames:
        t0 = time.perf_counter()
        r = frontend.track(fr)
        t_total += time.perf_counter() - t0
        results.append(r)
        status[r.status.value] = status.get(r.status.value, 0) + 1
        if init_frames is None and r.T_wc is not None:
            init_frames = len(results)
    return {"results": results, "seconds": t_total, "status": status, "init_frames": init_frames}


def cmd_bench_track(args: argparse.Namespace) -> int:
    from ..config import load_config
    from ..datasets import open_dataset, parse_size
    from ..eval.trajectory import ate, write_tum
    from ..tracking import make_frontend

    cfg = load_config(args.config, args.overrides)
    cfg.tracking.frontend = args.frontend
    size = parse_size(args.size) if args.size else None
    ds = open_dataset(args.data, size=size, max_frames=args.max_frames)
    frames = list(ds)
    if not frames:
        print("no frames", file=sys.stderr)
        return 1
    frontend = make_frontend(cfg, frames[0].intrinsics)
    run = run_tracking(frames, frontend)
    traj = frontend.trajectory()
    out: dict = {"data": args.data, "frontend": args.frontend, "size": f"{frames[0].intrinsics.width}x"
                 f"{frames[0].intrinsics.height}", "frames": len(frames), "frames_with_pose": len(traj),
                 "init_frames": run["init_frames"], "fps": len(frames) / max(run["seconds"], 1e-9),
                 "tracking_seconds": run["seconds"], "status": run["status"], "keyframes": len(frontend.keyframes())}
    if traj:
        ts = np.array([t for _, t, _ in traj])
        Ts = np.stack([T for _, _, T in traj])
        if args.out:
            Path(args.out).mkdir(parents=True, exist_ok=True)
            out["trajectory"] = str(write_tum(Path(args.out) / "trajectory.txt", ts, Ts))
        gt = [(f.timestamp, f.gt_T_wc) for f in frames if f.gt_T_wc is not None]
        if len(gt) >= 3 and len(traj) >= 3:
            res = ate(ts, Ts, np.array([t for t, _ in gt]), np.stack([T for _, T in gt]), align="sim3")
            out["ate_rmse_m"] = res.ate_rmse_m
            out["ate_scale"] = res.scale
            gp = res.gt_positions
            out["gt_path_length_m"] = float(np.linalg.norm(np.diff(gp, axis=0), axis=1).sum())
            out["ate_percent_of_path"] = 100.0 * res.ate_rmse_m / max(out["gt_path_length_m"], 1e-12)
            # what a motionless estimate scores after Sim(3) alignment (the spread of the GT positions)
            out["ate_rmse_m_static_baseline"] = float(np.sqrt(((gp - gp.mean(0)) ** 2).sum(1).mean()))
            depth_of = {f.index: f.depth for f in frames if f.depth is not None}
            if depth_of:
                out.update(pointmap_depth_error(frontend.keyframes(), depth_of, res.scale))
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>45}: {v}")
    return 0
