"""The GPU check: every CUDA path of omgs, run in one go, each step timed, all results in one JSON file.

``python scripts/gpu_check.py --out DIR`` (what ``scripts/gpu_check.sh`` runs after installing the CUDA packages)
writes ``DIR/gpu_check.json``; ``--dry-run`` runs the same steps on the CPU at tiny sizes (the plumbing, checked by
``tests/test_gpu_check.py``). Steps, each in its own subprocess with its own time limit, so one that fails or hangs
is recorded and the next one runs:

1. ``cuda_tests``     every test marked ``cuda`` (pytest -m cuda), with the pass / fail / skip counts;
2. ``gsplat_parity``  gsplat against the pure-PyTorch splatter on the same scenes (colour, alpha, depth, features,
                      their gradients, radii, means2d), each against a stated tolerance;
3. ``bench_render``   ``omgs bench render --backend gsplat`` at 20k, 200k and 1M Gaussians, 640x480, RGB + 16-d
                      features + depth;
4. ``run_tum``        the offline run (what ``omgs run`` calls) on TUM fr1/rpy at 640x480 on CUDA: ATE, held-out
                      PSNR / SSIM, fps, peak GPU memory, per-stage timings;
5. ``mast3r``         the MASt3R frontend on CUDA with a tiny network in the official checkpoint format: output
                      shapes, the pose path, its speed at 512 px;
6. ``server``         ``omgs-server --device cuda``: a short stream through the SDK, a render and a point query.

The JSON is rewritten after every step (a run cut short keeps what it measured). Each step: ``status`` (ok / failed /
error / timeout / skipped), ``seconds``, ``result`` (the step's own JSON) or ``error`` (the tail of its output).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from script_support import start_server

ROOT = Path(__file__).resolve().parents[1]
SCHEMA_VERSION = 1
STEPS = ("cuda_tests", "gsplat_parity", "bench_render", "mast3r", "server", "run_tum")  # run_tum last: the longest
# seconds each step may take on the GPU machine (the whole script: 8 minutes including the install)
STEP_LIMIT_S = {"cuda_tests": 90, "gsplat_parity": 60, "bench_render": 90, "mast3r": 60, "server": 90,
                "run_tum": 240}
DRY_LIMIT_S = {k: 240 for k in STEPS}  # a few seconds each on 2 idle cores; generous for a shared, loaded machine
TUM_CANDIDATES = ("../shared/data/tum_fr1_rpy_200", "shared/data/tum_fr1_rpy_200", "/work/shared/data/tum_fr1_rpy_200")

# Tolerances of the parity step. gsplat composites whole 16x16 tiles up to its own 3-sigma bound and uses fast math;
# the torch splatter culls per pixel pair: per-pixel differences are a fraction of 1/255 on average, gradients agree
# in direction (cosine) and size (relative L2), radii within a pixel.
TOL = {
    "color_mean_abs": 2e-3, "alpha_mean_abs": 2e-3, "depth_mean_abs_rel": 5e-3, "feature_mean_abs": 5e-3,
    "grad_cosine_min": 0.99, "grad_rel_l2_max": 0.05, "visible_agreement_min": 0.99, "radii_within_1px_min": 0.95,
    "means2d_max_abs_px": 1e-2,
}


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip() or None
    except Exception:
        return None


def _env(dry: bool) -> dict:
    """PYTHONPATH with the repository's three packages (the check runs from a plain checkout)."""
    env = dict(os.environ)
    paths = [str(ROOT), str(ROOT / "server"), str(ROOT / "client"), str(ROOT / "tests" / "tracking" / "mast3r")]
    env["PYTHONPATH"] = os.pathsep.join(paths + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    if dry:
        env["CUDA_VISIBLE_DEVICES"] = ""  # the dry run never touches a GPU, even where one is present
    return env


def find_tum() -> Path | None:
    for c in TUM_CANDIDATES:
        p = (ROOT / c).resolve()
        if (p / "rgb.txt").is_file():
            return p
    return None


# ==================================================================================================== steps
# Each step runs as ``python scripts/gpu_check.py step NAME --device D [--dry-run] --work DIR`` and prints one JSON
# line last: {"ok": bool, ...}.


def step_cuda_tests(args) -> dict:
    junit = Path(args.work) / "cuda_tests.xml"
    # the dry run collects only the files that hold CUDA tests (the whole suite's collection is slow on 2 cores)
    paths = (["tests/mapping/test_render.py", "tests/tracking/mast3r/test_mast3r_cuda.py"] if args.dry_run
             else ["tests"])
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "cuda", "-p", "no:cacheprovider", f"--junitxml={junit}",
           *paths]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=_env(args.dry_run))
    import xml.etree.ElementTree as ET

    counts = {"tests": 0, "passed": 0, "failed": 0, "errors": 0, "skipped": 0}
    failures = []
    if junit.is_file():
        for case in ET.parse(junit).getroot().iter("testcase"):
            counts["tests"] += 1
            name = f"{case.get('classname')}::{case.get('name')}"
            if case.find("failure") is not None:
                counts["failed"] += 1
                failures.append(name)
            elif case.find("error") is not None:
                counts["errors"] += 1
                failures.append(name)
            elif case.find("skipped") is not None:
                counts["skipped"] += 1
            else:
                counts["passed"] += 1
    # on the GPU machine every CUDA test must run: a skip there is a failure of the check
    ok = proc.returncode in (0, 5) and not failures and (args.dry_run or counts["skipped"] == 0) and counts["tests"] > 0
    return {"ok": ok, "command": " ".join(cmd[2:]), "returncode": proc.returncode, **counts, "failures": failures,
            "output_tail": (proc.stdout + proc.stderr)[-1500:]}


