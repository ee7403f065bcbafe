"""The semantic module inside the real mapper, and a miniature `omgs bench semantics` run."""

import json

import numpy as np
import pytest
import torch

from omgs_engine.bench.semantics import CachedSegmenter, keyframe_of, summarize
from omgs_engine.cli import build_parser
from omgs_engine.config import OmgsConfig
from omgs_engine.datasets.synthetic import render_sequence
from omgs_engine.eval.oracle import OracleEncoder
from omgs_engine.mapping.mapper import ExtraLoss, Mapper
from omgs_engine.semantics.module import SemanticModule
from omgs_engine.semantics.segmenters import GraphSegmenter


def test_module_trains_through_the_mapper():
    seq = render_sequence(1, frames=3, width=40, height=30, n_objects=3)
    cfg = OmgsConfig().merged({"mapping": {"map_resolution": 40, "renderer": "torch", "exposure_compensation": False,
                                           "prune_opacity": 0.0, "prune_screen_fraction": 100.0},
                               "semantics": {"sample_pixels": 200, "scale_gates": True}})
    module = SemanticModule(cfg.semantics, encoder=OracleEncoder(seq.class_names, dim=20), seed=0)
    assert isinstance(module, ExtraLoss)
    mapper = Mapper(cfg.mapping, feature_dim=cfg.semantics.feature_dim)
    mapper.add_loss(module)
    for kf_id, i in enumerate((0, 2)):
        kf = keyframe_of(seq[i], kf_id)
        mapper.add_keyframe(kf)
        # new Gaussians start with small random features (zero would be a fixed point of L_corr)
        assert bool((mapper.gmap.features.abs().sum(1) > 0).all())
        module.add_keyframe_from(kf, labels=seq[i].labels)
    before = mapper.gmap.features.detach().clone()
    w_before = module.readout.proj.weight.detach().clone()
    g_before = module.gates.logits.detach().clone()
    mapper.optimize(6)
    assert set(module.last_terms) == {"corr", "lang"}
    assert len(mapper.gmap) == len(before)  # nothing pruned: rows still line up
    assert not torch.equal(mapper.gmap.features.detach(), before)
    assert not torch.equal(module.readout.proj.weight.detach(), w_before)  # W_proj is in the mapper's optimiser
    assert not torch.equal(module.gates.logits.detach(), g_before)  # and so are the scale gates


def test_summary_means_spreads_and_paired_differences():
    rows = [{"setting": n, "seed": sd, "miou": m, "fwiou": m, "acc": m, "psnr": 20.0 + sd}
            for n, sd, m in [("full", 0, 0.9), ("full", 1, 0.8), ("no_memory", 0, 0.7), ("no_memory", 1, 0.7)]]
    s = summarize(rows, ["full", "no_memory"])
    assert s["full"]["seeds"] == [0, 1]
    assert abs(s["full"]["miou"]["mean"] - 0.85) < 1e-12
    assert abs(s["full"]["miou"]["std"] - np.std([0.9, 0.8], ddof=1)) < 1e-12
    assert "delta_vs_full" not in s["full"]["miou"]
    d = s["no_memory"]["miou"]["delta_vs_full"]
    assert abs(d["mean"] + 0.15) < 1e-12 and abs(d["min"] + 0.2) < 1e-12 and abs(d["max"] + 0.1) < 1e-12
    assert s["no_memory"]["psnr"]["delta_vs_full"]["mean"] == 0.0


def test_cached_segmenter_runs_once():
    calls = []

    class Counting(GraphSegmenter):
        def __call__(self, image):
            calls.append(1)
            return super().__call__(image)

    seg = CachedSegmenter(Counting())
    img = np.zeros((20, 20, 3), dtype=np.uint8)
    img[5:15, 5:15] = 200
    a = seg(img)
    b = seg(img.copy())
    assert len(calls) == 1 and a[0] is b[0]


