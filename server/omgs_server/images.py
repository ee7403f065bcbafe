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
    return _probe(data)[1:]


def _probe(data: bytes) -> tuple[str, int, int]:
    """(format, width, height as displayed) from the header; see :func:`image_size`."""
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
            return (im.format, h, w) if turned else (im.format, w, h)
    except Image.DecompressionBombError as exc:  # Pillow refuses headers over 2 x its pixel limit (was a 500)
        raise ImageError("resolution_too_large", f"image header claims too many pixels: {exc}") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ImageError("corrupt_image", f"not a decodable JPEG or PNG: {exc}") from None


#: start-of-frame markers of Huffman-coded DCT JPEGs: baseline / extended sequential, progressive (lossless and
#: arithmetic-coded ones get no data-size bound)
_SOF_SEQUENTIAL, _SOF_PROGRESSIVE = (0xC0, 0xC1), (0xC2,)
_SOF_ALL = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_truncation(data: bytes) -> str | None:
    """Why a JPEG stream is cut short, or None when it is whole.

    Walks the marker segments (APPn blocks, an EXIF thumbnail with its own markers included, are skipped by their
    length) and the entropy-coded data of each scan (where an FF byte is stuffed as FF 00 or is a restart marker), so
    the end-of-image marker (FF D9) found is the main image's; bytes after it (a camera's trailer, an MPO's next
    image) are allowed. A stream that reaches it may still hold less coded data than the size its header claims (a
    small image with its header rewritten, or one cut and closed): every 8x8 block costs a Huffman-coded JPEG at
    least two bits (a DC code and an AC symbol; one in a progressive one's DC scan), so less data than that is
    refused too. libjpeg would only warn and fill the missing blocks with grey."""
    n, i = len(data), 2  # past SOI (the header probe checked it)
    sof: tuple[int, bytes] | None = None
    coded = 0  # bytes of entropy-coded data over all scans
    while True:
        i = data.find(b"\xff", i)  # a marker (libjpeg skips stray bytes before one too)
        while 0 <= i < n - 1 and data[i + 1] == 0xFF:  # fill bytes
            i += 1
        if i < 0 or i >= n - 1:
            return "the data ends before its end-of-image marker (FF D9)"
        m = data[i + 1]
        if m == 0xD9:
            return _jpeg_too_little_data(sof, coded)
        if 0xD0 <= m <= 0xD7 or m in (0x01, 0x00):  # standalone markers (and a stray FF 00)
            i += 2
            continue
        if i + 4 > n:
            return "the data ends inside a marker segment"
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if m in _SOF_ALL and sof is None:
            sof = (m, data[i + 4:i + 2 + seg])
        i += 2 + seg
        if i > n:
            return "the data ends inside a marker segment"
        if m == 0xDA:  # start of scan: entropy-coded data up to the next real marker
            start = i
            while True:
                j = data.find(b"\xff", i)
                if j < 0 or j >= n - 1:
                    return "the scan data ends before the end-of-image marker (FF D9)"
                nxt = data[j + 1]
                if nxt == 0x00 or 0xD0 <= nxt <= 0xD7:
                    i = j + 2
                elif nxt == 0xFF:
                    i = j + 1
                else:
                    i = j
                    break
            coded += i - start


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def _jpeg_too_little_data(sof: tuple[int, bytes] | None, coded: int) -> str | None:
    if sof is None or sof[0] not in _SOF_SEQUENTIAL + _SOF_PROGRESSIVE or len(sof[1]) < 6:
        return None  # no bound known (the decoder judges the rest)
    marker, body = sof
    h, w, nc = int.from_bytes(body[1:3], "big"), int.from_bytes(body[3:5], "big"), body[5]
    comps = [(body[6 + 3 * k + 1] >> 4, body[6 + 3 * k + 1] & 15) for k in range(nc) if 6 + 3 * k + 2 < len(body)]
    if not comps or h == 0 or w == 0:
        return None
    hmax, vmax = max(c[0] for c in comps) or 1, max(c[1] for c in comps) or 1
    up = _ceil_div
    blocks = sum(up(up(w * hs, hmax), 8) * up(up(h * vs, vmax), 8) for hs, vs in comps)  # 8x8 blocks per component
    need = (blocks * (2 if marker in _SOF_SEQUENTIAL else 1) + 7) // 8
    if coded < need:
        return (f"its scan data ({coded} bytes) is too short for the {w}x{h} its header claims "
                f"(at least {need} bytes)")
    return None


def _png_truncation(data: bytes) -> str | None:
    """Why a PNG stream is cut short, or None when its chunks run to a whole IEND chunk."""
    n, i = len(data), 8  # past the signature
    while True:
        if i + 8 > n:
            return "the data ends before its IEND chunk"
        length = int.from_bytes(data[i:i + 4], "big")
        kind = data[i + 4:i + 8]
        i += 12 + length  # length, type, data, CRC
        if i > n:
            return f"the data ends inside its {kind.decode('latin-1')!r} chunk"
        if kind == b"IEND":
            return None


def decode_rgb(data: bytes, max_bytes: int, max_side: int, max_pixels: int) -> np.ndarray:
    """JPEG / PNG bytes -> [H, W, 3] uint8 RGB, with the limits checked first."""
    if len(data) == 0:
        raise ImageError("corrupt_image", "image is empty")
    if len(data) > max_bytes:
        raise ImageError("image_too_large", f"image is {len(data)} bytes, the limit is {max_bytes}")
    fmt, w, h = _probe(data)
    if w > max_side or h > max_side or w * h > max_pixels:
        raise ImageError("resolution_too_large",
                         f"image is {w}x{h}; limits: {max_side} px a side, {max_pixels} pixels")
    # a short payload (a cut upload, a partly written file) is refused whatever the decoder does with it: libjpeg
    # only warns at a premature end and fills the missing rows with grey, and a half-grey frame would be tracked
    cut = _png_truncation(data) if fmt == "PNG" else _jpeg_truncation(data)
    if cut is not None:
        raise ImageError("corrupt_image", f"image data is truncated ({fmt}, {len(data)} bytes): {cut}")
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
