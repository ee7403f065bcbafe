"""Image encoding for the wire: numpy RGB arrays to JPEG/PNG bytes and PNG answers back to arrays (OpenCV)."""

from __future__ import annotations

from typing import Literal

import numpy as np

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def image_format(data: bytes) -> Literal["jpeg", "png"] | None:
    """``"jpeg"`` or ``"png"`` from the magic bytes, ``None`` for anything else."""
    if data[:3] == JPEG_MAGIC:
        return "jpeg"
    if data[:8] == PNG_MAGIC:
        return "png"
    return None


def _check_image(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4))):
        raise ValueError(f"image must be [H, W], [H, W, 3] or [H, W, 4], got shape {image.shape}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image is empty: shape {image.shape}")
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating):
            if not np.all(np.isfinite(image)):
                raise ValueError("image contains NaN or infinite values")
            image = np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)  # floats are taken as [0, 1]
        else:
            raise ValueError(f"image dtype must be uint8 (or float in [0, 1]), got {image.dtype}")
    return image


def _to_bgr(image: np.ndarray) -> np.ndarray:
    import cv2

    if image.ndim == 2:
        return image
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_RGBA2BGR)
    return cv2.cvtColor(image, cv2.COLOR_RGB2BGR)


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """JPEG bytes of an RGB ``[H, W, 3]`` (or gray ``[H, W]``, RGBA ``[H, W, 4]``) uint8 image; ``quality``
    in 1..100."""
    import cv2

    if not 1 <= int(quality) <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
    image = _check_image(image)
    ok, buf = cv2.imencode(".jpg", _to_bgr(image), [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise ValueError("OpenCV could not encode the image as JPEG")
    return buf.tobytes()


def encode_png(image: np.ndarray) -> bytes:
    """Lossless PNG bytes of an RGB / gray / RGBA uint8 image."""
    import cv2

    image = _check_image(image)
    if image.ndim == 3 and image.shape[2] == 4:
        bgr = cv2.cvtColor(image, cv2.COLOR_RGBA2BGRA)
    else:
        bgr = _to_bgr(image)
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise ValueError("OpenCV could not encode the image as PNG")
    return buf.tobytes()


def encode_frame(image: np.ndarray | bytes, fmt: Literal["jpeg", "png"] = "jpeg", quality: int = 90) -> bytes:
    """Wire bytes for a frame: arrays are encoded, bytes are checked to be JPEG or PNG and passed through."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        if image_format(data) is None:
            raise ValueError("encoded frame bytes must be JPEG or PNG (magic bytes not recognised)")
        return data
    if fmt == "jpeg":
        return encode_jpeg(image, quality)
    if fmt == "png":
        return encode_png(image)
    raise ValueError(f"unknown frame format {fmt!r} (jpeg or png)")


def decode_image(data: bytes) -> np.ndarray:
    """Decode PNG/JPEG bytes as stored: colour comes back RGB ``[H, W, 3]`` (RGBA ``[H, W, 4]``), gray ``[H, W]``,
    and a 16-bit PNG (a depth render) keeps its uint16 values."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("could not decode image bytes (not a valid PNG/JPEG)")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img
