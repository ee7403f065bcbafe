"""A rendered synthetic sequence as a :class:`~omgs_engine.datasets.base.Dataset`."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from ...camera import Intrinsics
from ..base import Dataset, RawFrame
from .camera_path import camera_path, synthetic_intrinsics
from .raycast import RenderedView, render_view_antialiased
from .scene import CLASS_NAMES, Scene, make_scene


class SyntheticSequence(Dataset):
    """A rendered synthetic sequence; every frame has depth, labels, instances and GT pose.

    Frames are rendered once and held in memory: all up front when the sequence has at most ``EAGER_PIXELS`` pixels
    in total, otherwise on first access with the ``CACHE_FRAMES`` most recently used kept (same pixels either way).
    """

    has_depth = True
    EAGER_PIXELS = 24_000_000  # e.g. 300 frames at 320x240
    CACHE_FRAMES = 64

    def __init__(self, seed: int, scene: Scene, intrinsics: Intrinsics, poses: np.ndarray, *, supersample: int = 1,
                 fps: float = 30.0, eager: bool | None = None):
        super().__init__(intrinsics, len(poses))
        self.name = f"synthetic:{seed}"
        self.seed = seed
        self.scene = scene
        self.fps = fps
        self.supersample = supersample
        self.class_names = list(CLASS_NAMES)
        self.poses = poses
        self.eager = eager if eager is not None else len(poses) * intrinsics.width * intrinsics.height <= self.EAGER_PIXELS
        self._views: OrderedDict[int, RenderedView] = OrderedDict()
        if self.eager:
            for r in range(len(poses)):
                self._views[r] = self._render(r)

    def _render(self, r: int) -> RenderedView:
        return render_view_antialiased(self.scene, self.poses[r], self.native_intrinsics, self.supersample)

    def view(self, r: int) -> RenderedView:
        """The rendered view of raw frame ``r`` (rendered now if not held)."""
        v = self._views.get(r)
        if v is None:
            v = self._views[r] = self._render(r)
            if not self.eager and len(self._views) > self.CACHE_FRAMES:
                self._views.popitem(last=False)
        elif not self.eager:
            self._views.move_to_end(r)
        return v

    def _raw_timestamp(self, r: int) -> float:
        return r / self.fps

    def _raw_pose(self, r: int) -> np.ndarray:
        return self.poses[r]

    def _raw_read(self, r: int) -> RawFrame:
        v = self.view(r)
        return RawFrame(v.image, v.depth, v.labels, v.instances)


def render_sequence(seed: int, frames: int = 60, width: int = 320, height: int = 240,
                    n_objects: int = 6, *, supersample: int = 1, n_stacked: int = 0,
                    path: str = "arc") -> SyntheticSequence:
    """Render ``frames`` views of the scene of ``seed`` at ``width x height``.

    ``supersample`` (odd) antialiases the RGB with that many rays per pixel side (cost grows with its square).
    ``path``: the camera's walk (:func:`~.camera_path.camera_path`): ``arc`` or ``revisit`` (out and back).
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if width < 8 or height < 8:
        raise ValueError(f"image size must be at least 8x8, got {width}x{height}")
    scene = make_scene(seed, n_objects, n_stacked)
    K = synthetic_intrinsics(width, height)
    poses = camera_path(seed, frames, scene, path=path)
    if supersample < 1 or supersample % 2 == 0:
        raise ValueError(f"supersample must be an odd number >= 1, got {supersample}")
    return SyntheticSequence(seed, scene, K, poses, supersample=supersample)
