"""``omgs run``: the whole system offline on a dataset, with every output a user expects.

Writes into ``--out``: ``trajectory.txt`` (TUM, every frame with a pose), ``map.ply`` (3DGS PLY with semantic fields),
``renders/`` (held-out views rendered from their estimated poses, named like the dataset's frames, so ``omgs eval
--renders`` scores them), ``compare/`` (the same views next to their input), ``metrics.json`` (ATE when the data has GT poses, held-out
PSNR / SSIM, fps, peak RSS, timings) and ``run.log``. A frame that cannot be read is skipped with a warning and
listed under ``frames_unreadable``; the run goes on.

Open-set segmentation, when the data has semantic labels: every class that occurs in the labels of the streamed frames
is a text prompt (the paper's protocol: all GT object classes as prompts), each held-out view is labelled by the
prompt of highest relevancy, ``labels/`` gets the label maps (uint16 PNG of class ids, 65535 where the map does not
cover the pixel; named like the dataset's frames, so ``omgs eval --labels`` reads them) and ``metrics.json`` the
mIoU / FWIoU / accuracy against the GT labels under ``segmentation``. Text needs an image-text model: with none
configured (the CPU default) ``segmentation`` is null and ``segmentation_unavailable`` says why; nothing is guessed.
"""

from __future__ import annotations

import json
import logging
import resource
import sys
import time
from pathlib import Path

import numpy as np