def test_bench_command_prints_one_json_object_per_setting(capsys):
    args = build_parser().parse_args(
        ["bench", "semantics", "--json", "--settings", "full", "no_memory", "no_scale_gate", "--frames", "5",
         "--width", "40", "--height", "30", "--n-objects", "3", "--kf-every", "2", "--iterations-per-keyframe", "2",
         "--final-iterations", "2", "--sample-pixels", "100", "--embed-dim", "20", "--seeds", "0", "1"])
    from omgs_engine.cli.bench_semantics import cmd_bench_semantics

    assert cmd_bench_semantics(args) == 0
    *rows, summary = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert [(r["seed"], r["setting"]) for r in rows] == [(s, n) for s in (0, 1) for n in ("full", "no_memory",
                                                                                          "no_scale_gate")]
    assert set(summary["summary"]) == {"full", "no_memory", "no_scale_gate"} and summary["seeds"] == [0, 1]
    for r in rows:
        assert {"setting", "miou", "fwiou", "acc", "psnr"} <= set(r)
        assert 0.0 <= r["miou"] <= 1.0 and 0.0 <= r["acc"] <= 1.0 and np.isfinite(r["psnr"])
    # floors on this fixed scene (deterministic; on 2026-12-19 the six rows reached mIoU 0.33-0.56, accuracy
    # 0.79-0.92, the same with 1 or 2 threads): a readout that stopped learning the classes falls below them
    for r in rows:
        assert r["miou"] >= 0.25 and r["acc"] >= 0.70, (r["seed"], r["setting"], r["miou"], r["acc"])
    assert rows[1]["memory_entries"] == 0 and rows[0]["memory_entries"] > 0
    for r in rows:  # feature cosines within / across GT instances, of F and (with gates) through each level's gate
        assert len(r["feat_sim_levels"]) == (0 if r["setting"] == "no_scale_gate" else 4)
        assert all(-1.0 <= v <= 1.0 for pair in r["feat_sim_levels"] for v in pair)
    assert set(summary["summary"]["full"]["feat_sim"]) == {"within", "across", "levels"}
    assert set(summary["summary"]["no_scale_gate"]["feat_sim"]) == {"within", "across"}
    for r in rows:  # point queries clicked on the objects' parts, scored against the part and the whole object
        assert r["point_clicks"] > 0 and 0.0 <= r["point_fine_iou"] <= 1.0 and 0.0 <= r["point_coarse_iou"] <= 1.0
    assert "point_fine_iou" in summary["summary"]["full"]


def test_bench_passes_the_scale_level_spacing_to_the_module():
    from omgs_engine.bench.semantics import CachedSegmenter, build_scene, fill_defaults, train_setting
    from omgs_engine.semantics.segmenters import GraphSegmenter

    args = build_parser().parse_args(["bench", "semantics", "--scale-level-spacing", "log"])
    assert args.scale_level_spacing == "log"
    fill_defaults(args)
    args.iterations_per_keyframe, args.final_iterations, args.sample_pixels = 1, 1, 50
    seq = build_scene(0, 3, 40, 30, 2)
    _, module, _, _ = train_setting("full", seq, [0, 2], CachedSegmenter(GraphSegmenter(min_area=0.01)), args)
    sizes = np.concatenate([k.sizes for k in module.keyframes.values()])
    assert module.cfg.scale_level_spacing == "log"
    assert np.allclose(module.levels, sizes.min() * (sizes.max() / sizes.min()) ** ((np.arange(4) + 0.5) / 4))


def test_bench_runs_the_depth_aware_segmenter_and_caches_by_image_and_depth(capsys):
    from omgs_engine.cli.bench_semantics import cmd_bench_semantics
    from omgs_engine.semantics.segmenters import DepthGraphSegmenter

    args = build_parser().parse_args(
        ["bench", "semantics", "--json", "--settings", "full", "--frames", "5", "--width", "40", "--height", "30",
         "--n-objects", "3", "--kf-every", "2", "--iterations-per-keyframe", "2", "--final-iterations", "2",
         "--sample-pixels", "100", "--embed-dim", "20", "--segmenter", "graph_depth", "--graph-colour",
         "chromaticity", "--n-stacked", "1"])
    assert cmd_bench_semantics(args) == 0
    row, summary = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert summary["segmenter"] == "graph_depth" and summary["graph_colour"] == "chromaticity"
    assert summary["scene"]["n_stacked"] == 1
    assert 0.0 <= row["miou"] <= 1.0
    # deterministic: 0.37 / 0.90 on 2026-12-20 with keyframes seeding only where the map does not explain them
    # (0.44 / 0.91 seeding everywhere; this 40x30 clip is too small to judge that: at 128x96 over 13 frames the two
    # give mIoU 0.941 and 0.935)
    assert row["miou"] >= 0.33 and row["acc"] >= 0.85
    seq = render_sequence(0, frames=3, width=40, height=30, n_objects=2)
    seg = CachedSegmenter(DepthGraphSegmenter(min_area=0.01))
    assert seg.uses_depth
    fr = seq[0]
    a = seg(fr.image, depth=fr.depth, intrinsics=fr.intrinsics)
    b = seg(fr.image, depth=fr.depth.copy(), intrinsics=fr.intrinsics)
    c = seg(fr.image, depth=np.zeros_like(fr.depth), intrinsics=fr.intrinsics)  # other depth: computed anew
    assert a[0] is b[0] and c[0] is not a[0]


