"""``omgs bench semantics``: oracle-encoder text queries on a synthetic scene, the full model and its ablations
(:mod:`omgs_engine.bench.semantics`)."""

from __future__ import annotations

import argparse
import json
import sys
import time

from ..choices import GraphColour, ScaleLevelSpacing, Segmenter, names

# the config's segmenters that need no weights, and the evaluation-only GT masks
BENCH_SEGMENTERS = (*(s for s in names(Segmenter) if s != "sam"), "gt_masks")


def add_parser(bsub) -> None:
    p = bsub.add_parser("semantics", help="oracle-encoder text queries on a synthetic scene, full model + ablations")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="several seeds (scene, map and oracle draws): mean +- std and paired differences to the full "
                   "model")
    p.add_argument("--settings", nargs="+", default=None,
                   help="subset of settings to run (default: full and the five ablations; no_scale_gate, the full "
                   "model with one feature at every scale level, and fixed_scale_gate, gates kept at their prior, "
                   "run only when named)")
    p.add_argument("--segmenter", choices=BENCH_SEGMENTERS, default=None,
                   help="mask generator (default graph_depth: superpixels joined by the keyframe's depth; graph: the "
                   "server's default, colour only; gt_masks: evaluation only, SAM-like parts / objects / groups from "
                   "the scene's ground truth, see omgs_engine/eval/gt_masks.py)")
    p.add_argument("--segmenter-depth", dest="segmenter_depth", choices=["gt", "sweep"], default=None,
                   help="depth the segmenter and the mask sizes see (sweep: plane-sweep pointmaps as the classical "
                   "frontend makes them, from the neighbouring keyframes with GT poses; the map keeps GT depth)")
    p.add_argument("--graph-colour", dest="graph_colour", choices=names(GraphColour), default=None,
                   help="colour the graph segmenters work on (default chromaticity: invariant to shading and to a "
                   "texture's lightness; lab: the server's default)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--frames", type=int, default=None,
                   help="synthetic frames (default 48; the other defaults are listed in omgs_engine/bench/semantics.py)")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--n-objects", dest="n_objects", type=int, default=None)
    p.add_argument("--n-stacked", dest="n_stacked", type=int, default=None,
                   help="small objects standing on others (tables, cabinets, sofas, stools)")
    p.add_argument("--kf-every", dest="kf_every", type=int, default=None, help="a keyframe every N frames")
    p.add_argument("--iterations-per-keyframe", dest="iterations_per_keyframe", type=int, default=None)
    p.add_argument("--final-iterations", dest="final_iterations", type=int, default=None)
    p.add_argument("--lr-features", dest="lr_features", type=float, default=None)
    p.add_argument("--sample-pixels", dest="sample_pixels", type=int, default=None, help="|P|")
    p.add_argument("--pixel-stride", dest="pixel_stride", type=int, default=None, help="one Gaussian per N x N pixels")
    p.add_argument("--embed-dim", dest="embed_dim", type=int, default=None, help="oracle embedding dimension D")
    p.add_argument("--oracle-cone", dest="oracle_cone", type=float, default=None,
                   help="pairwise cosine of the oracle's text vectors (CLIP-like cone; default 0.8; 0 = orthonormal)")
    p.add_argument("--oracle-noise", dest="oracle_noise", type=float, default=None,
                   help="region-embedding noise of the oracle at --oracle-ref-area (default 0.1; 0 = exact)")
    p.add_argument("--oracle-ref-area", dest="oracle_ref_area", type=float, default=None,
                   help="mask area (fraction of the image) where the noise is --oracle-noise; it grows as "
                   "1/sqrt(area) below (default 0.1; 0 = the same noise for every mask)")
    p.add_argument("--oracle-part-bias", dest="oracle_part_bias", type=float, default=None,
                   help="weight of the oracle's part-crop bias for fragments of --oracle-part-floor or less of their "
                   "object: a model of CLIP reading a part crop as another class (default 0 = off; 1 = full)")
    p.add_argument("--oracle-part-floor", dest="oracle_part_floor", type=float, default=None,
                   help="share of an object's visible area at and below which a crop gets the full part bias "
                   "(default 0.05; the weight falls linearly in log(share) to 0 at the whole object)")
    p.add_argument("--min-mask-area", dest="min_mask_area", type=float, default=None,
                   help="the graph segmenter's smallest mask, as a fraction of the image (default 0.002, two cells "
                   "of SAM's 32 x 32 prompt grid; at one cell the 400-mask cap drops whole-object masks)")
    p.add_argument("--head-lr", dest="head_lr", type=float, default=None, help="Adam lr of W_proj (config default)")
    p.add_argument("--readout-temperature", dest="readout_temperature", type=float, default=None,
                   help="T of the memory read-out softmax((W_proj F) M^T / T) (default 0.3; the server's config "
                   "default is 1, the paper's form)")
    p.add_argument("--scale-level-spacing", dest="scale_level_spacing", choices=names(ScaleLevelSpacing), default=None,
                   help="where the S scale levels sit (semantics.scale_level_spacing; default: the config's)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0 = torch's default)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for every setting, e.g. --set semantics.feature_dim=8 (repeatable; "
                   "each setting's own switches apply on top)")
    p.set_defaults(_handler=cmd_bench_semantics)


