"""``omgs bench semantics``: oracle-encoder text queries on a synthetic scene, for the full model and each ablation.

A synthetic scene (``datasets.synthetic``) is mapped with GT poses and GT depth as the pointmap: every ``kf_every``-th
frame is a keyframe (Gaussians from its depth, masks from the CPU graph segmenter, region embeddings from the
evaluation-only :class:`~omgs_engine.eval.oracle.OracleEncoder`). The mapper optimises L_rgb + 0.05 L_corr +
0.05 L_lang. Then every class present in the scene's GT is a text prompt; on held-out frames (halfway between
keyframes, never trained on) the rendered features are read out through the memory bank, each pixel takes the prompt
of highest LERF relevancy, and the label map is scored against GT (mIoU, FWIoU, pixel accuracy over the summed
confusion matrix), with the PSNR of the rendered colour.

The oracle gives exact class embeddings for pure masks, so these numbers measure the 3D fusion (masks, lifting,
scales, contrastive loss, memory, read-out, queries), not open-vocabulary recognition. Masks are computed once per
keyframe and shared by every setting; everything is seeded.
"""

from __future__ import annotations

import argparse
import json
import sys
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
LABELS = {"full": "Ours (full)", "no_contrastive": "w/o contrastive loss", "no_regression": "w/o regression loss",
          "coarse_only": "only coarse scale", "fine_only": "only fine scale", "no_memory": "w/o memory"}


class CachedSegmenter:
    """Runs a segmenter once per distinct image (keyed by its bytes) so that all settings share the same masks."""

    def __init__(self, segmenter):
        self.inner = segmenter
        self.name = segmenter.name
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, image: np.ndarray):
        key = image.tobytes()
        if key not in self._cache:
            self._cache[key] = self.inner(image)
        return self._cache[key]


def seed_features(gmap, generator: torch.Generator, std: float = 0.1) -> int:
    """Give Gaussians whose semantic feature is exactly zero a small random one (returns how many).

    Zero features are a fixed point of the contrastive loss (its gradient <F_p2> vanishes), so a map whose new
    Gaussians start at zero needs this symmetry break when the language loss is off.
    """
    with torch.no_grad():
        f = gmap.features
        zero = f.abs().sum(dim=1) == 0
        k = int(zero.sum())
        if k:
            f[zero] = (torch.randn(k, f.shape[1], generator=generator) * std).to(f)
    return k


def build_scene(seed: int, frames: int, width: int, height: int, n_objects: int):
    from ..datasets.synthetic import render_sequence

    return render_sequence(seed, frames=frames, width=width, height=height, n_objects=n_objects)


def keyframe_of(frame, kf_id: int):
    from ..semantics.scales import backproject
    from ..tracking.base import Keyframe

    depth = frame.depth.astype(np.float32)
    pts = backproject(depth, frame.intrinsics).astype(np.float32)
    conf = (depth > 0).astype(np.float32)
    return Keyframe(kf_id, frame.index, frame.timestamp, frame.image, frame.intrinsics, frame.gt_T_wc, pts, conf)


