"""Segmentation metrics on hand-computed label maps."""

from __future__ import annotations

import numpy as np
import pytest

from omgs_engine.eval.segmentation import (
    confusion_matrix,
    fwiou,
    miou,
    per_class_iou,
    pixel_accuracy,
    segmentation_report,
)

GT = np.array([[0, 0, 1], [1, 2, -1]])
PRED = np.array([[0, 1, 1], [1, 0, 2]])


def test_confusion_matrix_ignores_unlabelled():
    cm = confusion_matrix(GT, PRED, 3)
    expected = np.array([[1, 1, 0, 0], [0, 2, 0, 0], [1, 0, 0, 0]])
    np.testing.assert_array_equal(cm, expected)


def test_hand_computed_scores():
    # class 0: tp 1, |gt| 2, |pred| 2 -> 1/3; class 1: tp 2, |gt| 2, |pred| 3 -> 2/3; class 2: tp 0 -> 0
    np.testing.assert_allclose(per_class_iou(GT, PRED, 3), [1 / 3, 2 / 3, 0.0])
    assert miou(GT, PRED, 3) == pytest.approx(1 / 3)
    assert fwiou(GT, PRED, 3) == pytest.approx(0.4 * (1 / 3) + 0.4 * (2 / 3))
    assert pixel_accuracy(GT, PRED) == pytest.approx(3 / 5)
    # a class in neither map is left out of the mean
    assert np.isnan(per_class_iou(GT, PRED, 4)[3]) and miou(GT, PRED, 4) == pytest.approx(1 / 3)


def test_invalid_predictions_count_as_wrong():
    gt, pred = np.array([0, 0]), np.array([0, -1])
    assert per_class_iou(gt, pred, 1)[0] == pytest.approx(0.5)
    assert pixel_accuracy(gt, pred) == 0.5
    assert miou(np.array([0, 1]), np.array([0, 1]), 2) == 1.0


def test_report_and_errors():
    r = segmentation_report(confusion_matrix(GT, PRED, 3), ["floor", "wall", "chair"])
    assert r["miou"] == pytest.approx(1 / 3) and r["pixel_accuracy"] == pytest.approx(0.6)
    assert r["per_class_iou"]["wall"] == pytest.approx(2 / 3) and r["labelled_pixels"] == 5
    with pytest.raises(ValueError, match="shape"):
        confusion_matrix(GT, PRED[:, :2], 3)
    with pytest.raises(ValueError, match="num_classes"):
        confusion_matrix(GT, PRED, 2)
