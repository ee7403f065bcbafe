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
    # the GT pose is interpolated to the RGB timestamp between the two GT samples around it
    h = int(np.searchsorted(gt_t, f.timestamp))
    w = (f.timestamp - gt_t[h - 1]) / (gt_t[h] - gt_t[h - 1])
    assert 0 < w < 1
    np.testing.assert_allclose(f.gt_T_wc[:3, 3], (1 - w) * gt_T[h - 1][:3, 3] + w * gt_T[h][:3, 3], atol=1e-9)
    for T in (gt_T[h - 1], gt_T[h]):  # a rotation between the two samples'
        assert abs(np.trace(T[:3, :3].T @ f.gt_T_wc[:3, :3]) - 3) < abs(np.trace(gt_T[h - 1][:3, :3].T @ gt_T[h][:3, :3]) - 3) + 1e-12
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


def test_gt_poses_are_interpolated_to_the_rgb_timestamps():
    from scipy.spatial.transform import Rotation

    from omgs_engine.datasets.io import interpolate_poses

    t_ref = np.array([0.0, 0.01, 0.02, 0.5])
    T_ref = np.stack([np.eye(4)] * 4)
    for i, (ang, x) in enumerate([(0.0, 0.0), (10.0, 1.0), (20.0, 2.0), (30.0, 3.0)]):
        T_ref[i][:3, :3] = Rotation.from_euler("z", ang, degrees=True).as_matrix()
        T_ref[i][:3, 3] = [x, 0, 0]
    out = interpolate_poses(t_ref, T_ref, np.array([0.0025, 0.015, 0.03, 0.51, 0.3, -0.01]), max_dt=0.02)
    ang = [None if T is None else Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)[2] for T in out]
    assert ang[0] == pytest.approx(2.5) and out[0][0, 3] == pytest.approx(0.25)
    assert ang[1] == pytest.approx(15.0) and out[1][0, 3] == pytest.approx(1.5)
    assert ang[2] == pytest.approx(20.0)  # past the gap's start: the nearest sample within max_dt
    assert ang[3] == pytest.approx(30.0)  # after the last sample: the nearest
    assert out[4] is None  # a gap: no sample within max_dt
    assert ang[5] == pytest.approx(0.0)  # before the first sample, within max_dt