def test_sweep_keyframe_is_a_frontend_like_pointmap():
    """Plane-sweep depth against the neighbouring keyframes with GT poses: where it has depth it agrees with the GT
    depth, the rest carries none; the keyframe is otherwise the frame's."""
    from omgs_engine.bench.semantics import sweep_keyframe

    seq = render_sequence(0, frames=13, width=128, height=96, n_objects=3)
    kfs = [0, 6, 12]
    kf = sweep_keyframe(seq, kfs, 1, 7, n_sparse=300)
    frame = seq[6]
    assert kf.id == 7 and kf.frame_index == frame.index and np.array_equal(kf.image, frame.image)
    assert np.allclose(kf.T_wc, frame.gt_T_wc)
    has = kf.confidence > 0
    assert 300 / (128 * 96) + 0.1 < has.mean() < 0.9  # the sweep adds depth, not everywhere (not the GT depth)
    z, gt = kf.points[..., 2][has], frame.depth[has]
    assert np.median(np.abs(z - gt) / gt) < 0.05
    assert np.all(kf.points[~has] == 0)


def test_bench_segmenter_depth_sweep(capsys, monkeypatch):
    import omgs_engine.bench.semantics as bench
    from omgs_engine.cli.bench_semantics import cmd_bench_semantics

    calls = []
    real = bench.sweep_keyframe
    monkeypatch.setattr(bench, "sweep_keyframe", lambda seq, kfs, k, kf_id: calls.append(k) or real(seq, kfs, k, kf_id))

    args = build_parser().parse_args(
        ["bench", "semantics", "--json", "--settings", "full", "no_memory", "--frames", "5", "--width", "40",
         "--height", "30", "--n-objects", "3", "--kf-every", "2", "--iterations-per-keyframe", "1",
         "--final-iterations", "1", "--sample-pixels", "100", "--embed-dim", "20", "--segmenter", "graph_depth",
         "--segmenter-depth", "sweep"])
    assert cmd_bench_semantics(args) == 0
    *rows, summary = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert summary["segmenter_depth"] == "sweep" and len(rows) == 2
    assert calls == [0, 1, 2]  # one pointmap per keyframe, shared by the two settings


def test_bench_set_overrides_every_setting_and_the_setting_wins():
    from omgs_engine.bench.semantics import DEFAULTS, CachedSegmenter, build_scene, fill_defaults, train_setting
    from omgs_engine.semantics.segmenters import GraphSegmenter

    args = build_parser().parse_args(["bench", "semantics", "--set", "semantics.scale_gates=false",
                                      "--set", "semantics.scale_mode=fine"])
    fill_defaults(args)
    args.iterations_per_keyframe, args.final_iterations, args.sample_pixels = 1, 1, 50
    seq = build_scene(0, 3, 40, 30, 2)
    seg = CachedSegmenter(GraphSegmenter(min_area=0.01))
    _, full, _, _ = train_setting("full", seq, [0, 2], seg, args)
    _, coarse, _, _ = train_setting("coarse_only", seq, [0, 2], seg, args)
    assert full.gates is None and coarse.gates is None  # the override reaches every setting
    assert full.cfg.scale_mode == "fine" and coarse.cfg.scale_mode == "coarse"  # the setting's own switch wins
    assert full.readout.temperature == DEFAULTS["readout_temperature"]
    bad = build_parser().parse_args(["bench", "semantics", "--set", "semantics.no_such_key=1"])
    fill_defaults(bad)
    with pytest.raises(ValueError):
        train_setting("full", seq, [0, 2], seg, bad)


def test_point_clicks_hit_the_middle_of_each_object_part():
    from omgs_engine.bench.semantics import point_clicks

    parts = np.full((20, 30), 8 * 0)  # floor (instance 0): never clicked
    parts[2:12, 2:12] = 8 * 6 + 1  # a box face, 100 px
    parts[2:12, 12:20] = 8 * 6 + 4  # its top, 80 px
    parts[15:18, 25:28] = 8 * 7  # 9 px: too small
    clicks = point_clicks(parts, min_pixels=30)
    assert sorted(p for _, _, p in clicks) == [49, 52]
    for x, y, pid in clicks:
        assert parts[y, x] == pid
    x, y, _ = next(c for c in clicks if c[2] == 49)
    assert 5 <= x <= 8 and 5 <= y <= 8  # the pixel farthest from the part's boundary
