"""Measure ``--engine ray`` against ``--engine local`` on this machine, in one run; writes JSON.

0. The bare actor hop: a call carrying one decoded frame to an actor that does nothing with it.
1. Pose latency p50 / p99 (live, 10 fps) and throughput (upload: poses per second) of one session, each engine
   (``scripts/load_test.py --engine ...``, against a one-node Ray cluster on loopback that this script starts).
2. Time from an engine actor's death (``ray.kill``) to the session answering frames again: a session streams
   ``--before-kill`` frames (checkpoint every ``--checkpoint-every``), its actor is killed, the next frame is sent at
   once; its answer's arrival minus the kill is the recovery time (new actor + checkpoint restore + log replay).
3. Sessions one node holds at 10 fps live before the pose latency p99 passes 100 ms: K = 1, 2, ... concurrent
   sessions (CPU default config), each engine, until p99 > 100 ms or ``--max-sessions``.

    .venv/bin/python scripts/bench_ray.py --out benchmarks/results/ray-2026-12-19.json

Results depend on what else runs on the machine: the JSON records the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import httpx
import msgpack

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


RAY_NUM_CPUS = "0.1"  # what each actor reserves: sessions share the 2 cores, in both engines alike (--ray-num-cpus)
SIZE: list[str] = []  # --width / --height given to load_test


def load_test(engine: str, address: str, *args: str) -> dict:
    args = (*args, *SIZE)
    cmd = [sys.executable, str(REPO / "scripts" / "load_test.py"), "--engine", engine, *args]
    if engine == "ray":
        cmd += ["--ray-address", address]
    env = {**os.environ, "OMGS_RAY_NUM_CPUS": RAY_NUM_CPUS}
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900, check=False).stdout
    res: dict = {"command": " ".join(["scripts/load_test.py", "--engine", engine, *args]), "wall_s": None,
                 "OMGS_RAY_NUM_CPUS": RAY_NUM_CPUS if engine == "ray" else None}
    res["wall_s"] = round(time.monotonic() - t0, 1)
    if m := re.search(r"frames sent (\d+)\s+poses (\d+)\s+skipped (\d+)\s+errors (\d+)", out):
        res.update(sent=int(m[1]), poses=int(m[2]), skipped=int(m[3]), errors=int(m[4]))
    if m := re.search(r"pose latency ms: p50 ([\d.]+)\s+p90 ([\d.]+)\s+p99 ([\d.]+)\s+max ([\d.]+)", out):
        res.update(p50_ms=float(m[1]), p90_ms=float(m[2]), p99_ms=float(m[3]), max_ms=float(m[4]))
    if m := re.search(r"achieved send rate per session: ([\d.]+) fps", out):
        res["send_fps_per_session"] = float(m[1])
    if "p99_ms" not in res:
        res["output_tail"] = out[-2000:]
    return res


def recovery(address: str, frames: int, before_kill: int, checkpoint_every: int, repeats: int) -> dict:
    """Kill the engine actor of a streaming session ``repeats`` times; seconds from the kill to the next answer."""
    import cv2
    import ray
    from websockets.sync.client import connect

    from omgs_engine.datasets.synthetic import render_sequence
    from tests.server.live_server import ServerProcess

    seq = list(render_sequence(0, frames=frames, width=320, height=240))
    jpgs = [cv2.imencode(".jpg", cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))[1].tobytes() for f in seq]
    K = seq[0].intrinsics
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"omgs-bench-ray-{os.getpid()}"
    srv = ServerProcess(tmp / "data", "bench-key", env={"OMGS_ENGINE": "ray", "OMGS_RAY_ADDRESS": address,
                                                        "OMGS_RAY_NUM_CPUS": "0.1", "OMGS_FSYNC": "false",
                                                        "OMGS_CHECKPOINT_EVERY": str(checkpoint_every)})
    tmp.mkdir(parents=True, exist_ok=True)
    srv.start(timeout=300)
    out = []
    try:
        for r in range(repeats):
            sid = httpx.post(srv.url + "/v1/sessions", headers=srv.headers, timeout=300, json={
                "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height},
                "config": {"system": {"synchronous": True}}}).json()["session_id"]

            def msg(i):
                return msgpack.packb({"type": "frame", "seq": i, "timestamp": i / 30, "image": jpgs[i % len(jpgs)]})

            with connect(f"{srv.ws_url}/v1/sessions/{sid}/stream", additional_headers=srv.headers,
                         max_size=None, open_timeout=60) as ws:
                ws.recv(timeout=60)
                for i in range(before_kill):  # one at a time: the engine is idle when it is killed
                    ws.send(msg(i))
                    assert msgpack.unpackb(ws.recv(timeout=300))["seq"] == i
                name = next(a["name"] for a in ray.util.list_named_actors(all_namespaces=True)
                            if a["name"].startswith(f"omgs-engine-{sid[:16]}-"))
                actor = ray.get_actor(name, namespace="omgs")
                t_kill = time.perf_counter()
                ray.kill(actor, no_restart=True)
                ws.send(msg(before_kill))
                m = msgpack.unpackb(ws.recv(timeout=600))
                t_answer = time.perf_counter() - t_kill
                ws.send(msg(before_kill + 1))
                m2 = msgpack.unpackb(ws.recv(timeout=600))
                t_next = time.perf_counter() - t_kill - t_answer
            ckpt = (before_kill // checkpoint_every) * checkpoint_every
            out.append({"kill_to_answer_s": round(t_answer, 2), "answer": m["type"], "next_frame_s": round(t_next, 3),
                        "next_answer": m2["type"], "frames_in_log": before_kill, "checkpoint_frame": ckpt,
                        "replayed": before_kill - ckpt})
            httpx.delete(f"{srv.url}/v1/sessions/{sid}", headers=srv.headers, timeout=120)
    finally:
        srv.stop()
    # the server's own account of each restore: new actor placed and started, then checkpoint + replay
    text = srv.log_path.read_text(errors="replace")
    stamp = r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+)"
    lost = re.findall(stamp + r" WARNING omgs.server.session: session (\S+): engine lost", text)
    for o, (t_lost, sid) in zip(out, lost):
        def ts(v):
            return datetime.strptime(v, "%Y-%m-%d %H:%M:%S,%f").timestamp()
        started = [t for t, s in re.findall(stamp + r" INFO omgs.server.ray: session (\S+): engine actor", text)
                   if s == sid.rstrip(":") and ts(t) > ts(t_lost)]
        m = re.search(r"session %s restored: checkpoint at frame \d+, \d+ frames replayed in ([\d.]+)s"
                      % re.escape(sid.rstrip(":")), text)
        if started:
            o["server_actor_start_s"] = round(ts(started[0]) - ts(t_lost), 2)
        if m:
            o["server_restore_s"] = float(m[1])  # actor start + checkpoint load + replay of the logged frames
            if started:
                o["server_replay_s"] = round(o["server_restore_s"] - o["server_actor_start_s"], 2)
    times = sorted(o["kill_to_answer_s"] for o in out)
    return {"runs": out, "median_kill_to_answer_s": times[len(times) // 2]}


def actor_hop(n: int = 300) -> dict:
    """The bare cost of the actor hop: a call carrying a 320x240 RGB frame (as the front sends each decoded frame) to
    an actor method that does nothing but answer a small result, p50 / p99 over ``n`` calls."""
    import numpy as np
    import ray

    @ray.remote(num_cpus=0.1)
    class Echo:
        def push(self, image):
            return image.shape

    a = Echo.remote()
    img = np.zeros((240, 320, 3), np.uint8)
    ray.get(a.push.remote(img))
    ms = []
    for _ in range(n):
        t = time.perf_counter()
        ray.get(a.push.remote(img))
        ms.append(1000 * (time.perf_counter() - t))
    ray.kill(a)
    q = np.percentile(ms, [50, 99])
    return {"calls": n, "frame_bytes": img.nbytes, "p50_ms": round(float(q[0]), 2), "p99_ms": round(float(q[1]), 2)}


def main(argv: list[str] | None = None) -> int:
    global RAY_NUM_CPUS
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--seconds", type=float, default=15.0, help="each load_test run")
    p.add_argument("--max-sessions", type=int, default=4)
    p.add_argument("--before-kill", type=int, default=30)
    p.add_argument("--checkpoint-every", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--skip", default="", help="comma-separated parts to skip: hop, latency, recovery, "
                   "capacity")
    p.add_argument("--ray-num-cpus", default=RAY_NUM_CPUS, help="OMGS_RAY_NUM_CPUS of the ray runs (Ray gives an "
                   "actor as many OpenMP threads as the CPUs it reserves, at least one)")
    p.add_argument("--width", type=int, default=None, help="frame size of the load_test runs (its default: 320)")
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--all-sessions", action="store_true", help="capacity: run every K up to --max-sessions, also "
                   "past the first p99 over 100 ms (to see how latency grows)")
    args = p.parse_args(argv)
    RAY_NUM_CPUS = str(args.ray_num_cpus)
    if args.width:
        SIZE.extend(["--width", str(args.width), "--height", str(args.height or args.width * 3 // 4)])
    import ray

    skip = set(filter(None, args.skip.split(",")))
    load_before = os.getloadavg()
    ray.init(address="local", num_cpus=2, num_gpus=0, include_dashboard=False, _node_ip_address="127.0.0.1",
             namespace="omgs-bench", log_to_driver=False)
    address = ray.get_runtime_context().gcs_address
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=REPO,
                            check=False).stdout.strip()
    res: dict = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "commit": commit,
                 "machine": {"node": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
                             "ray": ray.__version__, "shared": "yes: other jobs ran on the same 2 cores"},
                 "command": " ".join([Path(sys.executable).name, "scripts/bench_ray.py", *(argv or sys.argv[1:])]),
                 "load_average_before": [round(v, 1) for v in load_before]}
    try:
        sec = str(args.seconds)
        if "hop" not in skip:
            res["actor_hop"] = actor_hop()
            print("actor hop", res["actor_hop"], flush=True)
        if "latency" not in skip:
            res["latency_live_10fps"] = {e: load_test(e, address, "--sessions", "1", "--seconds", sec, "--fps", "10",
                                                      "--mode", "live") for e in ("local", "ray")}
            res["throughput_upload"] = {}
            for e in ("local", "ray"):
                r = load_test(e, address, "--sessions", "1", "--seconds", sec, "--fps", "30", "--mode", "upload")
                r["poses_per_s"] = round(r.get("poses", 0) * r.get("send_fps_per_session", 0.0) /
                                         max(1, r.get("sent", 1)), 2)
                res["throughput_upload"][e] = r
            print(json.dumps({k: res[k] for k in ("latency_live_10fps", "throughput_upload")}, indent=1), flush=True)
        if "recovery" not in skip:
            res["recovery"] = recovery(address, 60, args.before_kill, args.checkpoint_every, args.repeats)
            print(json.dumps(res["recovery"], indent=1), flush=True)
        if "capacity" not in skip:
            cap: dict = {}
            for e in ("local", "ray"):
                runs = []
                for k in range(1, args.max_sessions + 1):
                    r = load_test(e, address, "--sessions", str(k), "--seconds", sec, "--fps", "10", "--mode", "live")
                    runs.append({"sessions": k, **{f: r.get(f) for f in ("p50_ms", "p99_ms", "poses", "skipped",
                                                                         "errors", "command")}})
                    print(e, runs[-1], flush=True)
                    if (r.get("p99_ms") or 1e9) > 100.0 and not args.all_sessions:
                        break
                held = 0
                for x in runs:  # the largest K with every K' <= K under 100 ms
                    if (x["p99_ms"] or 1e9) > 100.0:
                        break
                    held = x["sessions"]
                cap[e] = {"sessions_held_p99_under_100ms": held, "runs": runs}
            res["capacity_live_10fps"] = cap
    finally:
        res["load_average_after"] = [round(v, 1) for v in os.getloadavg()]
        ray.shutdown()
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
