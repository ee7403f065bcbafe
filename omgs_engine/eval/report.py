"""The parts of an evaluation report (``omgs eval``): the GT of a spec, image (PSNR / SSIM / LPIPS) and segmentation
(mIoU / FWIoU / pixel accuracy) metrics of saved outputs against a dataset, the trajectory plot.

Renders and label maps are matched to the dataset's frames by file name (:meth:`Dataset.frame_names`): renders are
RGB PNGs (resized GT is compared when the sizes differ), labels are uint16 PNGs of class ids (65535 = unlabelled).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .trajectory import AteResult, read_tum


def load_gt(spec: str):
    """-> (timestamps, poses, dataset or None)."""
    p = Path(spec)
    if p.is_file():
        t, T = read_tum(p)
        return t, T, None
    from ..datasets import open_dataset

    ds = open_dataset(spec)
    gt = ds.gt_trajectory()
    if gt is None:
        raise ValueError(f"dataset {spec} has no ground-truth poses")
    return gt[0], gt[1], ds


def plot_trajectory(result: AteResult, path: str | Path, title: str = "") -> Path:
    """Top view (x-y of the GT frame; the axis pair with the largest spread) of the aligned estimate over GT."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gt, est = result.gt_positions, result.est_aligned
    spread = gt.max(0) - gt.min(0)
    a, b = sorted(np.argsort(spread)[-2:])
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    ax.plot(gt[:, a], gt[:, b], "-", color="0.3", lw=2, label="ground truth")
    ax.plot(est[:, a], est[:, b], "-", color="tab:red", lw=1.2, label=f"estimate ({result.align} aligned)")
    for i in range(0, len(gt), max(1, len(gt) // 50)):
        ax.plot([gt[i, a], est[i, a]], [gt[i, b], est[i, b]], "-", color="tab:orange", lw=0.5, alpha=0.6)
    ax.set_xlabel("xyz"[a] + " [m]")
    ax.set_ylabel("xyz"[b] + " [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(title or f"ATE RMSE {result.ate_rmse_m * 100:.2f} cm, {result.n_matched} poses")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def default_weights_dir() -> str:
    """The weights folder (env ``OMGS_WEIGHTS_DIR`` or the config default), where LPIPS looks for its weights."""
    from ..weights import resolve_weights_dir

    return str(resolve_weights_dir(None))


def image_metrics(ds, renders_dir: Path, weights_dir: str | None = None) -> dict:
    """PSNR / SSIM / LPIPS of every render named like a dataset frame, under both protocols (see
    :func:`omgs_engine.eval.images.score_view`): whole frames (``psnr``, ``ssim``, ``lpips``) and only the pixels the
    undistorted frame covers (``psnr_valid``, ...). ``per_view`` lists each render's figures."""
    from ..camera import resize_image
    from ..datasets.io import read_image_rgb
    from .images import load_lpips, score_view, summarise_views, undistortion_valid_mask

    lp, why = load_lpips(weights_dir)
    names = ds.frame_names()
    per_view, masks = [], {}
    for i, name in enumerate(names):
        path = renders_dir / name
        if not path.is_file():
            continue
        render = read_image_rgb(path).astype(np.float64) / 255
        gt = ds[i].image
        if gt.shape != render.shape:
            gt = resize_image(gt, render.shape[1], render.shape[0], "area")
        gt = gt.astype(np.float64) / 255
        key = render.shape[:2]
        if key not in masks:
            masks[key] = undistortion_valid_mask(ds.native_intrinsics, ds.intrinsics.scaled(key[1], key[0]))
        per_view.append({"name": name, **score_view(render, gt, masks[key], lp)})
    if not per_view:
        raise ValueError(f"no render in {renders_dir} is named like a frame of {ds.name} (e.g. {names[0]})")
    summary = summarise_views(per_view)
    out = {"psnr": summary["psnr"], "ssim": summary["ssim"], "psnr_valid": summary["psnr_valid"],
           "ssim_valid": summary["ssim_valid"], "n_images": len(per_view),
           "lpips": summary.get("lpips"), "lpips_valid": summary.get("lpips_valid"), "per_view": per_view}
    if lp is None:
        out["lpips_unavailable"] = why
    return out


def label_metrics(ds, labels_dir: Path) -> dict:
    """mIoU / FWIoU / pixel accuracy of predicted label PNGs named like the dataset frames."""
    from ..datasets.base import resize_nearest
    from ..datasets.io import read_png_uint16
    from .segmentation import confusion_matrix, segmentation_report

    if not ds.class_names:
        raise ValueError(f"dataset {ds.name} has no semantic labels")
    c = len(ds.class_names)
    cm = np.zeros((c, c + 1), np.int64)
    n = 0
    for i, name in enumerate(ds.frame_names()):
        path = labels_dir / name
        if not path.is_file():
            continue
        pred = read_png_uint16(path).astype(np.int64)
        pred[pred == 65535] = -1
        gt = ds[i].labels
        if gt is None:
            continue
        if gt.shape != pred.shape:
            gt = resize_nearest(gt, pred.shape[1], pred.shape[0])
        cm += confusion_matrix(gt, pred, c)
        n += 1
    if n == 0:
        raise ValueError(f"no label map in {labels_dir} is named like a labelled frame of {ds.name}")
    return {**segmentation_report(cm, ds.class_names), "n_label_maps": n}


def json_safe(x):
    """Non-finite floats (a PSNR of identical images) become None so the report is strict JSON."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [json_safe(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x
