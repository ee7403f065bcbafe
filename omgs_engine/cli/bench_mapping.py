"""``python -m omgs_engine.bench.mapping``: mapping quality with GT poses and depth (:mod:`omgs_engine.bench.mapping`)."""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    from ..allocator import tune_allocator

    tune_allocator()
    from ..bench import mapping
    from ..config import OmgsConfig, apply_overrides

    p = argparse.ArgumentParser(description=mapping.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="synthetic:0")
    p.add_argument("--size", default="160x120")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--keyframe-every", type=int, default=5)
    p.add_argument("--mapping-every", type=int, default=0, help="0: every non-keyframe is held out")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--no-fill-holes", action="store_true",
                   help="leave pixels without sensor depth empty (default: nearest valid depth, confidence 0.5)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="mapping config override, e.g. --set iterations_per_keyframe=50")
    p.add_argument("--save-dir", default=None, help="write render / GT / error PNGs of every view here")
    p.add_argument("--verbose", action="store_true")
    args = p.parse_args(argv)
    w, h = (int(x) for x in args.size.lower().split("x"))
    cfg = apply_overrides(OmgsConfig(), [f"mapping.{s}" for s in args.set]).mapping
    if not any(s.startswith("map_resolution=") for s in args.set):
        cfg = cfg.model_copy(update={"map_resolution": max(w, h)})
    log = (lambda m: print(m, file=sys.stderr, flush=True)) if args.verbose else None
    print(json.dumps(mapping.run(args.data, (w, h), args.frames, args.keyframe_every, args.mapping_every, cfg,
                                 args.threads, log, not args.no_fill_holes, args.save_dir)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
