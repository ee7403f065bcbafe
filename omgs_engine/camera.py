"""Pinhole intrinsics, resizing and undistortion.

Conventions: pixel centres at integer coordinates (OpenCV), x right, y down, z forward (camera looks along +z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera with optional OpenCV radial-tangential distortion ``[k1, k2, p1, p2, k3]``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
            raise ValueError(f"intrinsics must be finite numbers, got fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive integers, got {self.width}x{self.height}")
        if not all(math.isfinite(d) for d in self.distortion):
            raise ValueError("distortion coefficients must be finite")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))

    @property
    def K(self) -> np.ndarray:
        """[3, 3] float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(abs(d) > 0 for d in self.distortion)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the same camera resized to ``width x height`` (pixel-centre convention preserved)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    def fit_long_side(self, long_side: int) -> "Intrinsics":
        """Scaled so that the longer image side is ``long_side`` pixels (aspect kept, rounded)."""
        s = long_side / max(self.width, self.height)
        return self.scaled(max(1, round(self.width * s)), max(1, round(self.height * s)))

    def undistorted(self) -> "Intrinsics":
        return replace(self, distortion=())

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
                "height": self.height, "distortion": list(self.distortion)}

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]),
                   tuple(d.get("distortion", ()) or ()))

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float = 60.0) -> "Intrinsics":
        """A guess from a horizontal field of view (principal point at the centre)."""
        if not 1.0 < hfov_deg < 179.0:
            raise ValueError(f"field of view must be in (1, 179) degrees, got {hfov_deg}")
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


def resize_image(image: np.ndarray, width: int, height: int, interpolation: str = "area") -> np.ndarray:
    """Resize an [H, W, C] or [H, W] image with OpenCV (``area`` for shrinking, ``nearest`` for labels/depth)."""
    import cv2

    if image.shape[1] == width and image.shape[0] == height:
        return image
    flag = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}[interpolation]
    return cv2.resize(image, (int(width), int(height)), interpolation=flag)


class Undistorter:
    """Precomputed OpenCV remap from a distorted camera to its pinhole version (same K)."""

    def __init__(self, intrinsics: Intrinsics):
        import cv2

        self.source = intrinsics
        self.target = intrinsics.undistorted()
        K = intrinsics.K
        dist = np.array(intrinsics.distortion, dtype=np.float64)
        self._map1, self._map2 = cv2.initUndistortRectifyMap(
            K, dist, None, K, (intrinsics.width, intrinsics.height), cv2.CV_32FC1
        )

    def __call__(self, image: np.ndarray, interpolation: str = "linear") -> np.ndarray:
        import cv2

        flag = cv2.INTER_NEAREST if interpolation == "nearest" else cv2.INTER_LINEAR
        return cv2.remap(image, self._map1, self._map2, flag, borderMode=cv2.BORDER_CONSTANT)
