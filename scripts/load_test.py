"""Load test of the mapping server (prints, does not assert).

K concurrent sessions stream 320x240 JPEGs at a fixed frame rate for T seconds over loopback; prints pose latency
(client-measured: frame sent -> answer received) p50 / p99, frames skipped, errors, and the server's RSS.

    .venv/bin/python scripts/load_test.py --sessions 1 --seconds 20 --fps 30 --mode live
    .venv/bin/python scripts/load_test.py --url http://127.0.0.1:8000 --key KEY --sessions 4
    .venv/bin/python scripts/load_test.py --viewers 4 --repeat 2 --json benchmarks/results/viewer_latency.json

``--viewers N`` measures what watching costs: each run is done without viewers and then with N subscribers of each
session's ``/events`` stream that read slowly (``--viewer-read-bytes`` every ``--viewer-read-interval`` seconds,
a browser tab on a bad link), on the same server, ``--repeat`` times in turn. ``--json`` writes every run's
figures with the date, commit, machine and command.

Without ``--url`` it starts its own ``omgs-server`` (CPU) on a free loopback port with a temporary data directory
and stops it at the end. Frames come from the synthetic scene (``omgs_engine.datasets.synthetic``), played forward
and backward so the camera path stays continuous however long the run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import httpx
import msgpack
import numpy as np
from script_support import start_server


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _frames(n: int, width: int, height: int, quality: int) -> tuple[list[bytes], list[float]]:
    from omgs_engine.datasets.synthetic import render_sequence

    seq = list(render_sequence(0, frames=n, width=width, height=height))
    jpgs = []
    for f in seq:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        jpgs.append(buf.tobytes())
    K = seq[0].intrinsics
    return jpgs, [K.fx, K.fy, K.cx, K.cy]


async def _slow_viewer(url: str, key: str, sid: str, args, stats: dict) -> None:
    """An /events subscriber that reads ``viewer_read_bytes`` every ``viewer_read_interval`` s (a slow browser)."""
    host, port = url.split("://", 1)[1].split(":")
    sock = socket.socket()
    # a small receive buffer, so the kernel does not soak up what this reader does not read (a loopback socket's
    # default buffer would hold minutes of events and hide the server's coalescing)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, int(port)))
    sock.setblocking(False)
    reader, writer = await asyncio.open_connection(sock=sock, limit=args.viewer_read_bytes)
    writer.write((f"GET /v1/sessions/{sid}/events HTTP/1.1\r\nHost: {host}:{port}\r\nAuthorization: Bearer {key}"
                  "\r\nAccept: text/event-stream\r\n\r\n").encode())
    await writer.drain()
    try:
        while True:
            data = await reader.read(args.viewer_read_bytes)
            if not data:
                return
            stats["viewer_bytes"] += len(data)
            stats["viewer_events"] += data.count(b"event: ")
            await asyncio.sleep(args.viewer_read_interval)
    finally:
        writer.close()


async def _session(url: str, key: str, args, jpgs: list[bytes], K: list[float], stats: dict,
                   viewers: int = 0) -> None:
    from websockets.asyncio.client import connect

    headers = {"Authorization": f"Bearer {key}"}
    body = {"name": "load", "mode": args.mode, "config": json.loads(args.config) if args.config else None,
            "intrinsics": {"fx": K[0], "fy": K[1], "cx": K[2], "cy": K[3], "width": args.width,
                           "height": args.height}}
    async with httpx.AsyncClient(base_url=url, headers=headers, timeout=120) as http:
        r = await http.post("/v1/sessions", json=body)
        r.raise_for_status()
        sid = r.json()["session_id"]
    watchers = [asyncio.create_task(_slow_viewer(url, key, sid, args, stats)) for _ in range(viewers)]
    await asyncio.sleep(0.2 if viewers else 0)  # subscribed before the first frame
    order = list(range(len(jpgs))) + list(range(len(jpgs) - 2, 0, -1))  # ping-pong
    sent: dict[int, float] = {}
    total = int(args.seconds * args.fps)
    ws_url = url.replace("http", "ws", 1) + f"/v1/sessions/{sid}/stream"
    async with connect(ws_url, additional_headers=headers, max_size=None) as ws:
        hello = msgpack.unpackb(await ws.recv())
        window = asyncio.Semaphore(hello["window"]) if args.mode == "upload" else None
        got_done = asyncio.Event()

        async def receive():
            async for data in ws:
                m = msgpack.unpackb(data)
                now = time.perf_counter()
                if m["type"] == "done":
                    stats["done"].append(m)
                    got_done.set()
                    return
                if window is not None:
                    window.release()
                stats[m["type"]] += 1
                if m["type"] == "pose":
                    stats["latency"].append(now - sent.pop(m["seq"]))
                else:
                    sent.pop(m.get("seq"), None)
                    if m["type"] == "error":
                        stats["error_codes"].append(m["code"])

        rx = asyncio.create_task(receive())
        t0 = time.perf_counter()
        for seq in range(total):
            if window is not None:
                await window.acquire()
            else:
                delay = t0 + seq / args.fps - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
            i = order[seq % len(order)]
            sent[seq] = time.perf_counter()
            await ws.send(msgpack.packb({"type": "frame", "seq": seq, "timestamp": seq / args.fps,
                                         "image": jpgs[i]}, use_bin_type=True))
            stats["sent"] += 1
        stats["send_seconds"].append(time.perf_counter() - t0)
        await ws.send(msgpack.packb({"type": "end"}))
        await asyncio.wait_for(got_done.wait(), timeout=600)
        await rx
    for w in watchers:
        w.cancel()
    await asyncio.gather(*watchers, return_exceptions=True)
    if not args.keep:
        async with httpx.AsyncClient(base_url=url, headers=headers, timeout=120) as http:
            await http.delete(f"/v1/sessions/{sid}")


async def _run(url: str, key: str, args, jpgs, K, pid: int | None, viewers: int = 0) -> dict:
    stats = {"sent": 0, "pose": 0, "skipped": 0, "error": 0, "latency": [], "error_codes": [], "done": [],
             "send_seconds": [], "rss_mb": [], "viewers": viewers, "viewer_bytes": 0, "viewer_events": 0}

    async def sample_rss():
        while True:
            if pid is not None:
                r = _rss_mb(pid)
                if r is not None:
                    stats["rss_mb"].append(r)
            await asyncio.sleep(0.5)

    sampler = asyncio.create_task(sample_rss())
    try:
        await asyncio.gather(*[_session(url, key, args, jpgs, K, stats, viewers) for _ in range(args.sessions)])
    finally:
        sampler.cancel()
    return stats


def _server_sums(url: str, key: str) -> dict[str, float]:
    """The server's cumulative latency sums and counts (Prometheus), to take one run's share as a difference."""
    text = httpx.get(url + "/metrics", headers={"Authorization": f"Bearer {key}"}, timeout=30).text
    out = {}
    for line in text.splitlines():
        for name in ("omgs_pose_latency_seconds", "omgs_engine_push_seconds"):
            for part in ("sum", "count"):
                if line.startswith(f"{name}_{part} "):
                    out[f"{name}_{part}"] = float(line.split()[1])
    return out


def _summary(stats: dict) -> dict:
    lat = np.array(stats["latency"]) * 1000.0
    out = {"viewers_per_session": stats["viewers"], "frames_sent": stats["sent"], "poses": stats["pose"],
           "skipped": stats["skipped"], "errors": stats["error"]}
    if len(lat):
        out.update({f"pose_latency_ms_p{q}": round(float(np.percentile(lat, q)), 2) for q in (50, 90, 99)})
        out["pose_latency_ms_max"] = round(float(lat.max()), 2)
    n = stats.get("omgs_pose_latency_seconds_count")
    if n:
        out["server_pose_latency_ms_mean"] = round(1000 * stats["omgs_pose_latency_seconds_sum"] / n, 2)
        m = stats.get("omgs_engine_push_seconds_count") or 1.0
        out["server_push_ms_mean"] = round(1000 * stats.get("omgs_engine_push_seconds_sum", 0.0) / m, 2)
    if stats["viewers"]:
        out["viewer_events_read"] = stats["viewer_events"]
        out["viewer_bytes_read"] = stats["viewer_bytes"]
    if stats["rss_mb"]:
        out["server_rss_mb_peak"] = round(max(stats["rss_mb"]), 1)
    if "loadavg_1min" in stats:
        out["host_loadavg_1min_before_after"] = stats["loadavg_1min"]  # other work on the host during the run
    return out


# ---------------------------------------------------------------------------------------------------- --matrix

MATRIX_LIVE = (1, 2, 4)  # live sessions at --fps, each configuration with MATRIX_UPLOAD upload sessions beside
MATRIX_UPLOAD = 2


def _start_server(tmp: Path, key: str, sessions: int, extra: list[str] = ()):
    """A CPU-mode ``omgs-server`` on a free loopback port, data under ``tmp``; (process, url) once it answers."""
    return start_server(tmp / "data", tmp / "server.log",
                        {"OMGS_API_KEYS": key, "OMGS_MAX_SESSIONS": str(max(8, sessions))},
                        ["--log-level", "warning", *extra])


def _percentile(x: list[float], q: float) -> float | None:
    return round(float(np.percentile(np.array(x) * 1000.0, q)), 1) if x else None


async def _matrix_run(url: str, key: str, args, jpgs, K, live: int, upload: int, pid: int) -> dict:
    """One configuration: ``live`` live sessions at --fps and ``upload`` upload sessions at once, for --seconds."""
    t0 = time.perf_counter()
    rss: list[tuple[float, float]] = []
    queues: list[dict] = []

    def per_session_stats():
        return {"sent": 0, "pose": 0, "skipped": 0, "error": 0, "latency": [], "error_codes": [], "done": [],
                "send_seconds": []}

    async def sample():
        async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {key}"}, timeout=30) as http:
            while True:
                r = _rss_mb(pid)
                if r is not None:
                    rss.append((round(time.perf_counter() - t0, 1), round(r, 1)))
                try:
                    infos = (await http.get("/v1/sessions")).json()["sessions"]
                    queues.append({"t": round(time.perf_counter() - t0, 1),
                                   "depths": [i.get("queue_depths", {}) for i in infos],
                                   "keyframes": [i.get("keyframes", 0) for i in infos],
                                   "gaussians": [i.get("gaussians", 0) for i in infos]})
                except (httpx.HTTPError, ValueError, KeyError):
                    pass
                await asyncio.sleep(1.0)

    runs = [("live", per_session_stats()) for _ in range(live)] + \
           [("upload", per_session_stats()) for _ in range(upload)]
    sampler = asyncio.create_task(sample())
    try:
        await asyncio.gather(*[_session(url, key, argparse.Namespace(**{**vars(args), "mode": mode}), jpgs, K, st)
                               for mode, st in runs])
    finally:
        sampler.cancel()
    sessions = []
    for mode, st in runs:
        sessions.append({"mode": mode, "sent": st["sent"], "answered": st["pose"] + st["skipped"] + st["error"],
                         "pose": st["pose"], "skipped": st["skipped"], "errors": st["error"],
                         "error_codes": sorted(set(st["error_codes"])),
                         "pose_latency_ms_p50": _percentile(st["latency"], 50),
                         "pose_latency_ms_p99": _percentile(st["latency"], 99),
                         "seconds": round(max(st["send_seconds"]) if st["send_seconds"] else 0.0, 1)})
    vals = [r for _, r in rss]
    half = vals[len(vals) // 2:] if vals else []
    return {"live_sessions": live, "upload_sessions": upload, "fps": args.fps, "seconds": args.seconds,
            "sessions": sessions, "rss_mb": rss, "rss_mb_max": max(vals) if vals else None,
            "rss_mb_second_half_growth": round(half[-1] - half[0], 1) if len(half) > 1 else None,
            "queue_depths": queues, "max_queue_depths": {k: max((d.get(k, 0) for q in queues for d in q["depths"]),
                                                                default=0)
                                                         for k in ("mapping", "semantics")}}


def run_matrix(args) -> int:
    """``--matrix``: 1, 2 and 4 live sessions at --fps, each with 2 upload sessions beside, --seconds each, one
    fresh server per configuration; per session frames answered, p50 / p99 pose latency, skipped; server RSS and
    engine queue depths sampled every second. JSON to --out."""
    import platform
    from datetime import datetime, timezone

    jpgs, K = _frames(args.unique_frames, args.width, args.height, args.quality)
    key = "load-test-key"
    configs = []
    for live in args.matrix_live:
        with tempfile.TemporaryDirectory(prefix="omgs-matrix-") as tmp:
            proc, url = _start_server(Path(tmp), key, live + MATRIX_UPLOAD)
            try:
                print(f"matrix: {live} live + {MATRIX_UPLOAD} upload sessions, {args.fps:g} fps, {args.seconds:g} s",
                      flush=True)
                cfg = asyncio.run(_matrix_run(url, key, args, jpgs, K, live, MATRIX_UPLOAD, proc.pid))
            finally:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
        configs.append(cfg)
        for srow in cfg["sessions"]:
            print(f"  {srow['mode']:6s} sent {srow['sent']:5d} answered {srow['answered']:5d} pose {srow['pose']:5d} "
                  f"skipped {srow['skipped']:5d} errors {srow['errors']:3d} p50 {srow['pose_latency_ms_p50']} ms "
                  f"p99 {srow['pose_latency_ms_p99']} ms", flush=True)
        print(f"  server RSS max {cfg['rss_mb_max']} MiB, growth over the second half "
              f"{cfg['rss_mb_second_half_growth']} MiB; max queue depths {cfg['max_queue_depths']}", flush=True)
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    except OSError:
        commit = "unknown"
    out = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "commit": commit,
           "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} CPUs",
           "command": "python scripts/load_test.py " + " ".join(sys.argv[1:]), "notes": args.notes,
           "frame": f"{args.width}x{args.height} JPEG q{args.quality}, synthetic scene", "configs": configs}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


def stream_rss_growth(cfg: dict) -> float | None:
    """The server's RSS growth over the second half of the live stream (from ``seconds`` / 2 to ``seconds`` after
    the start: every session still sends frames), from a configuration's samples; the growth over all samples
    also counts the uploads' tail and their end-of-stream refinement. None without samples in both halves."""
    t_end = float(cfg["seconds"])
    inside = [(t, m) for t, m in cfg["rss_mb"] if t_end / 2 <= t <= t_end]
    return round(inside[-1][1] - inside[0][1], 1) if len(inside) > 1 else None


