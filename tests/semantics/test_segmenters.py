"""NMS by hand, stability score, the graph segmenter on a drawn image, and a tiny random SAM through the real loader."""

import numpy as np
import pytest
import torch

from omgs_engine.config import SemanticsConfig
from omgs_engine.semantics.segmenters import (
    GraphSegmenter,
    SamSegmenter,
    box_iou,
    box_nms,
    build_segmenter,
    mask_boxes,
    mask_nms,
    point_grid,
    stability_score,
)


def test_box_nms_by_hand():
    boxes = torch.tensor([[0.0, 0.0, 9.0, 9.0], [1.0, 1.0, 10.0, 10.0], [20.0, 20.0, 29.0, 29.0]])
    scores = torch.tensor([0.9, 0.95, 0.5])
    # boxes 0 and 1: 10x10 each, overlap 9x9 = 81 -> IoU 81 / 119
    assert box_iou(boxes[:1], boxes[1:2]).item() == pytest.approx(81 / 119)
    assert box_nms(boxes, scores, 0.5).tolist() == [1, 2]  # box 1 scores higher and suppresses box 0
    assert box_nms(boxes, scores, 0.7).tolist() == [1, 0, 2]  # 0.68 < 0.7: both kept, in score order


def test_mask_boxes_and_mask_nms():
    masks = torch.zeros(3, 5, 6, dtype=torch.bool)
    masks[0, 1:3, 2:5] = True
    masks[1, 1:3, 2:4] = True  # IoU with mask 0: 4 / 6
    assert mask_boxes(masks)[0].tolist() == [2.0, 1.0, 4.0, 2.0]
    assert mask_boxes(masks)[2].tolist() == [0.0, 0.0, 0.0, 0.0]  # empty
    scores = torch.tensor([0.5, 0.6, 0.1])
    assert mask_nms(masks[:2], scores[:2], 0.6).tolist() == [1]
    assert mask_nms(masks[:2], scores[:2], 0.7).tolist() == [1, 0]


def test_stability_score_and_grid():
    logits = torch.tensor([[3.0, 0.5], [-0.5, -3.0]])  # > 1: one pixel, > -1: three pixels
    assert stability_score(logits).item() == pytest.approx(1 / 3)
    grid = point_grid(2, 4, 2)
    assert grid.tolist() == [[1.0, 0.5], [3.0, 0.5], [1.0, 1.5], [3.0, 1.5]]


def _drawn_scene(rng):
    """Blue background; an object made of two green shades (parts) standing on it; a red disc."""
    img = np.zeros((60, 80, 3), dtype=np.float64)
    img[:] = (40, 60, 200)
    img[10:40, 10:25] = (30, 140, 40)  # object, left part
    img[10:40, 25:40] = (60, 170, 60)  # object, right part (lighter shade of the same green)
    yy, xx = np.mgrid[:60, :80]
    img[(yy - 30) ** 2 + (xx - 62) ** 2 < 81] = (210, 40, 40)
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_graph_segmenter_gives_parts_and_wholes(rng):
    image = _drawn_scene(rng)
    masks, scores = GraphSegmenter()(image)
    assert masks.dtype == bool and masks.shape[1:] == (60, 80) and scores.shape == (len(masks),)
    assert np.all((scores > 0) & (scores <= 1))

    def best_iou(target):
        return ((masks & target).sum((1, 2)) / (masks | target).sum((1, 2))).max()

    left = np.zeros((60, 80), bool)
    left[10:40, 10:25] = True
    right = np.zeros((60, 80), bool)
    right[10:40, 25:40] = True
    yy, xx = np.mgrid[:60, :80]
    disc = (yy - 30) ** 2 + (xx - 62) ** 2 < 81
    assert best_iou(left) > 0.8 and best_iou(right) > 0.8  # parts (smoothing moves the shared edge by a pixel)
    assert best_iou(left | right) > 0.9  # the whole object
    assert best_iou(disc) > 0.85
    with pytest.raises(ValueError):
        GraphSegmenter()(image.astype(np.float32))


def _tiny_sam(path):
    from transformers import SamConfig, SamModel
    from transformers.models.sam import SamImageProcessorPil

    cfg = SamConfig(
        vision_config={"hidden_size": 32, "output_channels": 32, "num_hidden_layers": 2, "num_attention_heads": 2,
                       "image_size": 64, "patch_size": 8, "window_size": 4, "global_attn_indexes": [1],
                       "num_pos_feats": 16, "mlp_dim": 64},
        prompt_encoder_config={"hidden_size": 32, "image_size": 64, "patch_size": 8, "mask_input_channels": 4},
        mask_decoder_config={"hidden_size": 32, "mlp_dim": 64, "num_hidden_layers": 2, "num_attention_heads": 2,
                                 "iou_head_hidden_dim": 32},
    )
    torch.manual_seed(0)
    SamModel(cfg).save_pretrained(str(path))
    SamImageProcessorPil(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64},
                         mask_size={"longest_edge": 16}, mask_pad_size={"height": 16, "width": 16}
                         ).save_pretrained(str(path))
    return path


