"""Map fidelity: held-out scoring over the pixels the undistorted frame covers, no-data borders kept out of the map,
keyframes in the map as soon as they are made, and a GT-pose / GT-depth PSNR floor on the real TUM frames."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from omgs_engine.camera import Intrinsics, Undistorter
from omgs_engine.config import OmgsConfig
from omgs_engine.eval.images import psnr, score_view, undistortion_valid_mask
from omgs_engine.mapping.mapper import Mapper, no_data_mask
from omgs_engine.tracking.base import Keyframe

TUM_FR1 = Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
TUM_RPY = Path(os.environ.get("OMGS_SHARED_DATA", Path(__file__).resolve().parents[2].parent / "shared" / "data")) \
    / "tum_fr1_rpy_200"


def test_valid_mask_is_what_the_undistorted_sensor_covers():
    valid = undistortion_valid_mask(TUM_FR1)
    assert valid.shape == (480, 640)
    # the fr1 calibration leaves a black border: corners invalid, the centre valid, most of the frame valid
    assert not valid[0, 0] and not valid[-1, -1] and valid[240, 320]
    assert 0.80 < valid.mean() < 0.99
    # exactly the pixels a remapped white image fills completely
    white = Undistorter(TUM_FR1)(np.full((480, 640, 3), 255, np.uint8))
    assert np.array_equal(valid, white[:, :, 0] == 255)
    # resized frames: the mask follows; no distortion: everything valid
    small = undistortion_valid_mask(TUM_FR1, TUM_FR1.undistorted().scaled(160, 120))
    assert small.shape == (120, 160) and abs(small.mean() - valid.mean()) < 0.05
    assert undistortion_valid_mask(TUM_FR1.undistorted()).all()


def test_scores_over_valid_pixels_ignore_the_border_only():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0.2, 0.8, (120, 160, 3))
    valid = np.zeros((120, 160), bool)
    valid[10:-10, 12:-12] = True
    render = ref.copy()
    render[~valid] = 1.0  # wrong only where the camera saw nothing
    m = score_view(render, ref, valid)
    assert m["psnr_valid"] == float("inf") and m["psnr"] < 20
    assert m["ssim_valid"] > m["ssim"]
    # an error inside the valid region counts under both protocols, the same MSE over fewer pixels
    render2 = ref.copy()
    render2[50:60, 50:60] += 0.1
    m2 = score_view(render2, ref, valid)
    mse_all = float(np.mean((render2 - ref) ** 2))
    assert m2["psnr"] == pytest.approx(psnr(render2, ref))
    assert m2["psnr_valid"] == pytest.approx(10 * np.log10(1 / (mse_all * valid.size / valid.sum())), rel=1e-6)
    # without a mask both protocols agree
    m3 = score_view(render2, ref, None)
    assert m3["psnr_valid"] == m3["psnr"] and m3["ssim_valid"] == m3["ssim"]


def _keyframe_with_border(kf_id: int = 0) -> Keyframe:
    K = Intrinsics(80.0, 80.0, 39.5, 29.5, 80, 60)
    img = np.full((60, 80, 3), 128, np.uint8)
    img[:, :, 1] = np.linspace(40, 200, 80).astype(np.uint8)[None, :]
    img[:4] = 0
    img[:, :5] = 0  # the fill of undistortion, touching the border
    img[30:34, 30:34] = 0  # a black object inside the view: real data
    pts = np.zeros((60, 80, 3), np.float32)
    v, u = np.mgrid[0:60, 0:80].astype(np.float32)
    pts[..., 2] = 2.0
    pts[..., 0] = (u - K.cx) / K.fx * 2.0
    pts[..., 1] = (v - K.cy) / K.fy * 2.0
    return Keyframe(kf_id, 0, 0.0, img, K, np.eye(4), pts, np.ones((60, 80), np.float32))


def test_no_data_border_seeds_no_gaussians_and_is_left_out_of_the_loss():
    kf = _keyframe_with_border()
    mask = no_data_mask(kf.image)
    assert mask[0, 40] and mask[30, 2] and not mask[31, 31] and not mask[30, 40]
    cfg = OmgsConfig().mapping.model_copy(update={"map_resolution": 80, "fill_holes": False})
    on = Mapper(cfg, feature_dim=0)
    on.add_keyframe(kf)
    off = Mapper(cfg.model_copy(update={"mask_no_data": False}), feature_dim=0)
    off.add_keyframe(kf)
    # one Gaussian per pixel without the mask; the border pixels (grown by one) are missing with it
    assert len(off.gmap) - len(on.gmap) == int(mask.sum())
    view = on.views[0]
    assert view.valid is not None and not bool(view.valid[0, 40]) and bool(view.valid[31, 31])
    # the loss does not see the border: a render that is wrong there only has the loss of a perfect one
    from omgs_engine.mapping.losses import rgb_loss

    target = view.image
    wrong = target.clone()
    wrong[~view.valid] = 1.0
    assert float(rgb_loss(wrong, target, 0.2, view.valid)) == pytest.approx(0.0, abs=1e-6)
    assert float(rgb_loss(wrong, target, 0.2)) > 0.05


def test_mapping_frames_move_with_their_keyframe_and_take_final_poses():
    """Bundle adjustment moves a keyframe and its Gaussians; the mapping frames tracked against it must follow, or
    their images pull the Gaussians towards where the keyframe used to be."""
    from omgs_engine.lie import inv_pose

    kf = _keyframe_with_border()
    cfg = OmgsConfig().mapping.model_copy(update={"map_resolution": 80})
    m = Mapper(cfg, feature_dim=0)
    m.add_keyframe(kf)
    T_map = np.eye(4)
    T_map[:3, 3] = [0.1, 0.0, 0.0]
    view = m.add_mapping_frame(5, kf.image, T_map, kf.intrinsics)
    assert view.anchor == 0
    T_new = np.eye(4)
    T_new[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_new[:3, 3] = [1.0, 2.0, 3.0]
    before = m.render_view(view, features=False).color.detach()
    m.update_pose(0, T_new)
    # the keyframe and its mapping frame moved by the same transform: the mapping frame sees the same image
    assert np.allclose(m.views[view.id].T_wc, T_new @ inv_pose(np.eye(4)) @ T_map)
    after = m.render_view(m.views[view.id], features=False).color.detach()
    assert float((after - before).abs().max()) < 1e-3
    # the final trajectory sets the mapping frames' poses directly; a Sim(3) scale is taken out of the rotation
    T_sim = np.eye(4)
    T_sim[:3, :3] *= 2.0
    T_sim[:3, 3] = [0.5, 0.0, 0.0]
    assert m.set_mapping_poses({5: T_sim, 99: np.eye(4)}) == 1
    assert np.allclose(m.views[view.id].T_wc[:3, :3], np.eye(3)) and np.allclose(m.views[view.id].T_wc[:3, 3],
                                                                                  [0.5, 0.0, 0.0])


def test_keyframe_enters_the_map_while_the_mapper_is_busy():
    """A keyframe's Gaussians are in the map right after the keyframe is made, not after the running optimisation
    batch: with a batch that would take minutes, the second keyframe must still be inserted within seconds."""
    from omgs_engine.datasets.synthetic import render_sequence
    from omgs_engine.system import SlamSystem

    seq = list(render_sequence(1, frames=40, width=160, height=120, n_objects=5))
    cfg = OmgsConfig().merged({"mapping": {"map_resolution": 80, "iterations_per_keyframe": 100000},
                               "semantics": {"enabled": False},
                               "tracking": {"classical": {"background_keyframes": False}},
                               "system": {"track_long_side": None, "worker_nice": 0}})
    system = SlamSystem(cfg)
    try:
        made_at = {}
        for f in seq:
            r = system.push(f)
            for kf in r.info.get("new_keyframes") or ([r.new_keyframe] if r.new_keyframe is not None else []):
                made_at[kf.id] = time.monotonic()
            if len(made_at) >= 3:
                break
        assert len(made_at) >= 3, "the synthetic sequence should give three keyframes"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            lag = system.map_lag()
            if lag["keyframes_inserted"] == lag["keyframes_made"]:
                break
            time.sleep(0.05)
        lag = system.map_lag()
        assert lag["keyframes_made"] == len(made_at)
        assert lag["keyframes_inserted"] == lag["keyframes_made"], lag
        assert lag["seconds_behind"] == 0.0
        assert system.status()["map_lag"]["keyframes_inserted"] == lag["keyframes_made"]
        # the mapper is still inside its first (huge) batch: insertion did not wait for it to end
        assert system.counters["mapping_iterations"] < 100000
        assert set(system._mapper.keyframe_order) == set(made_at)
    finally:
        system.close()


def test_gt_poses_and_depth_reach_the_bench_psnr():
    """The mapping bench's GT-pose / GT-depth rung on the first real TUM frames, scored like ``omgs run`` over the
    pixels the undistorted frames cover. The floor sits 1 dB under what this exact setting measured (see
    docs/notes/2026-12-19-map-fidelity.md)."""
    if not (TUM_RPY / "rgb.txt").is_file():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"the shared TUM sequence is missing at {TUM_RPY} (CI must have it)")
        pytest.skip(f"shared TUM sequence not found at {TUM_RPY}")
    from omgs_engine.bench.mapping import build_map
    from omgs_engine.datasets import open_dataset

    cfg = OmgsConfig().mapping.model_copy(update={"map_resolution": 80, "iterations_per_keyframe": 15,
                                                  "final_iterations": 40})
    torch.set_num_threads(1)
    mapper, held_out, _ = build_map(f"tum:{TUM_RPY}", (80, 60), 13, 4, 0, cfg)
    ds = open_dataset(f"tum:{TUM_RPY}", size=(80, 60), max_frames=13)
    valid = undistortion_valid_mask(ds.native_intrinsics, ds.intrinsics)
    scores = []
    with torch.no_grad():
        for f in held_out:
            out = mapper.gmap.render(f.gt_T_wc, f.intrinsics, features=False)
            img = (out.color.clamp(0, 1) * 255 + 0.5).byte().numpy()
            scores.append(score_view(img / 255.0, f.image / 255.0, valid))
    valid_psnr = float(np.mean([s["psnr_valid"] for s in scores]))
    whole_psnr = float(np.mean([s["psnr"] for s in scores]))
    assert valid_psnr >= GT_FLOOR_DB, (valid_psnr, whole_psnr)
    assert valid_psnr > whole_psnr  # the border was the rest of the old protocol's error


# measured 25.73 dB over the valid pixels (16.27 dB over whole frames) on 9 held-out views with exactly this setting
# (2026-12-19, after the no-data mask); the floor leaves 1 dB for platform differences
GT_FLOOR_DB = 24.7


def test_pose_refinement_corrects_wrong_training_poses():
    """mapping.lr_pose: a keyframe whose pose is off by about a degree is pulled back by the photometric loss (the
    first keyframe stays fixed: the gauge); with lr_pose=0 the error stays."""
    from omgs_engine.bench.mapping import keyframe_from_frame
    from omgs_engine.datasets import open_dataset
    from omgs_engine.lie import inv_pose, se3_exp, so3_log

    ds = open_dataset("synthetic:0?aa=3", size=(80, 60), max_frames=9)
    errors = {}
    for lr in (0.0, 0.002):
        torch.manual_seed(0)
        cfg = OmgsConfig().mapping.model_copy(update={"map_resolution": 80, "iterations_per_keyframe": 30,
                                                      "final_iterations": 60, "lr_pose": lr})
        m = Mapper(cfg, feature_dim=0)
        rng = np.random.default_rng(0)
        for i in range(0, 9, 2):
            f = ds[i]
            m.add_keyframe(keyframe_from_frame(i, f, True))  # Gaussians seeded at the true pose
            if i:  # then the view's pose is made wrong, as a frontend's error would be
                m.views[i].T_wc = f.gt_T_wc @ se3_exp(np.r_[rng.normal(0, 0.005, 3), rng.normal(0, np.radians(1), 3)])
            m.optimize()
        m.final_refine()
        assert m.views[0].pose_delta is None and m.views[0].correction is None  # the gauge
        errors[lr] = np.mean([np.degrees(np.linalg.norm(so3_log((inv_pose(ds[i].gt_T_wc) @ m.views[i].pose())[:3, :3])))
                              for i in range(2, 9, 2)])
    assert errors[0.0] > 0.8  # nothing moves the poses without refinement
    assert errors[0.002] < 0.4 * errors[0.0], errors


class _LockThatActs:
    """A lock that runs ``action`` when it is taken for the ``at``-th time: what another thread did while a step ran
    outside the lock."""

    def __init__(self, at: int, action):
        self.n, self.at, self.action = 0, at, action

    def __enter__(self):
        self.n += 1
        if self.n == self.at:
            self.action()
        return self

    def __exit__(self, *exc):
        return False


def test_a_step_outside_the_map_lock_survives_an_insertion_and_drops_on_a_reanchoring():
    """Mapper.step_unlocked (the threaded system's mapping step): a keyframe inserted while the gradients were being
    computed keeps the step for the Gaussians it saw (the new ones are left as seeded); a keyframe moved meanwhile
    (its Gaussians re-anchored in place) drops the step."""
    cfg = OmgsConfig().mapping.model_copy(update={"map_resolution": 80, "fill_holes": False})
    m = Mapper(cfg, feature_dim=0)
    m.add_keyframe(_keyframe_with_border(0))
    n0 = len(m.gmap)
    before = m.gmap.colors.detach().clone()
    kf1 = _keyframe_with_border(1)
    kf1.T_wc[:3, 3] = [0.05, 0.0, 0.0]
    assert m.step_unlocked(_LockThatActs(2, lambda: m.add_keyframe(kf1))) is True  # inserted before the commit
    assert len(m.gmap) > n0 and m.iteration == 1
    assert not torch.equal(m.gmap.colors[:n0].detach(), before)  # the step moved the Gaussians it saw
    seeded = Mapper(cfg, feature_dim=0)
    seeded.add_keyframe(_keyframe_with_border(0))
    seeded.add_keyframe(kf1)
    assert torch.allclose(m.gmap.colors[n0:].detach(), seeded.gmap.colors[len(seeded.gmap) - (len(m.gmap) - n0):])
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.1, 0.0]
    assert m.step_unlocked(_LockThatActs(2, lambda: m.update_pose(1, T))) is False  # re-anchored: dropped
    assert m.iteration == 1
    assert Mapper(cfg, feature_dim=0).step_unlocked(_LockThatActs(0, lambda: None)) is None  # an empty map
