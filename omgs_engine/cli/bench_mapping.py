"""``omgs bench mapping`` (or ``python -m omgs_engine.bench.mapping``): mapping quality with GT poses and depth
(:mod:`omgs_engine.bench.mapping`), and the map-fidelity ladder, warp and lag measurements
(:mod:`omgs_engine.bench.fidelity`)."""

from __future__ import annotations

import argparse
import json
import os
import sys


def provenance(argv: list[str] | None = None) -> dict:
    """date, commit, machine and command of a benchmark result."""
    import datetime
    import platform
    import subprocess

    import torch

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=False).stdout.strip() or None
    except OSError:
        commit = None
    cmd = "omgs bench mapping " + " ".join(sys.argv[1:] if argv is None else argv)
    return {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "commit": commit,
            "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} cores, torch threads "
                       f"{torch.get_num_threads()}, load {' '.join(f'{x:.1f}' for x in os.getloadavg())}",
            "command": cmd}


def _emit(result: dict, path: str | None, argv: list[str] | None) -> None:
    result = {**provenance(argv), **result}
    print(json.dumps(result, default=float))
    if path:
        from pathlib import Path

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(result, indent=1, default=float))


def add_parser(bsub) -> None:
    """``omgs bench mapping`` in ``omgs bench --help``; :func:`omgs_engine.cli.main` hands its arguments to
    :func:`main`, which has its own parser (``omgs bench mapping --help``)."""
    bsub.add_parser("mapping", add_help=False,
                    help="mapping quality with GT poses and depth; --ladder, --lag, --warp, --growth "
                         "(omgs bench mapping --help)")


def _size(text: str) -> tuple[int, int]:
    w, h = (int(x) for x in text.lower().split("x"))
    return w, h


def main(argv: list[str] | None = None) -> int:
    from ..allocator import tune_allocator

    tune_allocator()
    import torch

    from ..bench import mapping
    from ..config import OmgsConfig, apply_overrides

    p = argparse.ArgumentParser(prog="omgs bench mapping", description=mapping.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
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
    p.add_argument("--ladder", action="store_true",
                   help="the map-fidelity ladder (omgs_engine.bench.fidelity): resolution cap, GT / frontend poses x "
                        "GT / frontend depth on the held-out views of omgs run; --size defaults to the data's own, "
                        "--set takes full config keys (e.g. mapping.final_iterations=300)")
    p.add_argument("--rungs", default=None, help="ladder: comma-separated subset of the rungs")
    p.add_argument("--lag", action="store_true",
                   help="map lag during a threaded stream (omgs_engine.bench.fidelity.lag_trace); --set takes full "
                        "config keys")
    p.add_argument("--fps", type=float, default=None,
                   help="lag: pace the stream like a live camera at this rate (late frames are skipped); default: "
                        "as fast as tracking goes")
    p.add_argument("--warp", action="store_true",
                   help="pose consistency without a map (omgs_engine.bench.fidelity.warp_consistency): sensor depth "
                        "warped between frames with GT and with the frontend's poses")
    p.add_argument("--growth", action="store_true",
                   help="map growth on a revisiting walk (omgs_engine.bench.growth): Gaussians after the first pass "
                        "and at the end, held-out PSNR at both, peak RSS; e.g. --data "
                        "\"synthetic:0?frames=1000&size=160x120&path=revisit\"; --set takes full config keys")
    p.add_argument("--json-out", default=None, help="also write the JSON (with date, commit, machine, command) here")
    args = p.parse_args(argv)
    log = (lambda m: print(m, file=sys.stderr, flush=True)) if args.verbose else None
    own_size = None if args.size == p.get_default("size") else _size(args.size)  # ladder / warp: the data's own
    if args.lag:
        from ..bench.fidelity import lag_trace

        _emit(lag_trace(args.data, apply_overrides(OmgsConfig(), args.set), args.frames, fps=args.fps,
                        size=own_size), args.json_out, argv)
        return 0
    if args.growth:
        from ..bench.growth import revisit_growth

        frames = None if args.frames == p.get_default("frames") else args.frames
        _emit(revisit_growth(args.data, apply_overrides(OmgsConfig(), args.set), frames, log=log), args.json_out,
              argv)
        return 0
    if args.warp:
        from ..bench.fidelity import warp_consistency

        _emit(warp_consistency(args.data, apply_overrides(OmgsConfig(), args.set), args.frames, own_size, log=log),
              args.json_out, argv)
        return 0
    if args.ladder:
        from ..bench.fidelity import RUNGS, ladder

        if args.threads:
            torch.set_num_threads(args.threads)
        rungs = tuple(args.rungs.split(",")) if args.rungs else RUNGS
        _emit(ladder(args.data, apply_overrides(OmgsConfig(), args.set), args.frames, own_size, rungs, log),
              args.json_out, argv)
        return 0
    w, h = _size(args.size)
    cfg = apply_overrides(OmgsConfig(), [f"mapping.{s}" for s in args.set]).mapping
    if not any(s.startswith("map_resolution=") for s in args.set):
        cfg = cfg.model_copy(update={"map_resolution": max(w, h)})
    result = mapping.run(args.data, (w, h), args.frames, args.keyframe_every, args.mapping_every, cfg, args.threads,
                         log, not args.no_fill_holes, args.save_dir)
    _emit(result, args.json_out, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
