"""7-Scenes, Replica, ScanNet, image-folder and video readers on small folders written by the tests; base-class rules."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from omgs_engine.camera import Intrinsics
from omgs_engine.datasets import open_dataset
from omgs_engine.datasets.base import Dataset, RawFrame, resize_nearest
from omgs_engine.datasets.synthetic import render_sequence, write_video


def _img(i, w=40, h=30):
    a = np.zeros((h, w, 3), np.uint8)
    a[..., 0] = 10 * i
    a[..., 2] = 200
    return a


def _pose(i):
    T = np.eye(4)
    T[:3, 3] = [0.1 * i, 0.0, 0.0]
    return T


def test_seven_scenes(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"frame-{i:06d}.color.png"), _img(i, 640, 480)[:, :, ::-1])
        d = np.full((480, 640), 1500, np.uint16)
        d[:2, :2] = 65535
        cv2.imwrite(str(tmp_path / f"frame-{i:06d}.depth.png"), d)
        np.savetxt(tmp_path / f"frame-{i:06d}.pose.txt", _pose(i))
    ds = open_dataset(f"7scenes:{tmp_path}", size=(320, 240))
    assert len(ds) == 3 and ds.has_depth and ds.has_gt
    assert ds.native_intrinsics.fx == 585.0 and ds.intrinsics.fx == pytest.approx(292.5)
    f = ds[2]
    assert f.image[0, 0].tolist() == [20, 0, 200]  # RGB order kept
    assert f.depth[5, 5] == pytest.approx(1.5) and f.depth[0, 0] == 0  # 65535 = invalid
    np.testing.assert_allclose(f.gt_T_wc, _pose(2))
    assert f.timestamp == pytest.approx(2 / 30)
    (tmp_path / "frame-000001.pose.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="frame-000001.pose.txt: expected 16 numbers"):
        open_dataset(f"7scenes:{tmp_path}")


def test_replica_nice_slam_layout_with_semantics(tmp_path):
    (tmp_path / "results").mkdir()
    (tmp_path / "semantic_class").mkdir()
    lines = []
    for i in range(3):
        cv2.imwrite(str(tmp_path / "results" / f"frame{i:06d}.jpg"), _img(i, 1200, 680)[:, :, ::-1])
        cv2.imwrite(str(tmp_path / "results" / f"depth{i:06d}.png"), np.full((680, 1200), 13107, np.uint16))
        lab = np.zeros((480, 640), np.uint16)
        lab[:, 320:] = 7
        cv2.imwrite(str(tmp_path / "semantic_class" / f"semantic_class_{i}.png"), lab)
        lines.append(" ".join(f"{v:.6f}" for v in _pose(i).ravel()))
    (tmp_path / "traj.txt").write_text("\n".join(lines) + "\n")
    ds = open_dataset(f"replica:{tmp_path}", size=(600, 340))
    assert len(ds) == 3 and ds.has_gt and ds.has_depth and ds.class_names[7] == "class_7"
    assert not ds.class_names_known  # no classes.json: placeholders, which text prompts cannot use
    f = ds[1]
    assert f.depth[0, 0] == pytest.approx(2.0)  # 13107 / 6553.5
    assert f.labels.shape == (340, 600) and f.labels[0, 0] == 0 and f.labels[0, -1] == 7
    np.testing.assert_allclose(f.gt_T_wc, _pose(1))
    assert ds.frame_names()[1] == "frame000001.png"
    (tmp_path / "traj.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"traj.txt:1: expected 16 numbers"):
        open_dataset(f"replica:{tmp_path}")


def test_scannet(tmp_path):
    for sub in ("color", "depth", "pose", "intrinsic"):
        (tmp_path / sub).mkdir()
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 1170.0, 1170.0, 647.0, 483.0
    np.savetxt(tmp_path / "intrinsic" / "intrinsic_color.txt", K)
    for i in (0, 1, 10):
        cv2.imwrite(str(tmp_path / "color" / f"{i}.jpg"), _img(i, 1296, 968)[:, :, ::-1])
        cv2.imwrite(str(tmp_path / "depth" / f"{i}.png"), np.full((480, 640), 2500, np.uint16))
        T = _pose(i) if i != 1 else np.full((4, 4), -np.inf)
        np.savetxt(tmp_path / "pose" / f"{i}.txt", T)
    ds = open_dataset(f"scannet:{tmp_path}")
    assert len(ds) == 3 and ds.intrinsics.width == 1296 and ds.intrinsics.fx == 1170.0
    f = ds[2]
    assert f.index == 2 and f.timestamp == pytest.approx(10 / 30)
    assert f.depth.shape == (968, 1296) and f.depth[100, 100] == pytest.approx(2.5)
    assert ds[1].gt_T_wc is None  # -inf pose = invalid
    t, T = ds.gt_trajectory()
    assert len(t) == 2


def test_image_folder(tmp_path):
    for i in range(4):
        cv2.imwrite(str(tmp_path / f"img_{i:03d}.png"), _img(i)[:, :, ::-1])
    ds = open_dataset(f"images:{tmp_path}")
    assert len(ds) == 4 and not ds.has_gt and ds.gt_trajectory() is None
    assert ds.intrinsics_guessed and "field of view" in ds.intrinsics_note
    assert ds.intrinsics.fx == pytest.approx(20 / np.tan(np.radians(30)))
    assert ds[3].image[0, 0, 0] == 30
    (tmp_path / "intrinsics.yaml").write_text("fx: 50\nfy: 50\ncx: 19.5\ncy: 14.5\nwidth: 40\nheight: 30\n")
    ds = open_dataset(str(tmp_path))  # a bare folder of images is recognised
    assert not ds.intrinsics_guessed and ds.intrinsics.fx == 50
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no images"):
        open_dataset(f"images:{tmp_path / 'empty'}")


def test_video_round_trip(tmp_path):
    seq = render_sequence(0, frames=6, width=64, height=48, n_objects=3)
    path = write_video(seq, tmp_path / "clip.mp4", fps=30)
    ds = open_dataset(f"video:{path}")
    assert len(ds) == 6 and ds.fps == pytest.approx(30) and ds.intrinsics.width == 64 and ds.intrinsics_guessed
    frames = list(ds)
    assert [f.index for f in frames] == list(range(6))
    assert frames[5].timestamp == pytest.approx(5 / 30)
    # lossy codec: close to the source, not equal
    err = np.abs(frames[2].image.astype(float) - seq[2].image.astype(float)).mean()
    assert err < 25
    np.testing.assert_array_equal(ds[2].image, frames[2].image)  # random access re-decodes the same frame
    with pytest.raises(FileNotFoundError):
        open_dataset(f"video:{tmp_path / 'none.mp4'}")


class _Distorted(Dataset):
    """Hand-made reader: a distorted camera whose labels are all class 3."""

    def __init__(self, **kw):
        super().__init__(Intrinsics(40.0, 40.0, 19.5, 14.5, 40, 30, (0.4, 0.1, 0.0, 0.0, 0.0)), 2, **kw)

    def _raw_timestamp(self, r):
        return float(r)

    def _raw_read(self, r):
        return RawFrame(_img(r), np.ones((30, 40), np.float32), np.full((30, 40), 3, np.int32))


def test_undistortion_marks_outside_pixels_unlabelled():
    f = _Distorted()[0]
    assert set(np.unique(f.labels)) <= {-1, 3} and (f.labels == -1).any() and (f.labels == 3).mean() > 0.5
    assert np.all((f.depth == 0) == (f.labels == -1))
    g = _Distorted(undistort=False)[0]
    assert (g.labels == 3).all()


def test_resize_nearest_and_indexing():
    a = np.arange(16, dtype=np.int32).reshape(4, 4)
    np.testing.assert_array_equal(resize_nearest(a, 2, 2), [[5, 7], [13, 15]])
    np.testing.assert_array_equal(resize_nearest(a, 8, 8)[::2, ::2], a)
    ds = _Distorted(size=(20, 15))
    assert ds[-1].index == 1 and ds[0].labels.shape == (15, 20)
    with pytest.raises(IndexError):
        ds[2]
    with pytest.raises(ValueError, match="stride"):
        _Distorted(stride=0)


def test_open_dataset_recognises_bare_paths_and_rejects_bad_specs(tmp_path):
    from omgs_engine.datasets import _guess_kind

    (tmp_path / "replica" / "results").mkdir(parents=True)
    (tmp_path / "replica" / "traj.txt").write_text("")
    (tmp_path / "scannet" / "color").mkdir(parents=True)
    (tmp_path / "scannet" / "pose").mkdir()
    (tmp_path / "seven").mkdir()
    (tmp_path / "seven" / "frame-000000.color.png").write_bytes(b"")
    (tmp_path / "clip.mp4").write_bytes(b"")
    assert _guess_kind(tmp_path / "replica") == "replica"
    assert _guess_kind(tmp_path / "scannet") == "scannet"
    assert _guess_kind(tmp_path / "seven") == "7scenes"
    assert _guess_kind(tmp_path / "clip.mp4") == "video"
    with pytest.raises(ValueError, match="cannot tell"):
        open_dataset(str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="needs a path"):
        open_dataset("tum:")
    with pytest.raises(ValueError, match="OpenCV cannot open|no decodable"):
        open_dataset(f"video:{tmp_path / 'clip.mp4'}")
