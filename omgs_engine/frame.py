"""The frame: what datasets yield, what the system consumes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics


@dataclass
class DevicePose:
    """The device's own pose for a frame (ARKit, ARCore, a headset's tracker): a prior, not ground truth.

    T_wc: [4, 4] camera-to-world in the device's world (metric, gravity-aligned). gravity: [3] the gravity direction in
    the device's world when the device gives one. weight: in [0, 1], the trust in this pose (1 = normal tracking; a
    device that reports limited tracking, or a pose the server checked and found suspect, gets less; 0 = not used).
    reason: why the weight is below 1 (None when it is not).
    """

    T_wc: np.ndarray
    gravity: np.ndarray | None = None
    weight: float = 1.0
    reason: str | None = None


@dataclass
class Frame:
    """One RGB frame with optional ground truth.

    image: [H, W, 3] uint8 RGB. gt_T_wc: [4, 4] camera-to-world. depth: [H, W] float32 metres (0 = missing).
    labels: [H, W] int32 semantic class ids (-1 = unlabelled). instances: [H, W] int32 instance ids (-1 = none).
    """

    index: int
    timestamp: float
    image: np.ndarray
    intrinsics: Intrinsics
    gt_T_wc: np.ndarray | None = None
    depth: np.ndarray | None = None
    labels: np.ndarray | None = None
    instances: np.ndarray | None = None
    device: DevicePose | None = None  # the device's pose prior, when the client sends one

    def __post_init__(self) -> None:
        img = self.image
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"frame image must be [H, W, 3] uint8, got "
                             f"{getattr(img, 'shape', None)} {getattr(img, 'dtype', type(img).__name__)}")
        h, w = img.shape[:2]
        if (w, h) != (self.intrinsics.width, self.intrinsics.height):
            raise ValueError(f"image is {w}x{h} but intrinsics are for {self.intrinsics.width}x{self.intrinsics.height}")
        for name in ("depth", "labels", "instances"):
            a = getattr(self, name)
            if a is not None and a.shape[:2] != (h, w):
                raise ValueError(f"{name} is {a.shape[:2]} but image is {(h, w)}")
