"""``omgs synth``: write a procedural synthetic scene with exact ground truth in the TUM layout."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="write a procedural synthetic scene with exact ground truth (TUM layout)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--size", default="320x240", help="WxH")
    p.add_argument("--objects", type=int, default=6)
    p.add_argument("--stacked", type=int, default=0,
                   help="small objects standing on the tables, cabinets, sofas and stools (at most one each)")
    p.add_argument("--supersample", type=int, default=1, help="odd rays per pixel side for antialiased RGB")
    p.add_argument("--out", required=True)
    p.set_defaults(_handler=cmd_synth)


def cmd_synth(args: argparse.Namespace) -> int:
    """``omgs synth``: render a sequence and write it in the TUM layout."""
    from ..datasets.base import parse_size
    from ..datasets.synthetic import render_sequence, write_tum

    w, h = parse_size(args.size)
    stacked = getattr(args, "stacked", 0)
    seq = render_sequence(args.seed, args.frames, w, h, args.objects, supersample=getattr(args, "supersample", 1),
                          n_stacked=stacked)
    out = write_tum(seq, args.out)
    n_stacked = sum(o.on >= 0 for o in seq.scene.objects)
    print(f"wrote {len(seq)} frames {w}x{h} of synthetic scene {args.seed} ({args.objects} objects"
          f"{f', {n_stacked} standing on others' if stacked else ''}) to {out}")
    return 0
