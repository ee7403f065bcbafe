"""The server's image boundary: header checks before decoding, the error codes, EXIF orientation, and the intrinsics
a frame gets from its session's."""

from __future__ import annotations

import io

import numpy as np
import pytest
from omgs_client import protocol as P
from omgs_server import images as images_mod
from omgs_server.images import ImageError, decode_rgb, image_size
from omgs_server.session import FrameError, frame_intrinsics
from PIL import Image, ImageOps

LIMITS = {"max_bytes": 10**7, "max_side": 4096, "max_pixels": 10**8}


def _jpeg(rgb: np.ndarray, orientation: int | None = None) -> bytes:
    buf = io.BytesIO()
    kw = {}
    if orientation is not None:
        exif = Image.Exif()
        exif[0x0112] = orientation
        kw["exif"] = exif.tobytes()
    Image.fromarray(rgb).save(buf, "JPEG", quality=95, **kw)
    return buf.getvalue()


@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_exif_orientation_is_applied_as_displayed(orientation):
    """A phone's portrait photo is stored landscape with orientation 6 or 8: it was rejected as corrupt, because the
    decoder turns it and the header size does not."""
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:8, :16] = (255, 0, 0)  # a red block in the stored top-left corner, to see where it ends up
    rgb[40:, 48:] = (0, 0, 255)
    data = _jpeg(rgb, orientation)
    shown = np.asarray(ImageOps.exif_transpose(Image.open(io.BytesIO(data))).convert("RGB"))
    out = decode_rgb(data, **LIMITS)
    assert image_size(data) == (shown.shape[1], shown.shape[0]) and out.shape == shown.shape
    assert (orientation in (6, 8)) == (out.shape[:2] == (64, 48))
    assert np.abs(out.astype(int) - shown.astype(int)).max() <= 8  # two JPEG decoders, the same pixels


def test_limits_and_codes():
    rgb = np.full((48, 64, 3), 128, np.uint8)
    with pytest.raises(ImageError, match="image is 48x64; limits") as e:
        decode_rgb(_jpeg(rgb, 6), max_bytes=10**7, max_side=63, max_pixels=10**8)  # 64 px, whichever way it is
    assert e.value.code == "resolution_too_large"
    with pytest.raises(ImageError) as e:
        decode_rgb(_jpeg(rgb), max_bytes=100, max_side=4096, max_pixels=10**8)
    assert e.value.code == "image_too_large"
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, "GIF")
    for data, text in ((b"", "empty"), (b"\xff\xd8\xff\xdb garbage", "not a decodable"), (buf.getvalue(), "GIF")):
        with pytest.raises(ImageError, match=text) as e:
            decode_rgb(data, **LIMITS)
        assert e.value.code == "corrupt_image"


def test_session_intrinsics_scale_to_a_resized_frame_but_not_to_another_shape():
    K = P.Intrinsics(fx=500.0, fy=500.0, cx=319.5, cy=239.5, width=640, height=480)
    half = frame_intrinsics(None, 320, 240, K)
    assert (half.fx, half.fy, half.cx, half.cy) == (250.0, 250.0, 159.5, 119.5)
    assert frame_intrinsics(None, 321, 240, K).width == 321  # a rounded side is still the same camera
    for w, h in ((480, 640), (640, 360)):  # a portrait (rotated) frame, a crop: scaling would stretch fx and fy apart
        with pytest.raises(FrameError, match="another aspect ratio") as e:
            frame_intrinsics(None, w, h, K)
        assert e.value.code == "intrinsics_mismatch"
    own = frame_intrinsics([400.0, 400.0, 239.5, 319.5], 480, 640, K)  # the frame's own intrinsics always win
    assert (own.width, own.height, own.fx) == (480, 640, 400.0)


def _textured(h: int = 48, w: int = 64) -> np.ndarray:
    return np.random.default_rng(3).integers(0, 255, (h, w, 3), dtype=np.uint8)  # the pixel data outweighs the header