def _stats(a, b) -> dict:
    """Differences of two same-shape tensors (b against the reference a)."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    d = (a - b).abs()
    return {"mean_abs": float(d.mean()), "max_abs": float(d.max()), "ref_mean_abs": float(a.abs().mean())}


def _grad_stats(ga, gb) -> dict:
    import torch

    ga, gb = ga.detach().double().cpu().flatten(), gb.detach().double().cpu().flatten()
    na, nb = float(ga.norm()), float(gb.norm())
    cos = float(torch.dot(ga, gb) / (na * nb)) if na > 0 and nb > 0 else (1.0 if na == nb == 0 else 0.0)
    rel = float((ga - gb).norm() / na) if na > 0 else float(gb.norm())
    return {"cosine": cos, "rel_l2": rel, "ref_norm": na}


def step_gsplat_parity(args) -> dict:
    """gsplat (candidate) against the torch splatter (reference), both on ``device``. The dry run compares the torch
    splatter with itself on the CPU (the plumbing only; its numbers say nothing about gsplat)."""
    import torch

    from omgs_engine.bench.render import random_scene
    from omgs_engine.mapping.render import render

    device = args.device
    candidate = "torch" if args.dry_run else "gsplat"
    scenes = [(300, 48, 36, 8, 0)] if args.dry_run else [(2000, 64, 48, 16, 0), (20000, 320, 240, 16, 1),
                                                         (50000, 640, 480, 16, 2)]
    names = ["means", "quats", "scales", "opacities", "colors", "features"]
    results, ok = [], True
    for n, w, h, d, seed in scenes:
        base = random_scene(n, w, h, d, seed=seed, device=device)
        g = torch.Generator().manual_seed(100 + seed)
        weights = [torch.randn(h, w, 3, generator=g), torch.randn(h, w, d, generator=g), torch.randn(h, w, generator=g)]
        weights = [t.to(device) for t in weights]
        outs, grads = {}, {}
        for role, backend in (("ref", "torch"), ("cand", candidate)):
            params = [t.detach().clone().requires_grad_(True) for t in base[:6]]
            out = render(*params, base[6], base[7], w, h, backend=backend)
            out.means2d.retain_grad()
            loss = (out.color * weights[0]).sum() + (out.feature * weights[1]).sum() + (out.depth * weights[2]).sum()
            loss = loss + out.alpha.sum()
            loss.backward()
            m2 = out.means2d.reshape(-1, 2)
            outs[role] = out
            grads[role] = ({k: p.grad for k, p in zip(names, params)}
                | {"means2d": out.means2d.grad.reshape(-1, 2), "means2d_value": m2.detach()})
        ref, cand = outs["ref"], outs["cand"]
        gr, gc = grads["ref"], grads["cand"]
        depth = _stats(ref.depth, cand.depth)
        vis_r, vis_c = ref.radii.cpu() > 0, cand.radii.cpu() > 0
        both = vis_r & vis_c
        r_diff = (ref.radii.cpu().double() - cand.radii.cpu().double()).abs()[both]
        m2_diff = (gr["means2d_value"].cpu() - gc["means2d_value"].cpu()).abs()[both]
        row = {
            "gaussians": n, "width": w, "height": h, "feature_dim": d,
            "color": _stats(ref.color, cand.color), "alpha": _stats(ref.alpha, cand.alpha), "depth": depth,
            "feature": _stats(ref.feature, cand.feature),
            "grads": {k: _grad_stats(gr[k], gc[k]) for k in names + ["means2d"]},
            "visible_reference": int(vis_r.sum()), "visible_candidate": int(vis_c.sum()),
            "visible_agreement": float((vis_r == vis_c).double().mean()),
            "radii_within_1px": float((r_diff <= 1.0).double().mean()) if both.any() else 1.0,
            "means2d_max_abs_px": float(m2_diff.max()) if both.any() else 0.0,
        }
        checks = {
            "color": row["color"]["mean_abs"] <= TOL["color_mean_abs"],
            "alpha": row["alpha"]["mean_abs"] <= TOL["alpha_mean_abs"],
            "depth": depth["mean_abs"] <= TOL["depth_mean_abs_rel"] * max(depth["ref_mean_abs"], 1e-9),
            "feature": row["feature"]["mean_abs"] <= TOL["feature_mean_abs"],
            "grads": all(v["cosine"] >= TOL["grad_cosine_min"] and v["rel_l2"] <= TOL["grad_rel_l2_max"]
                         for v in row["grads"].values()),
            "visible": row["visible_agreement"] >= TOL["visible_agreement_min"],
            "radii": row["radii_within_1px"] >= TOL["radii_within_1px_min"],
            "means2d": row["means2d_max_abs_px"] <= TOL["means2d_max_abs_px"],
        }
        row["checks"] = checks
        ok = ok and all(checks.values())
        results.append(row)
    return {"ok": ok, "reference": "torch", "candidate": candidate, "device": device, "tolerances": TOL,
            "scenes": results}


def step_bench_render(args) -> dict:
    if args.dry_run:
        cmd = ["omgs", "bench", "render", "--backend", "torch", "--gaussians", "200", "--size", "64x48",
               "--feature-dim", "16", "--repeats", "1", "--json"]
    else:
        cmd = ["omgs", "bench", "render", "--backend", "gsplat", "--gaussians", "20000", "200000", "1000000",
               "--size", "640x480", "--feature-dim", "16", "--repeats", "5", "--json"]
    proc = subprocess.run([sys.executable, "-m", "omgs_engine.cli", *cmd[1:]], cwd=ROOT, capture_output=True,
                          text=True, env=_env(args.dry_run))
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    return {"ok": proc.returncode == 0 and len(rows) == (1 if args.dry_run else 3), "command": " ".join(cmd),
            "rows": rows, "output_tail": proc.stderr[-1500:] if proc.returncode else ""}


def _peak_gpu_mb() -> float | None:
    import torch

    return round(torch.cuda.max_memory_allocated() / 2**20, 1) if torch.cuda.is_available() else None


def step_run_tum(args) -> dict:
    """The offline run at full resolution on ``device`` (in process, so that the peak GPU memory is this run's)."""
    import torch

    from omgs_engine.config import load_config
    from omgs_engine.run import run_offline

    if args.dry_run:
        data, size, sets = "synthetic:0?frames=8&size=64x48", (64, 48), []
    else:
        tum = find_tum()
        if tum is None:
            return {"ok": False, "error": f"TUM fr1/rpy not found at any of {', '.join(TUM_CANDIDATES)}"}
        data, size = f"tum:{tum}", (640, 480)
        # full resolution: tracked and mapped at 640x480 (the CPU defaults downscale to 320 / 160)
        sets = ["system.track_long_side=640", "mapping.map_resolution=640"]
    dev = args.device
    cfg = load_config(None, [f"mapping.device={dev}", f"mapping.renderer={'torch' if dev == 'cpu' else 'gsplat'}",
                             *sets])
    if dev == "cuda":
        torch.cuda.reset_peak_memory_stats()
    out = Path(args.work) / "run_tum"
    t0 = time.perf_counter()
    m = run_offline(data, out, cfg, size=size, progress=False)
    keep = ("dataset", "frames", "frames_with_pose", "keyframes", "gaussians", "fps", "fps_streaming", "wall_s",
            "psnr", "ssim", "heldout_views", "backends", "timings_ms", "peak_rss_mb",
            "status_counts", "dropped")
    res = {k: m[k] for k in keep if k in m}
    res.update({k: v for k, v in m.items() if k.startswith("ate_") or k in ("n_matched", "scale", "align")})
    res["peak_gpu_mb"] = _peak_gpu_mb()
    res["seconds"] = round(time.perf_counter() - t0, 2)
    res["config_overrides"] = [f"mapping.device={dev}", *sets]
    # the dry run's 8 tiny frames do not get past initialisation: it checks that the run and its metrics work
    ok = (res.get("frames", 0) > 0 and "timings_ms" in res) if args.dry_run else (
        res.get("frames_with_pose", 0) > 0 and res.get("psnr") is not None)
    return {"ok": ok, **res}


def step_mast3r(args) -> dict:
    """The tiny network saved in the official checkpoint layout, loaded back, run at 512 px; the frontend tracks a
    synthetic sequence through it. The tiny network's own time says little about the real ViT-L; the pose path
    (matching, Gauss-Newton) around it does not depend on the network's size."""
    import numpy as np
    import torch
    from mast3r_scene import tiny_net

    from omgs_engine.config import OmgsConfig
    from omgs_engine.datasets.synthetic import render_sequence
    from omgs_engine.tracking import TrackStatus, make_frontend
    from omgs_engine.tracking.mast3r.model import load_mast3r, save_mast3r_checkpoint

    dev = args.device
    size = 64 if args.dry_run else 512
    frames_n = 2 if args.dry_run else 12
    w, h = (64, 48) if args.dry_run else (640, 480)
    p = Path(args.work) / "tiny_mast3r.pth"
    save_mast3r_checkpoint(tiny_net(seed=3, plane_depth=2.0), p)
    net = load_mast3r(p, dev)
    hh = size * 3 // 4 // 16 * 16
    x1 = torch.rand(1, 3, hh, size, device=dev) * 2 - 1
    with torch.no_grad():
        out1, out2 = net(x1, x1.clone())
        times = []
        for _ in range(1 if args.dry_run else 5):
            if dev == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            net(x1, x1.clone())
            if dev == "cuda":
                torch.cuda.synchronize()
            times.append((time.perf_counter() - t0) * 1e3)
    shapes = {f"view{i}.{k}": list(getattr(o, k).shape) for i, o in ((1, out1), (2, out2))
              for k in ("pts3d", "conf", "desc", "desc_conf") if hasattr(o, k)}
    frames = list(render_sequence(seed=2, frames=frames_n, width=w, height=h))

    def track(refine_radius: int | None) -> dict:
        over = {"checkpoint": str(p), "image_size": size, "keyframe_threshold": 1.01}
        if refine_radius is not None:
            over["match_refine_radius"] = refine_radius
        cfg = OmgsConfig().merged({"tracking": {"frontend": "mast3r", "mast3r": over}})
        fe = make_frontend(cfg, frames[0].intrinsics, device=dev)
        track_ms, res = [], []
        for f in frames:
            t0 = time.perf_counter()
            res.append(fe.track(f))
            if dev == "cuda":
                torch.cuda.synchronize()
            track_ms.append((time.perf_counter() - t0) * 1e3)
        # the tiny net sees a fronto-parallel plane at depth 2 that does not move: every pose is the identity
        err = [float(np.abs(np.asarray(r.T_wc) - np.eye(4)).max()) for r in res[1:] if r.T_wc is not None]
        return {"match_refine_radius": cfg.tracking.mast3r.match_refine_radius,
                "track_ms": [round(t, 2) for t in track_ms],
                "track_ms_median_after_first": round(float(np.median(track_ms[1:])), 2) if len(res) > 1 else None,
                "statuses": [r.status.value for r in res], "pose_max_abs_error": max(err) if err else None,
                "keyframes": len(fe.keyframes()),
                "pose_path_ok": (res[0].status == TrackStatus.INITIALIZING and bool(err) and max(err) < 1e-2
                                 and all(r.status == TrackStatus.TRACKING for r in res[1:]))}

    # the pose path checked as the CUDA test checks it (no subpixel refinement: the plane's descriptors are flat);
    # on the GPU also timed with the default matcher settings, the real model's path
    check = track(0)
    timed = None if args.dry_run else track(None)
    return {"ok": check["pose_path_ok"], "device": dev, "image_size": size, "input": [hh, size],
            "output_shapes": shapes, "network_ms_median": round(float(np.median(times)), 2), "frames": len(frames),
            "pose_check": check, "timed_default_matcher": timed, "peak_gpu_mb": _peak_gpu_mb()}


def step_server(args) -> dict:
    """A real omgs-server on ``device``; the SDK streams a short sequence, renders a view and asks a point query."""
    import numpy as np
    from omgs_client import OmgsClient
    from omgs_client.errors import BadRequest

    from omgs_engine.datasets.synthetic import render_sequence

    key = "gpu-check-key"
    data_dir = Path(args.work) / "server-data"
    log_path = Path(args.work) / "server.log"
    env = {**_env(args.dry_run), "OMGS_API_KEYS": key}
    proc, url = start_server(data_dir, log_path, env, device=args.device, timeout=60, cwd=ROOT)
    res: dict = {"device": args.device}
    try:
        n, (w, h) = (4, (96, 72)) if args.dry_run else (30, (640, 480))
        frames = list(render_sequence(seed=1, frames=n, width=w, height=h))
        K = frames[0].intrinsics
        with OmgsClient(url, api_key=key) as c:
            res["health"] = c.health().model_dump()
            info = c.create_session(name="gpu-check", intrinsics={"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy,
                                                                  "width": K.width, "height": K.height})
            sid = info.session_id
            t0 = time.perf_counter()
            st = c.stream(sid)  # connected
            try:
                for f in frames:
                    st.send(f.image, f.timestamp)
                done = st.end(timeout=120)
            finally:
                st.close()
            res["stream_s"] = round(time.perf_counter() - t0, 2)
            res["stream_fps"] = round(n / res["stream_s"], 2)
            res["done"] = done.model_dump()
            s = c.get_session(sid)
            res["backends"] = s.backends
            traj = c.trajectory(sid)
            T = traj.matrices()[-1] if len(traj.matrices()) else np.eye(4)
            t0 = time.perf_counter()
            img = c.render(sid, T, w, h)
            res["render_ms"] = round((time.perf_counter() - t0) * 1e3, 1)
            res["render_shape"] = list(img.shape)
            try:
                q = c.query_point(sid, T, w // 2, h // 2)
                pixels = None if q.mask is None else int(np.asarray(q.mask).sum())
                res["point_query"] = {"ok": True, "count": q.count, "mask_pixels": pixels}
            except BadRequest as exc:  # a clear refusal (e.g. the pixel shows no map) is an answer, not a crash
                res["point_query"] = {"ok": False, "error": str(exc)}
            c.delete_session(sid)
        # the dry run's few tiny frames may leave no map under the centre pixel: its query may be refused (422)
        ok = (res["done"]["frames_received"] == n and res["render_shape"][:2] == [h, w]
              and res["health"]["device"] == args.device and (args.dry_run or res["point_query"]["ok"]))
        return {"ok": ok, **res}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        res_log = log_path.read_text(errors="replace")[-1500:] if log_path.is_file() else ""
        if not res.get("done"):
            res["server_log_tail"] = res_log


STEP_FUNCS = {"cuda_tests": step_cuda_tests, "gsplat_parity": step_gsplat_parity, "bench_render": step_bench_render,
              "run_tum": step_run_tum, "mast3r": step_mast3r, "server": step_server}


# ==================================================================================================== driver


def machine(dry: bool) -> dict:
    info = {"hostname": socket.gethostname(), "platform": platform.platform(), "python": platform.python_version(),
            "cpus": os.cpu_count()}
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_cuda"] = torch.version.cuda
        if torch.cuda.is_available() and not dry:
            p = torch.cuda.get_device_properties(0)
            info["gpu"] = p.name
            info["gpu_memory_gb"] = round(p.total_memory / 2**30, 1)
            info["gpu_capability"] = f"{p.major}.{p.minor}"
    except Exception as exc:
        info["torch_error"] = f"{type(exc).__name__}: {exc}"
    try:
        import gsplat

        info["gsplat"] = gsplat.__version__
    except Exception as exc:
        info["gsplat"] = None
        info["gsplat_error"] = f"{type(exc).__name__}: {exc}"[:300]
    return info


def run_all(out_dir: Path, dry: bool, only: list[str] | None, budget_s: float, install: dict | None) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "gpu_check.json"
    device = "cpu" if dry else "cuda"
    record = {"schema": SCHEMA_VERSION, "kind": "gpu_check", "dry_run": dry, "date": _now(), "commit": _git_commit(),
              "device": device, "machine": machine(dry), "install": install, "budget_s": budget_s,
              "steps": {}, "summary": {}}
    t_start = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix="omgs-gpu-check-"))
    limits = DRY_LIMIT_S if dry else STEP_LIMIT_S
    for name in STEPS:
        entry: dict = {"status": "skipped"}
        record["steps"][name] = entry
        if only and name not in only:
            entry["reason"] = "not selected (--only)"
            continue
        left = budget_s - (time.monotonic() - t_start)
        limit = min(limits[name], left)
        if limit < 5:
            entry["reason"] = f"the check's budget ({budget_s:.0f} s) was spent"
            continue
        wd = work / name
        wd.mkdir()
        cmd = [sys.executable, str(Path(__file__).resolve()), "step", name, "--device", device, "--work", str(wd)]
        if dry:
            cmd.append("--dry-run")
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=_env(dry), timeout=limit)
            entry["seconds"] = round(time.perf_counter() - t0, 2)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
            result = json.loads(lines[-1]) if lines else None
            if result is None:
                entry.update(status="error", returncode=proc.returncode,
                             error=(proc.stdout + proc.stderr)[-3000:] or "no output")
            else:
                ok = bool(result.pop("ok", False))
                entry.update(status="ok" if ok else ("error" if "exception" in result else "failed"), result=result)
                if "exception" in result:
                    entry["error"] = result.get("traceback", result["exception"])[-3000:]
                elif not ok and result.get("output_tail"):
                    entry["error"] = result["output_tail"][-3000:]
        except subprocess.TimeoutExpired as exc:
            entry.update(status="timeout", seconds=round(time.perf_counter() - t0, 2), limit_s=limit,
                         error=((exc.stdout or b"")[-1500:].decode(errors="replace") if isinstance(exc.stdout, bytes)
                                else str(exc.stdout or "")[-1500:]))
        entry["limit_s"] = round(limit, 1)
        record["summary"] = {s: record["steps"][s]["status"] for s in record["steps"]}
        record["seconds"] = round(time.monotonic() - t_start, 2)
        _write(path, record)
    record["summary"] = {s: record["steps"][s]["status"] for s in STEPS}
    record["ok"] = all(v == "ok" for k, v in record["summary"].items() if not only or k in only)
    record["seconds"] = round(time.monotonic() - t_start, 2)
    _write(path, record)
    return record


