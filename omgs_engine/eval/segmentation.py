"""Semantic segmentation metrics over a confusion matrix: mIoU, frequency-weighted IoU, pixel accuracy.

Label maps are int arrays of class ids; -1 (or any negative id) is unlabelled and ignored. A GT pixel whose class is
outside ``[0, num_classes)`` is an error; a predicted id outside that range counts as wrong for its GT class.
mIoU averages IoU over the classes present in the GT or the prediction (classes absent from both are left out, the
usual convention); FWIoU weights each class's IoU by its GT pixel frequency.
"""

from __future__ import annotations

import numpy as np


def confusion_matrix(gt: np.ndarray, pred: np.ndarray, num_classes: int) -> np.ndarray:
    """[C, C + 1] int64 counts: rows = GT class, columns = predicted class, and a last column for GT pixels whose
    prediction is not a valid class (negative or >= C; they lower that class's IoU). GT pixels < 0 are ignored."""
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.shape != pred.shape:
        raise ValueError(f"label maps differ in shape: gt {gt.shape}, pred {pred.shape}")
    if num_classes < 1:
        raise ValueError(f"num_classes must be >= 1, got {num_classes}")
    g = gt.reshape(-1).astype(np.int64)
    p = pred.reshape(-1).astype(np.int64)
    keep = g >= 0
    if np.any(g[keep] >= num_classes):
        raise ValueError(f"GT class id {int(g[keep].max())} >= num_classes {num_classes}")
    g, p = g[keep], p[keep]
    p = np.where((p >= 0) & (p < num_classes), p, num_classes)
    cm = np.bincount(g * (num_classes + 1) + p, minlength=num_classes * (num_classes + 1))
    return cm.reshape(num_classes, num_classes + 1)


def _iou(cm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """-> ([C] IoU with NaN for classes in neither map, [C] GT pixel counts)."""
    c = cm.shape[0]
    tp = np.diag(cm[:, :c]).astype(np.float64)
    gt_count = cm.sum(axis=1).astype(np.float64)
    pred_count = cm[:, :c].sum(axis=0)
    union = gt_count + pred_count - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, tp / union, np.nan)
    return iou, gt_count


def per_class_iou(gt: np.ndarray, pred: np.ndarray, num_classes: int) -> np.ndarray:
    """[C] IoU per class (NaN where the class is in neither map)."""
    return _iou(confusion_matrix(gt, pred, num_classes))[0]


def miou(gt: np.ndarray, pred: np.ndarray, num_classes: int) -> float:
    iou = per_class_iou(gt, pred, num_classes)
    return float(np.nanmean(iou)) if np.any(np.isfinite(iou)) else float("nan")


def fwiou(gt: np.ndarray, pred: np.ndarray, num_classes: int) -> float:
    iou, freq = _iou(confusion_matrix(gt, pred, num_classes))
    total = freq.sum()
    if total == 0:
        return float("nan")
    return float(np.nansum(freq / total * np.nan_to_num(iou)))


def pixel_accuracy(gt: np.ndarray, pred: np.ndarray, num_classes: int | None = None) -> float:
    """Fraction of labelled GT pixels predicted correctly."""
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.shape != pred.shape:
        raise ValueError(f"label maps differ in shape: gt {gt.shape}, pred {pred.shape}")
    keep = gt >= 0
    n = int(keep.sum())
    return float("nan") if n == 0 else float(np.mean(gt[keep] == pred[keep]))


def segmentation_report(cm: np.ndarray, class_names: list[str] | None = None) -> dict:
    """Metrics from a [C, C + 1] confusion matrix, e.g. summed over many frames."""
    iou, freq = _iou(cm)
    total = freq.sum()
    names = class_names or [str(i) for i in range(len(iou))]
    return {
        "miou": float(np.nanmean(iou)) if np.any(np.isfinite(iou)) else None,
        "fwiou": float(np.nansum(freq / total * np.nan_to_num(iou))) if total else None,
        "pixel_accuracy": float(np.trace(cm) / total) if total else None,
        "per_class_iou": {names[i]: (None if np.isnan(v) else float(v)) for i, v in enumerate(iou)},
        "labelled_pixels": int(total),
    }