def _encoded(fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(_textured()).save(buf, fmt, **kw)
    return buf.getvalue()


def _lenient_imdecode(buf, flags):
    """A decoder that makes the best of a short file (as libjpeg does when it only warns): the missing rows grey."""
    from PIL import ImageFile

    old = ImageFile.LOAD_TRUNCATED_IMAGES
    ImageFile.LOAD_TRUNCATED_IMAGES = True
    try:
        with Image.open(io.BytesIO(bytes(buf))) as im:
            return np.ascontiguousarray(np.asarray(im.convert("RGB"))[:, :, ::-1])
    except Exception:  # noqa: BLE001 - not even a partial image
        return None
    finally:
        ImageFile.LOAD_TRUNCATED_IMAGES = old


@pytest.mark.parametrize("lenient", [False, True])
@pytest.mark.parametrize("fmt, kw", [("JPEG", {}), ("JPEG", {"progressive": True}),
                                     ("JPEG", {"restart_marker_blocks": 1}), ("PNG", {})])
def test_truncated_images_are_refused_whatever_the_decoder(monkeypatch, fmt, kw, lenient):
    """A short payload (a cut upload) was handed to the decoder, which may fill the missing part with grey: now every
    cut after the header is refused as truncated, with the decoder's leniency not mattering."""
    data = _encoded(fmt, **kw)
    if lenient:
        monkeypatch.setattr(images_mod.cv2, "imdecode", _lenient_imdecode)
        assert _lenient_imdecode(np.frombuffer(data[: len(data) // 2], np.uint8), 0) is not None  # it would decode
    assert decode_rgb(data, **LIMITS).shape == (48, 64, 3)
    assert decode_rgb(data + b"\0\0 a camera's trailer", **LIMITS).shape == (48, 64, 3)  # bytes after the end
    cuts = sorted({*range(len(data) // 10, len(data), max(1, len(data) // 40)), len(data) - 1, len(data) - 2,
                   len(data) - 3})
    truncated = 0
    for cut in cuts:
        with pytest.raises(ImageError) as e:
            decode_rgb(data[:cut], **LIMITS)
        assert e.value.code == "corrupt_image"
        # a cut inside the header fails the header probe; any later one is named truncated
        assert "truncated" in str(e.value) or "not a decodable" in str(e.value), (cut, str(e.value))
        truncated += "truncated (" in str(e.value)
    assert truncated >= 0.8 * len(cuts)
    with pytest.raises(ImageError, match=rf"truncated \({fmt}, {len(data) // 2} bytes\)"):
        decode_rgb(data[: len(data) // 2], **LIMITS)


def test_a_whole_jpeg_with_an_embedded_thumbnail_is_not_truncated():
    """An EXIF block may hold a thumbnail JPEG with its own end marker: that one does not end the main image."""
    thumb = io.BytesIO()
    Image.fromarray(_textured(8, 8)).save(thumb, "JPEG")
    exif = Image.Exif()
    exif[0x0112] = 1
    buf = io.BytesIO()
    Image.fromarray(_textured()).save(buf, "JPEG", exif=exif.tobytes() + thumb.getvalue())
    data = buf.getvalue()
    assert decode_rgb(data, **LIMITS).shape == (48, 64, 3)
    with pytest.raises(ImageError, match="truncated"):
        decode_rgb(data[:-20], **LIMITS)


def _claiming(data: bytes, width: int, height: int) -> bytes:
    """``data`` (a JPEG) with its frame header rewritten to say ``width x height``."""
    out = bytearray(data)
    i = 2
    while out[i + 1] not in (0xC0, 0xC1, 0xC2):
        i += 2 + int.from_bytes(out[i + 2:i + 4], "big")
    out[i + 5:i + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(out)


@pytest.mark.parametrize("progressive", [False, True])
def test_a_jpeg_with_less_data_than_its_header_claims_is_refused(progressive):
    """A 16x16 JPEG whose header says 1024x768 reaches its end marker, and the decoder filled the missing blocks with
    grey: it was tracked. Its scan data cannot hold that many blocks; the flattest real JPEGs of that size still can."""
    small = io.BytesIO()
    Image.fromarray(_textured(16, 16)).save(small, "JPEG", quality=80, progressive=progressive)
    with pytest.raises(ImageError, match=r"truncated .*scan data \(\d+ bytes\) is too short for the 1024x768") as e:
        decode_rgb(_claiming(small.getvalue(), 1024, 768), **LIMITS)
    assert e.value.code == "corrupt_image"
    for value in (0, 128, 255):  # flat images code the fewest bits per block
        for kw in ({"quality": 1}, {"quality": 1, "subsampling": 0}, {"quality": 1, "optimize": True}):
            buf = io.BytesIO()
            Image.fromarray(np.full((768, 1024, 3), value, np.uint8)).save(buf, "JPEG", progressive=progressive, **kw)
            assert decode_rgb(buf.getvalue(), **LIMITS).shape == (768, 1024, 3), (value, kw)
