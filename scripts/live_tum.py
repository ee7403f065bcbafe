"""TUM fr1/rpy streamed live: how many answers are initializing / tracking / lost / skipped.

    python scripts/live_tum.py [--data ../shared/data/tum_fr1_rpy_200] [--fps 30] [--size 320x240]
        [--set tracking.classical.wait_for_ba=true] [--json benchmarks/results/live_tum.json]
    python scripts/live_tum.py --emulate-drop 4 [--ba-delay 5]

Live (default): starts its own CPU ``omgs-server`` on a free loopback port (temporary data directory), creates a
``live`` session with the dataset's intrinsics, and streams the frames through the SDK's ``FrameStreamer`` at
``--fps`` (JPEG, the frames undistorted on the client as ``omgs-client`` does). The answers are counted by status,
the skipped ones by reason, and the seqs that were skipped are recorded (the drop pattern of this run). Beside the
stream a watcher samples the map twice a second (keyframes, Gaussians, ``map_lag``: keyframes made / inserted, seconds
behind, the longest insertion delay) and, when half the frames are sent, renders the newest pose of the trajectory
(time, coverage, PSNR against that frame): the map a live client sees mid-stream. The result depends on the machine's
load (a loaded machine skips more frames): the JSON keeps the load average.

``--emulate-drop K``: no server. The frames a live run would skip are dropped offline (every K-th frame, or
``--drop-seqs`` read from a live run's JSON) and the rest go straight to the classical frontend with the live mode's
setting (``wait_for_ba`` off). ``--ba-delay D`` makes the background bundle adjustment arrive exactly D frames after
its keyframe (the thread's timing, made deterministic); without it the thread's own timing decides. This tests the
tracking side of live mode without the timing of a loaded machine.

Writes one JSON document with date, commit, machine (load average before and after) and command.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

from script_support import start_server


def machine() -> dict:
    return {"cores": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "load_average": [round(x, 2) for x in os.getloadavg()]}


def commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def load_frames(data: str, size: tuple[int, int]):
    from omgs_engine.datasets import open_dataset

    return list(open_dataset(f"tum:{data}", size=size))


def delay_adjustments(frontend, frames_late: int) -> None:
    """Make ``frontend``'s background bundle adjustment apply exactly ``frames_late`` frames after its keyframe when
    nothing forces it earlier (a keyframe and a blocking sync still wait for it): the timing of the adjustment thread
    under live mode, deterministic. An emulation hook for this script and the tests."""
    orig = frontend._sync
    born: dict[int, int] = {}  # keyframe id of the pending adjustment -> frames seen when it was first found pending

    def sync(block: bool = True) -> None:
        p = frontend._pending_ba
        if p is not None and not block:
            # keyed by the keyframe, not by id(p): a freed tuple's id is reused, which made the delay depend on
            # the allocator (an adjustment applied early, now and then)
            submitted = born.setdefault(int(p[2]), frontend.n_frames)
            if frontend.n_frames - submitted < frames_late:
                return
            block = True
        orig(block)

    frontend._sync = sync


def jpeg_roundtrip(frames, quality: int):
    """The frames as the server sees them in live mode: undistorted on the client, JPEG-encoded, decoded, with the
    pinhole intrinsics."""
    import dataclasses

    import cv2

    from omgs_engine.camera import Undistorter

    k = frames[0].intrinsics
    und = Undistorter(k) if k.has_distortion else None
    kp = k.undistorted()
    out = []
    for f in frames:
        img = f.image if und is None else und(f.image)
        _, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        dec = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        out.append(dataclasses.replace(f, image=dec, intrinsics=kp))
    return out


def emulate(frames, drop: set[int], ba_delay: int | None, overrides: list[str]) -> dict:
    """The frames not in ``drop`` through the classical frontend with live mode's settings -> status counts."""
    from omgs_engine.config import load_config
    from omgs_engine.tracking import make_frontend

    cfg = load_config(None, ["tracking.classical.wait_for_ba=false", *overrides])
    fe = make_frontend(cfg, frames[0].intrinsics)
    if ba_delay is not None:
        delay_adjustments(fe, ba_delay)
    status: Counter = Counter()
    lost = []
    for f in frames:
        if f.index in drop:
            continue
        r = fe.track(f)
        status[r.status.value] += 1
        if r.status.value == "lost":
            lost.append(int(f.index))
    fe.close()
    return {"status": dict(status), "lost_seqs": lost, "dropped": len(drop)}


