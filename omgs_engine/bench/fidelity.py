"""The map-fidelity ladder: where held-out PSNR is lost between the truth and ``omgs run``.

    omgs bench mapping --ladder --data tum:../shared/data/tum_fr1_rpy_200 --frames 200

One frontend pass (the classical frontend on the frames as ``omgs run`` feeds it: resized to
``system.track_long_side``) fixes the keyframes, the mapping frames (every ``mapping.mapping_frame_every``-th frame
after a keyframe, as the system makes them) and the held-out views (every ``system.heldout_every``-th non-keyframe, as
``omgs run`` picks them; held-out views are never training views here). Each rung then maps the same keyframes with the
same schedule (insert, ``iterations_per_keyframe`` iterations after every new view, ``final_iterations`` at the end)
and scores the same held-out views at the dataset's resolution with :func:`omgs_engine.eval.images.score_view` (both
protocols: whole frame, and the pixels the undistorted frame covers):

- ``resolution``: each held-out frame shrunk to the map resolution (area) and scaled back (bilinear): the cap the map
  resolution puts on any map;
- ``gt_pose_gt_depth``: GT poses, the keyframes' sensor depth (nearest valid depth in the holes) as pointmaps;
- ``gt_pose_frontend_depth``: GT poses, the frontend's pointmaps scaled to metres by the trajectory's Sim(3)
  alignment (and the keyframe's own Sim(3) scale);
- ``frontend_pose_gt_depth``: the frontend's final poses aligned to GT by Sim(3), sensor depth;
- ``frontend``: the frontend's final poses and pointmaps (its map built offline, after its end-of-stream adjustment).

Held-out views are rendered with GT poses in the GT-pose rungs and with the frontend's aligned poses otherwise. The
``omgs run`` figure itself (the online system, threads, re-anchoring) is measured with ``omgs run`` and sits beside it
in the notes. Prints one JSON object; asserts nothing.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..camera import Intrinsics, resize_image
from ..config import OmgsConfig, apply_overrides
from ..eval.images import score_view, summarise_views, undistortion_valid_mask
from ..mapping.mapper import Mapper
from ..tracking.base import Keyframe


def _sim3_scale(T: np.ndarray) -> float:
    return float(np.cbrt(np.linalg.det(T[:3, :3])))


def align_pose(T: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
    """A (Sim(3)) T_wc of the estimate moved into the GT frame by x -> s R x + t -> (rigid T_wc, its points' scale)."""
    rho = _sim3_scale(T)
    out = np.eye(4)
    out[:3, :3] = R @ (T[:3, :3] / rho)
    out[:3, 3] = s * R @ T[:3, 3] + t
    return out, s * rho


def stream_frontend(data: str, cfg: OmgsConfig, frames: int | None, size: tuple[int, int] | None = None,
                    log=None) -> dict:
    """Run the frontend over the dataset as the system does; the keyframes, poses and view roles of the ladder."""
    from ..datasets import open_dataset
    from ..eval.trajectory import ate
    from ..frame import Frame
    from ..tracking import make_frontend

    ds = open_dataset(data, size=size, max_frames=frames)
    K = ds.intrinsics
    long_side = cfg.system.track_long_side
    tK = K.fit_long_side(long_side) if long_side and max(K.width, K.height) > long_side else K
    fe = make_frontend(cfg, tK)
    roles: dict[int, str] = {}
    since_map, non_kf = 0, 0
    t0 = time.perf_counter()
    try:
        for i in range(len(ds)):
            fr = ds[i]
            f = fr if tK == K else Frame(fr.index, fr.timestamp, resize_image(fr.image, tK.width, tK.height), tK)
            res = fe.track(f)
            if res.new_keyframe is not None:
                for kf in res.info.get("new_keyframes") or [res.new_keyframe]:
                    roles[kf.frame_index] = "keyframe"
                since_map = 0
                continue
            non_kf += 1
            if non_kf % cfg.system.heldout_every == 0:
                roles[fr.index] = "heldout"
                continue
            if res.T_wc is not None:
                since_map += 1
                if since_map >= cfg.mapping.mapping_frame_every:
                    since_map = 0
                    roles[fr.index] = "mapping"
        flush = getattr(fe, "flush", None)
        if flush is not None:
            flush()
        traj = fe.trajectory()
        kfs = fe.keyframes()
        for kf in kfs:
            _ = kf.points  # wait for background pointmaps
    finally:
        close = getattr(fe, "close", None)
        if close is not None:
            close()
    if log:
        log(f"frontend: {len(kfs)} keyframes, {len(traj)} poses in {time.perf_counter() - t0:.1f} s")
    gt = ds.gt_trajectory()
    ts = np.array([t for _, t, _ in traj])
    poses = np.array([T for _, _, T in traj]).reshape(-1, 4, 4)
    a = ate(ts, poses, gt[0], gt[1], align="sim3")
    return {"dataset": ds, "keyframes": kfs, "poses": {i: T for i, _, T in traj}, "roles": roles,
            "align": (a.scale, a.rotation, a.translation), "ate_rmse_m": a.ate_rmse_m, "frontend_s": time.perf_counter() - t0}


def _gt_keyframe(kf_id: int, frame, fill_holes: bool = True) -> Keyframe:
    from .mapping import keyframe_from_frame

    return keyframe_from_frame(kf_id, frame, fill_holes)


def rung_inputs(fe: dict, pose: str, depth: str) -> tuple[list[tuple[int, str, object]], dict[int, np.ndarray]]:
    """The views of one rung in frame order ((frame, 'keyframe', Keyframe) / (frame, 'mapping', (image, T, K))) and
    the held-out poses, in the GT frame. ``pose`` / ``depth``: 'gt' or 'frontend'."""
    ds, (s, R, t) = fe["dataset"], fe["align"]
    by_frame = {kf.frame_index: kf for kf in fe["keyframes"]}
    views: list[tuple[int, str, object]] = []
    for idx in sorted(fe["roles"]):
        role = fe["roles"][idx]
        if role == "heldout":
            continue
        fr = ds[idx]
        if role == "mapping":
            T = fr.gt_T_wc if pose == "gt" else align_pose(fe["poses"][idx], s, R, t)[0]
            if T is not None:
                views.append((idx, "mapping", (fr.image, T, fr.intrinsics)))
            continue
        kf = by_frame.get(idx)
        if kf is None:
            continue
        T_al, scale = align_pose(kf.T_wc, s, R, t)
        T = fr.gt_T_wc if pose == "gt" else T_al
        if T is None:
            continue
        if depth == "gt":
            g = _gt_keyframe(kf.id, fr)
            views.append((idx, "keyframe", Keyframe(kf.id, idx, fr.timestamp, g.image, g.intrinsics, T, g.points,
                                                    g.confidence)))
        else:
            views.append((idx, "keyframe", Keyframe(kf.id, idx, kf.timestamp, kf.image, kf.intrinsics, T,
                                                    (kf.points * scale).astype(np.float32), kf.confidence)))
    held = {}
    for idx, role in fe["roles"].items():
        if role != "heldout":
            continue
        if pose == "gt":
            T = ds[idx].gt_T_wc
        else:
            T = fe["poses"].get(idx)
            T = None if T is None else align_pose(T, s, R, t)[0]
        if T is not None:
            held[idx] = T
    return views, held


def map_views(views, cfg: OmgsConfig) -> tuple[Mapper, dict]:
    """Insert the views in order, optimising after each as the system does; then the final refinement."""
    torch.manual_seed(cfg.seed)
    mapper = Mapper(cfg.mapping, feature_dim=0, densify=cfg.tracking.frontend == "classical", seed=cfg.seed)
    t0 = time.perf_counter()
    for _, kind, v in views:
        if kind == "keyframe":
            mapper.add_keyframe(v)
        else:
            image, T, K = v
            mapper.add_mapping_frame(_, image, T, K)
        mapper.optimize()
    online = time.perf_counter() - t0
    mapper.final_refine()
    return mapper, {"online_s": round(online, 1), "total_s": round(time.perf_counter() - t0, 1)}


def score_heldout(render_fn, ds, held: dict[int, np.ndarray], exposure_fn=None) -> tuple[dict, list[dict]]:
    """Score ``render_fn(T, intrinsics) -> uint8 [H, W, 3]`` on the held-out views (both protocols). With
    ``exposure_fn(frame) -> (a, b)`` also ``psnr_valid_exposure``: the render with exp(a) c + b (the exposure the
    mapper interpolates from the neighbouring training views; the held-out image is not looked at)."""
    valid = undistortion_valid_mask(ds.native_intrinsics, ds.intrinsics)
    per_view = []
    for idx in sorted(held):
        img = render_fn(held[idx], ds.intrinsics)
        ref = ds[idx].image.astype(np.float32) / 255
        m = score_view(img.astype(np.float32) / 255, ref, valid)
        if exposure_fn is not None:
            a, b = exposure_fn(idx)
            lit = np.clip(np.round((np.exp(a) * img.astype(np.float32) / 255 + b) * 255), 0, 255) / 255
            m["psnr_valid_exposure"] = score_view(lit.astype(np.float32), ref, valid)["psnr_valid"]
        per_view.append({"frame": idx, **{k: round(v, 3) for k, v in m.items()}})
    summary = summarise_views(per_view)
    if exposure_fn is not None:
        summary["psnr_valid_exposure"] = float(np.mean([v["psnr_valid_exposure"] for v in per_view]))
    return summary, per_view


def _render_map(mapper: Mapper):
    def fn(T, K: Intrinsics):
        with torch.no_grad():
            out = mapper.gmap.render(T, K, features=False)
        return (out.color.clamp(0, 1) * 255 + 0.5).byte().cpu().numpy()

    return fn


def resolution_rung(ds, held: dict[int, np.ndarray], long_side: int) -> tuple[dict, list[dict]]:
    K = ds.intrinsics
    small = K.fit_long_side(long_side) if max(K.width, K.height) > long_side else K
    frames = {idx: ds[idx].image for idx in held}

    def fn_for(idx):
        def fn(_T, _K):
            s = resize_image(frames[idx], small.width, small.height, "area")
            return resize_image(s, K.width, K.height, "linear")
        return fn

    per_view = []
    valid = undistortion_valid_mask(ds.native_intrinsics, K)
    for idx in sorted(held):
        img = fn_for(idx)(None, None)
        m = score_view(img.astype(np.float32) / 255, frames[idx].astype(np.float32) / 255, valid)
        per_view.append({"frame": idx, **{k: round(v, 3) for k, v in m.items()}})
    return summarise_views(per_view), per_view


RUNGS = ("resolution", "gt_pose_gt_depth", "gt_pose_frontend_depth", "frontend_pose_gt_depth", "frontend")


def ladder(data: str, cfg: OmgsConfig, frames: int | None = None, size: tuple[int, int] | None = None,
           rungs: tuple[str, ...] = RUNGS, log=None) -> dict:
    """Every rung of the ladder on the same views; returns the rows (summary + per-view) and the view roles."""
    fe = stream_frontend(data, cfg, frames, size, log)
    ds = fe["dataset"]
    rows = {}
    base_cfg = cfg
    for rung_spec in rungs:
        t0 = time.perf_counter()
        # "RUNG@KEY=VALUE;KEY=VALUE": the rung with config overrides (before / after a change in one run)
        rung, _, overrides = rung_spec.partition("@")
        cfg = apply_overrides(base_cfg, [o for o in overrides.split(";") if o]) if overrides else base_cfg
        if rung not in RUNGS:
            raise ValueError(f"unknown rung {rung!r}; rungs: {', '.join(RUNGS)} (each may carry @KEY=VALUE;...)")
        if rung == "resolution":
            _, held = rung_inputs(fe, "gt", "gt")
            summary, per_view = resolution_rung(ds, held, cfg.mapping.map_resolution)
            rows[rung_spec] = {**summary, "per_view": per_view}
        else:
            pose, depth = {"gt_pose_gt_depth": ("gt", "gt"), "gt_pose_frontend_depth": ("gt", "frontend"),
                           "frontend_pose_gt_depth": ("frontend", "gt"), "frontend": ("frontend", "frontend")}[rung]
            views, held = rung_inputs(fe, pose, depth)
            mapper, info = map_views(views, cfg)
            summary, per_view = score_heldout(_render_map(mapper), ds, held, mapper.exposure_at)
            rows[rung_spec] = {**summary, "gaussians": len(mapper.gmap), **info, "per_view": per_view}
        if log:
            log(f"{rung_spec}: psnr {rows[rung_spec].get('psnr'):.2f} / valid {rows[rung_spec].get('psnr_valid'):.2f} "
                f"({time.perf_counter() - t0:.0f} s)")
    roles = fe["roles"]
    return {"data": data, "size": f"{ds.intrinsics.width}x{ds.intrinsics.height}", "frames": len(ds),
            "keyframes": sum(r == "keyframe" for r in roles.values()),
            "mapping_frames": sum(r == "mapping" for r in roles.values()),
            "heldout": sorted(i for i, r in roles.items() if r == "heldout"),
            "ate_rmse_m": fe["ate_rmse_m"], "frontend_s": round(fe["frontend_s"], 1),
            "map_resolution": base_cfg.mapping.map_resolution,
            "iterations_per_keyframe": base_cfg.mapping.iterations_per_keyframe,
            "final_iterations": base_cfg.mapping.final_iterations, "rows": rows}


def _warp_psnr(ds, valid: np.ndarray, a: int, b: int, T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Frame a's sensor depth and colours forward-warped into frame b with the given poses -> (PSNR of a's colours
    against b's image at the warped points, the same after a per-channel affine colour fit: exposure taken out).
    Over the points that land on valid pixels of both; no occlusion test."""
    from scipy.ndimage import map_coordinates

    K = ds.intrinsics
    fa, fb = ds[a], ds[b]
    v, u = np.nonzero((fa.depth > 0) & valid)
    z = fa.depth[v, u].astype(np.float64)
    X = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)
    T = np.linalg.inv(T_b) @ T_a
    Xb = X @ T[:3, :3].T + T[:3, 3]
    front = Xb[:, 2] > 1e-3
    ub = K.fx * Xb[:, 0] / np.where(front, Xb[:, 2], 1) + K.cx
    vb = K.fy * Xb[:, 1] / np.where(front, Xb[:, 2], 1) + K.cy
    ok = front & (ub > 0) & (vb > 0) & (ub < K.width - 1) & (vb < K.height - 1)
    ok[ok] &= valid[np.round(vb[ok]).astype(int), np.round(ub[ok]).astype(int)]
    ca = fa.image[v[ok], u[ok]].astype(np.float64) / 255
    cb = np.stack([map_coordinates(fb.image[:, :, c].astype(np.float64), [vb[ok], ub[ok]], order=1)
                   for c in range(3)], 1) / 255
    fit = np.stack([np.polyval(np.polyfit(cb[:, c], ca[:, c], 1), cb[:, c]) for c in range(3)], 1)
    return float(-10 * np.log10(np.mean((ca - cb) ** 2))), float(-10 * np.log10(np.mean((ca - fit) ** 2)))


def warp_consistency(data: str, cfg: OmgsConfig, frames: int | None = None, size: tuple[int, int] | None = None,
                     gaps: tuple[int, ...] = (1, 4), every: int = 8, log=None) -> dict:
    """How well the poses register the real frames, independent of any map: sensor depth of frame a warped into
    frame a + gap with the GT poses and with the frontend's (Sim(3)-aligned) poses. The better pose set gives the
    higher PSNR; the colour-fitted figure shows what the camera's exposure changes cost between the two frames."""
    fe = stream_frontend(data, cfg, frames, size, log)
    ds = fe["dataset"]
    s, R, t = fe["align"]
    valid = undistortion_valid_mask(ds.native_intrinsics, ds.intrinsics)
    rows = []
    for a in range(0, len(ds), every):
        for gap in gaps:
            b = a + gap
            if b >= len(ds) or a not in fe["poses"] or b not in fe["poses"] or ds[a].gt_T_wc is None \
                    or ds[b].gt_T_wc is None or ds[a].depth is None:
                continue
            g, g_fit = _warp_psnr(ds, valid, a, b, ds[a].gt_T_wc, ds[b].gt_T_wc)
            Fa, Fb = align_pose(fe["poses"][a], s, R, t)[0], align_pose(fe["poses"][b], s, R, t)[0]
            f, f_fit = _warp_psnr(ds, valid, a, b, Fa, Fb)
            rows.append({"a": a, "b": b, "gt": round(g, 2), "gt_colour_fit": round(g_fit, 2),
                         "frontend": round(f, 2), "frontend_colour_fit": round(f_fit, 2)})
    summary = {}
    for gap in gaps:
        sel = [r for r in rows if r["b"] - r["a"] == gap]
        if sel:
            summary[f"gap{gap}"] = {k: round(float(np.mean([r[k] for r in sel])), 2)
                                    for k in ("gt", "gt_colour_fit", "frontend", "frontend_colour_fit")}
            summary[f"gap{gap}"]["pairs"] = len(sel)
    return {"data": data, "size": f"{ds.intrinsics.width}x{ds.intrinsics.height}", "frames": len(ds),
            "ate_rmse_m": fe["ate_rmse_m"], "summary": summary, "pairs": rows}


def lag_trace(data: str, cfg: OmgsConfig, frames: int | None = None, every: int = 5, fps: float | None = None,
              size: tuple[int, int] | None = None) -> dict:
    """Stream the frames through a threaded :class:`SlamSystem` and record, every ``every`` frames, how far the map
    is behind: keyframes made, in the map, Gaussians, mapping queue, mapping iterations so far, and the frontend's
    keyframes whose pointmap is ready; at the end each keyframe's insertion delay (made -> its Gaussians in the map).
    ``fps=None``: as fast as tracking allows (as ``omgs run`` does); ``fps=30``: paced like a live camera, a frame
    more than one frame period late is skipped (as a live session skips frames it cannot track in time)."""
    from ..datasets import open_dataset
    from ..system import SlamSystem

    ds = open_dataset(data, size=size, max_frames=frames)
    system = SlamSystem(cfg, device="cpu")
    t0 = time.perf_counter()
    rows, skipped = [], 0
    try:
        for i in range(len(ds)):
            if fps:
                due = t0 + i / fps
                now = time.perf_counter()
                if now > due + 1.0 / fps:
                    skipped += 1
                    continue
                if now < due:
                    time.sleep(due - now)
            system.push(ds[i])
            if i % every:
                continue
            st = system.status()
            kfs = system.keyframes()
            rows.append({"frame": i, "s": round(time.perf_counter() - t0, 1), "keyframes": st["keyframes"],
                         "in_map": st["map_lag"]["keyframes_inserted"], "gaussians": st["gaussians"],
                         "queue": st["queue_depths"]["mapping"], "iterations": st["mapping_iterations"],
                         "seconds_behind": st["map_lag"]["seconds_behind"],
                         "pointmaps_ready": sum(k.pointmap_ready for k in kfs)})
        stream_s = time.perf_counter() - t0
        end = system.map_lag()
        with system._cv:  # each keyframe's insertion delay (made -> in the map); None: not in at the stream's end
            delays = {k: (None if k not in system._kf_inserted else round(system._kf_inserted[k][0] - t, 3))
                      for k, t in system._kf_made.items()}
        timings = system.status()["timings_ms"]
    finally:
        try:
            system.close()
        except RuntimeError as exc:  # a niced worker still inside a long job (e.g. a keyframe's segmentation)
            close_error = str(exc)
        else:
            close_error = None
    done = [d for d in delays.values() if d is not None]
    return {"data": data, "frames": len(ds), "size": f"{ds.intrinsics.width}x{ds.intrinsics.height}", "fps": fps,
            "frames_skipped": skipped, "stream_s": round(stream_s, 1), "worker_nice": cfg.system.worker_nice,
            "insert_nice": cfg.system.insert_nice, "rows": rows, "end_of_stream": end, "insert_delay_s": delays,
            "insert_delay_max_s": max(done) if done else None,
            "keyframes_within_1s": sum(d <= 1.0 for d in done), "timings_ms": timings, "close_error": close_error}