def _write(path: Path, record: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2, default=_jsonable) + "\n")
    os.replace(tmp, path)


def _jsonable(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    try:
        return float(v)
    except Exception:
        return str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd")
    st = sub.add_parser("step", help="run one step (the driver calls this)")
    st.add_argument("name", choices=STEPS)
    st.add_argument("--device", default="cuda")
    st.add_argument("--work", required=True)
    st.add_argument("--dry-run", action="store_true")
    ap.add_argument("--out", default=None, help="folder of gpu_check.json (default: $OUT, else benchmarks/results; "
                    "a dry run: $OUT, else a new temporary folder, never the recorded results)")
    ap.add_argument("--dry-run", action="store_true", help="CPU, tiny sizes: checks the plumbing")
    ap.add_argument("--only", nargs="*", choices=STEPS, help="run only these steps")
    ap.add_argument("--budget", type=float, default=None, help="seconds for all steps (default: 330 on the GPU, "
                    "what the 8 minutes leave after the install; 1200 in a dry run)")
    ap.add_argument("--install-json", default=None, help="the install phase's record (written by gpu_check.sh)")
    args = ap.parse_args(argv)
    if args.cmd == "step":
        import traceback

        try:
            if os.environ.get("OMGS_GPU_CHECK_FAIL") == args.name:  # test hook: this step fails
                raise RuntimeError(f"injected failure (OMGS_GPU_CHECK_FAIL={args.name})")
            res = STEP_FUNCS[args.name](args)
        except Exception as exc:
            res = {"ok": False, "exception": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
        print(json.dumps(res, default=_jsonable), flush=True)
        return 0
    install = None
    if args.install_json and Path(args.install_json).is_file():
        install = json.loads(Path(args.install_json).read_text())
    budget = args.budget if args.budget is not None else (1200.0 if args.dry_run else 330.0)
    out = args.out or os.environ.get("OUT") or (tempfile.mkdtemp(prefix="omgs-gpu-dry-") if args.dry_run
                                                else str(ROOT / "benchmarks" / "results"))
    args.out = out
    rec = run_all(Path(out), args.dry_run, args.only, budget, install)
    print(json.dumps(rec["summary"]))
    print(f"wrote {Path(args.out) / 'gpu_check.json'}")
    return 0 if rec["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
