"""The GPU figures for the docs, read from ``benchmarks/results/gpu_check.json`` (written by scripts/gpu_check.sh).

``gpu_figures()`` returns ``{"status": "never run", ...}`` when no GPU check was ever recorded (or only a dry run),
else the record's date, commit, GPU and the figures each step measured (None where a step did not succeed).
``python scripts/gpu_results.py`` prints them as a Markdown table (``--json``: the dict), for the README's GPU rows
and the benchmarks page.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "benchmarks" / "results" / "gpu_check.json"
NEVER = "never run"


def _ok(rec: dict, step: str) -> dict | None:
    s = rec.get("steps", {}).get(step, {})
    return s.get("result") if s.get("status") == "ok" else None


def gpu_figures(path: Path | str = DEFAULT) -> dict:
    path = Path(path)
    if not path.is_file():
        return {"status": NEVER, "reason": f"no {path.name}: scripts/gpu_check.sh has not been run on a GPU"}
    rec = json.loads(path.read_text())
    if rec.get("dry_run") or rec.get("kind") != "gpu_check":
        return {"status": NEVER, "reason": f"{path.name} holds a CPU dry run, not a GPU run"}
    m = rec.get("machine", {})
    out: dict = {"status": "ok" if rec.get("ok") else "partial", "date": rec.get("date"), "commit": rec.get("commit"),
                 "gpu": m.get("gpu"), "torch": m.get("torch"), "gsplat": m.get("gsplat"),
                 "steps": rec.get("summary", {})}
    t = rec.get("steps", {}).get("cuda_tests", {}).get("result") or {}
    out["cuda_tests"] = {k: t.get(k) for k in ("tests", "passed", "failed", "errors", "skipped")} if t else None
    p = _ok(rec, "gsplat_parity")
    out["gsplat_parity"] = None if p is None else {"scenes": len(p["scenes"]), "all_within_tolerance": True}
    b = _ok(rec, "bench_render")
    out["render_ms"] = None if b is None else {
        r["gaussians"]: {"size": f"{r['width']}x{r['height']}", "forward": r["forward_ms"],
                         "backward": r["backward_ms"], "total": r["total_ms"]}
        for r in b["rows"]}
    r = _ok(rec, "run_tum")
    out["run_tum"] = None if r is None else {k: r.get(k) for k in ("ate_rmse_m", "psnr", "ssim", "fps",
                                                                   "peak_gpu_mb", "keyframes", "gaussians")}
    k = _ok(rec, "mast3r")
    out["mast3r"] = None if k is None else {"network_ms": k.get("network_ms_median"),
                                            "track_ms": (k.get("timed_default_matcher") or k["pose_check"])
                                            .get("track_ms_median_after_first")}
    s = _ok(rec, "server")
    out["server"] = None if s is None else {"stream_fps": s.get("stream_fps"), "render_ms": s.get("render_ms")}
    return out


def markdown(fig: dict) -> str:
    if fig["status"] == NEVER:
        return f"| GPU (CUDA) | {NEVER} |\n|---|---|\n| why | {fig['reason']} |\n"
    rows = [("GPU", f"{fig['gpu']} (torch {fig['torch']}, gsplat {fig['gsplat']})"),
            ("recorded", f"{fig['date']}, commit {str(fig['commit'])[:10]}, status {fig['status']}")]
    ct = fig["cuda_tests"]
    rows.append(("CUDA tests", NEVER if ct is None else f"{ct['passed']}/{ct['tests']} passed"))
    rows.append(("gsplat parity", "failed or not run" if fig["gsplat_parity"] is None
                 else f"{fig['gsplat_parity']['scenes']} scenes within tolerance"))
    for n, v in (fig["render_ms"] or {}).items():
        rows.append((f"render {v['size']}, {int(n):,} Gaussians",
                     f"{v['forward']} ms forward, {v['backward']} ms backward"))
    r = fig["run_tum"]
    if r:
        rows.append(("TUM fr1/rpy 640x480", (f"ATE {r['ate_rmse_m']} m, PSNR {r['psnr']}, SSIM {r['ssim']}, "
                                             f"{r['fps']} fps, peak GPU {r['peak_gpu_mb']} MB")))
    k = fig["mast3r"]
    if k:
        rows.append(("MASt3R pose path 512 px (tiny net)", f"{k['track_ms']} ms / frame, network {k['network_ms']} ms"))
    s = fig["server"]
    if s:
        rows.append(("omgs-server --device cuda", f"{s['stream_fps']} fps streamed, render {s['render_ms']} ms"))
    return "| GPU (CUDA) | |\n|---|---|\n" + "".join(f"| {a} | {b} |\n" for a, b in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("path", nargs="?", default=str(DEFAULT))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    fig = gpu_figures(args.path)
    print(json.dumps(fig, indent=2) if args.json else markdown(fig), end="" if not args.json else "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
