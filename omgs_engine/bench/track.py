"""``omgs bench track``: tracking only (no mapping) on a dataset -> trajectory, fps, ATE and pointmap depth error.

Prints figures and asserts nothing. Timing covers ``frontend.track`` calls only (reading and decoding frames excluded):
``fps`` from wall-clock time, ``fps_cpu`` from the process's CPU time (the figure that does not depend on how many
other jobs share the cores).
"""

from __future__ import annotations

import time

import numpy as np


def pointmap_depth_error(keyframes, depth_of: dict[int, np.ndarray]) -> dict[str, float]:
    """Median relative depth error of keyframe pointmaps against GT depth [H, W] (0 = missing) after scale alignment.

    Two alignments: ``per_kf`` (each keyframe's median GT/estimate ratio over its valid pixels: the pointmap's shape)
    and ``global`` (one median ratio over every keyframe, each keyframe's Sim(3) scale folded in: shape and the
    consistency of scale across keyframes). Dense pixels (confidence < 1) and sparse triangulated points
    (confidence 1) are reported apart, with their image coverage.
    """
    from ..tracking.classical.pointmap import SPARSE_CONFIDENCE

    rows = []  # (est depth, gt depth, is sparse, keyframe number)
    coverage = {"dense": [], "sparse": []}
    for n, kf in enumerate(keyframes):
        gt = depth_of.get(kf.frame_index)
        if gt is None:
            continue
        z = kf.points[..., 2] * float(np.cbrt(np.linalg.det(kf.T_wc[:3, :3])))
        sparse = kf.confidence >= SPARSE_CONFIDENCE
        dense = (kf.confidence > 0) & ~sparse
        coverage["dense"].append(float(dense.mean()))
        coverage["sparse"].append(float(sparse.mean()))
        v = (kf.confidence > 0) & (gt > 0) & (z > 0)
        rows.append((z[v], gt[v], sparse[v], np.full(int(v.sum()), n)))
    out: dict[str, float | None] = {}
    if not rows:
        return out
    z, g, sp, kid = (np.concatenate(c) for c in zip(*rows))
    s_global = float(np.median(g / z))
    s_kf = np.ones_like(z)
    for n in np.unique(kid):
        sel = kid == n
        s_kf[sel] = np.median(g[sel] / z[sel])
    for align, s in (("per_kf", s_kf), ("global", s_global)):
        rel = np.abs(z * s - g) / g
        for name, sel in (("dense", ~sp), ("sparse", sp), ("all", np.ones_like(sp))):
            out[f"pointmap_{name}_median_rel_error_{align}"] = float(np.median(rel[sel])) if sel.any() else None
    out["pointmap_dense_pixels"] = int((~sp).sum())
    out["pointmap_sparse_pixels"] = int(sp.sum())
    out["pointmap_dense_coverage"] = float(np.mean(coverage["dense"]))
    out["pointmap_sparse_coverage"] = float(np.mean(coverage["sparse"]))
    return out


def run_tracking(frames, frontend) -> dict:
    """Feed every frame to ``frontend``; -> results list, total tracking seconds and per-status counts."""
    results, t_total, c_total, status = [], 0.0, 0.0, {}
    init_frames = None
    for fr in frames:
        t0, c0 = time.perf_counter(), time.process_time()
        r = frontend.track(fr)
        t_total += time.perf_counter() - t0
        c_total += time.process_time() - c0
        results.append(r)
        status[r.status.value] = status.get(r.status.value, 0) + 1
        if init_frames is None and r.T_wc is not None:
            init_frames = len(results)
    # end of stream: background keyframe work and the final refinement (timed apart from the per-frame rate)
    t0 = time.perf_counter()
    flush = getattr(frontend, "flush", None)
    if flush is not None:
        flush()
    return {"results": results, "seconds": t_total, "cpu_seconds": c_total, "status": status,
            "init_frames": init_frames, "flush_seconds": time.perf_counter() - t0}


DEFAULT_MAX_SIDE = 640  # without --size: the data's own resolution, larger frames (a phone's video) brought to this
