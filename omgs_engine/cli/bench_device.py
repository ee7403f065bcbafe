"""``omgs bench device``: device pose priors, provisional poses and focal estimation (:mod:`omgs_engine.bench.device`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ._common import add_config_args


def add_parser(bsub) -> None:
    p = bsub.add_parser("device", help="device pose priors (metric scale, first pose, ATE), provisional poses, focal")
    p.add_argument("--data", required=True, help="a sequence with ground-truth poses (TUM folder, synthetic:SEED, ...)")
    p.add_argument("--size", default="320x240", help="tracking resolution WxH (default 320x240)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--seed", type=int, default=0, help="seed of the device-pose corruption")
    p.add_argument("--noise-m", type=float, default=0.01, help="device position noise, RMS metres")
    p.add_argument("--noise-deg", type=float, default=0.5, help="device angle noise, RMS degrees")
    p.add_argument("--drift", type=float, default=0.01, help="device drift at the end, fraction of the path length")
    p.add_argument("--jump-m", type=float, default=0.05, help="one jump of the device's world, metres")
    p.add_argument("--focal", action="store_true", help="also estimate the focal length with the intrinsics withheld")
    p.add_argument("--alignment-seeds", type=int, default=0, metavar="N",
                   help="instead of the runs: the online alignment alone on N corruption seeds, the ground truth "
                   "(mapped by a known similarity) standing for a perfect frontend: jumps found, scale error")
    p.add_argument("--out", default=None, help="write the figures (with date, commit, machine, command) to this JSON")
    add_config_args(p)
    p.set_defaults(_handler=cmd_bench_device)


def provenance(argv: list[str]) -> dict:
    """Date, commit and machine of a measurement, and the command that made it."""
    import datetime
    import os
    import platform
    import subprocess

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=False,
                                cwd=Path(__file__).resolve().parent).stdout.strip() or None
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, check=False,
                                    text=True, timeout=10, cwd=Path(__file__).resolve().parent).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        commit, dirty = None, None
    return {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "commit": commit,
            "dirty_tree": dirty, "machine": {"node": platform.node(), "processor": platform.processor() or
                                             platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()},
            "command": "omgs bench device " + " ".join(argv)}


def cmd_bench_device(args: argparse.Namespace) -> int:
    from ..bench.device import device_benchmark, focal_benchmark, synthetic_turn_focal
    from ..config import load_config
    from ..datasets import open_dataset, parse_size

    cfg = load_config(args.config, args.overrides)
    ds = open_dataset(args.data, size=parse_size(args.size) if args.size else None, max_frames=args.max_frames)
    frames = list(ds)
    if not frames or any(f.gt_T_wc is None for f in frames):
        print("omgs bench device: the data needs ground-truth poses for every frame", file=sys.stderr)
        return 2
    corruption = {"noise_m": args.noise_m, "noise_deg": args.noise_deg, "drift": args.drift, "jump_m": args.jump_m}
    if args.alignment_seeds > 0:
        from ..bench.device import alignment_seeds

        out = {"data": args.data, **alignment_seeds(frames, cfg, args.alignment_seeds, **corruption)}
    else:
        out = {"data": args.data, "size": f"{frames[0].intrinsics.width}x{frames[0].intrinsics.height}",
               **device_benchmark(frames, cfg, seed=args.seed, **corruption)}
    if args.focal and args.alignment_seeds <= 0:
        out["focal"] = focal_benchmark(frames, cfg)
        out["focal_synthetic_turn"] = synthetic_turn_focal()
    out["provenance"] = provenance(sys.argv[3:] if len(sys.argv) > 3 else [])
    text = json.dumps(out, indent=2, default=float)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0
