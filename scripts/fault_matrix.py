"""Kill -9 at every step that writes: a real omgs-server process SIGKILLs itself at a crash point (``OMGS_FAULT``, see
``omgs_server.faults``), is restarted, and the history the client saw is checked.

    python scripts/fault_matrix.py                      every point x {fake, real engine sync, async}
    python scripts/fault_matrix.py --engines fake       the fake engine only (tests/server/test_faults_kill.py)
    python scripts/fault_matrix.py --out FILE.json      default: benchmarks/results/fault_matrix.json

Per case, after the restart: every acknowledged frame is present (resending its seq gives the identical stored
answer), every frame the client sends again is answered exactly once, the session holds each frame once (its count
and the trajectory's timestamps), and with a deterministic engine (the fake one, or the real one in synchronous mode)
the restored poses equal the acknowledged ones (the largest difference is recorded). The JSON records each case and
the totals: cases, faults injected, frames acknowledged, frames lost.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from script_support import free_port, synthetic_jpegs

ROOT = Path(__file__).resolve().parents[1]
KEY = "fault-matrix-key"
#: (crash point, the hit to die on, what the client does: stream / finalize / delete / restore)
CASES = [
    ("before_fsync", 9, "stream"), ("after_fsync", 9, "stream"), ("after_index", 9, "stream"),
    ("before_send", 9, "stream"), ("set_meta", 3, "stream"), ("checkpoint_files", 1, "finalize"),
    ("checkpoint_rename", 1, "finalize"), ("finalize_finish", 1, "finalize"), ("finalize_stored", 1, "finalize"),
    ("delete_renamed", 1, "delete"), ("restore_replay", 3, "restore"),
]
ENGINES = ("fake", "sync", "async")
POSE_TOL = 1e-6  # the trajectory endpoint prints 9 significant digits
CHEAP = {"mapping": {"iterations_per_keyframe": 2, "final_iterations": 2, "pixel_stride": 4},
         "semantics": {"sample_pixels": 256}}


def _env() -> dict:
    env = dict(os.environ)
    paths = [str(ROOT), str(ROOT / "server"), str(ROOT / "client")]
    env["PYTHONPATH"] = os.pathsep.join(paths + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.pop("OMGS_FAULT", None)
    return env


class Zygote:
    """A process that imported the server and the engine once and forks a fresh server process per start: a start
    costs a fork instead of the imports (seconds on a loaded machine). It starts no thread before forking."""

    def __init__(self, fake: bool):
        cmd = [sys.executable, str(Path(__file__).resolve()), "zygote"] + (["--fake-engine"] if fake else [])
        self.proc = subprocess.Popen(cmd, env=_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     bufsize=1)
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError("the zygote did not start")

    def ask(self, **req) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=10)
        except Exception:  # noqa: BLE001
            self.proc.kill()


class _Forked:
    """Popen's surface (poll, wait, kill, send_signal) for a server forked by the zygote."""

    def __init__(self, zygote: Zygote, pid: int):
        self.z, self.pid, self.returncode = zygote, pid, None

    def poll(self):
        return self.wait(0.0) if self.returncode is None else self.returncode

    def wait(self, timeout: float | None = None):
        if self.returncode is None:
            r = self.z.ask(wait=self.pid, timeout=3600 if timeout is None else timeout)
            self.returncode = r["returncode"]
            if self.returncode is None and timeout:
                raise subprocess.TimeoutExpired(str(self.pid), timeout)
        return self.returncode

    def send_signal(self, sig) -> None:
        if self.returncode is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class Server:
    def __init__(self, data_dir: Path, fake: bool, zygote: Zygote | None = None):
        self.data_dir, self.fake, self.zygote = data_dir, fake, zygote
        self.port = free_port()
        self.proc: subprocess.Popen | None = None
        self.log_path = data_dir.parent / "server.log"
        self.url = f"http://127.0.0.1:{self.port}"
        self.headers = {"Authorization": f"Bearer {KEY}"}

    def start(self, fault: str | None = None, extra: dict | None = None, wait: bool = True) -> Server:
        import httpx

        env = {**_env(), "OMGS_API_KEYS": KEY, "OMGS_CHECKPOINT_EVERY": "4", "OMGS_UPLOAD_WINDOW": "4",
               **(extra or {})}
        if fault:
            env["OMGS_FAULT"] = fault
        args = ["--host", "127.0.0.1", "--port", str(self.port), "--device", "cpu", "--data-dir", str(self.data_dir)]
        if self.zygote is not None:
            pid = self.zygote.ask(env={k: v for k, v in env.items() if k.startswith("OMGS_")}, args=args,
                                  log=str(self.log_path))["pid"]
            self.proc = _Forked(self.zygote, pid)
        else:
            cmd = [sys.executable, str(Path(__file__).resolve()), "serve"] + (["--fake-engine"] if self.fake else [])
            with open(self.log_path, "ab") as log:
                self.proc = subprocess.Popen(cmd + ["--"] + args, env=env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 120
        while wait:
            if self.proc.poll() is not None:
                return self  # died (a crash point during restore): the caller looks at returncode
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("omgs-server did not answer /healthz in 120 s:\n" + self.log()[-3000:])
            time.sleep(0.1)
        return self

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.is_file() else ""

    def wait_dead(self, timeout: float = 60) -> int | None:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def make_frames(n: int, w: int = 160, h: int = 120):
    return synthetic_jpegs(n, w, h)


def _msg(seq: int, ts: float, img: bytes) -> bytes:
    import msgpack

    return msgpack.packb({"type": "frame", "seq": seq, "timestamp": ts, "image": img}, use_bin_type=True)


def stream(srv: Server, sid: str, frames, seqs: list[int], end: bool, window: int = 4):
    """Send ``seqs`` with a window; (hello, answers as received, done or None). Stops quietly when the server dies."""
    import msgpack
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    answers, done, hello = [], None, None
    try:
        with connect(f"ws://127.0.0.1:{srv.port}/v1/sessions/{sid}/stream", additional_headers=srv.headers,
                     max_size=None, open_timeout=30, close_timeout=5) as ws:
            hello = msgpack.unpackb(ws.recv(timeout=60), raw=False)
            sent = 0
            while len(answers) < len(seqs):
                while sent < len(seqs) and sent - len(answers) < window:
                    s = seqs[sent]
                    ws.send(_msg(s, frames[s][0], frames[s][1]))
                    sent += 1
                answers.append(msgpack.unpackb(ws.recv(timeout=120), raw=False))
            if end:
                ws.send(msgpack.packb({"type": "end"}))
                while True:
                    m = msgpack.unpackb(ws.recv(timeout=300), raw=False)
                    if m["type"] == "done":
                        done = m
                        break
                    answers.append(m)
    except (ConnectionClosed, OSError, TimeoutError):
        pass
    return hello, answers, done


def _wait_restored(srv: Server, sid: str, timeout: float = 300) -> dict | None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = httpx.get(f"{srv.url}/v1/sessions/{sid}", headers=srv.headers, timeout=30)
        if r.status_code == 404:
            return None
        info = r.json()
        if info["state"] != "restoring":
            return info
        time.sleep(0.1)
    raise RuntimeError("the session did not finish restoring")


def _trajectory(srv: Server, sid: str) -> dict[float, list[float]]:
    import httpx
    import numpy as np
    from scipy.spatial.transform import Rotation

    text = httpx.get(f"{srv.url}/v1/sessions/{sid}/trajectory", headers=srv.headers, timeout=60).text
    out = {}
    for line in text.strip().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        v = [float(x) for x in line.split()]
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(v[4:8]).as_matrix()
        T[:3, 3] = v[1:4]
        out[round(v[0], 6)] = T.reshape(-1).tolist()
    return out


def _reference(srv: Server, frames, K: dict, cfg: dict, finalize: bool) -> dict[float, list[float]]:
    """The trajectory of a session that got every frame without a fault (and was finalized if ``finalize``)."""
    import httpx

    r = httpx.post(srv.url + "/v1/sessions", json={"intrinsics": K, "config": cfg}, headers=srv.headers, timeout=120)
    r.raise_for_status()
    sid = r.json()["session_id"]
    stream(srv, sid, frames, list(range(len(frames))), end=True)
    if finalize:
        httpx.post(f"{srv.url}/v1/sessions/{sid}/finalize", headers=srv.headers, timeout=600).raise_for_status()
    traj = _trajectory(srv, sid)
    httpx.delete(f"{srv.url}/v1/sessions/{sid}", headers=srv.headers, timeout=120)
    return traj


def _traj_diff(a: dict, b: dict) -> float:
    import numpy as np

    if set(a) != set(b):
        return float("inf")
    return max((float(np.abs(np.array(a[t]) - np.array(b[t])).max()) for t in a), default=0.0)


def run_case(point: str, nth: int, action: str, engine: str, work: Path, n_frames: int = 12, frames=None,
             zygote: Zygote | None = None, refs: dict | None = None) -> dict:
    """One kill -9 case; the dict of what happened and each check (``ok`` when all hold)."""
    import httpx
    import numpy as np

    frames, K = frames or make_frames(n_frames)
    n = len(frames)
    data = work / "data"
    srv = Server(data, fake=(engine == "fake"), zygote=zygote)
    res: dict = {"point": point, "nth": nth, "action": action, "engine": engine, "frames": n}
    cfg = {**CHEAP, "system": {"synchronous": engine != "async"}} if engine != "fake" else {}
    fault = f"{point}:{nth}"
    t0 = time.monotonic()
    # the restore case: no checkpoint, so the restart replays every frame (and reaches the crash point)
    extra = {"OMGS_CHECKPOINT_EVERY": "1000"} if action == "restore" else None
    try:
        srv.start(fault=None if action == "restore" else fault, extra=extra)
        r = httpx.post(srv.url + "/v1/sessions", json={"intrinsics": K, "config": cfg}, headers=srv.headers,
                       timeout=120)
        r.raise_for_status()
        sid = r.json()["session_id"]
        _, acked_list, done = stream(srv, sid, frames, list(range(n)), end=action in ("finalize", "delete"))
        if action == "finalize" and srv.proc.poll() is None:
            try:
                httpx.post(f"{srv.url}/v1/sessions/{sid}/finalize", headers=srv.headers, timeout=600)
            except httpx.HTTPError:
                pass
        elif action == "delete" and srv.proc.poll() is None:
            try:
                httpx.delete(f"{srv.url}/v1/sessions/{sid}", headers=srv.headers, timeout=120)
            except httpx.HTTPError:
                pass
        elif action == "restore":
            srv.proc.kill()  # a plain kill -9 after the stream; the crash point is in the restore that follows
        rc = srv.wait_dead(timeout=5 if action == "restore" else 60)
        res["killed"] = rc == -signal.SIGKILL
        if action == "restore":
            srv.start(fault=fault, extra=extra)  # dies replaying the log
            rc = srv.wait_dead(timeout=120)
            res["killed"] = rc == -signal.SIGKILL
        acked = {a["seq"]: a for a in acked_list if a.get("seq") is not None and a["type"] != "error"}
        res["acknowledged"] = len(acked)
        res["faults_injected"] = 1 if res["killed"] else 0

        srv.start()
        info = _wait_restored(srv, sid)
        if action == "delete":
            res["session_gone"] = info is None and not (data / "sessions" / sid).exists() and not any(
                p.name.startswith(".deleted-") for p in (data / "sessions").iterdir())
            res["lost"] = 0
            res["ok"] = bool(res["killed"] and res["session_gone"])
            return res
        res["state_after_restart"] = info["state"]
        res["next_seq_after_restart"] = info["next_seq"]
        res["recovery"] = info.get("recovery")
        restored = _trajectory(srv, sid)
        # restored poses vs the acknowledged ones (deterministic engines must match exactly)
        diffs = []
        for s, a in acked.items():
            if a["type"] == "pose" and a.get("T_wc") is not None:
                T = restored.get(round(frames[s][0], 6))
                diffs.append(float("inf") if T is None else float(np.abs(np.array(T) - np.array(a["T_wc"])).max()))
        res["poses_compared"] = len(diffs)
        res["pose_max_abs_diff"] = max(diffs) if diffs else None
        # every acknowledged frame present: its seq resent gives the stored answer, identical
        _, again, _ = stream(srv, sid, frames, sorted(acked), end=False)
        res["acknowledged_resent_identical"] = {a["seq"]: a for a in again} == acked
        lost = sum(1 for s in acked if not any(a.get("seq") == s and a == acked[s] for a in again))
        res["lost"] = lost
        # the client sends what it has no answer for: each is answered exactly once
        rest = [s for s in range(n) if s not in acked]
        _, answers, done = stream(srv, sid, frames, rest, end=True)
        seqs = [a.get("seq") for a in answers]
        res["answered_once"] = sorted(seqs) == rest and len(set(seqs)) == len(seqs)
        res["answer_kinds"] = sorted({a["type"] for a in answers})
        info = httpx.get(f"{srv.url}/v1/sessions/{sid}", headers=srv.headers, timeout=60).json()
        traj = _trajectory(srv, sid)
        res["frames_received_final"] = info["frames_received"]
        res["no_frame_twice"] = info["frames_received"] == n and len(traj) <= n
        if action == "finalize":
            r = httpx.post(f"{srv.url}/v1/sessions/{sid}/finalize", headers=srv.headers, timeout=600)
            res["finalized_after_restart"] = r.status_code == 200 and r.json()["state"] == "ready"
        deterministic = engine in ("fake", "sync")
        if deterministic:
            # the resumed session against one that saw every frame without a fault: a deterministic engine's
            # restored state (checkpoint + replay) must give the same trajectory
            refs = {} if refs is None else refs
            key = (engine, action == "finalize")
            if key not in refs:
                refs[key] = _reference(srv, frames, K, cfg, action == "finalize")
            res["resumed_vs_uninterrupted_max_abs_diff"] = _traj_diff(_trajectory(srv, sid), refs[key])
        # acknowledged poses: exact for the fake engine; the real one refines poses after answering them (bundle
        # adjustment), so for it the check is the resumed trajectory against the uninterrupted one
        res["ok"] = bool(res["killed"] and res["acknowledged_resent_identical"] and res["answered_once"]
                         and res["no_frame_twice"] and lost == 0
                         and (engine != "fake" or not diffs or res["pose_max_abs_diff"] <= POSE_TOL)
                         and (not deterministic or res["resumed_vs_uninterrupted_max_abs_diff"] <= POSE_TOL)
                         and res.get("finalized_after_restart", True))
        return res
    except Exception as exc:  # noqa: BLE001 - recorded as the case's failure
        res["ok"] = False
        res["exception"] = f"{type(exc).__name__}: {exc}"
        res["server_log_tail"] = srv.log()[-2000:]
        return res
    finally:
        srv.stop()
        res["seconds"] = round(time.monotonic() - t0, 2)


def run_matrix(engines, out: Path | None, n_frames: int = 12, points: list[str] | None = None) -> dict:
    frames = make_frames(n_frames)
    cases, refs = [], {}
    for fake in sorted({e == "fake" for e in engines}, reverse=True):
        zygote = Zygote(fake)
        try:
            for engine in [e for e in engines if (e == "fake") == fake]:
                for point, nth, action in CASES:
                    if points and point not in points:
                        continue
                    with tempfile.TemporaryDirectory(prefix="omgs-fault-") as tmp:
                        r = run_case(point, nth, action, engine, Path(tmp), frames=frames, zygote=zygote,
                                     refs=refs)
                    cases.append(r)
                    print(json.dumps({k: r.get(k) for k in ("engine", "point", "ok", "acknowledged", "lost",
                                                            "poses_compared", "pose_max_abs_diff",
                                                            "resumed_vs_uninterrupted_max_abs_diff", "seconds",
                                                            "exception")}),
                          flush=True)
        finally:
            zygote.close()
    rec = {"kind": "fault_matrix", "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "commit": subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                    check=False).stdout.strip(),
           "machine": {"hostname": socket.gethostname(), "platform": platform.platform(), "cpus": os.cpu_count()},
           "command": "python scripts/fault_matrix.py --engines " + " ".join(engines),
           "totals": {"cases": len(cases), "cases_ok": sum(bool(c.get("ok")) for c in cases),
                      "faults_injected": sum(c.get("faults_injected", 0) for c in cases),
                      "frames_acknowledged": sum(c.get("acknowledged", 0) for c in cases),
                      "frames_lost": sum(c.get("lost", 0) for c in cases),
                      "restored_poses_compared": sum(c.get("poses_compared", 0) for c in cases)},
           "cases": cases}
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rec, indent=2) + "\n")
    return rec