def cmd_bench_semantics(args: argparse.Namespace) -> int:
    import torch

    from ..bench.semantics import (
        EXTRA_SETTINGS,
        LABELS,
        SETTINGS,
        CachedSegmenter,
        build_scene,
        fill_defaults,
        print_summary,
        run_setting,
        segmenter_keyframes,
        summarize,
    )
    from ..eval.gt_masks import GtMaskSegmenter
    from ..semantics.segmenters import GRAPH_SEGMENTERS

    fill_defaults(args)
    names = args.settings or list(SETTINGS)
    unknown = [n for n in names if n not in SETTINGS and n not in EXTRA_SETTINGS]
    if unknown:
        print(f"unknown settings {unknown}; choose from {list(SETTINGS) + list(EXTRA_SETTINGS)}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    seeds = list(getattr(args, "seeds", None) or [args.seed])
    t_all = time.perf_counter()
    rows = []
    for seed in seeds:
        args.seed = seed
        seq = build_scene(seed, args.frames, args.width, args.height, args.n_objects, args.n_stacked)
        kf_indices = list(range(0, len(seq), args.kf_every))
        eval_indices = [i + args.kf_every // 2 for i in kf_indices if i + args.kf_every // 2 < len(seq)]
        if args.segmenter == "gt_masks":  # evaluation only: SAM-like nested masks from the scene's ground truth
            segmenter = CachedSegmenter(GtMaskSegmenter(seq, min_area=args.min_mask_area))
        else:
            segmenter = CachedSegmenter(GRAPH_SEGMENTERS[args.segmenter](min_area=args.min_mask_area,
                                                                         colour=args.graph_colour))
        seg_keyframes = segmenter_keyframes(seq, kf_indices, args)
        for name in names:
            row = {"seed": seed, **run_setting(name, seq, kf_indices, eval_indices, segmenter, args, seg_keyframes)}
            rows.append(row)
            if args.json:
                print(json.dumps(row), flush=True)
            else:
                print(f"seed {seed}  {LABELS[name]:<22} mIoU {row['miou']:.3f}  FWIoU {row['fwiou']:.3f}  "
                      f"Acc {row['acc']:.3f}  PSNR {row['psnr']:.2f}  feature cos within / across objects "
                      f"{row['feat_sim_within']:.2f} / {row['feat_sim_across']:.2f}  point IoU fine / coarse "
                      f"{_fmt(row['point_fine_iou'])} / {_fmt(row['point_coarse_iou'])}  ({row['seconds']:.0f} s, "
                      f"{row['gaussians']} Gaussians, {row['memory_entries']} memory entries)", flush=True)
    summary = summarize(rows, names)
    wall = round(time.perf_counter() - t_all, 1)
    if args.json:
        print(json.dumps({"summary": summary, "seeds": seeds, "wall_seconds": wall,
                          "oracle": {"cone": args.oracle_cone, "noise": args.oracle_noise,
                                     "ref_area": args.oracle_ref_area, "part_bias": args.oracle_part_bias,
                                     "part_floor": args.oracle_part_floor},
                          "scene": {"width": args.width, "height": args.height, "min_mask_area": args.min_mask_area,
                                    "n_objects": args.n_objects, "n_stacked": args.n_stacked},
                          "segmenter": args.segmenter,
                          "graph_colour": None if args.segmenter == "gt_masks" else args.graph_colour,
                          "segmenter_depth": args.segmenter_depth, "readout_temperature": args.readout_temperature,
                          "scale_level_spacing": getattr(args, "scale_level_spacing", None) or "config default",
                          "overrides": list(getattr(args, "overrides", None) or [])}),
              flush=True)
    else:
        print_summary(summary)
        print(f"({len(seeds)} seeds x {len(names)} settings, {wall:.0f} s wall)")
    return 0


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"
