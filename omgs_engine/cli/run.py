"""``omgs run``: the whole system offline on a dataset (the work is :func:`omgs_engine.run.run_offline`)."""

from __future__ import annotations

import argparse
import json
import sys

from ._common import add_config_args


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="run the whole system offline on a dataset")
    p.add_argument("--data", required=True,
                   help="tum:PATH | 7scenes:PATH | replica:PATH | scannet:PATH | video:FILE | images:DIR | synthetic:SEED")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    p.add_argument("--size", default=None, help="tracking resolution WxH (default: config)")
    p.add_argument("--no-progress", action="store_true")
    add_config_args(p)
    p.set_defaults(_handler=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    from ..config import load_config
    from ..datasets.base import parse_size
    from ..run import run_offline

    cfg = load_config(args.config, args.overrides)
    metrics = run_offline(args.data, args.out, cfg, size=parse_size(args.size) if args.size else None, max_frames=args.max_frames,
                          stride=args.stride, progress=not args.no_progress)
    keys = ["frames", "frames_with_pose", "keyframes", "gaussians", "ate_rmse_m", "psnr", "ssim", "psnr_valid",
            "ssim_valid", "fps",
            "peak_rss_mb"]
    summary = {k: metrics.get(k) for k in keys}
    if metrics.get("frames_unreadable"):
        bad = metrics["frames_unreadable"]
        print(f"omgs run: {len(bad)} frame(s) could not be read and were skipped (first: frame {bad[0]['frame']}: "
              f"{bad[0]['error']}); all are listed in metrics.json", file=sys.stderr)
    if "segmentation" in metrics:  # the data has labels: the open-set mIoU, or why there is none
        seg = metrics["segmentation"]
        summary["miou"] = None if seg is None else seg["miou"]
        if seg is None:
            print(f"omgs run: no open-set segmentation: {metrics['segmentation_unavailable']}", file=sys.stderr)
    print(json.dumps(summary, default=float))
    if not metrics.get("frames_with_pose"):
        print("omgs run: no frame was tracked (a monocular start needs parallax: more frames, more motion or a "
              "larger --size); the outputs are empty", file=sys.stderr)
        return 1
    print(f"outputs written to {args.out}", file=sys.stderr)
    return 0