def _server_main(fake: bool):
    """omgs-server's main, optionally on the fake engine of the server tests (tests/server/fake_engine.py)."""
    if fake:
        sys.path.insert(0, str(ROOT / "tests" / "server"))
        from fake_engine import FakeSlamSystem

        from omgs_engine import system

        system.SlamSystem = FakeSlamSystem
    import omgs_engine.system  # noqa: F401 - the imports a start would make, made once
    import omgs_server.app  # noqa: F401
    import omgs_server.manager  # noqa: F401
    import omgs_server.session  # noqa: F401
    from omgs_server.cli import main

    return main


def serve(argv: list[str]) -> int:
    args = argv[argv.index("--") + 1:] if "--" in argv else []
    return _server_main("--fake-engine" in argv)(args)


def zygote(argv: list[str]) -> int:
    """Read JSON requests on stdin: {env, args, log} forks a server (answers {pid}); {wait: pid, timeout} answers
    {returncode} (None while it runs). Ends at EOF."""
    main = _server_main("--fake-engine" in argv)
    print("ready", flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        if "wait" in req:
            deadline = time.monotonic() + float(req["timeout"])
            while True:
                pid, status = os.waitpid(req["wait"], os.WNOHANG)
                if pid:
                    rc = os.waitstatus_to_exitcode(status)
                    break
                if time.monotonic() >= deadline:
                    rc = None
                    break
                time.sleep(0.02)
            print(json.dumps({"returncode": rc}), flush=True)
            continue
        pid = os.fork()
        if pid == 0:  # the server: its own env, output to its log, then omgs-server's main
            try:
                try:  # Linux: die with the zygote, so no server outlives the run
                    import ctypes

                    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
                except (OSError, AttributeError):
                    pass
                fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
                os.dup2(fd, 1)
                os.dup2(fd, 2)
                null = os.open(os.devnull, os.O_RDONLY)
                os.dup2(null, 0)
                for k in [k for k in os.environ if k.startswith("OMGS_")]:
                    del os.environ[k]
                os.environ.update(req["env"])
                from omgs_server import faults

                faults._plan = faults.parse(os.environ.get("OMGS_FAULT"))
                code = main(req["args"]) or 0
            except BaseException:  # noqa: BLE001
                import traceback

                traceback.print_exc()
                code = 1
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
            os._exit(code)
        print(json.dumps({"pid": pid}), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "serve":
        return serve(argv[1:]) or 0
    if argv and argv[0] == "zygote":
        return zygote(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--engines", nargs="+", choices=ENGINES, default=list(ENGINES))
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--points", nargs="*", choices=[c[0] for c in CASES], help="only these crash points")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fault_matrix.json"))
    args = ap.parse_args(argv)
    rec = run_matrix(args.engines, Path(args.out), args.frames, args.points)
    print(json.dumps(rec["totals"]))
    return 0 if rec["totals"]["cases_ok"] == rec["totals"]["cases"] else 1


if __name__ == "__main__":
    sys.exit(main())