from .config import OmgsConfig


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MiB (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_offline(data: str, out: str | Path, cfg: OmgsConfig, *, size: tuple[int, int] | None = None,
                max_frames: int | None = None, stride: int = 1, progress: bool = True) -> dict:
    """Run the system over a dataset spec and write every output into ``out``; return the metrics dict."""
    from .datasets import open_dataset
    from .eval.trajectory import ate, write_tum
    from .system import SlamSystem

    out = Path(out)
    for sub in ("renders", "compare"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    logger = logging.getLogger("omgs.run")
    handler = logging.FileHandler(out / "run.log", mode="w")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("omgs")
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        dataset = open_dataset(data, size=size, max_frames=max_frames, stride=stride)
        logger.info("dataset %s: %d frames, %dx%d", dataset.name, len(dataset), dataset.intrinsics.width,
                    dataset.intrinsics.height)
        system = SlamSystem(cfg, device=cfg.mapping.device)
        heldout: list = []
        label_ids: set[int] = set()  # GT classes seen in the streamed frames: the text prompts
        statuses: dict[str, int] = {}
        t0 = time.perf_counter()
        unreadable: list[dict] = []
        try:
            iterator = range(len(dataset))
            if progress:
                from tqdm import tqdm

                iterator = tqdm(iterator, total=len(dataset), desc="omgs run", unit="frame", file=sys.stderr)
            non_kf = 0
            for i in iterator:
                try:
                    frame = dataset[i]
                except (ValueError, OSError) as exc:  # a corrupt or missing file: that frame only, the run goes on
                    logger.warning("frame %d unreadable: %s", i, exc)
                    unreadable.append({"frame": i, "error": str(exc)})
                    continue
                if frame.labels is not None and dataset.class_names:
                    label_ids.update(int(c) for c in np.unique(frame.labels) if 0 <= c < len(dataset.class_names))
                # the held-out views are every heldout_every-th non-keyframe; a frame that would be one is never a
                # mapping frame (if it becomes a keyframe it is not held out, and nothing changes)
                candidate = (non_kf + 1) % cfg.system.heldout_every == 0
                try:
                    result = system.push(frame, train=not candidate)
                except ValueError as exc:
                    logger.warning("frame %d rejected: %s", frame.index, exc)
                    continue
                statuses[result.status.value] = statuses.get(result.status.value, 0) + 1
                if not result.is_keyframe:
                    non_kf += 1
                    if non_kf % cfg.system.heldout_every == 0:
                        heldout.append(frame)
                if progress and hasattr(iterator, "set_postfix"):
                    iterator.set_postfix(status=result.status.value, kf=system.counters["keyframes"],
                                         gs=system.num_gaussians)
            track_time = time.perf_counter() - t0
            logger.info("streamed %d frames in %.1f s; finishing", len(dataset), track_time)
            lag_at_end = system.map_lag()  # how far the map was behind when the last frame was tracked
            final = system.finish()
            total_time = time.perf_counter() - t0

            traj = system.trajectory()
            ts = np.array([t for _, t, _ in traj])
            poses = np.array([T for _, _, T in traj]).reshape(-1, 4, 4)
            write_tum(out / "trajectory.txt", ts, poses)
            system.export_ply(out / "map.ply")

            pose_of = {i: T for i, _, T in traj}
            metrics: dict = {
                "dataset": dataset.name,
                "frames": len(dataset),
                "frames_with_pose": len(traj),
                "keyframes": system.counters["keyframes"],
                "gaussians": system.num_gaussians,
                "status_counts": statuses,
                "frames_unreadable": unreadable,
                "fps": len(dataset) / total_time if total_time > 0 else None,
                "fps_streaming": len(dataset) / track_time if track_time > 0 else None,
                "wall_s": total_time,
                "final_refine": final,
                "backends": system.backends(),
            }
            gt = dataset.gt_trajectory() if dataset.has_gt else None
            if gt is not None and len(traj) >= 3:
                res = ate(ts, poses, gt[0], gt[1], align="sim3")
                metrics.update({k: v for k, v in res.to_dict().items() if not isinstance(v, (list, np.ndarray))})
            # held-out views: rendered from the estimated pose (the map lives in the estimate's frame)
            metrics.update(heldout_images(system, dataset, heldout, pose_of, out, cfg.weights_root(),
                                          register=cfg.system.heldout_registration))
            if label_ids:
                metrics.update(heldout_segmentation(system, dataset, heldout, pose_of, sorted(label_ids),
                                                    out / "labels"))
            status = system.status()
            metrics["timings_ms"] = status["timings_ms"]
            metrics["dropped"] = status["dropped"]
            metrics["map_lag_end_of_stream"] = lag_at_end
            metrics["map_lag"] = status["map_lag"]
            metrics["map_growth"] = status["map_growth"]
            metrics["peak_rss_mb"] = peak_rss_mb()
            (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
            logger.info("metrics: %s", json.dumps({k: metrics[k] for k in ("frames", "keyframes", "gaussians",
                                                                          "fps", "psnr", "ssim")}, default=float))
            return metrics
        finally:
            system.close()
    finally:
        root.removeHandler(handler)
        handler.close()


def heldout_images(system, dataset, heldout: list, pose_of: dict, out: Path, weights_dir=None,
                   register: int = 0) -> dict:
    """Render every held-out view from its estimated pose into ``out/renders`` (and ``out/compare``) and score it with
    :func:`omgs_engine.eval.images.score_view`, the code ``omgs eval --renders`` uses: ``psnr`` / ``ssim`` over whole
    frames (the old protocol, kept for comparison) and ``psnr_valid`` / ``ssim_valid`` over the pixels the undistorted
    frame covers; LPIPS where its weights are present; ``heldout_per_view`` lists each view's figures.

    ``register`` > 0: each view's pose is first registered to the map (that many photometric iterations, the map
    fixed) and rendered there; ``tracked_pose`` then holds the same figures at the tracked poses, and each view
    records how far registration moved it (``registration_deg`` / ``registration_shift``, the latter in map units)."""
    import cv2

    from .eval.images import load_lpips, score_view, summarise_views, undistortion_valid_mask

    lp, why = load_lpips(weights_dir)
    valid = undistortion_valid_mask(dataset.native_intrinsics, dataset.intrinsics)
    names = dataset.frame_names()
    per_view, scores, tracked = [], [], []
    for frame in heldout:
        T = pose_of.get(frame.index)
        if T is None:
            continue
        ref = frame.image
        extra: dict = {}
        if register > 0:
            img0 = system.render(T, dataset.intrinsics, "rgb")
            tracked.append(score_view(img0.astype(np.float32) / 255, ref.astype(np.float32) / 255, valid, lp))
            T_reg, _ = system.register(ref, T, dataset.intrinsics, iterations=register)
            D = np.linalg.inv(T) @ T_reg
            extra = {"psnr_valid_tracked_pose": round(tracked[-1]["psnr_valid"], 4),
                     "registration_deg": round(float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2,
                                                                                   -1, 1)))), 4),
                     "registration_shift": round(float(np.linalg.norm(D[:3, 3])), 5)}
            T = T_reg
        img = system.render(T, dataset.intrinsics, "rgb")
        m = score_view(img.astype(np.float32) / 255, ref.astype(np.float32) / 255, valid, lp)
        scores.append(m)  # the means are over the unrounded figures (omgs eval --renders gives the same)
        per_view.append({"frame": frame.index, "name": names[frame.index], **{k: round(v, 4) for k, v in m.items()},
                         **extra})
        cv2.imwrite(str(out / "renders" / names[frame.index]), img[:, :, ::-1])
        cv2.imwrite(str(out / "compare" / names[frame.index]), np.concatenate([ref, img], axis=1)[:, :, ::-1])
    s = summarise_views(scores)
    res = {"heldout_views": len(per_view), "psnr": s.get("psnr"), "ssim": s.get("ssim"),
           "psnr_valid": s.get("psnr_valid"), "ssim_valid": s.get("ssim_valid"), "lpips": s.get("lpips"),
           "lpips_valid": s.get("lpips_valid"), "valid_fraction": float(valid.mean()), "heldout_per_view": per_view}
    if register > 0:
        t = summarise_views(tracked)
        res["registration_iterations"] = register
        res["tracked_pose"] = {k: t.get(k) for k in ("psnr", "ssim", "psnr_valid", "ssim_valid", "lpips",
                                                     "lpips_valid")}
    if lp is None:
        res["lpips_unavailable"] = why
    return res


