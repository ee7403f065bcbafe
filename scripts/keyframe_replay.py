"""Why a session makes its keyframes: the classical frontend on the load test's frames, with the reason of each.

The synthetic scene's frames played forward and back (as ``scripts/load_test.py`` sends them), optionally with a
share of the frames dropped at random (what an overloaded live session's tracker sees), tracked in process by the
classical frontend alone. Prints, per pass over the path, the keyframes made and the rule that made each
(the frontend's ``keyframe_reason``: ``relocalized``, ``tracked_ratio``, ``parallax``, ``interval``), the answers per tracking status and the ATE (Sim(3)).

    .venv/bin/python scripts/keyframe_replay.py --frames 1800 --keep 0.2 --json out.json
    .venv/bin/python scripts/keyframe_replay.py --set keyframe_revisit_angle_deg=0   # the rule off
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import subprocess
import sys
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

import numpy as np


def replay(frames: int, keep: float, unique: int, width: int, height: int, seed: int, overrides: dict) -> dict:
    from omgs_engine.config import ClassicalTrackingConfig
    from omgs_engine.datasets.synthetic import render_sequence
    from omgs_engine.eval.trajectory import ate
    from omgs_engine.tracking.classical import ClassicalFrontend

    seq = list(render_sequence(0, unique, width, height))
    order = list(range(unique)) + list(range(unique - 2, 0, -1))  # ping-pong, as load_test.py plays them
    rng = np.random.default_rng(seed)
    stream = [dataclasses.replace(seq[order[i % len(order)]], index=i, timestamp=i / 30.0)
              for i in range(frames) if rng.random() < keep]
    fe = ClassicalFrontend(ClassicalTrackingConfig(**overrides), seq[0].intrinsics)
    made: list[tuple[int, str]] = []  # keyframes after initialisation, with the reason the frontend gives
    status: Counter = Counter()
    for f in stream:
        r = fe.track(f)
        status[r.status.value] += 1
        if "keyframe_reason" in r.info:
            made.append((f.index, r.info["keyframe_reason"]))
    fe.flush()
    traj = fe.trajectory()
    err = ate(np.array([t for _, t, _ in traj]), np.stack([T for _, _, T in traj]),
              np.array([f.timestamp for f in stream]), np.stack([f.gt_T_wc for f in stream]))
    fe.close()
    period = len(order)
    passes = [dict(Counter(w for i, w in made if p * period <= i < (p + 1) * period))
              for p in range(-(-frames // period))]
    return {"frames_sent": frames, "frames_tracked_in": len(stream), "status": dict(status),
            "keyframes": len(made), "keyframes_per_pass": passes, "ate_sim3_m": err.ate_rmse_m,
            "initialising_keyframes": 2}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=1800, help="frames of the stream (1,800: 60 s at 30 fps)")
    p.add_argument("--keep", type=float, default=1.0, help="share of the frames tracked (the rest dropped at random)")
    p.add_argument("--unique-frames", type=int, default=90, help="synthetic frames rendered (played ping-pong)")
    p.add_argument("--size", default="320x240")
    p.add_argument("--seed", type=int, default=0, help="seed of the random drops")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a ClassicalTrackingConfig value, e.g. keyframe_revisit_angle_deg=0 (repeatable)")
    p.add_argument("--json", default=None, help="also write the figures (date, commit, machine, command) here")
    args = p.parse_args(argv)
    w, h = (int(v) for v in args.size.split("x"))
    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    out = replay(args.frames, args.keep, args.unique_frames, w, h, args.seed, overrides)
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=False,
                                cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    except OSError:
        commit = "unknown"
    doc = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "commit": commit,
           "machine": f"{platform.node()} {platform.machine()}",
           "command": "python scripts/keyframe_replay.py " + " ".join(sys.argv[1:] if argv is None else argv),
           **out}
    print(json.dumps(doc, indent=1))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
