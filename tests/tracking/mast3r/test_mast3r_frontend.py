"""The MASt3R frontend end to end on CPU with tiny models in the official format, on a short synthetic sequence."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from mast3r_scene import tiny_net

from omgs_engine.config import OmgsConfig
from omgs_engine.datasets.synthetic import render_sequence
from omgs_engine.lie import is_valid_pose
from omgs_engine.state_io import load_state, save_state
from omgs_engine.tracking import Frontend, TrackStatus, make_frontend
from omgs_engine.tracking.mast3r.frontend import Mast3rFrontend
from omgs_engine.tracking.mast3r.model import save_mast3r_checkpoint

PLANE_DEPTH = 2.0


@pytest.fixture(scope="module")
def frames():
    return list(render_sequence(seed=2, frames=5, width=64, height=48))


@pytest.fixture(scope="module")
def plane_ckpt(tmp_path_factory):
    p = tmp_path_factory.mktemp("w") / "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth"
    save_mast3r_checkpoint(tiny_net(seed=3, plane_depth=PLANE_DEPTH), p)
    return p


@pytest.fixture(scope="module")
def random_ckpt(tmp_path_factory):
    p = tmp_path_factory.mktemp("w") / "random.pth"
    save_mast3r_checkpoint(tiny_net(seed=4), p)
    return p


def _cfg(ckpt, **mast3r) -> OmgsConfig:
    # the tiny models' descriptors are random, so descriptor refinement is off unless a test asks for it
    mast3r = {"checkpoint": str(ckpt), "image_size": 64, "match_refine_radius": 0, **mast3r}
    over = {"tracking": {"frontend": "mast3r", "mast3r": mast3r}}
    return OmgsConfig().merged(over)


def _json_or_array(x) -> bool:
    if isinstance(x, dict):
        return all(isinstance(k, str) and _json_or_array(v) for k, v in x.items())
    if isinstance(x, list | tuple):
        return all(_json_or_array(v) for v in x)
    return x is None or isinstance(x, bool | int | float | str | np.ndarray)


def test_selected_by_config_and_clear_errors(tmp_path, frames, plane_ckpt):
    with pytest.raises(ValueError, match="checkpoint"):
        make_frontend(OmgsConfig().merged({"tracking": {"frontend": "mast3r"}}), frames[0].intrinsics)
    with pytest.raises(FileNotFoundError, match="not found"):
        make_frontend(_cfg(tmp_path / "nope.pth"), frames[0].intrinsics)
    fe = make_frontend(_cfg(plane_ckpt), frames[0].intrinsics)
    assert isinstance(fe, Mast3rFrontend) and isinstance(fe, Frontend)


def test_plane_model_tracks_end_to_end(frames, plane_ckpt):
    """The plane model predicts the same plane whatever it sees, which is right only for a camera that does not
    move: it is fed one view five times (the motion is the identity). Motion: the test after this one."""
    still = [dataclasses.replace(frames[0], index=i, timestamp=frames[0].timestamp + 0.1 * i) for i in range(5)]
    frames = still
    fe = make_frontend(_cfg(plane_ckpt), frames[0].intrinsics)
    results = [fe.track(f) for f in frames]
    assert results[0].status == TrackStatus.INITIALIZING and results[0].is_keyframe
    assert all(r.status == TrackStatus.TRACKING for r in results[1:])
    for r in results:
        assert r.T_wc is not None and is_valid_pose(r.T_wc)
        # both views predict the same fronto-parallel plane, and the camera is still: the motion is the identity
        assert np.allclose(r.T_wc, np.eye(4), atol=1e-3)
        assert r.info.get("valid_fraction", 1.0) > 0.5
    kf = results[0].new_keyframe
    assert kf.image.shape == (48, 64, 3) and kf.points.shape == (48, 64, 3) and kf.confidence.shape == (48, 64)
    assert (kf.intrinsics.width, kf.intrinsics.height) == (64, 48)
    assert kf.intrinsics == frames[0].intrinsics  # 64x48 needs no resize or crop
    # calibrated ray model: every point sits on its pixel's ray, at the plane's depth
    u = np.mgrid[0:48, 0:64][1]
    K = kf.intrinsics.K
    assert np.allclose(kf.points[..., 2], PLANE_DEPTH, rtol=1e-4)
    assert np.allclose(kf.points[..., 0] / kf.points[..., 2], (u - K[0, 2]) / K[0, 0], atol=1e-5)
    assert (kf.confidence >= 1.0).all()
    traj = fe.trajectory()
    assert [t[0] for t in traj] == [f.index for f in frames]
    assert len(fe.keyframes()) == 1


def test_official_format_model_follows_a_known_motion(frames, plane_ckpt):
    """The tiny official-format network loaded from its checkpoint, its pointmaps replaced by the scene's true depth
    and the true relative poses (mast3r_scene.GtGeometry; confidences and descriptors stay the network's), on a
    moving camera: every estimated pose follows the true one. A frontend that never moves is 13 cm and 4 degrees off
    by the last frame. At 64 x 48 a pixel is ~4 cm at the scene's depth: the first frame, 2 cm from the keyframe,
    has sub-pixel motion and gets the looser bound."""
    from mast3r_scene import GtGeometry

    from omgs_engine.lie import inv_pose, so3_log
    from omgs_engine.tracking.mast3r.inference import Mast3rInference
    from omgs_engine.tracking.mast3r.model import load_mast3r

    seq = list(render_sequence(seed=2, frames=8, width=64, height=48))
    cfg = _cfg(plane_ckpt, keyframe_threshold=0.0).tracking.mast3r  # one keyframe: frame-to-keyframe tracking
    fe = Mast3rFrontend.from_inference(cfg, seq[0].intrinsics, GtGeometry(Mast3rInference(load_mast3r(plane_ckpt)),
                                                                           seq))
    res = [fe.track(f) for f in seq]
    assert all(r.status == TrackStatus.TRACKING for r in res[1:]) and len(fe.keyframes()) == 1
    errs = []
    for r, f in zip(res, seq, strict=True):
        gt = inv_pose(seq[0].gt_T_wc) @ f.gt_T_wc  # world = the first camera
        errs.append((float(np.linalg.norm(r.T_wc[:3, 3] - gt[:3, 3])),
                     float(np.degrees(np.linalg.norm(so3_log(r.T_wc[:3, :3] @ gt[:3, :3].T)))),
                     float(np.linalg.norm(gt[:3, 3]))))
    assert errs[-1][2] > 0.1  # the camera moved
    assert all(t < 0.04 and a < 1.5 for t, a, _ in errs), errs
    assert all(t < 0.02 and a < 0.5 for t, a, _ in errs[2:]), errs  # measured 2026-12-19: <= 1.1 cm, <= 0.21 deg


def test_keyframes_backend_and_state_roundtrip(tmp_path, frames, plane_ckpt):
    cfg = _cfg(plane_ckpt, keyframe_threshold=1.01, loop_min_similarity=-1.0)  # a keyframe every frame
    fe = make_frontend(cfg, frames[0].intrinsics)
    results = [fe.track(f) for f in frames[:4]]
    assert all(r.is_keyframe for r in results)
    assert [k.id for k in fe.keyframes()] == [0, 1, 2, 3]
    assert len(fe.graph.edges) >= 3 and all(e.i > e.j for e in fe.graph.edges)
    for r in results[1:]:
        assert all(k != r.new_keyframe.id and is_valid_pose(T) for k, T in r.moved_keyframes.items())
    state = fe.state_dict()
    assert _json_or_array(state)
    save_state(tmp_path, "fe", state)
    fe2 = make_frontend(cfg, frames[0].intrinsics)
    fe2.load_state_dict(load_state(tmp_path, "fe"))
    for (i1, t1, T1), (i2, t2, T2) in zip(fe.trajectory(), fe2.trajectory(), strict=True):
        assert i1 == i2 and t1 == t2 and np.allclose(T1, T2)
    for a, b in zip(fe.keyframes(), fe2.keyframes(), strict=True):
        assert a.id == b.id and np.array_equal(a.points, b.points) and np.array_equal(a.image, b.image)
    # the restored frontend continues exactly like the original
    r1, r2 = fe.track(frames[4]), fe2.track(frames[4])
    assert r1.status == r2.status and np.allclose(r1.T_wc, r2.T_wc)


def test_lost_then_relocalised(frames, plane_ckpt):
    cfg = _cfg(plane_ckpt, min_valid_fraction=1.01, loop_min_similarity=-1.0)  # every tracking attempt fails
    fe = make_frontend(cfg, frames[0].intrinsics)
    st = [fe.track(f) for f in frames[:4]]
    assert [r.status for r in st] == [TrackStatus.INITIALIZING, TrackStatus.LOST, TrackStatus.RELOCALIZED,
                                      TrackStatus.LOST]
    assert st[1].T_wc is not None and not st[1].is_keyframe
    assert st[2].is_keyframe and st[2].info["relocalisation_candidates"]
    assert len(fe.trajectory()) == 4


def test_random_model_runs_and_answers_every_frame(frames, random_ckpt):
    fe = make_frontend(_cfg(random_ckpt, loop_min_similarity=-1.0, match_refine_radius=3), frames[0].intrinsics)
    for f in frames:
        r = fe.track(f)
        assert r.index == f.index and r.T_wc is not None and np.all(np.isfinite(r.T_wc))
        assert r.status in set(TrackStatus)
    assert len(fe.trajectory()) == len(frames)


def test_keyframe_intrinsics_follow_the_network_resize_and_crop(plane_ckpt):
    frames = list(render_sequence(seed=2, frames=2, width=100, height=60))
    fe = make_frontend(_cfg(plane_ckpt), frames[0].intrinsics)
    kf = fe.track(frames[0]).new_keyframe
    # long side 100 -> 64 (60 -> 38), then a centred crop to 64 x 32
    assert kf.image.shape == (32, 64, 3) and kf.points.shape == (32, 64, 3)
    k0, k = frames[0].intrinsics, kf.intrinsics
    assert (k.width, k.height) == (64, 32)
    assert k.fx == pytest.approx(k0.fx * 64 / 100) and k.fy == pytest.approx(k0.fy * 38 / 60)
    assert k.cy == pytest.approx((k0.cy + 0.5) * 38 / 60 - 0.5 - 3)
    assert fe.track(frames[1]).status == TrackStatus.TRACKING


def test_tracking_machinery_with_ground_truth_pointmaps():
    """The network replaced by a GT pointmap oracle (depth noise 0.5%): matching, Sim(3) tracking, keyframes and the
    backend must follow the true trajectory. At 64 x 48 a pixel is ~1.1 degrees, which bounds the accuracy."""
    from mast3r_scene import PointmapOracle

    from omgs_engine.config import Mast3rTrackingConfig
    from omgs_engine.eval.trajectory import ate

    frames = list(render_sequence(seed=2, frames=30, width=64, height=48))
    cfg = Mast3rTrackingConfig(image_size=64, keyframe_threshold=0.85)
    fe = Mast3rFrontend.from_inference(cfg, frames[0].intrinsics, PointmapOracle(frames, noise=0.005))
    res = [fe.track(f) for f in frames]
    assert all(r.status == TrackStatus.TRACKING for r in res[1:])
    assert len(fe.keyframes()) >= 3 and len(fe.graph.edges) >= 2
    traj = fe.trajectory()
    est_T = np.array([T for _, _, T in traj])
    gt_T = np.array([f.gt_T_wc for f in frames])
    ts = np.array([f.timestamp for f in frames])
    path = np.linalg.norm(np.diff(gt_T[:, :3, 3], axis=0), axis=1).sum()
    r = ate(ts, est_T, ts, gt_T)
    assert path > 0.3
    assert r.ate_rmse_m < 0.02, (r.ate_rmse_m, path)
    # metric pointmaps: the Sim(3) scale stays near 1
    assert abs(r.scale - 1.0) < 0.05


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="checks the no-CUDA message")
def test_cuda_requested_without_cuda_is_a_clear_error(frames, plane_ckpt):
    with pytest.raises(ValueError, match="CUDA is not available"):
        make_frontend(_cfg(plane_ckpt), frames[0].intrinsics, device="cuda")


def test_relocalisation_recovers_the_true_pose():
    """Two frames the "network" gets wrong make tracking fail; the next good frame is relocalised against retrieved
    keyframes and the trajectory goes on in the same world frame."""
    from mast3r_scene import PointmapOracle

    from omgs_engine.config import Mast3rTrackingConfig
    from omgs_engine.lie import inv_pose

    frames = list(render_sequence(seed=2, frames=16, width=64, height=48))
    cfg = Mast3rTrackingConfig(image_size=64, keyframe_threshold=0.85, loop_min_similarity=0.0)
    fe = Mast3rFrontend.from_inference(cfg, frames[0].intrinsics, PointmapOracle(frames, corrupt={9, 10}))
    res = [fe.track(f) for f in frames]
    st = [r.status for r in res]
    assert st[9] == TrackStatus.LOST and st[10] == TrackStatus.LOST
    assert st[11] == TrackStatus.RELOCALIZED and res[11].is_keyframe
    assert all(s == TrackStatus.TRACKING for s in st[12:])
    # world = first camera; metric pointmaps, so the poses are directly comparable with the GT. At 64 x 48 one pixel
    # is ~4 cm at the scene's depth, which bounds the accuracy of integer matches.
    err = [np.linalg.norm(r.T_wc[:3, 3] - (inv_pose(frames[0].gt_T_wc) @ f.gt_T_wc)[:3, 3]) for r, f in
           zip(res, frames, strict=True)]
    assert err[11] < 0.03
    assert max(err[11:]) < 0.06
