"""How many frames of a short TUM fr1/rpy clip the CPU pipeline tracks, with guessed or calibrated intrinsics.

    python scripts/intrinsics_tracking.py [--data ../shared/data/tum_fr1_rpy_200] [--frames 60]
        [--starts 0 60 120 140] [--out docs/notes/2026-12-19-intrinsics-tracking.json]

Each window of ``--frames`` frames becomes an mp4 (30 fps, in a temporary folder), read back as ``omgs-client upload``
reads it (``open_source``) and pushed through ``SlamSystem`` with the default config, once per intrinsics variant:

- ``guess``: no calibration, a 60 degree horizontal field of view (the CLI's guess);
- ``calib``: the dataset's ``intrinsics.yaml`` with its distortion line: frames undistorted on the client, same K;
- ``calib_nodist``: the calibrated K, the distortion ignored (frames sent as recorded);
- ``calib_crop``: undistorted to a new K that keeps only valid pixels (OpenCV ``getOptimalNewCameraMatrix``, alpha 0),
  so the frames have no black border.

Writes one JSON document (date, commit, machine, command, per window and variant the answers' status counts, the
first tracked frame, the frames ``trajectory()`` holds and how their poses were found, and the ATE RMSE of the
trajectory against the ground truth after a Sim(3) alignment).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
from omgs_client.sources import open_source, write_video

from omgs_engine.camera import Intrinsics
from omgs_engine.config import OmgsConfig
from omgs_engine.eval.trajectory import ate, read_tum
from omgs_engine.frame import Frame
from omgs_engine.system import SlamSystem

VARIANTS = ("guess", "calib", "calib_nodist", "calib_crop")


def run_variant(video: Path, data: Path, variant: str, tmp: Path, stamps: np.ndarray) -> dict:
    """One run; ``stamps`` are the window's real TUM times (frame i of the clip was taken at ``stamps[i]``)."""
    import yaml

    calib = yaml.safe_load((data / "intrinsics.yaml").read_text())
    nodist = tmp / "nodist.yaml"
    nodist.write_text(yaml.safe_dump({k: calib[k] for k in ("fx", "fy", "cx", "cy", "width", "height")}))
    src = open_source(video, intrinsics={"guess": None, "calib": data / "intrinsics.yaml"}.get(variant, nodist))
    k = src.intrinsics
    K = Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height)
    maps = None
    if variant == "calib_crop":
        K0 = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]])
        dist = np.asarray(calib["distortion"], np.float64)
        newK, _ = cv2.getOptimalNewCameraMatrix(K0, dist, (k.width, k.height), 0.0, (k.width, k.height))
        maps = cv2.initUndistortRectifyMap(K0, dist, None, newK, (k.width, k.height), cv2.CV_32FC1)
        K = Intrinsics(newK[0, 0], newK[1, 1], newK[0, 2], newK[1, 2], k.width, k.height)
    status: dict[str, int] = {}
    first_tracked = None
    t0 = time.monotonic()
    with SlamSystem(OmgsConfig(), device="cpu") as system:
        for f in src:
            img = f.image if maps is None else cv2.remap(f.image, *maps, cv2.INTER_LINEAR)
            r = system.push(Frame(index=f.index, timestamp=f.timestamp, image=img, intrinsics=K))
            status[r.status.value] = status.get(r.status.value, 0) + 1
            if first_tracked is None and r.status.value == "tracking":
                first_tracked = f.index
        st = system.status()
        traj = system.trajectory()
        frontend = getattr(system, "_frontend", None)
        sources: dict[str, int] = {}
        for rec in getattr(frontend, "frames", {}).values():  # how each trajectory pose was found (classical frontend)
            sources[rec["source"]] = sources.get(rec["source"], 0) + 1
    ate_m = None
    if len(traj) >= 3:
        gt_t, gt_T = read_tum(data / "groundtruth.txt")
        est_t = np.array([stamps[i] for i, _, _ in traj])
        est_T = np.array([T for _, _, T in traj]).reshape(-1, 4, 4)
        ate_m = round(float(ate(est_t, est_T, gt_t, gt_T, align="sim3").ate_rmse_m), 4)
    return {"ate_rmse_m": ate_m, "variant": variant, "fx": round(K.fx, 2), "fy": round(K.fy, 2),
            "cx": round(K.cx, 2), "cy": round(K.cy, 2),
            "status": status, "frames_tracked": int(st.get("frames_tracked", 0)), "first_tracked": first_tracked,
            "trajectory_frames": len(traj), "pose_sources": sources,
            "keyframes": int(st.get("keyframes", 0)), "seconds": round(time.monotonic() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="../shared/data/tum_fr1_rpy_200")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--starts", type=int, nargs="+", default=[0, 60, 120, 140])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--out", default="docs/notes/2026-12-19-intrinsics-tracking.json")
    args = p.parse_args(argv)
    data = Path(args.data)
    rows = [line.split() for line in (data / "rgb.txt").read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    names = [r[1] for r in rows]
    times = np.array([float(r[0]) for r in rows])
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    doc = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "commit": commit,
           "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} CPUs",
           "command": " ".join(["python", "scripts/intrinsics_tracking.py", *(sys.argv[1:] if argv is None else argv)]),
           "data": str(data),
           "frames": args.frames, "windows": []}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for start in args.starts:
            window = names[start:start + args.frames]
            video = write_video(tmp / f"clip{start}.mp4",
                                [cv2.cvtColor(cv2.imread(str(data / n)), cv2.COLOR_BGR2RGB) for n in window], fps=30)
            runs = []
            for v in args.variants:
                runs.append(run_variant(video, data, v, tmp, times[start:start + args.frames]))
                print(json.dumps({"start": start, **runs[-1]}), file=sys.stderr, flush=True)
            doc["windows"].append({"start": start, "runs": runs})
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
