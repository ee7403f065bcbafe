"""``omgs bench track``: tracking only, fps and ATE (:mod:`omgs_engine.bench.track`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..choices import Frontend, names
from ._common import add_config_args


def add_parser(bsub) -> None:
    p = bsub.add_parser("track", help="tracking only: fps and ATE")
    p.add_argument("--data", required=True)
    p.add_argument("--frontend", choices=names(Frontend), default="classical")
    p.add_argument("--size", default=None, help="tracking resolution WxH (default: the data's own, at most 640 px on the long "
                   "side; 640x480 for TUM)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--json", action="store_true")
    add_config_args(p)
    p.set_defaults(_handler=cmd_bench_track)


def cmd_bench_track(args: argparse.Namespace) -> int:
    import numpy as np

    from ..bench.track import DEFAULT_MAX_SIDE, pointmap_depth_error, run_tracking
    from ..config import load_config
    from ..datasets import open_dataset, parse_size
    from ..eval.trajectory import ate, write_tum
    from ..tracking import make_frontend

    cfg = load_config(args.config, args.overrides)
    cfg.tracking.frontend = args.frontend
    size = parse_size(args.size) if args.size else None
    ds = open_dataset(args.data, size=size, max_frames=args.max_frames)
    k = ds.intrinsics
    if size is None and max(k.width, k.height) > DEFAULT_MAX_SIDE:  # the data's own size, within a CPU budget
        fit = k.fit_long_side(DEFAULT_MAX_SIDE)
        ds = open_dataset(args.data, size=(fit.width, fit.height), max_frames=args.max_frames)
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
                 "fps_cpu": len(frames) / max(run["cpu_seconds"], 1e-9), "tracking_seconds": run["seconds"],
                 "end_of_stream_seconds": run["flush_seconds"], "refined_frames": getattr(frontend, "refined_frames", 0),
                 "status": run["status"], "keyframes": len(frontend.keyframes())}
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
                out.update(pointmap_depth_error(frontend.keyframes(), depth_of))
    if args.json:
        print(json.dumps(out, allow_nan=False))
    else:
        for k, v in out.items():
            print(f"{k:>45}: {v}")
    return 0
