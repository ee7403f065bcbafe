"""Map growth on a revisiting walk: does the map grow with the scene or with time?

    omgs bench mapping --growth --data "synthetic:0?frames=1000&size=160x120&path=revisit"

The synthetic ``revisit`` walk goes along its arc for the first half of the frames and back over it for the second
half, so after the first pass the room has been seen. The frames go through a synchronous :class:`SlamSystem` (the
whole system: frontend, keyframes, mapping; deterministic), and the bench records every ``every`` frames the map's
Gaussians, keyframes and the process's peak RSS. Held-out views (every ``heldout_every``-th frame of the first pass,
pushed with ``train=False``: tracked, never trained on) are scored at the end of the first pass and again at the end
of the walk, at the poses the system holds for them then, with :func:`omgs_engine.eval.images.score_view`. The
figures asked of a map that grows with the scene: ``growth`` (Gaussians at the end / after the first pass) at most
1.5, held-out PSNR not lower at the end, peak RSS bounded. Prints one JSON object; asserts nothing.
"""

from __future__ import annotations

import resource
import time

import numpy as np

from ..config import OmgsConfig
from ..eval.images import score_view, summarise_views


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _score(system, views: list) -> dict:
    poses = {i: T for i, _, T in system.trajectory()}
    rows = []
    for f in views:
        T = poses.get(f.index)
        if T is None:
            continue
        img = system.render(T, f.intrinsics, "rgb").astype(np.float32) / 255
        rows.append(score_view(img, f.image.astype(np.float32) / 255))
    s = summarise_views(rows)
    return {"views": s["views"], "psnr": round(s.get("psnr", float("nan")), 2), "ssim": round(s.get("ssim", float("nan")), 4)}


def _snapshot(system, views: list) -> dict:
    st = system.status()
    return {"gaussians": st["gaussians"], "keyframes": st["keyframes"], "heldout": _score(system, views)}


def revisit_growth(data: str, cfg: OmgsConfig, frames: int | None = None, every: int = 50, heldout_every: int = 25,
                   log=None) -> dict:
    from ..datasets import open_dataset
    from ..system import SlamSystem

    ds = open_dataset(data, max_frames=frames)
    n = len(ds)
    half = n // 2
    cfg = cfg.merged({"system": {"synchronous": True}})
    held = [i for i in range(heldout_every // 2, half, heldout_every)]
    trace, first_pass, t0 = [], None, time.perf_counter()
    with SlamSystem(cfg, device="cpu") as system:
        for i in range(n):
            system.push(ds[i], train=i not in held)
            if (i + 1) % every == 0 or i + 1 in (half, n):
                st = system.status()
                row = {"frame": i + 1, "gaussians": st["gaussians"], "keyframes": st["keyframes"],
                       "peak_rss_mb": round(_peak_rss_mb(), 1), "seconds": round(time.perf_counter() - t0, 1)}
                trace.append(row)
                if log:
                    log(str(row))
            if i + 1 == half:
                kf_frames = {kf.frame_index for kf in system.keyframes()}
                held_views = [ds[j] for j in held if j not in kf_frames]
                first_pass = _snapshot(system, held_views)
        end = _snapshot(system, held_views)
        budget_pruned = system._mapper.budget_pruned
    return {"data": data, "frames": n, "first_pass_frames": half, "first_pass": first_pass, "end": end,
            "growth": round(end["gaussians"] / max(1, first_pass["gaussians"]), 3),
            "keyframe_growth": round(end["keyframes"] / max(1, first_pass["keyframes"]), 3),
            "budget_pruned": budget_pruned, "peak_rss_mb": round(_peak_rss_mb(), 1),
            "seconds": round(time.perf_counter() - t0, 1), "trace": trace}
