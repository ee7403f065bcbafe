"""Class-agnostic mask generators: image uint8 [H, W, 3] -> masks bool [N, H, W] + scores [N].

- ``GraphSegmenter`` (CPU default, no weights): a stand-in for SAM. Felzenszwalb graph segmentation at several scale
  parameters gives parts; superpixel merging on the region adjacency graph of mean colours (at growing thresholds)
  gives whole surfaces. Together they cover parts to whole surfaces, like SAM's multi-granular masks, but they are
  colour-driven, not learned: expect over-segmentation on texture and merges across similar-coloured objects.
- ``SamSegmenter``: SAM from a local transformers folder (``SamModel`` + ``SamProcessor``) with automatic mask
  generation as in SAM's AMG: a regular point grid (32 x 32), three masks per point, predicted-IoU (0.88) and
  stability-score (0.95) filters, box non-maximum suppression (own implementation; no torchvision).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor


@runtime_checkable
class Segmenter(Protocol):
    """Class-agnostic multi-granular mask generator."""

    name: str

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """image [H, W, 3] uint8 RGB -> (masks [N, H, W] bool, scores [N] float32 in [0, 1], higher = better)."""
        ...


def check_image(image: np.ndarray) -> None:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3] uint8 RGB, got {getattr(image, 'shape', None)} "
                         f"{getattr(image, 'dtype', type(image).__name__)}")


# --------------------------------------------------------------------------------------------------------------------
# Non-maximum suppression (boxes and masks), written here so that nothing needs torchvision
# --------------------------------------------------------------------------------------------------------------------


def mask_boxes(masks: Tensor | np.ndarray) -> Tensor:
    """Tight boxes [N, 4] (x0, y0, x1, y1, inclusive pixel indices) of masks [N, H, W]; empty masks give zeros."""
    m = torch.as_tensor(masks, dtype=torch.bool)
    n, h, w = m.shape
    boxes = torch.zeros(n, 4)
    if n == 0:
        return boxes
    rows, cols = m.any(dim=2), m.any(dim=1)  # [N, H], [N, W]
    ar_h, ar_w = torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32)
    big = float(max(h, w) + 1)
    boxes[:, 0] = torch.where(cols, ar_w, big).min(dim=1).values
    boxes[:, 1] = torch.where(rows, ar_h, big).min(dim=1).values
    boxes[:, 2] = torch.where(cols, ar_w, -1.0).max(dim=1).values
    boxes[:, 3] = torch.where(rows, ar_h, -1.0).max(dim=1).values
    boxes[~m.flatten(1).any(dim=1)] = 0.0
    return boxes


def box_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU [N, M] of boxes (x0, y0, x1, y1) in inclusive pixel indices (area = (x1 - x0 + 1)(y1 - y0 + 1))."""
    area_a = (a[:, 2] - a[:, 0] + 1).clamp_min(0) * (a[:, 3] - a[:, 1] + 1).clamp_min(0)
    area_b = (b[:, 2] - b[:, 0] + 1).clamp_min(0) * (b[:, 3] - b[:, 1] + 1).clamp_min(0)
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = (rb - lt + 1).clamp_min(0)
    inter = wh[..., 0] * wh[..., 1]
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp_min(1e-9)


