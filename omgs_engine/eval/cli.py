"""``omgs eval``: ATE / RPE of a TUM-format estimate against a GT trajectory or a dataset, plus optional image
(PSNR / SSIM / LPIPS) and segmentation (mIoU / FWIoU / pixel accuracy) metrics; a JSON report and a trajectory plot.

Renders and label maps are matched to the dataset's frames by file name (:meth:`Dataset.frame_names`): renders are
RGB PNGs (resized GT is compared when the sizes differ), labels are uint16 PNGs of class ids (65535 = unlabelled).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .trajectory import AteResult, ate, read_tum, rpe


def _load_gt(spec: str):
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


def _weights_dir() -> str:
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


def _json_safe(x):
    """Non-finite floats (a PSNR of identical images) become None so the report is strict JSON."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def cmd_eval(args: argparse.Namespace) -> int:
    gt_t, gt_T, ds = _load_gt(args.gt)
    est_t, est_T = read_tum(args.est)
    res = ate(est_t, est_T, gt_t, gt_T, align=args.align, max_dt=args.max_dt)
    report: dict = {**res.to_dict(), "gt": str(args.gt), "est": str(args.est), "n_estimated": len(est_t),
                    "n_gt": len(gt_t)}
    if res.n_matched > 1:
        report["rpe"] = rpe(est_t, est_T, gt_t, gt_T, delta=1, align=args.align, max_dt=args.max_dt).to_dict()
    if args.renders or args.labels:
        if ds is None:
            raise ValueError("--renders / --labels need --gt to be a dataset spec (e.g. tum:PATH), not a file")
        if args.renders:
            report["images"] = image_metrics(ds, Path(args.renders), _weights_dir())
        if args.labels:
            report["segmentation"] = label_metrics(ds, Path(args.labels))
    report = _json_safe(report)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        plot_trajectory(res, out / "trajectory.png")
    if args.json:
        sys.stdout.write(json.dumps(report) + "\n")
    else:
        print(f"ATE RMSE {res.ate_rmse_m:.6f} m (mean {res.ate_mean_m:.6f}, median {res.ate_median_m:.6f}, "
              f"max {res.ate_max_m:.6f}) over {res.n_matched} poses, align {res.align}, scale {res.scale:.6f}")
        if "rpe" in report:
            r = report["rpe"]
            print(f"RPE (1 frame) {r['rpe_trans_rmse_m']:.6f} m, {r['rpe_rot_rmse_deg']:.4f} deg")
        for key in ("images", "segmentation"):
            if key in report:
                print(f"{key}: " + json.dumps({k: v for k, v in report[key].items() if k != "per_class_iou"}))
        if args.out:
            print(f"wrote {Path(args.out) / 'report.json'} and {Path(args.out) / 'trajectory.png'}")
    return 0
