"""The Dataset base class: frame selection (stride, max_frames), undistortion and resizing shared by every reader.

A reader subclasses :class:`Dataset` and implements three cheap hooks over *raw* indices (positions in the files):
``_raw_timestamp(r)``, ``_raw_pose(r)`` (GT ``T_wc`` or None) and ``_raw_read(r)`` (the pixels at native resolution).
The base class maps dataset positions to raw indices, undistorts (image: bilinear; depth, labels, instances: nearest,
pixels from outside the source image become missing / unlabelled) and resizes (image: area; the rest: nearest), and
builds the :class:`~omgs_engine.frame.Frame`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics, Undistorter, resize_image
from ..frame import Frame


@dataclass
class RawFrame:
    """Pixels of one frame at the native resolution (before undistortion / resize)."""

    image: np.ndarray  # [H, W, 3] uint8 RGB
    depth: np.ndarray | None = None  # [H, W] float32 metres, 0 = missing
    labels: np.ndarray | None = None  # [H, W] int32, -1 = unlabelled
    instances: np.ndarray | None = None  # [H, W] int32, -1 = none


def resize_nearest(a: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize of an [H, W] array of any dtype (pixel-centre convention, exact for integer labels)."""
    h, w = a.shape[:2]
    if (w, h) == (width, height):
        return a
    ys = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    xs = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    return a[ys[:, None], xs[None, :]]


def parse_size(text: str) -> tuple[int, int]:
    """``"320x240"`` -> ``(320, 240)`` (W, H)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size must look like WxH (e.g. 320x240), got {text!r}") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"size must be positive, got {text!r}")
    return w, h


class Dataset:
    """A sequence of frames with intrinsics and optional ground truth.

    ``intrinsics`` are those of the frames as yielded (after undistortion and resize). ``class_names[i]`` names label id
    ``i`` (None when the data has no semantic labels); ``class_names_known`` is False when they are placeholders
    (``class_<id>``: labels without a names file), which no text prompt can use.
    """

    name: str = "dataset"
    class_names: list[str] | None = None
    class_names_known: bool = True
    has_depth: bool = False
    intrinsics_guessed: bool = False  # True when no calibration was found (image folders, videos)
    intrinsics_note: str = ""

    def __init__(
        self,
        native: Intrinsics,
        n_raw: int,
        *,
        size: tuple[int, int] | None = None,
        max_frames: int | None = None,
        stride: int = 1,
        undistort: bool = True,
    ):
        self.native_intrinsics = native
        self._undistorter = Undistorter(native) if (undistort and native.has_distortion) else None
        base = native.undistorted() if self._undistorter is not None else native
        if size is not None:
            w, h = int(size[0]), int(size[1])
            if w <= 0 or h <= 0:
                raise ValueError(f"size must be positive (W, H), got {size}")
            base = base.scaled(w, h)
        self.intrinsics = base
        self._n_raw = n_raw
        self.select(max_frames=max_frames, stride=stride)

    def select(self, *, max_frames: int | None = None, stride: int = 1) -> Dataset:
        """Use every ``stride``-th raw frame, at most ``max_frames`` of them (in place; returns self)."""
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        raw = list(range(0, self._n_raw, stride))
        self._raw_indices = raw[:max_frames] if max_frames is not None else raw
        return self

    # -------------------------------------------------------------------------------------------- hooks for readers
    def _raw_timestamp(self, r: int) -> float:
        raise NotImplementedError

    def _raw_pose(self, r: int) -> np.ndarray | None:
        return None

    def _raw_read(self, r: int) -> RawFrame:
        raise NotImplementedError

    # ------------------------------------------------------------------------------------------------- public API
    @property
    def has_gt(self) -> bool:
        return any(self._raw_pose(r) is not None for r in self._raw_indices)

    def __len__(self) -> int:
        return len(self._raw_indices)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {self.name} with {len(self)} frames")
        i %= len(self)
        r = self._raw_indices[i]
        raw = self._raw_read(r)
        image, depth, labels, instances = self._transform(raw)
        pose = self._raw_pose(r)
        return Frame(index=i, timestamp=float(self._raw_timestamp(r)), image=image, intrinsics=self.intrinsics,
                     gt_T_wc=None if pose is None else np.array(pose, dtype=np.float64), depth=depth, labels=labels,
                     instances=instances)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def timestamps(self) -> np.ndarray:
        """[N] timestamps of the frames (no image is read)."""
        return np.array([self._raw_timestamp(r) for r in self._raw_indices], dtype=np.float64)

    def frame_names(self) -> list[str]:
        """[N] PNG file names that identify the frames (renders / label maps for ``omgs eval`` use these names)."""
        return [self._raw_name(r) for r in self._raw_indices]

    def _raw_name(self, r: int) -> str:
        return f"{self._raw_timestamp(r):.6f}.png"

    def gt_trajectory(self) -> tuple[np.ndarray, np.ndarray] | None:
        """GT of the frames: ([N] timestamps, [N, 4, 4] T_wc), frames without a GT pose left out; None without GT."""
        ts, poses = [], []
        for r in self._raw_indices:
            p = self._raw_pose(r)
            if p is not None:
                ts.append(self._raw_timestamp(r))
                poses.append(p)
        if not poses:
            return None
        return np.array(ts, dtype=np.float64), np.stack(poses).astype(np.float64)

    def __repr__(self) -> str:
        k = self.intrinsics
        return (f"{type(self).__name__}(name={self.name!r}, frames={len(self)}, size={k.width}x{k.height}, "
                f"depth={self.has_depth}, gt={self.has_gt}, classes={len(self.class_names or [])})")

    # ------------------------------------------------------------------------------------------------- internals
    def _transform(self, raw: RawFrame):
        n = self.native_intrinsics
        if raw.image.ndim != 3 or raw.image.shape[:2] != (n.height, n.width):
            raise ValueError(f"{self.name}: image is {raw.image.shape} but the calibration says {n.width}x{n.height}")
        image, depth, labels, instances = raw.image, raw.depth, raw.labels, raw.instances
        if self._undistorter is not None:
            u = self._undistorter
            image = u(image, "linear")
            if depth is not None:
                depth = u(depth.astype(np.float32), "nearest")
            # labels shifted by one so that the remap's zero border reads back as -1 (unlabelled)
            if labels is not None:
                labels = u(labels.astype(np.float32) + 1.0, "nearest").astype(np.int32) - 1
            if instances is not None:
                instances = u(instances.astype(np.float32) + 1.0, "nearest").astype(np.int32) - 1
        k = self.intrinsics
        if (k.width, k.height) != (image.shape[1], image.shape[0]):
            image = resize_image(image, k.width, k.height, "area")
            depth = None if depth is None else resize_nearest(depth, k.width, k.height)
            labels = None if labels is None else resize_nearest(labels, k.width, k.height)
            instances = None if instances is None else resize_nearest(instances, k.width, k.height)
        return (np.ascontiguousarray(image, dtype=np.uint8),
                None if depth is None else np.ascontiguousarray(depth, dtype=np.float32),
                None if labels is None else np.ascontiguousarray(labels, dtype=np.int32),
                None if instances is None else np.ascontiguousarray(instances, dtype=np.int32))
