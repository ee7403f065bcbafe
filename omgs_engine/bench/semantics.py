"""``omgs bench semantics``: oracle-encoder text queries on a synthetic scene, for the full model and each ablation.

A synthetic scene (``datasets.synthetic``) is mapped with GT poses and GT depth as the pointmap: every ``kf_every``-th
frame is a keyframe (Gaussians from its depth, masks from a CPU graph segmenter, region embeddings from the
evaluation-only :class:`~omgs_engine.eval.oracle.OracleEncoder`). The mapper optimises L_rgb + 0.05 L_corr +
0.05 L_lang. Then every class present in the scene's GT is a text prompt; on held-out frames (halfway between
keyframes, never trained on) the rendered features are read out through the memory bank, each pixel takes the prompt
of highest LERF relevancy, and the label map is scored against GT (mIoU, FWIoU, pixel accuracy over the summed
confusion matrix), with the PSNR of the rendered colour.

The oracle gives exact class embeddings for pure masks, so these numbers measure the 3D fusion (masks, lifting,
scales, contrastive loss, memory, read-out, queries), not open-vocabulary recognition. Masks are computed once per
keyframe and shared by every setting; everything is seeded. By default the oracle is CLIP-like (``DEFAULTS``): texts
in a cone of cosine 0.8 and region noise 0.1 at 10% of the image growing as 1/sqrt(area). The oracle's part-crop bias
(a crop showing a share f of its object pulled toward a fixed other class, fully at f <= 0.05) is available with
``--oracle-part-bias 1`` but off by default: with the graph segmenter ~90% of the masks are texture fragments of under
22% of their object, so one confuser direction per class outvotes every grouping (all settings fall to ~0.18 mIoU; see
``docs/notes/2026-12-19-semantic-ablations.md``). See :mod:`omgs_engine.eval.oracle`.

Resolution: 128 x 96 with the graph segmenter's smallest mask at 0.2% of the image (two cells of SAM's 32 x 32
prompt grid). At the earlier 96 x 72 / 0.4%, objects half hidden behind others (seed 1: chair, vase, plant at
10-50 pixels per keyframe) got no mask in any keyframe, hence no language target. Each row also reports the mean
cosine of rendered features between pixels of the same GT instance and of different instances (held-out views),
of F (what the language read-out decodes) and through each level's gate (``feat_sim_levels``, finest first: what
L_corr and point queries compare; empty without gates). ``--settings no_scale_gate`` (not in the default list) runs
the full model with the paper's plain Corr_f = <F_p1, F_p2> on one feature at every level, ``fixed_scale_gate`` with
the gates kept at their prior.

The bench's own configuration (``DEFAULTS``, since 2026-12-15): masks from ``graph_depth`` (superpixels joined into
surfaces and objects by the keyframe's depth) on rg chromaticity, read-out temperature 0.3; the server's defaults
are ``--segmenter graph --graph-colour lab --readout-temperature 1`` (the tables made before that date used them).
``--segmenter-depth sweep``: the segmenter and the mask sizes see a pointmap as the classical frontend makes it
(:func:`sweep_keyframe`) instead of the GT depth; the map keeps the GT depth. ``--n-stacked N``: small objects
standing on others. ``--segmenter gt_masks`` (evaluation only, :mod:`omgs_engine.eval.gt_masks`): SAM-like nested
masks from the scene's ground truth (faces, objects, an object with what stands on it) instead of a CPU stand-in, to
measure the pipeline as it would run on SAM's masks. The measured tables are in ``docs/notes/2026-12-19-semantic-ablations.md``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

SETTINGS: dict[str, dict] = {
    "full": {},
    "no_contrastive": {"use_contrastive": False},
    "no_regression": {"use_regression": False},
    "coarse_only": {"scale_mode": "coarse"},
    "fine_only": {"scale_mode": "fine"},
    "no_memory": {"use_memory": False},
}
# run only when named with --settings: the full model with the paper's plain Corr_f (no scale gates: one feature at
# every level), and with the gates fixed at their block prior (diagnostic)
EXTRA_SETTINGS: dict[str, dict] = {"no_scale_gate": {"scale_gates": False},
                                   "fixed_scale_gate": {"scale_gates": True, "scale_gate_learned": False}}
METRICS = ("miou", "fwiou", "acc", "psnr")
POINT_METRICS = ("point_fine_iou", "point_coarse_iou")  # when the dataset has part ids (the synthetic scenes)
# the CPU configuration (the other knobs are the config defaults); the oracle defaults are its CLIP-like region model.
# Segmenter and read-out: the bench's own (see the module docstring), not the server's defaults (graph, lab, T = 1)
DEFAULTS = {"frames": 48, "width": 128, "height": 96, "n_objects": 6, "n_stacked": 0, "kf_every": 6,
            "iterations_per_keyframe": 10, "final_iterations": 40, "lr_features": 0.01, "sample_pixels": 1000,
            "embed_dim": 32, "pixel_stride": 1, "min_mask_area": 0.002, "oracle_cone": 0.8, "oracle_noise": 0.1,
            "oracle_ref_area": 0.1, "oracle_part_bias": 0.0, "oracle_part_floor": 0.05,
            "segmenter": "graph_depth", "graph_colour": "chromaticity", "segmenter_depth": "gt",
            "readout_temperature": 0.3}
LABELS = {"full": "Ours (full)", "no_contrastive": "w/o contrastive loss", "no_regression": "w/o regression loss",
          "coarse_only": "only coarse scale", "fine_only": "only fine scale", "no_memory": "w/o memory",
          "no_scale_gate": "w/o scale gate", "fixed_scale_gate": "fixed scale gate"}


class CachedSegmenter:
    """Runs a segmenter once per distinct image (keyed by its bytes) so that all settings share the same masks."""

    def __init__(self, segmenter):
        self.inner = segmenter
        self.name = segmenter.name
        self.uses_depth = bool(getattr(segmenter, "uses_depth", False))
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, image: np.ndarray, **geometry):
        key = image.tobytes() + b"".join(v.tobytes() for _, v in sorted(geometry.items()) if isinstance(v, np.ndarray))
        if key not in self._cache:
            self._cache[key] = self.inner(image, **geometry)
        return self._cache[key]


def build_scene(seed: int, frames: int, width: int, height: int, n_objects: int, n_stacked: int = 0):
    from ..datasets.synthetic import render_sequence

    return render_sequence(seed, frames=frames, width=width, height=height, n_objects=n_objects, n_stacked=n_stacked)


def keyframe_of(frame, kf_id: int):
    from ..semantics.scales import backproject
    from ..tracking.base import Keyframe

    depth = frame.depth.astype(np.float32)
    pts = backproject(depth, frame.intrinsics).astype(np.float32)
    conf = (depth > 0).astype(np.float32)
    return Keyframe(kf_id, frame.index, frame.timestamp, frame.image, frame.intrinsics, frame.gt_T_wc, pts, conf)


def sweep_keyframe(seq, kf_indices: list[int], k: int, kf_id: int, n_sparse: int = 300):
    """The keyframe ``kf_indices[k]`` with a pointmap as the classical frontend makes one, for the segmenter and the
    mask sizes: plane-sweep depth (``tracking.classical.pointmap.dense_depth``, the frontend's checks) against the
    neighbouring keyframes with GT relative poses, merged with ``n_sparse`` GT-depth pixels standing in for the map's
    points (which also bound the sweep); pixels that fail the checks carry no depth."""
    from ..lie import inv_pose
    from ..tracking.base import Keyframe
    from ..tracking.classical.features import to_gray
    from ..tracking.classical.pointmap import build_pointmap, dense_depth

    frame = seq[kf_indices[k]]
    K = frame.intrinsics.K
    T_wk = np.asarray(frame.gt_T_wc, np.float64)
    nbrs = [(to_gray(seq[kf_indices[j]].image), inv_pose(np.asarray(seq[kf_indices[j]].gt_T_wc, np.float64)) @ T_wk)
            for j in (k - 1, k + 1) if 0 <= j < len(kf_indices)]
    gt = frame.depth
    ys, xs = np.nonzero(gt > 0)
    pick = np.random.default_rng(kf_indices[k]).choice(len(ys), size=min(n_sparse, len(ys)), replace=False)
    uv = np.stack([xs[pick], ys[pick]], 1).astype(np.float64)
    z = gt[ys[pick], xs[pick]].astype(np.float64)
    depth, conf = dense_depth(to_gray(frame.image), nbrs, K, z, downscale=1, planes=48, max_side=160)
    pts, conf = build_pointmap(depth, conf, uv, z, K)
    return Keyframe(kf_id, frame.index, frame.timestamp, frame.image, frame.intrinsics, frame.gt_T_wc, pts, conf)


def segmenter_keyframes(seq, kf_indices: list[int], args) -> list | None:
    """The keyframes the segmenter and the mask sizes see under ``--segmenter-depth``: None for ``gt`` (the mapped
    keyframes themselves), the :func:`sweep_keyframe` pointmaps for ``sweep``. Computed once per scene and shared by
    every setting."""
    if args.segmenter_depth != "sweep":
        return None
    return [sweep_keyframe(seq, kf_indices, k, k) for k in range(len(kf_indices))]


def train_setting(name: str, seq, kf_indices: list[int], segmenter, args, seg_keyframes: list | None = None):
    """Map the keyframes under one setting. Returns (mapper, module, prompts, class ids of the prompts).
    ``seg_keyframes`` (from :func:`segmenter_keyframes`): what the segmenter sees instead of the GT keyframes."""
    from ..config import OmgsConfig, apply_overrides
    from ..eval.oracle import OracleEncoder
    from ..mapping.mapper import Mapper
    from ..semantics.module import SemanticModule

    torch.manual_seed(args.seed)
    w, h = seq.intrinsics.width, seq.intrinsics.height
    cfg = OmgsConfig().merged({
        "mapping": {"map_resolution": max(w, h), "iterations_per_keyframe": args.iterations_per_keyframe,
                    "final_iterations": args.final_iterations, "lr_features": args.lr_features,
                    "exposure_compensation": False, "renderer": "torch", "device": "cpu",
                    "pixel_stride": args.pixel_stride},
        "semantics": {"sample_pixels": args.sample_pixels,
                      **({} if getattr(args, "head_lr", None) is None else {"head_lr": args.head_lr}),
                      "readout_temperature": args.readout_temperature,
                      **({} if getattr(args, "scale_level_spacing", None) is None
                         else {"scale_level_spacing": args.scale_level_spacing})},
    })
    # --set overrides for every setting, then the setting's own switches on top
    cfg = apply_overrides(cfg, getattr(args, "overrides", None) or []).merged(
        {"semantics": {**SETTINGS, **EXTRA_SETTINGS}[name]})
    present = sorted({int(c) for i in kf_indices for c in np.unique(seq[i].labels) if c >= 0})
    prompts = [seq.class_names[c] for c in present]
    encoder = OracleEncoder(seq.class_names, dim=args.embed_dim, seed=args.seed, cone=args.oracle_cone,
                            noise=args.oracle_noise, noise_ref_area=args.oracle_ref_area,
                            part_bias=args.oracle_part_bias, part_floor=args.oracle_part_floor)
    module = SemanticModule(cfg.semantics, segmenter=segmenter, encoder=encoder, encoder_reason="oracle",
                            seed=args.seed)
    # new Gaussians get small random features from the map itself (zero would be a fixed point of L_corr)
    mapper = Mapper(cfg.mapping, device="cpu", feature_dim=cfg.semantics.feature_dim, seed=args.seed)
    mapper.add_loss(module)
    for kf_id, i in enumerate(kf_indices):
        frame = seq[i]
        kf = keyframe_of(frame, kf_id)
        mapper.add_keyframe(kf)
        # with seg_keyframes the segmenter and the mask sizes see a frontend-like pointmap; the map keeps the GT depth
        module.add_keyframe_from(kf if seg_keyframes is None else seg_keyframes[kf_id], labels=frame.labels,
                                 instances=frame.instances)
        mapper.optimize()
    mapper.final_refine()
    return mapper, module, prompts, present


def evaluate(mapper, module, seq, eval_indices: list[int], prompts: list[str], present: list[int]) -> dict:
    """Text-query label maps on the held-out views, scored against GT (summed confusion matrix), and colour PSNR."""
    from ..eval.segmentation import confusion_matrix, segmentation_report
    from ..mapping.losses import psnr

    c = len(seq.class_names)
    cm = np.zeros((c, c + 1), dtype=np.int64)
    point_fine: list[float] = []
    point_coarse: list[float] = []
    psnrs, within, across = [], [], []
    levels = 0 if module.gates is None else module.gates.num_levels
    lvl_within, lvl_across = [[] for _ in range(levels)], [[] for _ in range(levels)]
    gen = np.random.default_rng(0)
    lut = np.array(present, dtype=np.int64)
    with torch.no_grad():
        for i in eval_indices:
            frame = seq[i]
            out = mapper.gmap.render(frame.gt_T_wc, frame.intrinsics, features=True)
            pred_idx = module.text_labels(out.feature, prompts).cpu().numpy()
            pred = lut[pred_idx]
            pred[out.alpha.cpu().numpy() < 0.5] = -1  # empty space answers nothing
            cm += confusion_matrix(frame.labels, pred, c)
            # does the contrastive loss reach the features? cosine of rendered features within vs across GT objects
            inst = frame.instances.reshape(-1)
            pix = gen.choice(np.nonzero(inst >= 0)[0], size=min(1500, int((inst >= 0).sum())), replace=False)
            raw = out.feature.reshape(-1, out.feature.shape[-1])[torch.from_numpy(pix)]
            same = inst[pix][:, None] == inst[pix][None, :]
            off = ~np.eye(len(pix), dtype=bool)
            for k, (w_list, a_list) in enumerate([(within, across), *zip(lvl_within, lvl_across)]):
                f = torch.nn.functional.normalize(raw if k == 0 else module.gated(raw, k - 1), dim=-1)
                sim = (f @ f.T).numpy()
                w_list.append(float(sim[same & off].mean()))
                a_list.append(float(sim[~same].mean()))
            target = torch.as_tensor(frame.image).float() / 255.0
            psnrs.append(psnr(out.color.clamp(0, 1), target))
            view = seq.view(i) if hasattr(seq, "view") else None
            if view is not None and view.parts is not None:
                point_scores(mapper, module, out, view, point_fine, point_coarse)
    rep = segmentation_report(cm, seq.class_names)
    return {"miou": rep["miou"], "fwiou": rep["fwiou"], "acc": rep["pixel_accuracy"], "psnr": float(np.mean(psnrs)),
            "feat_sim_within": float(np.mean(within)), "feat_sim_across": float(np.mean(across)),
            # the same through each level's gate g_s (0 = finest), as L_corr and point queries compare features
            "feat_sim_levels": [[round(float(np.mean(a)), 4), round(float(np.mean(b)), 4)]
                                for a, b in zip(lvl_within, lvl_across)],
            "per_class_iou": {seq.class_names[k]: rep["per_class_iou"][seq.class_names[k]] for k in present},
            # point queries (no language) clicked on object parts: the finest level against the part, the
            # coarsest against the whole object (mean IoU over the clicks)
            "point_fine_iou": float(np.mean(point_fine)) if point_fine else None,
            "point_coarse_iou": float(np.mean(point_coarse)) if point_coarse else None,
            "point_clicks": len(point_fine)}


MIN_PART_PIXELS = 30  # a part is clicked when it shows at least this many pixels


def point_clicks(parts: np.ndarray, min_pixels: int = MIN_PART_PIXELS) -> list[tuple[int, int, int]]:
    """One click per object part (not the room's surfaces; ``parts`` as ``RenderedView.parts``) with at least
    ``min_pixels`` pixels: (x, y, part id) at the part's pixel farthest from its boundary."""
    from scipy.ndimage import distance_transform_edt

    from ..datasets.synthetic import FIRST_OBJECT_ID, PART_STRIDE

    out = []
    for pid in np.unique(parts):
        if pid // PART_STRIDE < FIRST_OBJECT_ID:
            continue
        m = parts == pid
        if m.sum() < min_pixels:
            continue
        y, x = np.unravel_index(int(np.argmax(distance_transform_edt(np.pad(m, 1))[1:-1, 1:-1])), m.shape)
        out.append((int(x), int(y), int(pid)))
    return out


def point_scores(mapper, module, out, view, fine: list[float], coarse: list[float]) -> None:
    """Point queries at the finest and the coarsest level from each click of :func:`point_clicks` on a rendered
    view: IoU of the 2D mask with the clicked part (finest) and with its whole object (coarsest), appended."""
    from ..datasets.synthetic import PART_STRIDE

    alpha = out.alpha.cpu().numpy()
    top = module.cfg.scale_levels - 1
    feats, means = mapper.gmap.features.detach(), mapper.gmap.means.detach()
    for x, y, pid in point_clicks(view.parts):
        if alpha[y, x] < 0.5:
            continue
        whole = view.instances == pid // PART_STRIDE
        for level, target, sink in ((0, view.parts == pid, fine), (top, whole, coarse)):
            _, mask = module.point_selection(out.feature, x, y, level, feats, means)
            m = mask.cpu().numpy()
            sink.append(float((m & target).sum() / max((m | target).sum(), 1)))


def run_setting(name: str, seq, kf_indices: list[int], eval_indices: list[int], segmenter, args,
                seg_keyframes: list | None = None) -> dict:
    t0 = time.perf_counter()
    mapper, module, prompts, present = train_setting(name, seq, kf_indices, segmenter, args, seg_keyframes)
    train_s = time.perf_counter() - t0
    ev = evaluate(mapper, module, seq, eval_indices, prompts, present)
    per_class = ev.pop("per_class_iou")
    return {"setting": name, **ev, "gaussians": len(mapper.gmap), "memory_entries": len(module.bank),
            "keyframes": len(kf_indices), "eval_views": len(eval_indices), "prompts": len(prompts),
            "seconds": round(time.perf_counter() - t0, 1), "train_seconds": round(train_s, 1),
            "per_class_iou": per_class}


def summarize(rows: list[dict], names: list[str]) -> dict:
    """Per setting over seeds: mean and sample std of each metric, and the paired difference to the full model
    (same seed, same scene, same masks and oracle draws) with its mean, std and min..max over seeds."""
    out: dict = {}
    seeds = sorted({r["seed"] for r in rows})
    by = {(r["setting"], r["seed"]): r for r in rows}
    for name in names:
        rs = [by[(name, s)] for s in seeds if (name, s) in by]
        entry: dict = {"seeds": [r["seed"] for r in rs]}
        for m in METRICS + POINT_METRICS:
            if not rs or any(r.get(m) is None for r in rs):
                continue
            v = np.array([r[m] for r in rs], dtype=np.float64)
            entry[m] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0}
            if name != "full" and all(("full", r["seed"]) in by for r in rs):
                d = v - np.array([by[("full", r["seed"])][m] for r in rs])
                entry[m]["delta_vs_full"] = {"mean": float(d.mean()), "std": float(d.std(ddof=1)) if len(d) > 1
                                             else 0.0, "min": float(d.min()), "max": float(d.max())}
        if rs and all("feat_sim_within" in r for r in rs):  # mean over seeds of the feature cosines
            entry["feat_sim"] = {"within": float(np.mean([r["feat_sim_within"] for r in rs])),
                                 "across": float(np.mean([r["feat_sim_across"] for r in rs]))}
            if all(r.get("feat_sim_levels") for r in rs):
                entry["feat_sim"]["levels"] = np.mean([r["feat_sim_levels"] for r in rs], axis=0).round(4).tolist()
        out[name] = entry
    return out


def print_summary(summary: dict) -> None:
    print("\nmean +- std over seeds; d(mIoU) = setting - full on the same seed: mean +- std [min, max]")
    print(f"{'setting':<22} {'mIoU':>15} {'FWIoU':>15} {'Acc':>15} {'PSNR':>14}  d(mIoU)")
    for name, e in summary.items():
        cells = [f"{e[m]['mean']:.3f} +- {e[m]['std']:.3f}" for m in ("miou", "fwiou", "acc")]
        cells.append(f"{e['psnr']['mean']:.2f} +- {e['psnr']['std']:.2f}")
        d = e["miou"].get("delta_vs_full")
        dd = "" if d is None else f"{d['mean']:+.3f} +- {d['std']:.3f} [{d['min']:+.3f}, {d['max']:+.3f}]"
        pt = "".join(f"  {m.split('_')[1]} point IoU {e[m]['mean']:.3f}" for m in POINT_METRICS if m in e)
        print(f"{LABELS[name]:<22} {cells[0]:>15} {cells[1]:>15} {cells[2]:>15} {cells[3]:>14}  {dd}{pt}")


def fill_defaults(args: argparse.Namespace) -> argparse.Namespace:
    """Set every option the command line left unset (None) to its value in ``DEFAULTS`` (in place; returned)."""
    for k, v in DEFAULTS.items():
        if getattr(args, k, None) is None:
            setattr(args, k, v)
    return args