def test_tiny_sam_through_the_real_loader(tmp_path, rng):
    path = _tiny_sam(tmp_path / "sam")
    image = (rng.random((30, 40, 3)) * 255).astype(np.uint8)
    # filters off: masks come out at the image size, boxes NMS'd
    seg = SamSegmenter(path, points_per_side=4, pred_iou_thresh=-1e9, stability_thresh=0.0)
    masks, scores = seg(image)
    assert masks.dtype == bool and masks.shape[1:] == (30, 40) and len(scores) == len(masks) >= 1
    boxes = mask_boxes(torch.from_numpy(masks))
    iou = box_iou(boxes, boxes) - torch.eye(len(boxes))
    assert len(masks) == 1 or float(iou.max()) <= 0.7  # the NMS contract
    # the paper's filters (0.88 / 0.95) keep a subset of those
    strict = SamSegmenter(path, points_per_side=4)
    assert len(strict(image)[0]) <= len(masks)
    # through the config
    cfg = SemanticsConfig(segmenter="sam", sam_path=str(path), sam_points_per_side=2)
    assert isinstance(build_segmenter(cfg), SamSegmenter)
    with pytest.raises(FileNotFoundError):
        SamSegmenter(tmp_path / "missing")


def _box_room(rng, h=96, w=128):
    """Ray-cast room: floor y = 1 (camera y points down), back wall z = 4, a box x in [-0.5, 0.4], y in [0.45, 1],
    z in [2.2, 2.9] standing on the floor; every surface covered in strong random texture (colour alone fragments
    it). -> (image, depth, intrinsics, surface id [H, W]: 0 floor, 1 wall, 2 box)."""
    from omgs_engine.camera import Intrinsics

    f = 100.0
    K = Intrinsics(fx=f, fy=f, cx=(w - 1) / 2, cy=(h - 1) / 2 - 20, width=w, height=h)
    v, u = np.mgrid[:h, :w].astype(np.float64)
    r = np.stack([(u - K.cx) / f, (v - K.cy) / f, np.ones_like(u)], -1)
    t = np.full((h, w), np.inf)
    sid = np.full((h, w), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(r[..., 1] > 0, 1.0 / r[..., 1], np.inf)
        lo, hi = np.array([-0.5, 0.45, 2.2]), np.array([0.4, 1.0, 2.9])
        t1, t2 = (lo - 0 * r) / r, (hi - 0 * r) / r
        t_near = np.minimum(t1, t2).max(-1)
        t_far = np.maximum(t1, t2).min(-1)
    t_box = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
    for k, tk in enumerate([t_floor, np.full((h, w), 4.0), t_box]):
        closer = tk < t
        t[closer], sid[closer] = tk[closer], k
    depth = t  # z of the hit: the rays have z = 1
    base = np.array([(90, 120, 60), (150, 150, 170), (180, 70, 50)], np.float64)[sid]
    texture = np.repeat(rng.uniform(-55, 55, (h // 4, w // 4, 3)), 4, 0).repeat(4, 1)  # 4-px colour blotches
    image = np.clip(base + texture, 0, 255).astype(np.uint8)
    return image, depth.astype(np.float32), K, sid


def test_depth_segmenter_joins_texture_into_surfaces_and_objects(rng):
    from omgs_engine.semantics.segmenters import DepthGraphSegmenter

    image, depth, K, sid = _box_room(rng)
    seg = DepthGraphSegmenter(min_area=0.002)
    masks, scores = seg(image, depth=depth, intrinsics=K)
    colour_only, _ = GraphSegmenter(min_area=0.002)(image)
    assert len(masks) < len(colour_only) / 2  # the texture fragments are gone
    assert masks.dtype == bool and scores.shape == (len(masks),)

    def best(region):
        iou = [(m & region).sum() / (m | region).sum() for m in masks]
        k = int(np.argmax(iou))
        return iou[k], (masks[k] & region).sum() / masks[k].sum()

    for k, name in enumerate(["floor", "wall", "box"]):
        iou, purity = best(sid == k)
        assert iou > 0.7 and purity > 0.9, (name, iou, purity)  # one mask per surface / the whole box


def test_depth_segmenter_falls_back_to_colour_without_depth(rng):
    from omgs_engine.semantics.segmenters import DepthGraphSegmenter

    image, depth, K, _ = _box_room(rng)
    ref, ref_scores = GraphSegmenter(min_area=0.002)(image)
    seg = DepthGraphSegmenter(min_area=0.002)
    for kwargs in ({}, {"depth": np.zeros_like(depth), "intrinsics": K}):  # no depth / a pointmap with none
        masks, scores = seg(image, **kwargs)
        assert np.array_equal(masks, ref) and np.array_equal(scores, ref_scores)
    with pytest.raises(ValueError):
        seg(image, depth=depth[:-1], intrinsics=K)


def test_regions_without_a_reliable_plane_join_nothing():
    """A one-pixel strip (its points lie on a line: any normal across it fits) between two halves of one plane keeps
    them apart; without the strip the halves are one surface."""
    from omgs_engine.camera import Intrinsics
    from omgs_engine.semantics.segmenters import geometric_partitions

    h, w = 30, 41
    K = Intrinsics(fx=40.0, fy=40.0, cx=20.0, cy=15.0, width=w, height=h).K
    depth = np.full((h, w), 2.0)
    labels = np.zeros((h, w), int)
    labels[:, 21:] = 1
    surfaces, objects = geometric_partitions(labels, depth, K, 3.0, 20.0)
    assert surfaces[0, 0] == surfaces[0, -1] and objects[0, 0] == objects[0, -1]
    labels[:, 20] = 2  # the strip
    surfaces, objects = geometric_partitions(labels, depth, K, 3.0, 20.0)
    for part in (surfaces, objects):
        assert part[0, 0] != part[0, -1] and part[0, 20] not in (part[0, 0], part[0, -1])


def _two_textured_halves(rng):
    """Left half green, right half blue, each painted with light / dark blobs of its own hue (lightness 0.3-1, as
    the synthetic scenes' textures), plus sensor noise."""
    import cv2

    h, w = 60, 80
    blobs = cv2.GaussianBlur(rng.normal(size=(h, w)), (0, 0), 2.0)
    lightness = np.where(blobs > 0, 1.0, 0.3)
    hue = np.zeros((h, w, 3))
    hue[:, : w // 2] = (60, 200, 50)
    hue[:, w // 2:] = (50, 90, 210)
    img = hue * lightness[..., None] + rng.normal(0, 2, (h, w, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def test_rg_chromaticity_ignores_lightness():
    from omgs_engine.semantics.segmenters import CHROMA_OFFSET, rg_chromaticity

    colour = np.array([[[120, 60, 30]]], dtype=np.uint8)
    dark = (colour * 0.3).astype(np.uint8)  # the same hue at 30 % lightness
    c, d = rg_chromaticity(colour)[0, 0], rg_chromaticity(dark)[0, 0]
    assert np.allclose(c.sum(), 1.0) and np.allclose(d.sum(), 1.0)
    assert np.allclose(c, (colour[0, 0] + CHROMA_OFFSET) / (colour.sum() + 3 * CHROMA_OFFSET))
    assert np.abs(c - d).max() < 0.06  # vs 0.39 between red and green
    assert np.abs(c - rg_chromaticity(np.array([[[30, 120, 60]]], np.uint8))[0, 0]).max() > 0.3


def test_chromaticity_keeps_a_textured_surface_whole(rng):
    image = _two_textured_halves(rng)
    halves = np.zeros((2, 60, 80), bool)
    halves[0, :, :40] = True
    halves[1, :, 40:] = True

    def best(masks, region):
        return max((m & region).sum() / (m | region).sum() for m in masks)

    chroma, _ = GraphSegmenter(min_area=0.01, colour="chromaticity")(image)
    lab, _ = GraphSegmenter(min_area=0.01, colour="lab")(image)
    for region in halves:
        assert best(chroma, region) > 0.95  # each textured half as one mask
        assert best(lab, region) < 0.9  # Lab cuts it along its blobs
    with pytest.raises(ValueError):
        GraphSegmenter(colour="hsv")


def test_build_segmenter_passes_the_colour():
    from omgs_engine.semantics.segmenters import DepthGraphSegmenter

    assert build_segmenter(SemanticsConfig()).colour == "lab"
    seg = build_segmenter(SemanticsConfig(segmenter="graph_depth", graph_colour="chromaticity"))
    assert isinstance(seg, DepthGraphSegmenter) and seg.colour == "chromaticity" and "chromaticity" in seg.name
