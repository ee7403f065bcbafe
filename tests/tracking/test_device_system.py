"""A whole session with device poses (SlamSystem on a short synthetic sequence): a pose from the first frame, in
the device's world; the trajectory and renders in that world; a bad device pose answered with the reason."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from omgs_engine.config import OmgsConfig
from omgs_engine.frame import DevicePose
from omgs_engine.system import SlamSystem

FAST = {"mapping": {"map_resolution": 60, "iterations_per_keyframe": 2, "final_iterations": 2},
        "semantics": {"enabled": False}, "system": {"track_long_side": None, "synchronous": True}}


def test_session_with_device_poses():
    from omgs_engine.datasets.synthetic import render_sequence

    seq = list(render_sequence(1, frames=24, width=128, height=96, n_objects=5))
    rng = np.random.default_rng(0)
    with SlamSystem(OmgsConfig().merged(FAST)) as system:
        answers = []
        for f in seq:
            T = f.gt_T_wc.copy()
            T[:3, 3] += 0.003 * rng.normal(size=3)
            if f.index == 10:
                T[:3, 3] += 10.0  # a wild jump: rejected for this frame only
            answers.append(system.push(replace(f, device=DevicePose(T))))
        st = system.status()["device"]
        traj = system.trajectory()
        view = answers[-1].T_wc
        rgb = system.render(view, seq[-1].intrinsics)
        depth = system.render(view, seq[-1].intrinsics, output="depth")
        scale = system._answers.depth_scale()
    assert all(a.T_wc is not None for a in answers)
    assert answers[0].info["pose_source"] == "device"
    assert answers[10].info["device_pose"] == "rejected" and "m/s" in answers[10].info["device_pose_reason"]
    assert st["world"] == "device" and st["device_rejected"] == 1 and st["device_used"] == 23
    err = [np.linalg.norm(a.T_wc[:3, 3] - seq[a.index].gt_T_wc[:3, 3]) for a in answers]
    assert max(err) < 0.05, err
    gt = {f.index: f.gt_T_wc for f in seq}
    terr = [np.linalg.norm(T[:3, 3] - gt[i][:3, 3]) for i, _, T in traj]
    assert len(traj) >= 20 and np.sqrt(np.mean(np.square(terr))) < 0.05
    # the map seen from an answered pose (the device's world), its depth in metres
    assert rgb.shape == (96, 128, 3) and rgb.std() > 5
    gt_depth = seq[-1].depth
    both = (depth > 0) & (gt_depth > 0)
    assert both.mean() > 0.3
    # in metres: the map's depth times the alignment's scale (the frontend's own scale is 3-4 units per metre here);
    # loose, since 24 frames at 128x96 leave the frontend's local scale uncertain
    assert scale == pytest.approx(st["alignment"]["scale"]) and scale > 2.0
    assert np.median(depth[both] / gt_depth[both]) == pytest.approx(1.0, rel=0.5)


def test_checkpoint_keeps_the_device_alignment(tmp_path):
    """A session restored from a checkpoint answers in the device's world at once, with the same alignment, and goes
    on exactly as the uninterrupted session does."""
    from omgs_engine.datasets.synthetic import render_sequence

    seq = list(render_sequence(1, frames=24, width=128, height=96, n_objects=5))
    rng = np.random.default_rng(1)
    frames = []
    for f in seq:
        T = f.gt_T_wc.copy()
        T[:3, 3] += 0.003 * rng.normal(size=3)
        frames.append(replace(f, device=DevicePose(T)))
    cfg = OmgsConfig().merged(FAST)
    with SlamSystem(cfg) as a:
        for f in frames[:16]:
            a.push(f)
        a.checkpoint(tmp_path / "ck")
        before = a.status()["device"]
        rest_a = [a.push(f) for f in frames[16:]]
        after_a = a.status()["device"]
    with SlamSystem.restore(tmp_path / "ck", cfg) as b:
        assert b.status()["device"] == before
        rest_b = [b.push(f) for f in frames[16:]]
        after_b = b.status()["device"]
    assert before["world"] == "device"
    assert after_b == after_a
    for x, y in zip(rest_a, rest_b):
        assert x.info["pose_source"] == y.info["pose_source"]
        np.testing.assert_allclose(y.T_wc, x.T_wc, atol=1e-6)
