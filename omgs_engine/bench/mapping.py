"""Mapping quality with ground-truth poses and GT-depth initialisation: held-out PSNR / SSIM.

    omgs bench mapping --data synthetic:0 --size 160x120 --frames 60
    omgs bench mapping --data tum:../shared/data/tum_fr1_rpy_200 --size 160x120 --frames 100

Every ``--keyframe-every``-th frame is a keyframe (its GT depth back-projected is its pointmap, GT pose its pose;
pixels without sensor depth take the nearest valid depth unless ``--no-fill-holes``);
every ``--mapping-every``-th of the others is a mapping frame; all remaining frames are held out and only evaluated
(rendered without exposure compensation, compared with the real image). ``psnr`` / ``ssim`` are over whole frames;
``psnr_covered`` only over pixels the map covers (alpha > 0.9), ``coverage`` their fraction; ``psnr_train`` is the
training views' PSNR (with their learned exposure, as they were fitted), so the train / held-out gap is visible.
``--save-dir`` writes render / GT / error images of every view. Prints one JSON object; asserts nothing.

Aliasing. ``synthetic:N`` renders one ray per pixel (point sampling). Its textures carry detail beyond the Nyquist
limit at 160x120, so every frame holds aliasing that no other view predicts: on ``synthetic:0`` (frames 0-9) the
point-sampled frames differ from their 5x5-supersampled versions by 29.4 dB, and reprojecting the two neighbouring
keyframes into a held-out view with its exact GT depth gives 27.0 dB. Held-out PSNR on point-sampled frames thus
measures mostly the aliasing (training views can memorise their own; held-out views get none of it right).
``synthetic:N?aa=3`` integrates each pixel over its area as a camera does; use it to measure the map.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from ..camera import Intrinsics
from ..config import MappingConfig
from ..frame import Frame
from ..mapping.losses import psnr, ssim
from ..mapping.mapper import Mapper
from ..tracking.base import Keyframe


def depth_to_points(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """[H, W] z-depth -> [H, W, 3] camera-frame points (OpenCV pixel centres)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    x = (u - intr.cx) / intr.fx * depth
    y = (v - intr.cy) / intr.fy * depth
    return np.stack([x, y, depth], axis=-1).astype(np.float32)


def fill_depth_holes(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth with every missing (0) pixel set to its nearest valid pixel's depth, and the [H, W] mask of filled ones."""
    from scipy.ndimage import distance_transform_edt

    missing = ~(depth > 0)
    if not missing.any() or missing.all():
        return depth, missing & ~missing.all()
    _, (iy, ix) = distance_transform_edt(missing, return_indices=True)
    return depth[iy, ix], missing


def keyframe_from_frame(kf_id: int, frame: Frame, fill_holes: bool = False) -> Keyframe:
    """A keyframe whose pointmap is the back-projected GT depth (confidence 1; 0.5 for filled holes)."""
    if frame.depth is None or frame.gt_T_wc is None:
        raise ValueError(f"frame {frame.index} needs depth and a GT pose")
    depth = np.nan_to_num(frame.depth.astype(np.float32), nan=0.0)
    conf = (depth > 0).astype(np.float32)
    if fill_holes:
        depth, filled = fill_depth_holes(depth)
        conf[filled] = 0.5
    return Keyframe(id=kf_id, frame_index=frame.index, timestamp=frame.timestamp, image=frame.image,
                    intrinsics=frame.intrinsics, T_wc=frame.gt_T_wc, points=depth_to_points(depth, frame.intrinsics),
                    confidence=conf)


def build_map(data: str, size: tuple[int, int], frames: int, keyframe_every: int, mapping_every: int,
              cfg: MappingConfig, threads: int = 0, log=None, fill_holes: bool = True) -> tuple[Mapper, list[Frame], dict]:
    """Map the sequence with GT poses; returns the mapper, the held-out frames and the timings / counts."""
    from ..datasets import open_dataset

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    ds = open_dataset(data, size=size, max_frames=frames)
    mapper = Mapper(cfg, feature_dim=0)
    held_out: list[Frame] = []
    t0 = time.perf_counter()
    n_kf = 0
    since_kf = 0
    for frame in ds:
        if frame.gt_T_wc is None:
            continue
        if frame.index % keyframe_every == 0 and frame.depth is not None:
            mapper.add_keyframe(keyframe_from_frame(n_kf, frame, fill_holes))
            n_kf += 1
            since_kf = 0
            st = mapper.optimize()
            if log:
                log(f"keyframe {n_kf - 1} (frame {frame.index}): {st}")
            continue
        since_kf += 1
        if mapping_every > 0 and since_kf % mapping_every == 0:
            mapper.add_mapping_frame(frame.index, frame.image, frame.gt_T_wc, frame.intrinsics)
        else:
            frame.native_intrinsics = ds.native_intrinsics  # for the valid-pixel mask of the evaluation
            held_out.append(frame)
    t_online = time.perf_counter() - t0
    fin = mapper.final_refine()
    if log:
        log(f"final refinement: {fin}")
    t_total = time.perf_counter() - t0
    return mapper, held_out, {"frames": len(ds), "keyframes": n_kf, "online_s": t_online, "total_s": t_total}


def _save_png(path, img: np.ndarray) -> None:
    import cv2

    cv2.imwrite(str(path), np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)[:, :, ::-1])


