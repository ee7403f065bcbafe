"""``omgs bench render``: the splatter's forward / backward time and memory (:mod:`omgs_engine.bench.render`)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from ..choices import Renderer, names


def add_parser(bsub) -> None:
    p = bsub.add_parser("render", help="splatter forward/backward time and memory")
    p.add_argument("--gaussians", type=int, nargs="+", default=[5000, 20000, 50000])
    p.add_argument("--size", nargs="+", default=["160x120", "320x240"], help="WxH (several allowed)")
    p.add_argument("--feature-dim", type=int, default=16)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--backend", choices=names(Renderer), default="auto")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch's default)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(_handler=cmd_bench_render)


def cmd_bench_render(args: argparse.Namespace) -> int:
    from ..datasets.base import parse_size

    sizes = [parse_size(s) for s in args.size]
    if args.backend == "gsplat":  # checked here, once, rather than as a traceback from every child process
        import importlib.util

        import torch

        if not torch.cuda.is_available():
            raise ValueError("--backend gsplat needs CUDA (this torch sees no GPU); use --backend torch or auto")
        if importlib.util.find_spec("gsplat") is None:
            raise ValueError("--backend gsplat needs the gsplat package (pip install gsplat); use --backend torch")
    for width, height in sizes:
        for n in args.gaussians:
            cfg = json.dumps([n, width, height, args.feature_dim, args.repeats, args.backend,
                              getattr(args, "threads", 0)])
            proc = subprocess.run([sys.executable, "-m", "omgs_engine.bench.render", cfg],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                print(proc.stderr, file=sys.stderr)
                return proc.returncode
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            if args.json:
                print(json.dumps(row), flush=True)
            else:
                print(f"{n:>7d} gaussians {width}x{height}: forward {row['forward_ms']:8.1f} ms  backward "
                      f"{row['backward_ms']:8.1f} ms  total {row['total_ms']:8.1f} ms  peak RSS "
                      f"{row['peak_rss_mb']:7.1f} MB  (CPU time {row['forward_cpu_ms']:.0f} + "
                      f"{row['backward_cpu_ms']:.0f} ms, {row['threads']} threads, {row['visible']} visible, {row['device']})", flush=True)
    return 0