def _watch_map(url: str, key: str, sid: str, stop, mid, frames_by_ts: dict, rows: list, mid_render: dict,
               save_dir: str | None = None) -> None:
    """Twice a second (a thread beside the stream): the session's keyframes, Gaussians and map lag (``map_lag``).
    Once ``mid`` is set (half the frames sent): a render at the newest pose the trajectory holds, timed, with its
    coverage (pixels the map's depth reaches) and its PSNR against that frame (undistorted, as sent), both at
    160x120: does a live client see the current view's surroundings?"""
    import numpy as np
    from omgs_client import OmgsClient

    t0 = time.monotonic()
    with OmgsClient(url, api_key=key) as c:
        while not stop.wait(0.5):
            info = c.get_session(sid)
            lag = info.map_lag.model_dump() if info.map_lag is not None else {}
            rows.append({"s": round(time.monotonic() - t0, 1), "keyframes": info.keyframes,
                         "gaussians": info.gaussians, **lag})
            if mid.is_set() and not mid_render:
                traj = c.trajectory(sid)
                if not len(traj):
                    continue
                ts, T = float(traj.timestamps[-1]), traj.matrices()[-1]
                t1 = time.monotonic()
                rgb = c.render(sid, T, 160, 120, output="rgb")
                depth = c.render(sid, T, 160, 120, output="depth")
                mid_render.update({"at_s": round(t1 - t0, 1), "render_ms": round((time.monotonic() - t1) * 1e3, 1),
                                   "coverage": round(float((depth > 0).mean()), 3), "keyframes": info.keyframes})
                index, image = frames_by_ts.get(round(ts, 6), (None, None))
                if image is not None:
                    import cv2

                    small = cv2.resize(image, (160, 120), interpolation=cv2.INTER_AREA).astype(np.float64)
                    mse = float(np.mean((rgb.astype(np.float64) - small) ** 2))
                    mid_render.update({"frame_index": index,
                                       "psnr": round(10 * np.log10(255.0 ** 2 / max(mse, 1e-9)), 2)})
                    if save_dir:  # render | frame side by side, RGB -> BGR for OpenCV
                        Path(save_dir).mkdir(parents=True, exist_ok=True)
                        pair = np.concatenate([rgb, small.astype(np.uint8)], axis=1)[..., ::-1]
                        cv2.imwrite(str(Path(save_dir) / f"mid_stream_{index:04d}.png"), pair)


