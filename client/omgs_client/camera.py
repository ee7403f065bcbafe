"""Camera intrinsics on the client side: read from a YAML file or guessed from a field of view, scaled on resize.

Same conventions as the engine (pixel centres at integer coordinates, OpenCV axes); this module needs no torch and
does not import the engine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

DEFAULT_HFOV_DEG = 60.0


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the frames that are sent. ``guessed`` is True when they come from a field-of-view guess
    rather than a calibration; tools state that in their output."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    guessed: bool = False
    source: str = ""
    distortion: tuple[float, ...] = ()  # OpenCV k1 k2 p1 p2 [k3...]; sources undistort frames when it is set

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
            raise ValueError(f"intrinsics must be finite numbers, got fx={self.fx} fy={self.fy} cx={self.cx} "
                             f"cy={self.cy}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive integers, got {self.width}x{self.height}")
        if not all(isinstance(d, (int, float)) and math.isfinite(d) for d in self.distortion):
            raise ValueError(f"distortion coefficients must be finite numbers, got {self.distortion}")
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for k in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, k, float(getattr(self, k)))

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float = DEFAULT_HFOV_DEG) -> CameraIntrinsics:
        """A guess from a horizontal field of view, principal point at the image centre, square pixels."""
        if not 1.0 < hfov_deg < 179.0:
            raise ValueError(f"field of view must be in (1, 179) degrees, got {hfov_deg}")
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, width, height, guessed=True,
                   source=f"guessed from a {hfov_deg:g} degree horizontal field of view")

    @classmethod
    def from_yaml(cls, path: str | Path) -> CameraIntrinsics:
        """Read ``fx fy cx cy width height`` and optional ``distortion`` (top level, or under an ``intrinsics:`` /
        ``camera:`` key)."""
        import yaml

        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"intrinsics file not found: {path}") from None
        except yaml.YAMLError as e:
            raise ValueError(f"intrinsics file {path} is not valid YAML: {e}") from None
        if isinstance(data, dict):
            for key in ("intrinsics", "camera"):
                if isinstance(data.get(key), dict) and "fx" in data[key]:
                    data = data[key]
                    break
        if not isinstance(data, dict):
            raise ValueError(f"intrinsics file {path} must hold a mapping with fx fy cx cy width height")
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in data]
        if missing:
            raise ValueError(f"intrinsics file {path} lacks {', '.join(missing)}")
        dist = data.get("distortion") or ()
        if not isinstance(dist, (list, tuple)):
            raise ValueError(f"intrinsics file {path}: distortion must be a list [k1, k2, p1, p2, k3]")
        try:
            return cls(float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]),
                       int(data["width"]), int(data["height"]), guessed=False, source=f"read from {path}",
                       distortion=tuple(float(d) for d in dist))
        except (TypeError, ValueError) as e:
            raise ValueError(f"intrinsics file {path}: {e}") from None

    @property
    def has_distortion(self) -> bool:
        return any(d != 0 for d in self.distortion)

    def undistorted(self) -> CameraIntrinsics:
        """The pinhole camera of undistorted frames (same K, no distortion)."""
        return replace(self, distortion=())

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera with its images resized to ``width x height`` (pixel-centre convention preserved;
        distortion coefficients are resolution independent)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5,
                       cy=(self.cy + 0.5) * sy - 0.5, width=int(width), height=int(height))

    def to_dict(self) -> dict:
        """The contract's ``{fx, fy, cx, cy, width, height}`` body."""
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}

    def describe(self) -> str:
        return (f"fx={self.fx:.1f} fy={self.fy:.1f} cx={self.cx:.1f} cy={self.cy:.1f} {self.width}x{self.height}"
                + (" distorted" if self.has_distortion else "") + (f" ({self.source})" if self.source else ""))