def mask_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU [N, M] of bool masks a [N, H, W], b [M, H, W]."""
    fa, fb = a.flatten(1).to(torch.float32), b.flatten(1).to(torch.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None, :] - inter
    return inter / union.clamp_min(1e-9)


def _greedy_nms(iou: Tensor, scores: Tensor, threshold: float) -> Tensor:
    order = torch.argsort(scores, descending=True, stable=True)
    suppressed = torch.zeros(len(scores), dtype=torch.bool)
    keep = []
    for i in order.tolist():
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= iou[i] > threshold
    return torch.tensor(keep, dtype=torch.int64)


def box_nms(boxes: Tensor, scores: Tensor, iou_threshold: float) -> Tensor:
    """Greedy NMS: indices of kept boxes [K] in descending score order; a box is dropped when its IoU with a kept,
    higher-scoring box exceeds ``iou_threshold``."""
    if len(boxes) == 0:
        return torch.zeros(0, dtype=torch.int64)
    return _greedy_nms(box_iou(boxes, boxes), scores, iou_threshold)


def mask_nms(masks: Tensor, scores: Tensor, iou_threshold: float) -> Tensor:
    """Greedy NMS on mask IoU; same contract as :func:`box_nms`."""
    if len(masks) == 0:
        return torch.zeros(0, dtype=torch.int64)
    return _greedy_nms(mask_iou(masks, masks), scores, iou_threshold)


# --------------------------------------------------------------------------------------------------------------------
# CPU default: multi-scale graph segmentation
# --------------------------------------------------------------------------------------------------------------------


# chromaticity differences stretched to 8-bit colour differences (see GraphSegmenter); chosen on synthetic scenes
# 10-12 (not the benchmark's 0-2) by mask purity and best IoU per object: 2 gave more, purer masks, 5 fewer, less
# pure ones, 3 lies between them (best IoU per object 0.88-0.94 / 0.90-0.95 / 0.90-0.93 for 2 / 3 / 5)
CHROMA_GAIN = 3.0
CHROMA_OFFSET = 8.0  # added to each 8-bit channel before the ratio: the chromaticity of near-black pixels is noise


def rg_chromaticity(image: np.ndarray) -> np.ndarray:
    """(r, g, b) / (r + g + b) [H, W, 3] of a uint8 RGB image, each channel offset by ``CHROMA_OFFSET``."""
    x = image.astype(np.float64) + CHROMA_OFFSET
    return x / x.sum(axis=-1, keepdims=True)


def min_mask_pixels(min_area: float, shape: tuple[int, ...]) -> int:
    """The smallest mask a segmenter keeps, in pixels of an image of ``shape`` (H, W, ...): ``min_area`` of it, and
    never under 4 pixels."""
    return max(4, round(min_area * shape[0] * shape[1]))


class GraphSegmenter:
    """Multi-scale graph segmentation, the CPU stand-in for SAM (named so in docs and API answers).

    Parts: Felzenszwalb segmentation at each of ``scales`` (the k parameter, larger = coarser; scaled with the image
    size against a 160-pixel long side). Surfaces: the finest partition's regions merged hierarchically on their region
    adjacency graph (average linkage: the closest adjacent pair by mean colour merges first, means are updated), cut
    at each of ``merge_thresholds``. Both work on ``colour``:

    - ``"lab"`` (default): RGB for Felzenszwalb, Lab with lightness weighted by ``lightness_weight`` for the merges,
      so that shading and texture contrast matter less than hue.
    - ``"chromaticity"`` (opt-in): rg chromaticity (r, g, b) / (r + g + b), invariant to shading and to a texture's
      light / dark pattern of one hue, so a textured surface is not cut into its blobs. Differences of chromaticity
      (a few hundredths between the hues of a room) are stretched by ``CHROMA_GAIN`` to the range of 8-bit colour
      differences that ``scales`` and ``merge_thresholds`` are given in; ``CHROMA_OFFSET`` is added to every channel
      first, so that the chromaticity of near-black pixels (noise) counts for little. Grey surfaces of different
      lightness (a white wall, a grey floor) look alike in it.

    Masks smaller than ``min_area`` (fraction of the image) or covering the whole image are dropped, near duplicates
    (mask IoU > ``dedup_iou``) suppressed. The score of a mask is its chroma homogeneity, exp(-mean std of a*, b* / 10).
    """

    name = "graph (CPU multi-scale stand-in for SAM)"
    COLOURS = ("lab", "chromaticity")

    def __init__(self, scales: tuple[float, ...] = (40.0, 150.0), sigma: float = 0.6,
                 merge_thresholds: tuple[float, ...] = (6.0, 10.0, 15.0, 22.0, 30.0), lightness_weight: float = 0.35,
                 min_area: float = 0.004, dedup_iou: float = 0.9, max_masks: int = 400, colour: str = "lab"):
        if not scales:
            raise ValueError("GraphSegmenter needs at least one scale")
        if colour not in self.COLOURS:
            raise ValueError(f"colour must be one of {self.COLOURS}, got {colour!r}")
        self.scales, self.sigma = tuple(float(s) for s in scales), float(sigma)
        self.merge_thresholds = tuple(sorted(float(t) for t in merge_thresholds))
        self.lightness_weight = float(lightness_weight)
        self.min_area, self.dedup_iou, self.max_masks = float(min_area), float(dedup_iou), int(max_masks)
        self.colour = colour
        self.name = f"{type(self).name}, {colour}"

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from skimage.color import rgb2lab

        check_image(image)
        lab = rgb2lab(image)
        seg_image, feat = self._colour_images(image, lab)
        partitions = [self._felzenszwalb(seg_image, k) for k in self.scales]
        partitions += hierarchical_merge(feat, partitions[0], self.merge_thresholds)
        return self._masks_of(partitions, lab, self._min_px(image))

    def _colour_images(self, image: np.ndarray, lab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(uint8 [H, W, 3] image Felzenszwalb runs on, float [H, W, C] features the merges compare) in ``colour``."""
        if self.colour == "lab":
            return image, lab * np.array([self.lightness_weight, 1.0, 1.0])
        chroma = rg_chromaticity(image)
        seg_image = np.clip((chroma - 1.0 / 3.0) * (255.0 * CHROMA_GAIN) + 128.0, 0, 255).astype(np.uint8)
        return seg_image, chroma * (100.0 * CHROMA_GAIN)

    def _min_px(self, image: np.ndarray) -> int:
        return min_mask_pixels(self.min_area, image.shape)

    def _felzenszwalb(self, image: np.ndarray, scale: float) -> np.ndarray:
        """Felzenszwalb regions [H, W] of a uint8 image (already in ``colour``: see ``_colour_images``) at ``scale``
        (given for a 160-pixel long side, scaled to the image)."""
        from skimage.segmentation import felzenszwalb

        size_factor = max(image.shape[:2]) / 160.0
        return felzenszwalb(image, scale=scale * size_factor, sigma=self.sigma, min_size=max(4, self._min_px(image) // 2))

    def _masks_of(self, partitions: list[np.ndarray], lab: np.ndarray, min_px: int) -> tuple[np.ndarray, np.ndarray]:
        """Every region of the label images as a mask (at least ``min_px``, not the whole image), scored by chroma
        homogeneity in ``lab``, near duplicates suppressed -> (masks [N, H, W], scores [N])."""
        h, w = lab.shape[:2]
        masks = [m for labels in partitions for m in (labels == r for r in np.unique(labels))
                 if min_px <= m.sum() < h * w]
        if not masks:
            return np.zeros((0, h, w), dtype=bool), np.zeros(0, dtype=np.float32)
        stack = np.stack(masks)
        scores = np.array([np.exp(-lab[m][:, 1:].std(axis=0).mean() / 10.0) for m in stack], dtype=np.float32)
        keep = mask_nms(torch.from_numpy(stack), torch.from_numpy(scores), self.dedup_iou)[: self.max_masks].numpy()
        keep = np.sort(keep)
        return stack[keep], scores[keep]


def hierarchical_merge(features: np.ndarray, labels: np.ndarray, thresholds: tuple[float, ...]) -> list[np.ndarray]:
    """Average-linkage region merging on the 4-connected region adjacency graph.

    features: [H, W, C] per-pixel features; labels: [H, W] initial regions. Repeatedly merges the adjacent pair whose
    mean features are closest (Euclidean), updating means, and returns one label image per threshold (ascending): the
    partition at the moment the closest remaining pair is at least that far apart.
    """
    import heapq

    h, w = labels.shape
    _, inv = np.unique(labels, return_inverse=True)
    inv = inv.reshape(h, w)
    n = int(inv.max()) + 1
    count = np.bincount(inv.ravel(), minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(inv.ravel(), weights=features[..., c].ravel(), minlength=n)
                     for c in range(features.shape[2])], axis=1)
    pairs = np.concatenate([np.stack([inv[:, :-1].ravel(), inv[:, 1:].ravel()], 1),
                            np.stack([inv[:-1, :].ravel(), inv[1:, :].ravel()], 1)])
    pairs = np.unique(np.sort(pairs[pairs[:, 0] != pairs[:, 1]], axis=1), axis=0)
    neighbours: list[set[int]] = [set() for _ in range(n)]
    for a, b in pairs.tolist():
        neighbours[a].add(b)
        neighbours[b].add(a)
    alive = np.ones(n, dtype=bool)
    version = np.zeros(n, dtype=np.int64)  # bumped when a region changes: heap entries of older versions are stale
    parent = np.arange(n)

    def dist(a: int, b: int) -> float:
        return float(np.linalg.norm(sums[a] / count[a] - sums[b] / count[b]))

    def snapshot() -> np.ndarray:
        root = parent.copy()
        while True:
            nxt = root[root]
            if np.array_equal(nxt, root):
                return root[inv]
            root = nxt

    heap = [(dist(a, b), a, b, 0, 0) for a, b in pairs.tolist()]
    heapq.heapify(heap)
    out: list[np.ndarray] = []
    for t in thresholds:
        while heap:
            d, a, b, va, vb = heap[0]
            if not (alive[a] and alive[b]) or va != version[a] or vb != version[b]:
                heapq.heappop(heap)
                continue
            if d >= t:
                break
            heapq.heappop(heap)
            sums[a] += sums[b]
            count[a] += count[b]
            alive[b] = False
            version[a] += 1
            parent[b] = a
            for c in neighbours[b]:
                neighbours[c].discard(b)
                if c != a:
                    neighbours[c].add(a)
                    neighbours[a].add(c)
            neighbours[a].discard(b)
            neighbours[b] = set()
            for c in neighbours[a]:
                heapq.heappush(heap, (dist(a, c), a, c, int(version[a]), int(version[c])))
        out.append(snapshot())
    return out


class DepthGraphSegmenter(GraphSegmenter):
    """The graph stand-in for SAM with the keyframe's depth: whole surfaces and whole objects by geometry.

    Colour fragments of textured surfaces are what SAM does not give and what the contrastive loss cannot use. With a
    depth map, the finest Felzenszwalb partition's regions are joined on their adjacency graph by 3D geometry, in the
    manner of locally convex connected patches (Stein et al., CVPR 2014). Each region gets its centroid c and the
    normal n of the plane fitted to its points (towards the camera). Two adjacent regions are *continuous* when the
    3D gap between facing boundary pixels is, in the median, under ``max_step_ratio`` times the local sampling step
    (the mean 3D distance between neighbouring pixels of the same region: large on a face seen at a grazing angle),
    *smooth* when their normals differ by less than ``smooth_deg``, and *convex* when (n_i - n_j) . (c_i - c_j) > 0.
    Two partitions result:
    surfaces (continuous and smooth) and objects (continuous and smooth or convex: an object's faces meet at convex
    edges, an object and the floor or wall it stands on at a concave one). Their regions are the masks, with the
    parent class's filters (smallest area, near-duplicate suppression) and scores. Regions with too little depth are
    not joined. Without depth, or with depth on less than ``min_depth_coverage`` of the image (the classical
    frontend's sparse pointmaps), it answers exactly as :class:`GraphSegmenter`.
    """

    name = "graph + depth (CPU multi-scale stand-in for SAM: colour superpixels joined by 3D geometry)"
    uses_depth = True

    def __init__(self, *args, max_step_ratio: float = 3.0, smooth_deg: float = 20.0,
                 min_depth_coverage: float = 0.5, **kwargs):
        super().__init__(*args, **kwargs)
        if not (max_step_ratio > 0 and 0 < smooth_deg < 90 and 0 <= min_depth_coverage <= 1):
            raise ValueError(f"bad geometry thresholds: max_step_ratio={max_step_ratio}, smooth_deg={smooth_deg}, "
                             f"min_depth_coverage={min_depth_coverage}")
        self.max_step_ratio, self.smooth_deg = float(max_step_ratio), float(smooth_deg)
        self.min_depth_coverage = float(min_depth_coverage)

    def __call__(self, image: np.ndarray, depth: np.ndarray | None = None,
                 intrinsics=None) -> tuple[np.ndarray, np.ndarray]:
        check_image(image)
        h, w = image.shape[:2]
        if depth is None or intrinsics is None or (np.asarray(depth) > 0).mean() < self.min_depth_coverage:
            return super().__call__(image)
        depth = np.asarray(depth, dtype=np.float64)
        if depth.shape != (h, w) or (intrinsics.width, intrinsics.height) != (w, h):
            raise ValueError(f"depth {depth.shape} / intrinsics {intrinsics.width}x{intrinsics.height} do not match "
                             f"the image {w}x{h}")
        from skimage.color import rgb2lab

        lab = rgb2lab(image)
        fine = self._felzenszwalb(self._colour_images(image, lab)[0], self.scales[0])
        partitions = geometric_partitions(fine, depth, intrinsics.K, self.max_step_ratio, self.smooth_deg)
        return self._masks_of(partitions, lab, self._min_px(image))


MIN_PLANE_POINTS = 16  # points a superpixel needs for its plane fit to count
MIN_PLANE_SPREAD = 0.05  # second / largest eigenvalue of the points' scatter: below it the region is a strip
MAX_PLANE_THICKNESS = 0.3  # smallest / second eigenvalue: above it the points do not lie on one plane


def geometric_partitions(labels: np.ndarray, depth: np.ndarray, K: np.ndarray, max_step_ratio: float,
                         smooth_deg: float) -> list[np.ndarray]:
    """Regions of ``labels`` [H, W] joined by geometry -> [surfaces, objects] label images (see
    :class:`DepthGraphSegmenter`). depth [H, W] (0 = none), K [3, 3] the pinhole intrinsics."""
    h, w = labels.shape
    _, inv = np.unique(labels, return_inverse=True)
    inv = inv.reshape(h, w)
    n = int(inv.max()) + 1
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    valid = depth > 0
    pts = rays * depth[..., None]
    flat, vf = inv.ravel(), valid.ravel()
    cnt = np.bincount(flat[vf], minlength=n).astype(np.float64)
    has = cnt >= np.maximum(4, 0.5 * np.bincount(flat, minlength=n))  # at least half the region carries depth
    # per region: centroid and the plane fitted to its points (normal = least-variance direction of their scatter),
    # turned towards the camera; a fit over the region's own points does not mix in the surfaces around it
    Pv, fv = pts.reshape(-1, 3)[vf], flat[vf]
    cen = np.stack([np.bincount(fv, Pv[:, c], minlength=n) for c in range(3)], 1) / np.maximum(cnt, 1)[:, None]
    d = Pv - cen[fv]
    cov = np.stack([np.bincount(fv, d[:, i] * d[:, j], minlength=n) for i in range(3) for j in range(3)], 1)
    cov = cov.reshape(n, 3, 3) / np.maximum(cnt, 1)[:, None, None] + 1e-12 * np.eye(3)
    lam, vec = np.linalg.eigh(cov)  # ascending eigenvalues
    nor = vec[:, :, 0]
    nor[(nor * cen).sum(1) > 0] *= -1
    # a normal is only as good as the fit: a thin strip of pixels (points near a line: any direction across it fits)
    # or a region folded over an edge (no plane fits) gets none, and such a region joins nothing by geometry
    has &= (cnt >= MIN_PLANE_POINTS) & (lam[:, 1] > MIN_PLANE_SPREAD * lam[:, 2]) & (lam[:, 0] < MAX_PLANE_THICKNESS
                                                                                      * lam[:, 1])
    # 4-neighbour pixel pairs (horizontal, then vertical) and their regions
    idx = np.arange(h * w).reshape(h, w)
    ia_all = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    ib_all = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    a_all, b_all = flat[ia_all], flat[ib_all]
    both = vf[ia_all] & vf[ib_all]
    # boundary pairs: in different regions that both carry a plane, both pixels with depth
    sel = (a_all != b_all) & both & has[a_all] & has[b_all]
    a, b, ia, ib = a_all[sel], b_all[sel], ia_all[sel], ib_all[sel]
    if len(a) == 0:
        return [inv.copy(), inv.copy()]
    # the local sampling step: mean 3D distance of each pixel to its 4-neighbours in the same region (both with depth)
    P = pts.reshape(-1, 3)
    same = (a_all == b_all) & both
    d_same = np.linalg.norm(P[ia_all[same]] - P[ib_all[same]], axis=1)
    step_sum = np.bincount(ia_all[same], d_same, h * w) + np.bincount(ib_all[same], d_same, h * w)
    step_cnt = np.bincount(ia_all[same], minlength=h * w) + np.bincount(ib_all[same], minlength=h * w)
    step = step_sum / np.maximum(step_cnt, 1)
    fallback = np.median(d_same) if len(d_same) else 1.0
    step = np.where(step_cnt > 0, step, fallback)
    # a boundary is a depth jump where the gap across it is many local steps: at grazing views the step is large
    # on both sides and a real edge between two faces stays continuous; behind an occluding edge it is not
    dev = np.linalg.norm(P[ia] - P[ib], axis=1) / np.maximum(np.maximum(step[ia], step[ib]), 1e-9)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = lo.astype(np.int64) * n + hi
    order = np.lexsort((dev, key))
    key, dev = key[order], dev[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], len(key)]
    median = dev[(starts + ends - 1) // 2]  # lower median of each edge's deviations
    ei, ej = key[starts] // n, key[starts] % n
    continuous = median < max_step_ratio
    cosang = np.clip((nor[ei] * nor[ej]).sum(1), -1.0, 1.0)
    smooth = cosang > np.cos(np.radians(smooth_deg))
    convex = ((nor[ei] - nor[ej]) * (cen[ei] - cen[ej])).sum(1) > 0
    return [_components(n, ei[join], ej[join])[inv] for join in (continuous & smooth,
                                                                  continuous & (smooth | convex))]


def _components(n: int, ei: np.ndarray, ej: np.ndarray) -> np.ndarray:
    """Connected components of n nodes under the edges (ei, ej) -> a component id [n] per node."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(ei), np.int8), (ei, ej)), shape=(n, n))
    return connected_components(graph, directed=False)[1]


# --------------------------------------------------------------------------------------------------------------------
# SAM (transformers) with automatic mask generation
# --------------------------------------------------------------------------------------------------------------------


def stability_score(logits: Tensor, threshold: float = 0.0, offset: float = 1.0) -> Tensor:
    """SAM's stability: IoU of the masks binarised at threshold + offset and threshold - offset. logits [..., H, W]."""
    hi = (logits > threshold + offset).flatten(-2).sum(-1).to(torch.float32)
    lo = (logits > threshold - offset).flatten(-2).sum(-1).to(torch.float32)
    return hi / lo.clamp_min(1.0)


def point_grid(points_per_side: int, width: int, height: int) -> np.ndarray:
    """[n * n, 2] (x, y) pixel coordinates of a regular grid with cells' centres (SAM's build_point_grid)."""
    offs = (np.arange(points_per_side) + 0.5) / points_per_side
    xs, ys = np.meshgrid(offs * width, offs * height)
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


class SamSegmenter:
    """SAM automatic mask generation through transformers, from a local model folder (no download).

    path: a folder written by ``SamModel.save_pretrained`` (+ the processor's ``preprocessor_config.json``; SAM's
    defaults are used when it is missing).
    """

    name = "sam"

    def __init__(self, path: str | Path, points_per_side: int = 32, pred_iou_thresh: float = 0.88,
                 stability_thresh: float = 0.95, box_nms_thresh: float = 0.7, points_per_batch: int = 64,
                 min_area: float = 0.0, device: str | torch.device = "cpu"):
        from transformers import SamModel, SamProcessor
        from transformers.models.sam import SamImageProcessorPil

        p = Path(path).expanduser()
        if not (p / "config.json").is_file():
            raise FileNotFoundError(f"no SAM model at {p} (expected a transformers folder with config.json)")
        self.device = torch.device(device)
        self.model = SamModel.from_pretrained(str(p)).to(self.device).eval()
        if (p / "preprocessor_config.json").is_file():
            image_processor = SamImageProcessorPil.from_pretrained(str(p))  # the PIL backend needs no torchvision
        else:
            image_processor = SamImageProcessorPil()
        self.processor = SamProcessor(image_processor=image_processor)
        self.points_per_side, self.points_per_batch = int(points_per_side), int(points_per_batch)
        self.pred_iou_thresh, self.stability_thresh = float(pred_iou_thresh), float(stability_thresh)
        self.box_nms_thresh, self.min_area = float(box_nms_thresh), float(min_area)

    @torch.no_grad()
    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        check_image(image)
        h, w = image.shape[:2]
        enc = self.processor(images=image, return_tensors="pt")
        pixel_values = enc["pixel_values"].to(self.device)
        reshaped = enc.get("reshaped_input_sizes")
        embeddings = self.model.get_image_embeddings(pixel_values)
        target = self.processor.image_processor.size["longest_edge"]
        scale = target / max(h, w)
        if reshaped is None:
            reshaped = torch.tensor([[int(h * scale + 0.5), int(w * scale + 0.5)]])
        grid = point_grid(self.points_per_side, w, h)
        all_masks, all_scores = [], []
        for start in range(0, len(grid), self.points_per_batch):
            pts = torch.as_tensor(grid[start:start + self.points_per_batch] * scale, dtype=torch.float32)
            input_points = pts[None, :, None, :].to(self.device)  # [1, B, 1, 2] in model-input pixels
            input_labels = torch.ones(1, len(pts), 1, dtype=torch.int64, device=self.device)
            out = self.model(image_embeddings=embeddings, input_points=input_points, input_labels=input_labels,
                             multimask_output=True)
            logits = self.processor.image_processor.post_process_masks(
                [out.pred_masks[0].cpu()], [(h, w)], reshaped.tolist(), binarize=False)[0]  # [B, 3, H, W]
            iou = out.iou_scores[0].cpu()  # [B, 3]
            logits, iou = logits.flatten(0, 1), iou.flatten()
            stab = stability_score(logits)
            keep = (iou >= self.pred_iou_thresh) & (stab >= self.stability_thresh)
            all_masks.append(logits[keep] > 0.0)
            all_scores.append(iou[keep])
        masks = torch.cat(all_masks) if all_masks else torch.zeros(0, h, w, dtype=torch.bool)
        scores = torch.cat(all_scores) if all_scores else torch.zeros(0)
        area = masks.flatten(1).sum(1)
        ok = area > max(0.0, self.min_area * h * w)
        masks, scores = masks[ok], scores[ok]
        keep = box_nms(mask_boxes(masks), scores, self.box_nms_thresh)
        return masks[keep].numpy(), scores[keep].numpy().astype(np.float32)


GRAPH_SEGMENTERS: dict[str, type[GraphSegmenter]] = {"graph": GraphSegmenter, "graph_depth": DepthGraphSegmenter}


def build_segmenter(cfg, weights_root: Path | None = None) -> Segmenter:
    """The segmenter a SemanticsConfig names (``graph`` needs nothing; ``sam`` needs ``sam_path``)."""
    if cfg.segmenter in GRAPH_SEGMENTERS:
        return GRAPH_SEGMENTERS[cfg.segmenter](colour=cfg.graph_colour)
    if cfg.segmenter == "sam":
        if not cfg.sam_path:
            raise ValueError("semantics.segmenter='sam' needs semantics.sam_path (a local transformers SAM folder)")
        path = Path(cfg.sam_path).expanduser()
        if not path.is_absolute() and weights_root is not None:
            path = weights_root / path
        return SamSegmenter(path, points_per_side=cfg.sam_points_per_side, pred_iou_thresh=cfg.sam_pred_iou_thresh,
                            stability_thresh=cfg.sam_stability_thresh)
    raise ValueError(f"unknown segmenter {cfg.segmenter!r}")