def live(frames, fps: float, overrides: list[str], jpeg_quality: int, save_dir: str | None = None) -> dict:
    from omgs_client import OmgsClient

    from omgs_engine.camera import Undistorter

    k = frames[0].intrinsics
    und = Undistorter(k) if k.has_distortion else None
    kp = k.undistorted()
    config: dict = {}
    for ov in overrides:  # a.b.c=value -> nested dict (values parsed as YAML scalars)
        import yaml

        key, val = ov.split("=", 1)
        node = config
        *path, last = key.split(".")
        for p in path:
            node = node.setdefault(p, {})
        node[last] = yaml.safe_load(val)
    tmp = tempfile.TemporaryDirectory(prefix="omgs-live-tum-")
    key = "live-tum-key"
    proc, url = start_server(Path(tmp.name) / "data", Path(tmp.name) / "server.log", {"OMGS_API_KEYS": key},
                             ["--log-level", "warning"])
    try:
        status: Counter = Counter()
        skipped: list[int] = []
        posed_missing = 0
        with OmgsClient(url, api_key=key) as c:
            sess = c.create_session("live-tum", mode="live", config=config or None,
                                    intrinsics={"fx": kp.fx, "fy": kp.fy, "cx": kp.cx, "cy": kp.cy,
                                                "width": kp.width, "height": kp.height})
            sent = {}  # timestamp -> (frame index, the image as sent), for the watcher's mid-stream render
            stop, mid, rows, mid_render = threading.Event(), threading.Event(), [], {}
            watcher = threading.Thread(target=_watch_map, args=(url, key, sess.session_id, stop, mid, sent, rows,
                                                                mid_render, save_dir), daemon=True)
            watcher.start()
            try:
                with c.stream(sess.session_id, jpeg_quality=jpeg_quality) as st:
                    seq_of: dict[int, int] = {}
                    t0 = time.monotonic()
                    for n, f in enumerate(frames):
                        wait = t0 + n / fps - time.monotonic()
                        if wait > 0:
                            time.sleep(wait)
                        img = f.image if und is None else und(f.image)
                        sent[round(float(f.timestamp), 6)] = (int(f.index), img)
                        seq_of[st.send(img, float(f.timestamp))] = int(f.index)
                        if n == len(frames) // 2:
                            mid.set()
                    lag_last_frame = c.get_session(sess.session_id).map_lag
                    st.end(timeout=600)
                    answers = list(st.answers(timeout=5))
            finally:
                stop.set()
                watcher.join(timeout=60)
            lag_end = c.get_session(sess.session_id).map_lag
            for a in answers:
                if a.kind == "skipped":
                    status[f"skipped_{a.reason}"] += 1
                    skipped.append(seq_of.get(a.seq, a.seq))
                elif a.kind == "pose":
                    status[a.status] += 1
                    if a.T_wc is None and a.status != "initializing":
                        posed_missing += 1
                else:
                    status["error"] += 1
            c.delete_session(sess.session_id)
        dump = (lambda m: None if m is None else m.model_dump())
        return {"status": dict(status), "skipped_seqs": sorted(skipped), "answers": len(answers),
                "non_skipped_without_pose": posed_missing,
                "map": {"max_insert_delay_s": None if lag_end is None else lag_end.max_insert_delay_s,
                        "after_last_frame": dump(lag_last_frame), "after_end": dump(lag_end),
                        "max_seconds_behind": max((r.get("seconds_behind", 0.0) for r in rows), default=None),
                        "mid_stream_render": mid_render or None, "samples": rows}}
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
        tmp.cleanup()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="../shared/data/tum_fr1_rpy_200")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--emulate-drop", type=int, default=None, metavar="K", help="offline: drop every K-th frame")
    ap.add_argument("--drop-seqs", default=None, help="offline: drop the frames a live run's JSON lists as skipped")
    ap.add_argument("--ba-delay", type=int, default=None, help="offline: the adjustment arrives D frames late")
    ap.add_argument("--jpeg", action="store_true", help="offline: the frames through the client's undistortion and "
                    "a JPEG round trip (--jpeg-quality), as live mode sends them")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None, help="write the result here")
    ap.add_argument("--save-render", default=None, metavar="DIR",
                    help="live: write the mid-stream render beside its frame (PNG) into DIR")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    m0 = machine()
    t0 = time.monotonic()
    frames = load_frames(args.data, (w, h))
    if args.emulate_drop is not None or args.drop_seqs is not None:
        drop: set[int] = set()
        if args.emulate_drop is not None:
            if args.emulate_drop < 2:
                ap.error("--emulate-drop must be >= 2")
            drop = {f.index for f in frames if f.index % args.emulate_drop == args.emulate_drop - 1}
        if args.drop_seqs is not None:
            drop |= set(json.loads(Path(args.drop_seqs).read_text())["result"]["skipped_seqs"])
        if args.jpeg:
            frames = jpeg_roundtrip(frames, args.jpeg_quality)
        result = {"mode": "emulated", "jpeg": args.jpeg, "ba_delay": args.ba_delay, **emulate(frames, drop, args.ba_delay,
                                                                          args.overrides)}
    else:
        result = {"mode": "live", "fps": args.fps, **live(frames, args.fps, args.overrides, args.jpeg_quality,
                                                             args.save_render)}
    m0["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    doc = {"name": "live_tum", "date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "commit": commit(),
           "machine": m0, "command": " ".join(["python", "scripts/live_tum.py", *(argv or sys.argv[1:])]),
           "wall_seconds": round(time.monotonic() - t0, 1), "frames": len(frames), "size": f"{w}x{h}",
           "result": result}
    text = json.dumps(doc, indent=1)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