def run_setting(name: str, seq, kf_indices: list[int], eval_indices: list[int], segmenter, args) -> dict:
    from ..config import OmgsConfig
    from ..eval.oracle import OracleEncoder
    from ..eval.segmentation import confusion_matrix, segmentation_report
    from ..mapping.losses import psnr
    from ..mapping.mapper import Mapper
    from ..semantics.module import SemanticModule

    t0 = time.perf_counter()
    torch.manual_seed(args.seed)
    w, h = seq.intrinsics.width, seq.intrinsics.height
    cfg = OmgsConfig().merged({
        "mapping": {"map_resolution": max(w, h), "iterations_per_keyframe": args.iterations_per_keyframe,
                    "final_iterations": args.final_iterations, "lr_features": args.lr_features,
                    "exposure_compensation": False, "renderer": "torch", "device": "cpu",
                    "pixel_stride": args.pixel_stride},
        "semantics": {"sample_pixels": args.sample_pixels, **SETTINGS[name]},
    })
    present = sorted({int(c) for i in kf_indices for c in np.unique(seq[i].labels) if c >= 0})
    prompts = [seq.class_names[c] for c in present]
    encoder = OracleEncoder(seq.class_names, dim=args.embed_dim, seed=args.seed, cone=args.oracle_cone,
                            noise=args.oracle_noise)
    module = SemanticModule(cfg.semantics, segmenter=segmenter, encoder=encoder, encoder_reason="oracle",
                            seed=args.seed)
    mapper = Mapper(cfg.mapping, device="cpu", feature_dim=cfg.semantics.feature_dim, seed=args.seed)
    mapper.add_loss(module)
    gen = torch.Generator().manual_seed(args.seed)
    for kf_id, i in enumerate(kf_indices):
        frame = seq[i]
        kf = keyframe_of(frame, kf_id)
        mapper.add_keyframe(kf)
        seed_features(mapper.gmap, gen)
        module.add_keyframe_from(kf, labels=frame.labels)
        mapper.optimize()
    mapper.final_refine()
    train_s = time.perf_counter() - t0

    c = len(seq.class_names)
    cm = np.zeros((c, c + 1), dtype=np.int64)
    psnrs = []
    lut = np.array(present, dtype=np.int64)
    with torch.no_grad():
        for i in eval_indices:
            frame = seq[i]
            out = mapper.gmap.render(frame.gt_T_wc, frame.intrinsics, features=True)
            pred_idx = module.text_labels(out.feature, prompts).cpu().numpy()
            pred = lut[pred_idx]
            pred[out.alpha.cpu().numpy() < 0.5] = -1  # empty space answers nothing
            cm += confusion_matrix(frame.labels, pred, c)
            target = torch.as_tensor(frame.image).float() / 255.0
            psnrs.append(psnr(out.color.clamp(0, 1), target))
    rep = segmentation_report(cm, seq.class_names)
    return {"setting": name, "miou": rep["miou"], "fwiou": rep["fwiou"], "acc": rep["pixel_accuracy"],
            "psnr": float(np.mean(psnrs)), "gaussians": len(mapper.gmap), "memory_entries": len(module.bank),
            "keyframes": len(kf_indices), "eval_views": len(eval_indices), "prompts": len(prompts),
            "seconds": round(time.perf_counter() - t0, 1), "train_seconds": round(train_s, 1),
            "per_class_iou": {seq.class_names[c]: rep["per_class_iou"][seq.class_names[c]] for c in present}}


def cmd_bench_semantics(args: argparse.Namespace) -> int:
    from ..semantics.segmenters import GraphSegmenter

    defaults = {"frames": 48, "width": 96, "height": 72, "n_objects": 6, "kf_every": 6, "iterations_per_keyframe": 10,
                "final_iterations": 40, "lr_features": 0.01, "sample_pixels": 1000, "embed_dim": 32,
                "pixel_stride": 1, "oracle_cone": 0.0, "oracle_noise": 0.0}
    for k, v in defaults.items():
        if getattr(args, k, None) is None:
            setattr(args, k, v)
    names = args.settings or list(SETTINGS)
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        print(f"unknown settings {unknown}; choose from {list(SETTINGS)}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    seq = build_scene(args.seed, args.frames, args.width, args.height, args.n_objects)
    kf_indices = list(range(0, len(seq), args.kf_every))
    eval_indices = [i + args.kf_every // 2 for i in kf_indices if i + args.kf_every // 2 < len(seq)]
    segmenter = CachedSegmenter(GraphSegmenter())
    rows = []
    for name in names:
        row = run_setting(name, seq, kf_indices, eval_indices, segmenter, args)
        rows.append(row)
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(f"{LABELS[name]:<22} mIoU {row['miou']:.3f}  FWIoU {row['fwiou']:.3f}  Acc {row['acc']:.3f}  "
                  f"PSNR {row['psnr']:.2f}  ({row['seconds']:.0f} s, {row['gaussians']} Gaussians, "
                  f"{row['memory_entries']} memory entries)", flush=True)
    return 0
