"""Network input preparation (resize, crop to multiples of 16, [-1, 1]) and batched pair inference."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from ...camera import Intrinsics, Undistorter, resize_image
from .model import Encoded, Mast3rNet, PairOutput

__all__ = ["Mast3rInference", "NetworkImage", "network_geometry", "prepare_image"]


@dataclass
class NetworkImage:
    """image: [h, w, 3] uint8 (the network input); tensor: [1, 3, h, w] float in [-1, 1]; intrinsics of ``image``."""

    image: np.ndarray
    tensor: torch.Tensor
    intrinsics: Intrinsics


def network_geometry(width: int, height: int, size: int, patch: int = 16) -> tuple[int, int, int, int, int, int]:
    """(resized w, resized h, crop x0, crop y0, crop w, crop h) for MASt3R's input convention.

    size 224: the short side goes to 224, then a centred 224 x 224 crop. Otherwise the long side goes to ``size`` and
    the image is centre-cropped to multiples of the patch size (a square image is cropped to 4:3, as in training).
    """
    if size == 224:
        s = 224 / min(width, height)
    else:
        s = size / max(width, height)
    rw, rh = max(patch, round(width * s)), max(patch, round(height * s))
    if size == 224:
        cw = ch = 224
    else:
        cw, ch = (rw // patch) * patch, (rh // patch) * patch
        if cw == ch:
            ch = max(patch, (int(cw * 3 / 4) // patch) * patch)
    return rw, rh, (rw - cw) // 2, (rh - ch) // 2, cw, ch


def prepare_image(image: np.ndarray, intrinsics: Intrinsics, size: int, device: str | torch.device = "cpu",
                  undistorter: Undistorter | None = None) -> NetworkImage:
    """[H, W, 3] uint8 RGB frame -> the network input and the intrinsics of that (resized, cropped) image."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3] uint8, got {image.shape} {image.dtype}")
    H, W = image.shape[:2]
    if (W, H) != (intrinsics.width, intrinsics.height):
        raise ValueError(f"image is {W}x{H} but intrinsics are for {intrinsics.width}x{intrinsics.height}")
    if intrinsics.has_distortion:
        undistorter = undistorter or Undistorter(intrinsics)
        image = undistorter(image)
        intrinsics = intrinsics.undistorted()
    rw, rh, x0, y0, cw, ch = network_geometry(W, H, size)
    interp = "area" if rw < W else "linear"
    img = np.ascontiguousarray(resize_image(image, rw, rh, interp)[y0: y0 + ch, x0: x0 + cw])
    k = intrinsics.scaled(rw, rh)
    k = replace(k, cx=k.cx - x0, cy=k.cy - y0, width=cw, height=ch)
    t = torch.from_numpy(img).to(device).permute(2, 0, 1)[None].float() / 127.5 - 1.0
    return NetworkImage(img, t, k)


def image_tensor(image: np.ndarray, device: str | torch.device = "cpu") -> torch.Tensor:
    """[h, w, 3] uint8 network image -> [1, 3, h, w] in [-1, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).to(device).permute(2, 0, 1)[None].float() / 127.5 - 1.0


class Mast3rInference:
    """The network behind a no-grad API: encode once per image, decode batches of (view 1, view 2) pairs."""

    def __init__(self, net: Mast3rNet):
        self.net = net.eval()

    @property
    def device(self) -> torch.device:
        return self.net.device

    @torch.inference_mode()
    def encode(self, img: torch.Tensor) -> Encoded:
        """img [B, 3, h, w] in [-1, 1] -> encoder tokens."""
        return self.net.encode(img.to(self.device))

    @torch.inference_mode()
    def decode(self, e1: Encoded, e2: Encoded) -> tuple[PairOutput, PairOutput]:
        """Batched pairs (e1[b], e2[b]); outputs of both views in view 1's camera, each field [B, h, w, ...]."""
        return self.net.decode(e1, e2)

    @torch.inference_mode()
    def mono(self, e: Encoded) -> PairOutput:
        """Single-image pointmap: the image paired with itself, view 1's output."""
        return self.net.decode(e, e)[0]


def stack_encoded(items: list[Encoded]) -> Encoded:
    """Concatenate single encodings [1, N, C] of equal size into a batch."""
    if not items:
        raise ValueError("nothing to stack")
    hw = items[0].hw
    if any(e.hw != hw for e in items):
        raise ValueError("all encodings in a batch must have the same image size")
    return Encoded(torch.cat([e.feat for e in items]), torch.cat([e.pos for e in items]), hw)
