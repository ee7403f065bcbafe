"""``omgs run`` end to end on a short synthetic sequence: its outputs, and the open-set segmentation of the held-out
views by text prompts (a tiny random CLIP through the real loader: the numbers are meaningless, the path is real)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from omgs_engine.cli import main
from omgs_engine.config import OmgsConfig
from omgs_engine.datasets import open_dataset
from omgs_engine.datasets.io import read_label_png
from omgs_engine.eval.report import image_metrics, label_metrics
from omgs_engine.run import heldout_segmentation, run_offline
from omgs_engine.system import SlamSystem, TextQueryUnavailable

DATA = "synthetic:0?frames=30&size=160x120"
FAST = {"mapping": {"iterations_per_keyframe": 5, "final_iterations": 10}, "system": {"heldout_every": 4},
        "semantics": {"sample_pixels": 256}}


def test_run_writes_labels_that_omgs_eval_scores_alike(tmp_path, make_tiny_clip):
    clip = make_tiny_clip(tmp_path / "clip")
    cfg = OmgsConfig().merged({**FAST, "semantics": {**FAST["semantics"], "encoder": "clip",
                                                     "encoder_path": str(clip)}})
    out = tmp_path / "run"
    metrics = run_offline(DATA, out, cfg, progress=False)
    assert metrics["frames_with_pose"] == 30 and metrics["ate_rmse_m"] < 0.05
    assert {p.name for p in out.iterdir()} >= {"trajectory.txt", "map.ply", "metrics.json", "renders", "compare",
                                               "labels"}
    assert json.loads((out / "metrics.json").read_text())["segmentation"] == metrics["segmentation"]

    ds = open_dataset(DATA)
    seen = sorted({int(c) for f in ds for c in np.unique(f.labels) if c >= 0})
    assert metrics["segmentation_prompts"] == [ds.class_names[c] for c in seen]  # every GT class is a prompt
    seg = metrics["segmentation"]
    files = sorted(p.name for p in (out / "labels").iterdir())
    assert seg["views"] == len(files) == metrics["heldout_views"] > 0
    assert set(files) <= set(ds.frame_names())
    for name in files:
        pred = read_label_png(out / "labels" / name)
        assert pred.shape == (120, 160) and set(np.unique(pred)) <= set(seen) | {-1}
    assert 0.0 <= seg["miou"] <= 1.0 and seg["labelled_pixels"] == len(files) * 160 * 120
    # a floor on the held-out renders of this fixed run (2026-12-19: 22.26 dB with 1 thread, 22.27 with 2). The
    # mIoU gets none: with a random CLIP it is chance-level (0.008) and a floor on it would test nothing
    assert metrics["psnr"] >= 20.0
    # omgs eval --labels / --renders read the maps and the renders back to the same numbers
    again = label_metrics(ds, out / "labels")
    assert again["miou"] == pytest.approx(seg["miou"]) and again["n_label_maps"] == len(files)
    images = image_metrics(ds, out / "renders")
    assert images["n_images"] == metrics["heldout_views"] and images["psnr"] == pytest.approx(metrics["psnr"])
    assert images["ssim"] == pytest.approx(metrics["ssim"])
    assert sorted(p.name for p in (out / "compare").iterdir()) == sorted(p.name for p in (out / "renders").iterdir())


def test_without_an_encoder_segmentation_says_why(tmp_path):
    ds = open_dataset("synthetic:0?frames=4&size=64x48")
    frames = list(ds)
    with SlamSystem(OmgsConfig()) as system:  # the CPU default: no image-text model
        with pytest.raises(TextQueryUnavailable, match="no image-text encoder"):
            system.text_labels(frames[0].gt_T_wc, ds.intrinsics, ["floor"])
        with pytest.raises(ValueError, match="non-empty"):
            system.text_labels(frames[0].gt_T_wc, ds.intrinsics, ["floor", " "])
        with pytest.raises(ValueError, match="T_wc"):
            system.text_labels(np.full((4, 4), np.nan), ds.intrinsics, ["floor"])
        res = heldout_segmentation(system, ds, frames, {f.index: f.gt_T_wc for f in frames}, [0, 1],
                                   tmp_path / "labels")
    assert res["segmentation"] is None and res["segmentation_prompts"] == ds.class_names[:2]
    assert "no image-text encoder configured" in res["segmentation_unavailable"]
    assert not (tmp_path / "labels").exists()  # nothing guessed, nothing written


def test_with_an_encoder_but_no_answer_yet_or_no_class_names(tmp_path, make_tiny_clip):
    ds = open_dataset("synthetic:0?frames=4&size=64x48")
    frames = list(ds)
    poses = {f.index: f.gt_T_wc for f in frames}
    cfg = OmgsConfig().merged({"semantics": {"encoder": "clip", "encoder_path": str(make_tiny_clip(tmp_path / "c"))}})
    with SlamSystem(cfg) as system:
        assert system.text_query_unavailable_reason is None
        with pytest.raises(TextQueryUnavailable, match="memory bank"):  # no keyframe encoded yet
            system.text_labels(frames[0].gt_T_wc, ds.intrinsics, ["floor"])
        early = heldout_segmentation(system, ds, frames, poses, [0, 1], tmp_path / "early")
        ds.class_names_known = False  # as a Replica folder with labels but no classes.json
        unnamed = heldout_segmentation(system, ds, frames, poses, [0, 1], tmp_path / "unnamed")
    assert early["segmentation"] is None and "memory bank" in early["segmentation_unavailable"]
    assert unnamed["segmentation"] is None and "have no names" in unnamed["segmentation_unavailable"]
    assert not (tmp_path / "early").exists() and not (tmp_path / "unnamed").exists()


def test_cli_skips_an_unreadable_frame_and_fails_when_nothing_was_tracked(tmp_path, capsys, monkeypatch):
    from omgs_engine.datasets.synthetic import SyntheticSequence

    read = SyntheticSequence._raw_read

    def corrupt_third(self, r):
        if r == 3:
            raise ValueError("cannot decode image 3 (simulated)")
        return read(self, r)

    monkeypatch.setattr(SyntheticSequence, "_raw_read", corrupt_third)
    # 96x72 over 24 frames: the classical frontend's monocular start never finds enough parallax
    rc = main(["run", "--data", "synthetic:0?frames=24&size=96x72", "--out", str(tmp_path / "r"), "--no-progress",
               "--set", "mapping.final_iterations=5"])
    err = capsys.readouterr().err
    assert rc == 1 and "no frame was tracked" in err and "no open-set segmentation" in err
    assert "1 frame(s) could not be read" in err
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert metrics["frames_unreadable"] == [{"frame": 3, "error": "cannot decode image 3 (simulated)"}]
    assert (tmp_path / "r" / "map.ply").is_file()  # the (empty) outputs are still written


def test_a_missing_mast3r_checkpoint_stops_before_the_first_frame(tmp_path, capsys):
    """It was a per-frame rejection: every frame answered with the same error, then "no frame was tracked"."""
    cfg = OmgsConfig().merged({"tracking": {"frontend": "mast3r", "mast3r": {"checkpoint": str(tmp_path / "no.pth")}}})
    with pytest.raises(FileNotFoundError, match="MASt3R checkpoint not found"):
        SlamSystem(cfg)
    rc = main(["run", "--data", "synthetic:0?frames=4&size=64x48", "--out", str(tmp_path / "r"), "--no-progress",
               "--set", "tracking.frontend=mast3r"])
    assert rc == 2 and "needs tracking.mast3r.checkpoint" in capsys.readouterr().err
