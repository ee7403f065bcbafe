"""Encoding, intrinsics and frame sources (OpenCV): known answers on tiny inputs."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from omgs_client.camera import CameraIntrinsics
from omgs_client.encoding import decode_image, encode_frame, encode_jpeg, encode_png, image_format
from omgs_client.sources import FrameSubsampler, ImageFolderSource, VideoSource, open_source, output_size, write_video


def _smooth_image(h=60, w=80):
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 3 % 256, y * 4 % 256, (x + y) % 256], -1).astype(np.uint8)


def test_jpeg_round_trip_keeps_rgb_order_and_quality_knob():
    img = np.zeros((32, 48, 3), np.uint8)
    img[..., 0] = 200  # red
    data = encode_jpeg(img, 95)
    assert image_format(data) == "jpeg"
    back = decode_image(data)
    assert back.shape == (32, 48, 3) and abs(int(back[..., 0].mean()) - 200) < 4 and back[..., 2].mean() < 4
    smooth = _smooth_image()
    assert len(encode_jpeg(smooth, 20)) < len(encode_jpeg(smooth, 95))
    with pytest.raises(ValueError):
        encode_jpeg(img, 0)


def test_png_lossless_and_bytes_pass_through():
    img = _smooth_image()
    png = encode_png(img)
    assert image_format(png) == "png" and np.array_equal(decode_image(png), img)
    assert encode_frame(png) == png
    with pytest.raises(ValueError, match="JPEG or PNG"):
        encode_frame(b"GIF89a....")
    gray = encode_frame(img[..., 0], "png")
    assert decode_image(gray).shape == (60, 80)
    f = encode_frame(img.astype(np.float32) / 255.0, "png")
    assert np.array_equal(decode_image(f), img)
    with pytest.raises(ValueError, match="NaN"):
        encode_frame(np.full((4, 4, 3), np.nan, np.float32))


def test_depth_png_keeps_uint16():
    d = (np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000)
    ok, buf = cv2.imencode(".png", d)
    assert np.array_equal(decode_image(buf.tobytes()), d)


def test_intrinsics_fov_guess_yaml_and_scaling(tmp_path):
    k = CameraIntrinsics.from_fov(640, 480, 90.0)
    assert k.guessed and "guessed" in k.describe()
    assert math.isclose(k.fx, 320.0) and k.cx == 319.5 and k.cy == 239.5
    half = k.scaled(320, 240)
    assert math.isclose(half.fx, 160.0) and half.cx == 159.5  # pixel-centre convention
    y = tmp_path / "cam.yaml"
    y.write_text("width: 640\nheight: 480\nfx: 517.3\nfy: 516.5\ncx: 318.6\ncy: 255.3\ndistortion: [0.1]\n")
    c = CameraIntrinsics.from_yaml(y)
    assert not c.guessed and (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (517.3, 516.5, 318.6, 255.3, 640, 480)
    assert c.to_dict() == {"fx": 517.3, "fy": 516.5, "cx": 318.6, "cy": 255.3, "width": 640, "height": 480}
    y.write_text("fx: 1\nfy: 1\n")
    with pytest.raises(ValueError, match="lacks cx, cy, width, height"):
        CameraIntrinsics.from_yaml(y)
    with pytest.raises(ValueError, match="positive"):
        CameraIntrinsics(0, 1, 0, 0, 10, 10)
    with pytest.raises(ValueError, match="finite"):
        CameraIntrinsics(float("nan"), 1, 0, 0, 10, 10)


def test_shared_tum_intrinsics_file(tum_rpy_path):
    c = CameraIntrinsics.from_yaml(tum_rpy_path / "intrinsics.yaml")
    assert (c.fx, c.width, c.height) == (517.3, 640, 480)


def test_subsampler_keeps_at_most_fps():
    ts = [i / 30 for i in range(90)]  # 3 s at 30 fps
    sub = FrameSubsampler(10)
    kept = [i for i, t in enumerate(ts) if sub.keep(t)]
    assert kept == list(range(0, 90, 3))
    sub = FrameSubsampler(7)
    kept_t = [t for t in ts if sub.keep(t)]
    # the 1/7 s clock does not drift: 21 frames in 3 s, each gap 4 or 5 source frames (never more than one early)
    gaps = {round((b - a) * 30) for a, b in zip(kept_t, kept_t[1:])}
    assert len(kept_t) == 21 and gaps == {4, 5}
    sub = FrameSubsampler(None)
    assert all(sub.keep(t) for t in ts)
    assert output_size(640, 480, 320) == (320, 240) and output_size(640, 480, (100, 50)) == (100, 50)


def test_video_source_fps_resize_and_intrinsics(tmp_path):
    frames = [np.full((120, 160, 3), (i * 8, 100, 50), np.uint8) for i in range(30)]
    path = write_video(tmp_path / "v.avi", frames, fps=30)
    src = VideoSource(path, fps=10, resize=80)
    assert src.native_size == (160, 120) and src.size == (80, 60) and src.native_fps == pytest.approx(30)
    assert src.intrinsics_guessed and src.intrinsics.width == 80
    out = list(src)
    assert [f.source_index for f in out] == list(range(0, 30, 3)) and [f.index for f in out] == list(range(10))
    assert src.estimated_length() == 10
    assert out[1].image.shape == (60, 80, 3) and out[1].timestamp == pytest.approx(0.1)
    assert abs(int(out[2].image[..., 0].mean()) - 48) < 6  # RGB order kept through the codec
    cal = CameraIntrinsics(200.0, 200.0, 79.5, 59.5, 160, 120)
    src2 = open_source(path, resize=80, intrinsics=cal)
    assert not src2.intrinsics_guessed and src2.intrinsics.fx == pytest.approx(100.0)
    with pytest.raises(ValueError, match="aspect"):
        VideoSource(path, intrinsics=CameraIntrinsics(200.0, 200.0, 50, 50, 100, 100))
    with pytest.raises(FileNotFoundError):
        VideoSource(tmp_path / "missing.mp4")


def test_image_folder_source_names_and_tum_list(tmp_path):
    for i in (10, 2, 1):  # natural order: 1, 2, 10
        cv2.imwrite(str(tmp_path / f"frame_{i}.png"), np.full((20, 30, 3), i, np.uint8))
    src = ImageFolderSource(tmp_path)
    out = list(src)
    assert [int(f.image[0, 0, 0]) for f in out] == [1, 2, 10]
    assert [f.timestamp for f in out] == pytest.approx([0, 1 / 30, 2 / 30])
    tum = tmp_path / "tum"
    (tum / "rgb").mkdir(parents=True)
    lines = ["# color images", "# file", "# timestamp filename"]
    for i in range(6):
        cv2.imwrite(str(tum / "rgb" / f"{100 + i * 0.05:.6f}.png"), np.full((20, 30, 3), i, np.uint8))
        lines.append(f"{100 + i * 0.05:.6f} rgb/{100 + i * 0.05:.6f}.png")
    (tum / "rgb.txt").write_text("\n".join(lines) + "\n")
    src = open_source(tum, fps=10)
    out = list(src)
    assert src.native_fps == pytest.approx(20) and [f.source_index for f in out] == [0, 2, 4]
    assert out[1].timestamp == pytest.approx(100.1)
    assert src.estimated_length() == 3


def test_unreadable_files_are_skipped_and_listed(tmp_path):
    for i in range(5):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.full((20, 30, 3), 10 * i, np.uint8))
    (tmp_path / "2.png").write_bytes(b"\x89PNG truncated")  # a corrupt file in the middle
    src = ImageFolderSource(tmp_path)
    out = list(src)
    assert [int(f.image[0, 0, 0]) for f in out] == [0, 10, 30, 40]  # the rest still streams
    assert [f.index for f in out] == [0, 1, 2, 3] and [f.source_index for f in out] == [0, 1, 3, 4]
    assert len(src.unreadable) == 1 and src.unreadable[0][0] == 2 and "2.png" in src.unreadable[0][1]
    assert [f.index for f in src] == [0, 1, 2, 3] and len(src.unreadable) == 1  # same seqs again (resume), listed once
    (tmp_path / "0.png").write_bytes(b"")
    with pytest.raises(ValueError, match="cannot read"):  # the first file sets the size: no stream without it
        ImageFolderSource(tmp_path)


def test_distortion_from_yaml_is_undistorted_by_the_source(tmp_path):
    img = _smooth_image(120, 160)
    cv2.imwrite(str(tmp_path / "0001.png"), img[..., ::-1])
    y = tmp_path / "cam.yaml"
    y.write_text("width: 160\nheight: 120\nfx: 150\nfy: 150\ncx: 79.5\ncy: 59.5\ndistortion: [0.2, -0.3, 0, 0, 0]\n")
    src = ImageFolderSource(tmp_path, intrinsics=y, resize=80)
    assert not src.intrinsics.has_distortion and src.intrinsics.fx == pytest.approx(75.0)  # pinhole, resized
    out = next(iter(src)).image
    K = np.array([[150, 0, 79.5], [0, 150, 59.5], [0, 0, 1]])
    ref = cv2.resize(cv2.undistort(img, K, np.array([0.2, -0.3, 0, 0, 0])), (80, 60), interpolation=cv2.INTER_AREA)
    assert np.abs(out.astype(int) - ref.astype(int)).mean() < 2.0
    plain = next(iter(ImageFolderSource(tmp_path, resize=80))).image
    assert np.abs(out.astype(int) - plain.astype(int)).mean() > 2.0  # the undistortion did something


def test_shared_tum_folder_as_a_source(tum_rpy_path):
    src = open_source(tum_rpy_path, fps=2, resize=320)  # picks up its intrinsics.yaml (with distortion)
    assert not src.intrinsics_guessed and src.size == (320, 240) and src.intrinsics.fx == pytest.approx(517.3 / 2)
    first = next(iter(src))
    assert first.image.shape == (240, 320, 3) and first.timestamp > 1e9
