"""Image bytes in (JPEG / PNG, size checked from the header before decoding) and PNG out."""

from __future__ import annotations

import io

import cv2
import numpy as np


class ImageError(ValueError):
    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


# EXIF orientations that turn the stored image by 90 degrees (transpose, 90 cw, transverse, 90 ccw)
_QUARTER_TURNS = {5, 6, 7, 8}


def image_size(data: bytes) -> tuple[int, int]:
    """(width, height) as displayed, from the header only (no decoding: a tiny file cannot make us allocate a huge
    image). A JPEG's EXIF orientation counts, as OpenCV's decoder applies it: a phone's portrait photo, stored
    landscape with orientation 6, is a portrait frame."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.format not in ("JPEG", "PNG", "MPO"):
                raise ImageError("corrupt_image", f"image must be JPEG or PNG, got {im.format}")
            w, h = int(im.size[0]), int(im.size[1])
            try:
                turned = im.getexif().get(0x0112, 1) in _QUARTER_TURNS
            except Exception:  # noqa: BLE001 - a broken EXIF block: the stored layout, as the decoder then keeps it
                turned = False
            return (h, w) if turned else (w, h)
    except Image.DecompressionBombError as exc:  # Pillow refuses headers over 2 x its pixel limit (was a 500)
        raise ImageError("resolution_too_large", f"image header claims too many pixels: {exc}") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ImageError("corrupt_image", f"not a decodable JPEG or PNG: {exc}") from None


def decode_rgb(data: bytes, max_bytes: int, max_side: int, max_pixels: int) -> np.ndarray:
    """JPEG / PNG bytes -> [H, W, 3] uint8 RGB, with the limits checked first."""
    if len(data) == 0:
        raise ImageError("corrupt_image", "image is empty")
    if len(data) > max_bytes:
        raise ImageError("image_too_large", f"image is {len(data)} bytes, the limit is {max_bytes}")
    w, h = image_size(data)
    if w > max_side or h > max_side or w * h > max_pixels:
        raise ImageError("resolution_too_large",
                         f"image is {w}x{h}; limits: {max_side} px a side, {max_pixels} pixels")
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if arr is None or arr.shape[:2] != (h, w):
        raise ImageError("corrupt_image", "image data is corrupt (decoding failed)")
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def png_bytes(image: np.ndarray) -> bytes:
    """[H, W, 3] uint8 RGB, [H, W] uint8 or [H, W] uint16 -> PNG bytes."""
    if image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def depth_png(depth_m: np.ndarray) -> bytes:
    """[H, W] float metres -> 16-bit PNG in millimetres (0 = empty, clipped at 65535)."""
    mm = np.nan_to_num(depth_m.astype(np.float64) * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
    return png_bytes(np.clip(np.rint(mm), 0, 65535).astype(np.uint16))


def unit_png(x: np.ndarray) -> bytes:
    """[H, W] float in [0, 1] -> 8-bit grayscale PNG, round(255 x)."""
    x = np.nan_to_num(x.astype(np.float64), nan=0.0)
    return png_bytes(np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8))