def matrix_table(paths: list[str]) -> str:
    """The markdown table of one or more ``--matrix`` JSON documents (docs/reliability.md), one block per document:
    per configuration and session the frames and latencies, per configuration the server's RSS (its peak, its
    growth over the second half of the stream and over the second half of all samples), the most keyframes all
    sessions held at once and the deepest mapping queue."""
    lines = ["| run | live + upload | mode | sent | pose | skipped | errors | pose p50 / p99 ms | seconds | "
             "server RSS max MiB | RSS growth, 2nd half of the stream MiB | RSS growth, 2nd half of all samples MiB | "
             "keyframes, most at once | max mapping queue |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for path in paths:
        doc = json.loads(Path(path).read_text())
        tag = f"{doc['date'][:10]} `{doc['commit'][:7]}`"
        for cfg in doc["configs"]:
            kfs = max((sum(q["keyframes"]) for q in cfg["queue_depths"] if "keyframes" in q), default=None)
            stream = stream_rss_growth(cfg)
            for n, srow in enumerate(cfg["sessions"]):
                head = (f"| {tag} | {cfg['live_sessions']} + {cfg['upload_sessions']} " if n == 0 else "|  |  ")
                tail = (f"| {cfg['rss_mb_max']:.0f} | {'' if stream is None else f'{stream:.0f}'} | "
                        f"{cfg['rss_mb_second_half_growth']:.0f} | {'' if kfs is None else kfs} | "
                        f"{cfg['max_queue_depths']['mapping']} |" if n == 0 else "|  |  |  |  |  |")
                lines.append(f"{head}| {srow['mode']} | {srow['sent']} | {srow['pose']} | {srow['skipped']} | "
                             f"{srow['errors']} | {srow['pose_latency_ms_p50']} / {srow['pose_latency_ms_p99']} | "
                             f"{srow['seconds']} {tail}")
    return "\n".join(lines)


def _write_json(args, runs: list[dict], argv) -> None:
    import platform
    from datetime import datetime, timezone

    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                    capture_output=True, text=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = None, None
    doc = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "commit": commit, "dirty": dirty,
        "machine": {"host": platform.node(), "cpu": platform.processor() or platform.machine(),
                    "cores": os.cpu_count(), "python": platform.python_version(), "note": args.machine_note},
        "command": "python scripts/load_test.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "settings": {k: getattr(args, k) for k in ("sessions", "seconds", "fps", "width", "height", "mode",
                                                   "viewers", "viewer_read_bytes", "viewer_read_interval",
                                                   "repeat", "viewers_first")},
        "runs": [_summary(r) for r in runs],
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.json}")


