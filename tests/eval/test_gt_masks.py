"""The evaluation-only GT multi-granular masks: parts, objects and groups worked out by hand, and on a scene."""

import json

import numpy as np
import pytest

from omgs_engine.datasets.synthetic import PART_STRIDE, render_sequence
from omgs_engine.eval.gt_masks import GtMaskSegmenter, gt_masks


def _toy():
    """4 x 6 view: floor (instance 0) on the left column, a box (6) with two visible faces, a vase (7) on the box,
    and a ball (8) standing on the vase (so on the box through it)."""
    inst = np.array([[0, 6, 6, 6, 7, 7],
                     [0, 6, 6, 6, 7, 7],
                     [0, 6, 6, 6, 8, 8],
                     [0, 0, 0, 0, 0, -1]])
    parts = np.where(inst >= 0, PART_STRIDE * inst, -1)
    parts[:2, 3] = PART_STRIDE * 6 + 5  # the box's second visible face
    parts[2, 3] = PART_STRIDE * 6 + 5
    return parts, inst, {7: 6, 8: 7}


def test_parts_objects_and_groups_by_hand():
    parts, inst, on = _toy()
    masks = gt_masks(parts, inst, on)
    as_sets = [set(zip(*np.nonzero(m))) for m in masks]
    face_a = {(r, c) for r in range(3) for c in (1, 2)}
    face_b = {(r, 3) for r in range(3)}
    box, vase, ball = face_a | face_b, {(r, c) for r in (0, 1) for c in (4, 5)}, {(2, 4), (2, 5)}
    floor = {(r, 0) for r in range(4)} | {(3, c) for c in range(1, 5)}
    # parts of the box only (the others show one part each), then the objects, then groups: the box with the vase
    # and the ball (the ball stands on the box through the vase), and the vase with the ball
    assert as_sets == [face_a, face_b, floor, box, vase, ball, box | vase | ball, vase | ball]
    assert len(gt_masks(parts, inst, on, granularities=("object",))) == 4
    assert len(gt_masks(parts, inst, {}, granularities=("group",))) == 0


def test_small_and_duplicate_masks_are_dropped():
    parts, inst, on = _toy()
    masks = gt_masks(parts, inst, on, min_px=3)
    assert len(masks) == 7 and min(int(m.sum()) for m in masks) >= 3  # the ball (2 px) is gone
    # a box showing one face: its part would repeat the object and is not listed
    one_face = np.where(inst >= 0, PART_STRIDE * inst, -1)
    assert len(gt_masks(one_face, inst, {}, granularities=("part", "object"))) == 4
    with pytest.raises(ValueError, match="granularities"):
        gt_masks(parts, inst, on, granularities=("whole",))


def test_segmenter_answers_for_the_frames_of_its_sequence_only():
    seq = render_sequence(10, frames=3, width=64, height=48, n_objects=6, n_stacked=2)
    seg = GtMaskSegmenter(seq, min_area=0.002)
    assert seg.stands_on and all(v >= 0 for v in seg.stands_on.values())
    masks, scores = seg(seq[1].image)
    view = seq.view(1)
    assert masks.shape[1:] == view.instances.shape and scores.shape == (len(masks),) and (scores == 1).all()
    for iid in np.unique(view.instances):  # every instance that shows enough pixels is one of the masks
        m = view.instances == iid
        if m.sum() >= round(0.002 * m.size):
            assert any(np.array_equal(m, k) for k in masks)
    with pytest.raises(ValueError, match="not a frame"):
        seg(np.zeros_like(seq[1].image))


def test_segmenter_renders_no_more_views_than_a_lookup_needs():
    seq = render_sequence(10, frames=4, width=64, height=48, n_objects=6, n_stacked=2)
    image_1 = seq.view(1).image
    calls: list[int] = []
    view = seq.view
    seq.view = lambda r: (calls.append(r), view(r))[1]
    seg = GtMaskSegmenter(seq)
    assert calls == []  # building it looks at no frame
    seg(image_1)
    assert calls == [0, 1, 1]  # hashed frames 0 and 1 until found, then frame 1's GT for the masks
    seg(image_1)
    assert calls == [0, 1, 1, 1]  # found without hashing again
    with pytest.raises(ValueError, match="not a frame"):
        seg(np.zeros_like(image_1))
    assert sorted(set(calls)) == [0, 1, 2, 3]  # a miss looks through the rest, once


def test_bench_runs_on_gt_masks(capsys):
    from omgs_engine.cli.bench_semantics import cmd_bench_semantics
    from omgs_engine.cli import build_parser

    args = build_parser().parse_args(
        ["bench", "semantics", "--json", "--settings", "full", "--frames", "5", "--width", "40", "--height", "30",
         "--n-objects", "3", "--kf-every", "2", "--iterations-per-keyframe", "2", "--final-iterations", "2",
         "--sample-pixels", "100", "--embed-dim", "20", "--segmenter", "gt_masks"])
    assert cmd_bench_semantics(args) == 0
    row, summary = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert summary["segmenter"] == "gt_masks" and summary["graph_colour"] is None  # the GT masks use no colour
    assert 0.0 <= row["miou"] <= 1.0 and row["memory_entries"] > 0
    assert row["miou"] >= 0.55 and row["acc"] >= 0.80  # reached 0.74 / 0.94 on 2026-12-19 (deterministic)
