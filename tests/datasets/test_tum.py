"""TUM reader on the shared fr1_rpy sequence and on small hand-written folders."""

from __future__ import annotations

import numpy as np
import pytest

from omgs_engine.datasets import open_dataset
from omgs_engine.datasets.tum import TUM_CALIBRATIONS, TumDataset
from omgs_engine.eval.trajectory import read_tum


def test_shared_sequence(tum_rpy_path):
    ds = open_dataset(f"tum:{tum_rpy_path}")
    assert len(ds) == 200 and ds.has_depth and ds.has_gt and ds.class_names is None
    k = ds.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (517.3, 516.5, 318.6, 255.3, 640, 480)
    assert not k.has_distortion and ds.native_intrinsics.has_distortion  # undistorted by default
    f = ds[0]
    assert f.timestamp == pytest.approx(1305031229.528748) and f.index == 0
    assert f.image.shape == (480, 640, 3) and f.depth.dtype == np.float32
    assert 0.3 < np.median(f.depth[f.depth > 0]) < 5.0
    gt_t, gt_T = read_tum(tum_rpy_path / "groundtruth.txt")
    j = np.abs(gt_t - f.timestamp).argmin()
    np.testing.assert_allclose(f.gt_T_wc, gt_T[j])
    t, T = ds.gt_trajectory()
    assert len(t) == 200 and T.shape == (200, 4, 4)
    assert ds.frame_names()[0] == "1305031229.528748.png"


def test_shared_sequence_resize_stride_and_raw(tum_rpy_path):
    ds = open_dataset(f"tum:{tum_rpy_path}", size=(320, 240), max_frames=4, stride=10)
    assert len(ds) == 4
    assert ds.intrinsics.fx == pytest.approx(517.3 / 2) and ds.intrinsics.cx == pytest.approx((318.6 + 0.5) / 2 - 0.5)
    f = ds[3]
    assert f.image.shape == (240, 320, 3) and f.depth.shape == (240, 320)
    full = open_dataset(f"tum:{tum_rpy_path}")
    assert f.timestamp == full[30].timestamp
    raw = open_dataset(f"tum:{tum_rpy_path}", undistort=False, max_frames=1)
    assert raw.intrinsics.has_distortion
    assert not np.array_equal(raw[0].image, full[0].image)  # undistortion really remaps
    # the distorted image's corners map outside the source: missing depth there after undistortion
    assert full[0].depth[0, 0] == 0


def _write_folder(root, n=3, w=32, h=24, gt=True):
    import cv2

    (root / "rgb").mkdir(parents=True)
    lines = []
    for i in range(n):
        t = 100.0 + i / 30
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.full((h, w, 3), 40 * i, np.uint8))
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (root / "rgb.txt").write_text("# color images\n" + "\n".join(lines) + "\n")
    if gt:
        (root / "groundtruth.txt").write_text("".join(
            f"{100.0 + i / 30 + 0.004:.4f} {i} 0 0 0 0 0 1\n" for i in range(n)))


def test_published_calibration_by_folder_name(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg2_desk"
    _write_folder(root, w=640, h=480)
    ds = TumDataset(root, undistort=False)
    assert ds.intrinsics == TUM_CALIBRATIONS["fr2"]
    assert not ds.has_depth and ds.has_gt
    np.testing.assert_allclose([f.gt_T_wc[0, 3] for f in ds], [0, 1, 2])


def test_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="TUM folder not found"):
        open_dataset(f"tum:{tmp_path / 'nope'}")
    root = tmp_path / "seq"
    _write_folder(root, gt=False)
    with pytest.raises(ValueError, match="no intrinsics.yaml"):
        open_dataset(f"tum:{root}")
    (root / "intrinsics.yaml").write_text("fx: 30\nfy: 30\ncx: 15.5\ncy: 11.5\nwidth: 32\n")
    with pytest.raises(ValueError, match="missing height"):
        open_dataset(f"tum:{root}")
    (root / "intrinsics.yaml").write_text("fx: 30\nfy: 30\ncx: 15.5\ncy: 11.5\nwidth: 32\nheight: 24\n")
    ds = open_dataset(f"tum:{root}")
    assert len(ds) == 3 and not ds.has_gt and ds.gt_trajectory() is None
    (root / "rgb.txt").write_text("100.0 rgb/missing.png\nbad\n")
    with pytest.raises(ValueError, match=r"rgb.txt:2"):
        open_dataset(f"tum:{root}")
    (root / "rgb.txt").write_text("100.0 rgb/missing.png\n")
    with pytest.raises(FileNotFoundError, match="missing.png"):
        open_dataset(f"tum:{root}")[0]