def _report(args, stats: dict) -> None:
    lat = np.array(stats["latency"]) * 1000.0
    print("\n== results ==")
    print(f"frames sent {stats['sent']}  poses {stats['pose']}  skipped {stats['skipped']}  errors {stats['error']}"
          + (f" {sorted(set(stats['error_codes']))}" if stats["error_codes"] else ""))
    if stats["send_seconds"]:
        print(f"achieved send rate per session: {stats['sent'] / args.sessions / max(stats['send_seconds']):.1f} fps")
    if len(lat):
        print(f"pose latency ms: p50 {np.percentile(lat, 50):.1f}  p90 {np.percentile(lat, 90):.1f}  "
              f"p99 {np.percentile(lat, 99):.1f}  max {lat.max():.1f}  (n={len(lat)})")
    if stats.get("omgs_pose_latency_seconds_count"):
        n = stats["omgs_pose_latency_seconds_count"]
        lat_mean = 1000 * stats["omgs_pose_latency_seconds_sum"] / n
        push_mean = 1000 * stats.get("omgs_engine_push_seconds_sum", 0.0) / max(1.0, stats.get(
            "omgs_engine_push_seconds_count", 1.0))
        print(f"server side (means): frame received -> pose sent {lat_mean:.1f} ms, of which SlamSystem.push "
              f"{push_mean:.1f} ms, server {lat_mean - push_mean:.1f} ms (queueing, decoding, storage, sending)")
    if stats["rss_mb"]:
        print(f"server RSS MiB: peak {max(stats['rss_mb']):.0f}  end {stats['rss_mb'][-1]:.0f}")
    else:
        print("server RSS: unknown (server not started by this script)")
    for d in stats["done"]:
        print(f"done: tracked {d['frames_tracked']}  keyframes {d['keyframes']}  gaussians {d['gaussians']}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--url", help="a running server (default: start one)")
    p.add_argument("--key", help="API key for --url")
    p.add_argument("--sessions", type=int, default=1)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--mode", choices=["live", "upload"], default="live")
    p.add_argument("--quality", type=int, default=90, help="JPEG quality")
    p.add_argument("--unique-frames", type=int, default=90, help="synthetic frames rendered (played ping-pong)")
    p.add_argument("--config", default=None, help="engine config overrides for each session, JSON")
    p.add_argument("--keep", action="store_true", help="do not delete the sessions at the end")
    p.add_argument("--viewers", type=int, default=0, help="also run with N slow /events subscribers per session "
                   "and compare (see above)")
    p.add_argument("--viewer-read-bytes", type=int, default=1024)
    p.add_argument("--viewer-read-interval", type=float, default=0.5)
    p.add_argument("--repeat", type=int, default=1, help="with --viewers: runs of each kind, alternating")
    p.add_argument("--viewers-first", action="store_true", help="with --viewers: each pair starts with the viewers "
                   "(later runs on one server tend to be slower: run both orders)")
    p.add_argument("--json", type=Path, nargs="?", const=Path("-"), help="write the results (and date, commit, "
                   "machine, command) to this file; with no file, print the first run's figures as one JSON object, "
                   "the last line (what scripts/benchmarks.py reads)")
    p.add_argument("--machine-note", default="", help="free text about the machine, kept in the JSON")
    p.add_argument("--engine", choices=["local", "ray"], default="local", help="the started server's --engine")
    p.add_argument("--ray-address", default=None, help="the started server's --ray-address (with --engine ray)")
    p.add_argument("--matrix", action="store_true", help="1, 2 and 4 live sessions plus 2 upload sessions, "
                   "--seconds each; JSON to --out (see run_matrix)")
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "benchmarks" / "results"
                                        / "load_matrix.json"), help="--matrix: where the JSON goes")
    p.add_argument("--notes", default="", help="--matrix: a note kept in the JSON (e.g. what else ran)")
    p.add_argument("--matrix-live", type=int, nargs="+", default=list(MATRIX_LIVE), metavar="N",
                   help="--matrix: the live-session counts to run (default 1 2 4), each with 2 upload sessions")
    p.add_argument("--table", nargs="+", default=None, metavar="JSON",
                   help="print the markdown table of --matrix JSON documents (docs/reliability.md) and exit")
    args = p.parse_args(argv)
    if args.table:
        print(matrix_table(args.table))
        return 0
    if args.matrix:
        return run_matrix(args)

    print(f"rendering {args.unique_frames} synthetic {args.width}x{args.height} frames ...", flush=True)
    jpgs, K = _frames(args.unique_frames, args.width, args.height, args.quality)
    print(f"mean JPEG {np.mean([len(j) for j in jpgs]) / 1024:.1f} KiB", flush=True)

    proc = None
    tmp = None
    url, key = args.url, args.key
    if url is None:
        tmp = tempfile.TemporaryDirectory(prefix="omgs-load-")
        key = "load-test-key"
        extra = [] if args.engine == "local" and not args.ray_address else \
            ["--engine", args.engine] + (["--ray-address", args.ray_address] if args.ray_address else [])
        try:
            proc, url = _start_server(Path(tmp.name), key, args.sessions, extra)
        except RuntimeError as exc:
            print(exc, file=sys.stderr)
            return 1
    try:
        pid = proc.pid if proc is not None else None
        print(f"{args.sessions} session(s), {args.mode}, {args.fps:g} fps for {args.seconds:g} s -> {url}", flush=True)
        pair = (args.viewers, 0) if args.viewers_first else (0, args.viewers)
        plan = [v for _ in range(args.repeat) for v in (pair if args.viewers else (0,))]
        runs = []
        for viewers in plan:
            if args.viewers:
                print(f"-- run {len(runs) + 1}/{len(plan)}: {viewers} slow viewer(s) per session", flush=True)
            before, load_before = _server_sums(url, key), os.getloadavg()[0]
            stats = asyncio.run(_run(url, key, args, jpgs, K, pid, viewers))
            after = _server_sums(url, key)
            stats["loadavg_1min"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
            for k, v in after.items():
                stats[k] = v - before.get(k, 0.0)
            if pid is not None:
                r = _rss_mb(pid)
                if r is not None:
                    stats["rss_mb"].append(r)
            _report(args, stats)
            runs.append(stats)
    finally:
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        if tmp is not None:
            tmp.cleanup()

    if args.json == Path("-"):
        print(json.dumps(_summary(runs[0])))
    elif args.json:
        _write_json(args, runs, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