def evaluate(mapper: Mapper, held_out: list[Frame], save_dir: str | None = None) -> dict:
    """Held-out metrics (no exposure compensation) and the training views' PSNR (with their learned exposure).

    ``save_dir``: per held-out frame ``NNNN_render.png``, ``NNNN_gt.png`` and ``NNNN_err.png`` (|error| x 4), and
    the same for the training views (``train_NNNN_*``), for looking at where the error is.
    """
    from pathlib import Path

    out_dir = Path(save_dir) if save_dir else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
    from ..eval.images import masked_psnr, undistortion_valid_mask

    psnrs, ssims, covered, coverage, per_view, valid_psnrs = [], [], [], [], [], []
    masks: dict = {}
    with torch.no_grad():
        for frame in held_out:
            img = torch.as_tensor(frame.image).float() / 255.0
            out = mapper.gmap.render(frame.gt_T_wc, frame.intrinsics, features=False)
            pred = out.color.clamp(0, 1)
            if pred.shape != img.shape:  # the map renders at the evaluation resolution directly
                raise RuntimeError("render size mismatch")
            psnrs.append(psnr(pred, img))
            ssims.append(float(ssim(pred, img)))
            seen = out.alpha > 0.9  # pixels the map covers: separates fidelity from coverage of the held-out view
            coverage.append(float(seen.float().mean()))
            if bool(seen.any()):
                mse = float(((pred - img)[seen] ** 2).mean())
                covered.append(-10.0 * np.log10(max(mse, 1e-12)))
            native = getattr(frame, "native_intrinsics", None)
            key = (frame.intrinsics.width, frame.intrinsics.height)
            if key not in masks:
                masks[key] = None if native is None else undistortion_valid_mask(native, frame.intrinsics)
            m = masks[key]
            valid_psnrs.append(psnrs[-1] if m is None else masked_psnr(pred.numpy(), img.numpy(), m))
            per_view.append({"frame": frame.index, "psnr": round(psnrs[-1], 2), "psnr_valid": round(valid_psnrs[-1], 2)})
            if out_dir:
                for name, a in (("render", pred), ("gt", img), ("err", ((pred - img).abs() * 4).clamp(0, 1))):
                    _save_png(out_dir / f"{frame.index:04d}_{name}.png", a.numpy())
        train = []
        for view in mapper.views.values():
            pred = mapper.render_view(view, features=False).color.clamp(0, 1)
            train.append(psnr(pred, view.image))
            if out_dir:
                for name, a in (("render", pred), ("err", ((pred - view.image).abs() * 4).clamp(0, 1))):
                    _save_png(out_dir / f"train_{view.frame_index:04d}_{name}.png", a.numpy())
    r = lambda x, k=2: round(float(x), k)
    return {
        "psnr": r(np.mean(psnrs)) if psnrs else None, "ssim": r(np.mean(ssims), 4) if ssims else None,
        "psnr_valid": r(np.mean(valid_psnrs)) if valid_psnrs else None,
        "psnr_min": r(np.min(psnrs)) if psnrs else None, "psnr_covered": r(np.mean(covered)) if covered else None,
        "coverage": r(np.mean(coverage), 4) if coverage else None,
        "psnr_train": r(np.mean(train)) if train else None, "per_view": per_view,
    }


def run(data: str, size: tuple[int, int], frames: int, keyframe_every: int, mapping_every: int,
        cfg: MappingConfig, threads: int = 0, log=None, fill_holes: bool = True, save_dir: str | None = None) -> dict:
    mapper, held_out, info = build_map(data, size, frames, keyframe_every, mapping_every, cfg, threads, log,
                                       fill_holes)
    metrics = evaluate(mapper, held_out, save_dir)
    return {
        "data": data, "size": f"{size[0]}x{size[1]}", "frames": info["frames"], "keyframes": info["keyframes"],
        "mapping_frames": sum(v.kind == "mapping" for v in mapper.views.values()), "held_out": len(held_out),
        "gaussians": len(mapper.gmap), "iterations_per_keyframe": cfg.iterations_per_keyframe,
        "final_iterations": cfg.final_iterations, "map_resolution": cfg.map_resolution, "fill_holes": fill_holes,
        **metrics,
        "online_s": round(info["online_s"], 1), "total_s": round(info["total_s"], 1),
        "threads": torch.get_num_threads(),
    }


if __name__ == "__main__":  # the command line lives in omgs_engine.cli.bench_mapping
    from omgs_engine.cli.bench_mapping import main

    sys.exit(main())