def heldout_segmentation(system, dataset, heldout: list, pose_of: dict, class_ids: list[int], labels_dir: Path) -> dict:
    """Text-prompt segmentation of the held-out views against their GT labels (see the module docstring)."""
    from .datasets.io import write_label_png
    from .eval.segmentation import confusion_matrix, segmentation_report
    from .system import TextQueryUnavailable

    prompts = [dataset.class_names[c] for c in class_ids]

    def unavailable(reason: str) -> dict:
        return {"segmentation": None, "segmentation_unavailable": reason, "segmentation_prompts": prompts}

    reason = system.text_query_unavailable_reason
    if reason is None and not dataset.class_names_known:
        reason = f"the classes of {dataset.name} have no names (add a classes.json): text prompts need them"
    if reason is not None:
        return unavailable(reason)
    names = dataset.frame_names()
    lut = np.array(class_ids + [-1], dtype=np.int64)  # prompt index -> class id; -1 (index -1) stays unlabelled
    c = len(dataset.class_names)
    cm = np.zeros((c, c + 1), np.int64)
    n = 0
    for frame in heldout:
        T = pose_of.get(frame.index)
        if T is None or frame.labels is None:
            continue
        try:
            pred = lut[system.text_labels(T, dataset.intrinsics, prompts)]
        except TextQueryUnavailable as exc:  # e.g. no keyframe reached the memory bank
            return unavailable(str(exc))
        labels_dir.mkdir(parents=True, exist_ok=True)
        write_label_png(labels_dir / names[frame.index], pred)
        cm += confusion_matrix(frame.labels, pred, c)
        n += 1
    if n == 0:
        return unavailable("no held-out view with a pose and GT labels")
    report = segmentation_report(cm, dataset.class_names)
    report["per_class_iou"] = {k: v for k, v in report["per_class_iou"].items() if v is not None}
    return {"segmentation": {**report, "views": n}, "segmentation_prompts": prompts}
