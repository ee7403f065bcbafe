"""Initialisation of the classical frontend on rotation-dominated starts: the rotation-only model and its de-rotated
flow, a pure rotation recognised as such, and a reference that loses its tracks keeping the baseline gathered."""

from __future__ import annotations

import numpy as np
import pytest

from omgs_engine.camera import Intrinsics
from omgs_engine.config import ClassicalTrackingConfig
from omgs_engine.datasets.synthetic import make_scene, render_sequence, render_view, synthetic_intrinsics
from omgs_engine.eval.trajectory import ate
from omgs_engine.frame import Frame
from omgs_engine.lie import so3_exp
from omgs_engine.tracking.base import TrackStatus
from omgs_engine.tracking.classical import ClassicalFrontend
from omgs_engine.tracking.classical.geometry import project

K_320 = Intrinsics.from_fov(320, 240, 62.0).K


def _pair(R: np.ndarray, t: np.ndarray, n: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of n points (1.5-4 m in front of camera 1) in camera 1 (identity) and camera 2 (X2 = R X1 + t)."""
    rng = np.random.default_rng(seed)
    X = np.stack([rng.uniform(-1.2, 1.2, n), rng.uniform(-0.9, 0.9, n), rng.uniform(1.5, 4.0, n)], 1)
    T2 = np.eye(4)
    T2[:3, :3], T2[:3, 3] = R, t
    return project(np.eye(4), X, K_320)[0], project(T2, X, K_320)[0]


def test_derotated_flow_is_noise_under_rotation_and_parallax_under_translation():
    from omgs_engine.tracking.classical.frontend.initialiser import derotated_flow

    R = so3_exp(np.array([0.1, 1.0, 0.2]) / np.linalg.norm([0.1, 1.0, 0.2]) * np.radians(12.0))
    uv1, uv2 = _pair(R, np.zeros(3))
    flow, angle = derotated_flow(uv1, uv2, K_320)
    assert flow < 1e-6 and angle == pytest.approx(12.0, abs=1e-6)
    # tracking noise of a third of a pixel stays under the pure-rotation threshold
    noise = np.random.default_rng(1).normal(0.0, 0.3 / np.sqrt(2), uv2.shape)
    flow, _ = derotated_flow(uv1, uv2 + noise, K_320)
    assert flow < ClassicalTrackingConfig().init_rotation_only_px
    # 8 cm sideways with the same rotation: the part of the flow a rotation cannot imitate (points at 1.5-4 m)
    uv1, uv2 = _pair(R, np.array([0.08, 0.0, 0.0]))
    flow, angle = derotated_flow(uv1, uv2, K_320)
    assert flow > 2 * ClassicalTrackingConfig().init_rotation_only_px
    assert derotated_flow(uv1[:7], uv2[:7], K_320) is None


def _rotating(n: int, size: tuple[int, int] = (160, 120)) -> tuple[list[Frame], Intrinsics]:
    """n frames turning 0.6 degrees per frame about the camera centre, no translation."""
    scene = make_scene(1)
    K = synthetic_intrinsics(*size)
    T0 = render_sequence(1, 1, *size)[0].gt_T_wc
    axis = np.array([0.3, 1.0, 0.1]) / np.linalg.norm([0.3, 1.0, 0.1])
    frames = []
    for i in range(n):
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ so3_exp(axis * np.radians(0.6) * i)
        frames.append(Frame(i, i / 30.0, render_view(scene, T, K).image, K))
    return frames, K


def test_pure_rotation_is_recognised_and_keeps_the_reference():
    """Every pair of a pure rotation is scored under the rotation-only model and recognised: no essential matrix is
    fitted to it (no two-view parallax in the answers) and the first frame stays the reference."""
    frames, K = _rotating(12)  # 6.6 degrees: at 160x120 the drift of the tracks stays under 0.5 px that far
    fe = ClassicalFrontend(ClassicalTrackingConfig(), K)
    for f in frames:
        r = fe.track(f)
        assert r.status == TrackStatus.INITIALIZING and r.T_wc is None
        if f.index == 0:
            continue
        assert r.info["init_pure_rotation"] is True, f.index
        assert r.info["init_derotated_px"] < fe.cfg.init_rotation_only_px
        assert r.info["init_rotation_deg"] == pytest.approx(0.6 * f.index, abs=0.3)
        assert "init_parallax_deg" not in r.info  # no two-view solution was tried
    assert fe.buffer[fe.ref_buffer_pos]["index"] == 0
    assert fe.trajectory() == []
    # with init_rotation_reference_deg the reference follows the rotation once it turned that far
    fe = ClassicalFrontend(ClassicalTrackingConfig(init_rotation_reference_deg=4.0), K)
    moved = [f.index for f in frames if fe.track(f).info.get("init_reference_reset")]
    assert moved and 6 <= moved[0] <= 8  # 4 degrees at 0.6 per frame
    assert fe.buffer[fe.ref_buffer_pos]["index"] == moved[-1]


def test_reference_reset_keeps_the_baseline():
    """With ``init_reset_keeps_baseline`` a reference that lost too many tracks gives way to the earliest buffered
    frame that still shares enough with the current frame (not to the current frame, which has no baseline at all);
    off (the default), to the current frame."""
    cfg = ClassicalTrackingConfig(init_min_inliers=20, init_reset_ratio=0.3, init_reset_keeps_baseline=True)
    fe = ClassicalFrontend(cfg, Intrinsics.from_fov(160, 120, 62.0))
    cur = np.arange(100, 200)
    fe.trk_id = cur
    # frame 0 shares 10 of its 100 tracks, frame 1 only 15 of 100 (< 30 %), frame 2 25 of 60, frame 3 all
    fe.buffer = [{"ids": np.r_[np.arange(90), cur[:10]]}, {"ids": np.r_[np.arange(85), cur[:15]]},
                 {"ids": np.r_[np.arange(35), cur[:25]]}, {"ids": cur.copy()}]
    fe.ref_buffer_pos = 0
    assert not fe._shares_enough(fe.buffer[0], 10)
    assert fe._next_reference() == 2
    fe.ref_buffer_pos = 2  # nothing after frame 2 but the current frame: the pair starts again
    assert fe._next_reference() == 3
    fe.ref_buffer_pos = 0
    fe.cfg = ClassicalTrackingConfig(init_min_inliers=20, init_reset_ratio=0.3, init_reset_keeps_baseline=False)
    assert fe._next_reference() == 3


def test_fast_turn_of_the_real_clip_initialises_before_its_reference_is_lost(tum_rpy_path):
    """TUM fr1/rpy from frame 30 turns by about 2 degrees a frame: the first reference keeps its tracks for about
    ten frames. The map is made against it on the frame it is given up (the pair passes the parallax test but no
    second frame against it will come), instead of starting the pair again from zero, which left this clip
    initialising until its 26th frame; every frame gets a pose (the buffered ones backfilled) and the accuracy stays."""
    from omgs_engine.datasets import open_dataset

    ds = open_dataset(f"tum:{tum_rpy_path}", size=(320, 240), max_frames=60)
    frames = [ds[i] for i in range(30, 60)]
    fe = ClassicalFrontend(ClassicalTrackingConfig(), frames[0].intrinsics)
    results = [fe.track(f) for f in frames]
    n_init = fe.init_frames
    assert n_init is not None and n_init <= 15, n_init
    assert results[n_init - 1].info.get("init_before_reset") is True
    assert all(r.status == TrackStatus.TRACKING for r in results[n_init - 1:])
    traj = fe.trajectory()
    assert [i for i, _, _ in traj] == list(range(30, 60))
    # the whole window, the backfilled frames included, against the ground truth (Sim(3) aligned): about 1 cm
    res = ate(np.array([t for _, t, _ in traj]), np.stack([T for _, _, T in traj]),
              np.array([f.timestamp for f in frames]), np.stack([f.gt_T_wc for f in frames]))
    assert res.n_matched == 30 and res.ate_rmse_m < 0.015, res.ate_rmse_m
    fe.close()
