"""Multi-granular masks from a synthetic scene's ground truth: evaluation only, never selectable in the server.

It stands in for SAM when asking what the 3D semantic pipeline does with masks that nest the way SAM's do, which the
CPU stand-in segmenters (colour and depth graphs) cannot give. The paper itself trains on ground-truth masks for its
comparison with semantic SLAM systems; these are the same idea made multi-granular, at SAM's three granularities:

- ``part``: each face of an object (``RenderedView.parts``: a box's six sides, a cylinder's side and caps) when the
  object shows more than one; a sphere and each room surface are one part, already its object;
- ``object``: each instance (every object; the floor, the ceiling and each wall);
- ``group``: an object with what stands on it (``SceneObject.on``), when at least one of those is visible: "the table
  with the vase on it", the whole that SAM's coarsest mask at a point on the table often is.

Only the visible pixels of a view count; masks under ``min_area`` of the image are dropped (as the graph segmenters
do) and identical masks kept once. Scores are 1. The segmenter finds the view of an image by its bytes among the
sequence's frames, so it answers only for images of the sequence it was built on.
"""

from __future__ import annotations

import hashlib

import numpy as np

GRANULARITIES = ("part", "object", "group")


def gt_masks(parts: np.ndarray, instances: np.ndarray, stands_on: dict[int, int], min_px: int = 1,
             granularities: tuple[str, ...] = GRANULARITIES) -> np.ndarray:
    """Masks [N, H, W] bool of one view: parts ([H, W] part ids, ``PART_STRIDE`` * instance + face), instances
    ([H, W], < 0 = none), ``stands_on`` {instance: the instance it stands on}. Order: parts, objects, groups; masks
    with fewer than ``min_px`` pixels are dropped and duplicates kept once."""
    from ..datasets.synthetic import FIRST_OBJECT_ID

    unknown = [g for g in granularities if g not in GRANULARITIES]
    if unknown:
        raise ValueError(f"unknown granularities {unknown}; choose from {GRANULARITIES}")
    if parts.shape != instances.shape or parts.ndim != 2:
        raise ValueError(f"parts {parts.shape} and instances {instances.shape} must be the same [H, W]")
    out: list[np.ndarray] = []
    ids = [int(i) for i in np.unique(instances) if i >= 0]
    if "part" in granularities:
        for iid in ids:
            if iid < FIRST_OBJECT_ID:
                continue
            pids = np.unique(parts[instances == iid])
            if len(pids) > 1:
                out += [parts == p for p in pids]
    if "object" in granularities:
        out += [instances == iid for iid in ids]
    if "group" in granularities:
        for sup in ids:
            above = [i for i in ids if _rests_on(i, sup, stands_on)]
            if above:
                out.append(np.isin(instances, [sup, *above]))
    keep, seen = [], set()
    for m in out:
        if int(m.sum()) < min_px:
            continue
        key = hashlib.sha1(np.packbits(m).tobytes()).digest()
        if key not in seen:
            seen.add(key)
            keep.append(m)
    h, w = parts.shape
    return np.stack(keep) if keep else np.zeros((0, h, w), dtype=bool)


def _rests_on(iid: int, sup: int, stands_on: dict[int, int]) -> bool:
    """Whether ``iid`` stands on ``sup``, directly or through others (a vase on a box on a table)."""
    seen = set()
    while iid in stands_on and iid not in seen:
        seen.add(iid)
        iid = stands_on[iid]
        if iid == sup:
            return True
    return False


class GtMaskSegmenter:
    """The Segmenter interface over :func:`gt_masks` for the frames of one synthetic sequence (evaluation only)."""

    name = "GT multi-granular masks (synthetic ground truth; evaluation only)"
    uses_depth = False

    def __init__(self, seq, min_area: float = 0.002, granularities: tuple[str, ...] = GRANULARITIES):
        if not hasattr(seq, "view") or not hasattr(seq, "scene"):
            raise TypeError("GT masks need a synthetic sequence (with .scene and .view)")
        if not 0.0 <= min_area < 1.0:
            raise ValueError(f"min_area must be in [0, 1), got {min_area}")
        self.seq = seq
        self.min_area = float(min_area)
        self.granularities = tuple(granularities)
        self.stands_on = {o.instance_id: o.on for o in seq.scene.objects if o.on >= 0}
        self._frames: dict[bytes, int] = {}  # image hash -> frame, filled as far as a lookup had to look
        self._hashed = 0

    def _frame_of(self, image: np.ndarray) -> int | None:
        """The frame whose image this is: hashes the sequence's frames in order only until it is found (a lazily
        rendered sequence renders no more views than it must)."""
        key = self._key(image)
        while key not in self._frames and self._hashed < len(self.seq):
            self._frames.setdefault(self._key(self.seq.view(self._hashed).image), self._hashed)
            self._hashed += 1
        return self._frames.get(key)

    @staticmethod
    def _key(image: np.ndarray) -> bytes:
        return hashlib.sha1(np.ascontiguousarray(image).tobytes()).digest() + repr(image.shape).encode()

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self._frame_of(image)
        if r is None:
            raise ValueError("GT masks: the image is not a frame of this synthetic sequence")
        view = self.seq.view(r)
        from ..semantics.segmenters import min_mask_pixels

        min_px = min_mask_pixels(self.min_area, image.shape)  # the graph segmenters' rule
        masks = gt_masks(view.parts, view.instances, self.stands_on, min_px, self.granularities)
        return masks, np.ones(len(masks), dtype=np.float32)
