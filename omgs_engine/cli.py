"""``omgs``: the engine's command line (offline runs, evaluation, synthetic data, weights, benchmarks).

Each sub-command's work lives in its own module; this file only parses arguments and dispatches (imports are lazy so
``omgs --help`` stays fast).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .choices import Align, Frontend, GraphColour, Renderer, ScaleLevelSpacing, Segmenter, names

# bench semantics: the config's segmenters that need no weights, and the evaluation-only GT masks
BENCH_SEGMENTERS = (*(s for s in names(Segmenter) if s != "sam"), "gt_masks")


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML config file (defaults: the paper's values on CPU backends)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. --set mapping.final_iterations=100 (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="omgs", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run the whole system offline on a dataset")
    p.add_argument("--data", required=True,
                   help="tum:PATH | 7scenes:PATH | replica:PATH | scannet:PATH | video:FILE | images:DIR | synthetic:SEED")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    p.add_argument("--size", default=None, help="tracking resolution WxH (default: config)")
    p.add_argument("--no-progress", action="store_true")
    _add_config_args(p)
    p.set_defaults(_handler="omgs_engine.run:cmd_run")

    p = sub.add_parser("eval", help="evaluate a trajectory (and renders / labels) against ground truth")
    p.add_argument("--gt", required=True, help="ground-truth trajectory (TUM format) or a dataset spec such as tum:PATH")
    p.add_argument("--est", required=True, help="estimated trajectory (TUM format)")
    p.add_argument("--align", choices=names(Align), default="sim3")
    p.add_argument("--max-dt", type=float, default=0.02, help="timestamp association tolerance, seconds")
    p.add_argument("--renders", default=None, help="folder of rendered PNGs named like the GT rgb files")
    p.add_argument("--labels", default=None, help="folder of predicted label PNGs (for mIoU)")
    p.add_argument("--out", default=None, help="folder for report.json and trajectory.png")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(_handler="omgs_engine.eval.cli:cmd_eval")

    p = sub.add_parser("synth", help="write a procedural synthetic scene with exact ground truth (TUM layout)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--size", default="320x240", help="WxH")
    p.add_argument("--objects", type=int, default=6)
    p.add_argument("--stacked", type=int, default=0,
                   help="small objects standing on the tables, cabinets, sofas and stools (at most one each)")
    p.add_argument("--supersample", type=int, default=1, help="odd rays per pixel side for antialiased RGB")
    p.add_argument("--out", required=True)
    p.set_defaults(_handler="omgs_engine.datasets.synthetic:cmd_synth")

    p = sub.add_parser("weights", help="list model weights omgs can use, or fetch one (needs internet)")
    wsub = p.add_subparsers(dest="weights_command")
    p.add_argument("--weights-dir", default=None, help="weights folder (default: config weights_dir / OMGS_WEIGHTS_DIR)")
    p.add_argument("--json", action="store_true")
    pf = wsub.add_parser("fetch", help="download one model from its official location, sha256-checked, resumable")
    pf.add_argument("name")
    pf.add_argument("--url", default=None, help="override the download URL (mirrors)")
    pf.add_argument("--sha256", default=None, help="override the expected sha256")
    pf.add_argument("--no-verify", action="store_true",
                    help="for files with no public hash: download unchecked and print the sha256")
    pf.add_argument("--weights-dir", dest="weights_dir_fetch", default=None)
    p.set_defaults(_handler="omgs_engine.weights:cmd_weights")

    p = sub.add_parser("config", help="print the default configuration (or a loaded one) as YAML")
    _add_config_args(p)
    p.set_defaults(_handler="omgs_engine.cli:cmd_config")

    bench = sub.add_parser("bench", help="benchmarks (print numbers, assert nothing)")
    bsub = bench.add_subparsers(dest="bench_command", required=True)

    p = bsub.add_parser("render", help="splatter forward/backward time and memory")
    p.add_argument("--gaussians", type=int, nargs="+", default=[5000, 20000, 50000])
    p.add_argument("--size", nargs="+", default=["160x120", "320x240"], help="WxH (several allowed)")
    p.add_argument("--feature-dim", type=int, default=16)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--backend", choices=names(Renderer), default="auto")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch's default)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(_handler="omgs_engine.bench.render:cmd_bench_render")

    p = bsub.add_parser("track", help="tracking only: fps and ATE")
    p.add_argument("--data", required=True)
    p.add_argument("--frontend", choices=names(Frontend), default="classical")
    p.add_argument("--size", default=None, help="tracking resolution WxH (default: the data's own, at most 640 px on the long "
                   "side; 640x480 for TUM)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--json", action="store_true")
    _add_config_args(p)
    p.set_defaults(_handler="omgs_engine.bench.track:cmd_bench_track")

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
    p.set_defaults(_handler="omgs_engine.bench.semantics:cmd_bench_semantics")

    return parser


def cmd_config(args: argparse.Namespace) -> int:
    import yaml

    from .config import load_config

    cfg = load_config(args.config, args.overrides)
    sys.stdout.write(yaml.safe_dump(cfg.model_dump(), sort_keys=False))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .allocator import tune_allocator

    tune_allocator()
    module_name, func_name = args._handler.split(":")
    handler = getattr(importlib.import_module(module_name), func_name)
    try:
        return int(handler(args) or 0)
    except (FileNotFoundError, ValueError) as exc:  # user errors: one clear line, no traceback
        print(f"omgs {args.command}: error: {_user_message(exc)}", file=sys.stderr)
        return 2


def _user_message(exc: Exception) -> str:
    """The error as a user reads it: a config's validation error as ``key: problem`` (see validation_problems)."""
    from .config import validation_problems

    problems = validation_problems(exc)
    return str(exc) if problems is None else f"invalid configuration: {problems}"


if __name__ == "__main__":
    sys.exit(main())
