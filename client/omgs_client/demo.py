"""End-to-end demo of the client on the embedded default: starts a CPU ``omgs-server`` on a free loopback port,
writes a synthetic scene (``omgs synth``), uploads it with the ``omgs-client`` CLI, then queries, renders and exports
with the SDK, and stops the server.

    python -m omgs_client.demo [OUT_DIR] [--frames 40] [--size 160x120] [--final-iterations 30]

Needs the server install (``pip install omgs[server]``) for ``omgs-server`` and ``omgs``; the client itself imports
neither (they run as processes).
"""

from __future__ import annotations

import argparse
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np


def _exe(name: str) -> list[str]:
    local = Path(sys.executable).with_name(name)
    if local.exists():
        return [str(local)]
    found = shutil.which(name)
    if found:
        return [found]
    raise SystemExit(f"demo: '{name}' not found; install the server: pip install 'omgs[server]'")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m omgs_client.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("out", nargs="?", default="client_demo_out")
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--size", default="160x120")
    p.add_argument("--final-iterations", type=int, default=30,
                   help="final map refinement budget (the engine default, 300, takes minutes on a CPU)")
    args = p.parse_args(argv)

    from .cli import main as cli
    from .client import OmgsClient

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    key = secrets.token_urlsafe(16).lstrip("-")  # a key starting with '-' would read as an option below
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    data_dir = Path(tempfile.mkdtemp(prefix="omgs-demo-data-"))
    log = open(out / "server.log", "wb")
    print(f"demo: starting omgs-server (CPU, embedded default) on {url}, data in {data_dir}", flush=True)
    server = subprocess.Popen([*_exe("omgs-server"), "--host", "127.0.0.1", "--port", str(port), "--device", "cpu",
                               "--data-dir", str(data_dir), "--log-level", "info"],  # requests, sessions, timings
                              stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "OMGS_API_KEYS": key})
    try:
        deadline = time.monotonic() + 120
        while True:
            if server.poll() is not None:
                raise SystemExit(f"demo: omgs-server exited ({server.returncode}); see {out / 'server.log'}")
            try:
                if httpx.get(f"{url}/healthz", timeout=1, trust_env=False).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise SystemExit("demo: omgs-server did not become healthy in 120 s")
            time.sleep(0.2)

        scene = out / "scene"
        print(f"demo: writing a {args.frames}-frame synthetic scene to {scene}", flush=True)
        subprocess.run([*_exe("omgs"), "synth", "--seed", "0", "--frames", str(args.frames), "--size", args.size,
                        "--out", str(scene)], check=True)

        common = ["--server", url, "--api-key", key]
        print("demo: omgs-client upload", flush=True)
        rc = cli(["upload", str(scene), "--out", str(out / "session"), "--set",
                  f"mapping.final_iterations={args.final_iterations}", *common])
        if rc != 0:
            return rc
        with OmgsClient(url, key) as c:
            sid = c.list_sessions()[-1].session_id
            traj = c.trajectory(sid)
            T = traj.matrices()[-1]
            k = c.get_session(sid).intrinsics
            depth = c.render(sid, T, k.width, k.height, output="depth")
            ys, xs = np.nonzero(depth)
            if len(xs) == 0:
                raise SystemExit("demo: the last view renders empty")
            i = int(np.argmin((xs - k.width / 2) ** 2 + (ys - k.height / 2) ** 2))  # covered pixel nearest the centre
            x, y = int(xs[i]), int(ys[i])
            from .errors import BadRequest

            try:
                hit = c.query_point(sid, T, x, y, scale=3, view=(T, k.width, k.height))  # coarsest of S = 4 levels
            except BadRequest:
                hit = c.query_point(sid, T, x, y, scale=0, view=(T, k.width, k.height))
            hit.save_mask(out / "point_mask.png")
            print(f"demo: point query at pixel ({x}, {y}) of the last view: {hit.count} Gaussians, "
                  f"{hit.response.mask_pixels} mask pixels, centroid "
                  f"{None if hit.centroid is None else hit.centroid.round(3).tolist()} -> {out / 'point_mask.png'}")
            for output in ("rgb", "depth", "features"):
                png = c.render(sid, T, k.width, k.height, output=output, as_png=True)
                (out / f"render_{output}.png").write_bytes(png)
            print(f"demo: renders -> {out}/render_{{rgb,depth,features}}.png")
            from .errors import TextQueriesUnavailable

            try:
                r = c.query_text(sid, "a chair", view=(T, k.width, k.height))
                r.save_mask(out / "text_mask.png")
                print(f"demo: text query 'a chair': {r.count} Gaussians -> {out / 'text_mask.png'}")
            except TextQueriesUnavailable as e:
                print(f"demo: text query refused as expected on the CPU default: {e.message}")
        # the trajectory against the scene's exact ground truth (Sim(3)-aligned: monocular scale is free)
        ev = subprocess.run([*_exe("omgs"), "eval", "--gt", str(scene / "groundtruth.txt"),
                             "--est", str(out / "session" / "trajectory.txt"), "--out", str(out / "eval"), "--json"],
                            check=True, capture_output=True, text=True)
        import json

        report = json.loads(ev.stdout)
        print(f"demo: omgs eval: ATE RMSE {report['ate_rmse_m'] * 100:.2f} cm over {report['n_matched']} poses "
              f"-> {out / 'eval'}/report.json, trajectory.png")
        (out / "SUMMARY.md").write_text(
            "# omgs demo (embedded default: CPU backends, synthetic scene)\n\n"
            f"- scene: {scene} ({args.frames} frames, {args.size}), uploaded as session {sid}\n"
            f"- trajectory, map: {out / 'session'}/trajectory.txt, map.ply\n"
            f"- ATE RMSE (Sim(3)-aligned): {report['ate_rmse_m'] * 100:.2f} cm over {report['n_matched']} poses\n"
            f"- point query at ({x}, {y}): {hit.count} Gaussians, mask {out / 'point_mask.png'}\n"
            f"- renders: render_rgb.png, render_depth.png (16-bit mm), render_features.png (PCA)\n"
            "- text query: refused on the CPU default (no image-text model configured)\n")
        print(f"demo: done; trajectory and map in {out / 'session'}, summary in {out / 'SUMMARY.md'}")
        return 0
    finally:
        server.terminate()
        try:
            server.wait(15)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()
        shutil.rmtree(data_dir, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
