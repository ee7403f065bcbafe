"""The classical frontend end to end on rendered synthetic scenes (exact ground truth)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from omgs_engine.camera import Intrinsics
from omgs_engine.config import ClassicalTrackingConfig
from omgs_engine.datasets.synthetic import make_scene, render_sequence, render_view, synthetic_intrinsics
from omgs_engine.eval.trajectory import ate
from omgs_engine.frame import Frame
from omgs_engine.lie import so3_exp
from omgs_engine.tracking.base import Frontend, TrackStatus
from omgs_engine.tracking.classical import ClassicalFrontend

N_FRAMES = 45


@pytest.fixture(scope="module")
def sequence() -> list[Frame]:
    return list(render_sequence(0, N_FRAMES, 320, 240))


@pytest.fixture(scope="module")
def tracked(sequence):
    fe = ClassicalFrontend(ClassicalTrackingConfig(), sequence[0].intrinsics)
    results = [fe.track(f) for f in sequence]
    return fe, results


def _ate(fe, frames):
    traj = fe.trajectory()
    ts = np.array([t for _, t, _ in traj])
    Ts = np.stack([T for _, _, T in traj])
    return ate(ts, Ts, np.array([f.timestamp for f in frames]), np.stack([f.gt_T_wc for f in frames]))


def test_protocol_and_every_frame_posed(tracked, sequence):
    fe, results = tracked
    assert isinstance(fe, Frontend)
    n_init = fe.init_frames
    assert n_init is not None and 2 <= n_init <= 20
    # the live answer while initialising has no pose; every later frame has one
    for r in results[: n_init - 1]:
        assert r.status == TrackStatus.INITIALIZING and r.T_wc is None
    for r in results[n_init - 1:]:
        assert r.T_wc is not None and r.status != TrackStatus.INITIALIZING
    assert results[n_init - 1].is_keyframe
    assert len(results[n_init - 1].info["new_keyframes"]) == 2  # the pair that made the map
    # the trajectory covers every frame, the pre-initialisation ones included
    traj = fe.trajectory()
    assert [i for i, _, _ in traj] == list(range(N_FRAMES))
    for _, _, T in traj:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


def test_ate_under_one_percent_of_path(tracked, sequence):
    fe, results = tracked
    res = _ate(fe, sequence)
    gt = np.stack([f.gt_T_wc[:3, 3] for f in sequence])
    path = np.linalg.norm(np.diff(gt, axis=0), axis=1).sum()
    assert res.n_matched == N_FRAMES
    assert res.ate_rmse_m < 0.01 * path, (res.ate_rmse_m, path)
    assert sum(r.status == TrackStatus.TRACKING for r in results) >= N_FRAMES - fe.init_frames - 2
    # orientations too (the buffered pre-initialisation frames included), relative to the first frame
    traj = fe.trajectory()
    R0, G0 = traj[0][2][:3, :3], sequence[0].gt_T_wc[:3, :3]
    for (i, _, T), f in zip(traj, sequence):
        dR = (R0.T @ T[:3, :3]).T @ (G0.T @ f.gt_T_wc[:3, :3])
        assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.5, i


def test_keyframes_and_pointmaps(tracked, sequence):
    fe, results = tracked
    kfs = fe.keyframes()
    assert len(kfs) >= 3
    ids = [k.id for k in kfs]
    assert ids == sorted(set(ids))
    for r in results:
        assert set(r.moved_keyframes) <= set(ids)
    res = _ate(fe, sequence)
    for kf in kfs:
        assert kf.points.shape == (240, 320, 3) and kf.confidence.shape == (240, 320)
        assert kf.image.shape == (240, 320, 3)
        valid = kf.confidence > 0
        assert valid.sum() >= 50
        assert (kf.points[valid][:, 2] > 0).all()
        # pointmap depth (scale from the trajectory alignment, the keyframe's Sim(3) scale folded in) vs GT depth
        gt = sequence[kf.frame_index].depth
        s = res.scale * np.cbrt(np.linalg.det(kf.T_wc[:3, :3]))
        rel = np.abs(kf.points[..., 2][valid] * s - gt[valid]) / gt[valid]
        assert np.median(rel) < 0.05, (kf.id, np.median(rel))
    # at least one keyframe got a dense pointmap beyond its sparse points
    assert max(((k.confidence > 0) & (k.confidence < 1)).sum() for k in kfs) > 1000


@pytest.mark.parametrize("split", [4, 25])  # while initialising, and with a map
def test_state_dict_round_trip(sequence, split):
    cfg = ClassicalTrackingConfig(dense=False)
    a = ClassicalFrontend(cfg, sequence[0].intrinsics)
    for f in sequence[:split]:
        a.track(f)
    state = a.state_dict()
    for k, v in state.items():
        assert isinstance(v, (np.ndarray, str, int, float)), k
    b = ClassicalFrontend(cfg, sequence[0].intrinsics)
    b.load_state_dict(state)
    for f in sequence[split:split + 12]:
        ra, rb = a.track(f), b.track(f)
        assert ra.status == rb.status
        if ra.T_wc is None:
            assert rb.T_wc is None
        else:
            np.testing.assert_allclose(ra.T_wc, rb.T_wc, atol=1e-9)
    assert [i for i, _, _ in a.trajectory()] == [i for i, _, _ in b.trajectory()]
    # the end-of-stream refinement needs the per-frame observations: the restored frontend has them too
    moved_a, moved_b = a.flush(), b.flush()
    assert sorted(moved_a) == sorted(moved_b)
    for (_, _, A), (_, _, B) in zip(a.trajectory(), b.trajectory(), strict=True):
        np.testing.assert_allclose(A, B, atol=1e-9)
    other = ClassicalFrontend(cfg, Intrinsics(100, 100, 50, 50, 320, 240))
    with pytest.raises(ValueError):
        other.load_state_dict(state)


def test_pure_rotation_does_not_initialise():
    scene = make_scene(1)
    K = synthetic_intrinsics(160, 120)
    T0 = render_sequence(1, 1, 160, 120)[0].gt_T_wc
    fe = ClassicalFrontend(ClassicalTrackingConfig(), K)
    for i in range(20):  # 0.6 degrees per frame about the camera centre, no translation
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ so3_exp(np.array([0.3, 1.0, 0.1]) / np.linalg.norm([0.3, 1.0, 0.1]) * 0.0105 * i)
        v = render_view(scene, T, K)
        r = fe.track(Frame(i, i / 30.0, v.image, K))
        assert r.status == TrackStatus.INITIALIZING and r.T_wc is None
    assert fe.trajectory() == []


def test_rolling_shutter_correction():
    """A rolling-shutter image (row v rendered at the pose of its read-out time while the camera turns) is resampled
    to the middle row's time with the angular velocity measured from the two previous frames' tracks."""
    scene = make_scene(1)
    K = synthetic_intrinsics(96, 72)
    h = K.height
    T_mid = render_sequence(1, 1, 96, 72)[0].gt_T_wc
    omega = np.array([0.8, 4.0, 0.6])  # rad/s, camera frame (a fast turn)
    readout, dt = 0.03, 1 / 30.0
    rs = np.zeros((h, K.width, 3), np.uint8)
    for v in range(h):
        T = T_mid.copy()
        T[:3, :3] = T_mid[:3, :3] @ so3_exp(omega * (v - h / 2) / h * readout)
        rs[v] = render_view(scene, T, K).image[v]
    gs = render_view(scene, T_mid, K).image
    cfg = ClassicalTrackingConfig(rolling_shutter_readout_s=readout)
    fe = ClassicalFrontend(cfg, K)
    # the two previous frames: tracks turned by the body rotation exp(omega dt) between them
    rng = np.random.default_rng(0)
    uv0 = np.stack([rng.uniform(5, 90, 50), rng.uniform(5, 66, 50)], 1)
    b0 = np.linalg.solve(K.K, np.concatenate([uv0, np.ones((50, 1))], 1).T).T
    b1 = b0 @ so3_exp(omega * dt)  # rays in the newer camera: exp(omega dt)^T b
    uv1 = (b1 @ K.K.T)[:, :2] / (b1 @ K.K.T)[:, 2:]
    fe.prev2_ids, fe.prev2_uv, fe.prev2_ts = np.arange(50), uv0.astype(np.float32), 0.0
    fe.prev_ids, fe.prev_uv, fe.prev_ts = np.arange(50), uv1.astype(np.float32), dt
    np.testing.assert_allclose(fe._angular_velocity(), omega, atol=0.05)
    fixed = fe._prepare(Frame(2, 2 * dt, rs, K))
    inner = (slice(8, h - 8), slice(8, K.width - 8))

    def err(a):
        return np.abs(a[inner].astype(float) - gs[inner].astype(float)).mean()

    assert err(fixed) < 0.6 * err(rs)  # what stays is resampling blur of the sharp synthetic texture
    # global shutter (the default): the frame is left as it is
    fe0 = ClassicalFrontend(ClassicalTrackingConfig(), K)
    assert np.array_equal(fe0._prepare(Frame(0, 0.0, rs, K)), rs)


def test_bad_frames_are_refused(sequence):
    fe = ClassicalFrontend(ClassicalTrackingConfig(), sequence[0].intrinsics)
    small = Intrinsics(100, 100, 40, 30, 80, 60)
    with pytest.raises(ValueError):
        fe.track(Frame(0, 0.0, np.zeros((60, 80, 3), np.uint8), small))
    with pytest.raises(ValueError):
        ClassicalFrontend(ClassicalTrackingConfig(), "not intrinsics")


def test_distorted_input_is_undistorted(sequence):
    """A frame whose intrinsics carry distortion goes through the undistortion remap before tracking."""
    k = sequence[0].intrinsics
    kd = Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height, (0.05, 0.0, 0.0, 0.0, 0.0))
    fe = ClassicalFrontend(ClassicalTrackingConfig(), kd)
    assert fe.intrinsics.has_distortion is False
    f = Frame(0, 0.0, sequence[0].image, kd)
    img = fe._prepare(f)
    assert img.shape == f.image.shape and not np.array_equal(img, f.image)
    assert np.array_equal(fe._prepare(sequence[0]), sequence[0].image)  # already pinhole: untouched


def test_lost_then_relocalized(sequence):
    """Blank frames lose every track (status lost, a held pose); the next real view is found again by ORB matching
    against the keyframes and PnP, close to where the camera truly is."""
    from omgs_engine.eval.trajectory import umeyama

    fe = ClassicalFrontend(ClassicalTrackingConfig(dense=False), sequence[0].intrinsics)
    for f in sequence[:30]:
        fe.track(f)
    traj = fe.trajectory()
    s, R, t = umeyama(np.stack([T[:3, 3] for _, _, T in traj]), np.stack([sequence[i].gt_T_wc[:3, 3] for i, _, _ in traj]))
    for i in range(30, 33):
        r = fe.track(Frame(i, sequence[i].timestamp, np.zeros_like(sequence[i].image), sequence[i].intrinsics))
        assert r.status == TrackStatus.LOST and r.T_wc is not None
    r = fe.track(sequence[40])
    assert r.status == TrackStatus.RELOCALIZED
    assert np.linalg.norm(s * R @ r.T_wc[:3, 3] + t - sequence[40].gt_T_wc[:3, 3]) < 0.03
    r = fe.track(sequence[41])
    assert r.status == TrackStatus.TRACKING
    assert [i for i, _, _ in fe.trajectory()] == list(range(33)) + [40, 41]


def test_background_keyframe_work_equals_synchronous(sequence, tracked):
    """Bundle adjustment, ORB and pointmaps in the background thread change nothing but where the time is spent."""
    fe_bg, res_bg = tracked  # the default: background_keyframes=True
    fe_sync = ClassicalFrontend(ClassicalTrackingConfig(background_keyframes=False), sequence[0].intrinsics)
    res_sync = [fe_sync.track(f) for f in sequence]
    assert [r.is_keyframe for r in res_bg] == [r.is_keyframe for r in res_sync]
    for (i, _, A), (j, _, B) in zip(fe_bg.trajectory(), fe_sync.trajectory(), strict=True):
        assert i == j
        np.testing.assert_allclose(A, B, atol=1e-9)
    for a, b in zip(fe_bg.keyframes(), fe_sync.keyframes(), strict=True):
        np.testing.assert_allclose(a.T_wc, b.T_wc, atol=1e-9)
        np.testing.assert_allclose(a.points, b.points, atol=1e-6)
        np.testing.assert_array_equal(a.confidence, b.confidence)
    # a keyframe made after initialisation is answered with its PnP pose; the next answer reports where the
    # adjustment moved it (the synchronous frontend answers the adjusted pose at once)
    k = next(i for i, r in enumerate(res_bg) if r.is_keyframe and "new_keyframes" not in r.info)
    kid = res_bg[k].new_keyframe.id
    assert kid in res_bg[k + 1].moved_keyframes
    np.testing.assert_allclose(res_bg[k + 1].moved_keyframes[kid], res_sync[k].new_keyframe.T_wc, atol=1e-9)
    fe_sync.close()


def test_pending_pointmap_is_waited_for(sequence):
    """A keyframe handed out before its pointmap is done: the first reader waits, and close() finishes the work."""
    fe = ClassicalFrontend(ClassicalTrackingConfig(), sequence[0].intrinsics)
    kfs = []
    for f in sequence[:30]:
        r = fe.track(f)
        kfs += r.info.get("new_keyframes") or ([r.new_keyframe] if r.is_keyframe else [])
    assert len(kfs) >= 3
    for kf in kfs:
        assert kf.points.shape == (240, 320, 3) and kf.confidence.shape == (240, 320)
        assert kf.pointmap_ready and (kf.confidence > 0).sum() > 100
    moved = fe.flush()
    assert all(T.shape == (4, 4) for T in moved.values())
    fe.close()
    fe.close()  # idempotent


def test_final_refinement_at_end_of_stream(sequence):
    """flush(): bundle adjustment over all keyframes and each frame re-solved against it; it reports the keyframes it
    moved, re-solves most tracked frames, and the trajectory stays as accurate (it is ~1 % of the path already)."""
    out = {}
    for refine in (False, True):
        fe = ClassicalFrontend(ClassicalTrackingConfig(final_refinement=refine, dense=False), sequence[0].intrinsics)
        for f in sequence:
            fe.track(f)
        moved = fe.flush()
        out[refine] = (_ate(fe, sequence).ate_rmse_m, moved, fe.refined_frames)
        assert fe.flush() == {}  # nothing new the second time
    assert out[False][2] == 0 and out[True][2] >= N_FRAMES // 2
    assert len(out[True][1]) >= 2
    assert out[True][0] <= 1.1 * out[False][0] + 1e-4


def test_adjustment_applied_when_ready_keeps_every_frame_and_reports_moves(sequence):
    """wait_for_ba=False (live sessions): the frame after a keyframe does not wait; the adjustment lands later, every
    keyframe's adjusted pose is still reported (in some later answer or by flush), and the accuracy holds."""
    fe = ClassicalFrontend(ClassicalTrackingConfig(wait_for_ba=False, dense=False), sequence[0].intrinsics)
    results = [fe.track(f) for f in sequence]
    reported = {k for r in results for k in r.moved_keyframes} | set(fe.flush())
    made = {kf.id for r in results for kf in (r.info.get("new_keyframes") or ([r.new_keyframe] if r.is_keyframe
                                                                                else []))}
    init_pair = set(k.id for k in results[fe.init_frames - 1].info["new_keyframes"])
    assert made - init_pair <= reported  # the init pair is adjusted before it is handed out
    assert [i for i, _, _ in fe.trajectory()] == list(range(N_FRAMES))
    path = float(np.linalg.norm(np.diff(np.stack([f.gt_T_wc[:3, 3] for f in sequence]), axis=0), axis=1).sum())
    assert _ate(fe, sequence).ate_rmse_m < 0.01 * path
    fe.close()


def test_backward_keyframe_maps_the_frames_before_the_pair(tum_rpy_path):
    """On the real clip the initialisation pair forms late (frames 14 and 24); with ``init_backward_keyframe`` an
    earlier buffered frame posed by PnP becomes a keyframe too, with points of its own triangulated against the
    reference, and is handed out with the pair (the current keyframe last)."""
    from omgs_engine.datasets import open_dataset

    frames = list(open_dataset(f"tum:{tum_rpy_path}", size=(320, 240), max_frames=32))
    fe = ClassicalFrontend(ClassicalTrackingConfig(init_backward_keyframe=True), frames[0].intrinsics)
    results = [fe.track(f) for f in frames]
    fe.flush()
    init = results[fe.init_frames - 1]
    made = init.info["new_keyframes"]
    assert len(made) == 3 and made[-1].id == init.new_keyframe.id
    ref, back = made[0], made[1]
    assert back.frame_index < ref.frame_index
    assert fe.frames[back.frame_index]["source"] == "keyframe"
    own = [p for p, o in fe.map.obs.items() if back.id in o and ref.id in o]
    assert len(own) >= fe.cfg.min_tracked_points
    assert [i for i, _, _ in fe.trajectory()] == list(range(len(frames)))
    # off (the default): the pair alone
    fe0 = ClassicalFrontend(ClassicalTrackingConfig(), frames[0].intrinsics)
    res0 = [fe0.track(f) for f in frames]
    assert len(res0[fe0.init_frames - 1].info["new_keyframes"]) == 2


def test_noise_and_still_frames_never_raise_and_tracking_goes_on(sequence):
    """Frames of random noise, and the same frame over and over, made the two-view initialisation raise cv2.error
    (five-point solver) out of track(). Before the map they are initialising frames, after it lost ones; the
    sequence that follows initialises and tracks as usual."""
    K = sequence[0].intrinsics
    noise = [np.random.default_rng(s).integers(0, 256, (K.height, K.width, 3), dtype=np.uint8) for s in range(3)]
    fe = ClassicalFrontend(ClassicalTrackingConfig(), K)
    try:
        i = 0

        def push(image):
            nonlocal i
            r = fe.track(Frame(i, i / 30.0, image, K))
            i += 1
            return r

        before = [push(noise[0]) for _ in range(6)] + [push(noise[k % 3]) for k in range(4)]
        before += [push(sequence[0].image) for _ in range(4)]  # a still camera
        assert all(r.status == TrackStatus.INITIALIZING and r.T_wc is None for r in before)
        first = [push(f.image) for f in sequence[:20]]
        assert fe.initialized and first[-1].status == TrackStatus.TRACKING
        after = [push(noise[1]) for _ in range(5)] + [push(noise[k % 3]) for k in range(5)]
        assert all(r.status == TrackStatus.LOST and r.T_wc is not None for r in after)
        back = [push(f.image) for f in sequence[20:]]
        assert back[-1].status in (TrackStatus.TRACKING, TrackStatus.RELOCALIZED)
        assert sum(r.status == TrackStatus.LOST for r in back) <= 3
    finally:
        fe.close()


def _replayed(frames: list[Frame], order: list[int]) -> list[Frame]:
    """The frames in ``order`` as one stream: new indices and timestamps at 30 fps."""
    return [dataclasses.replace(frames[j], index=i, timestamp=i / 30.0) for i, j in enumerate(order)]


@pytest.mark.parametrize("revisit_deg", [5.0, 0.0])
def test_a_revisit_or_a_camera_standing_still_adds_no_keyframe(sequence, revisit_deg):
    """The path walked out, back and out again, then the camera held still: after the first pass every view is
    covered by a keyframe, so the parallax and interval rules add none (``keyframe_revisit_angle_deg``); with the
    rule off (0) they go on adding keyframes by time and by distance from the last one."""
    n = len(sequence)
    order = list(range(n)) + list(range(n - 2, 0, -1)) + list(range(n)) + [n - 1] * 60
    stream = _replayed(sequence, order)
    fe = ClassicalFrontend(ClassicalTrackingConfig(keyframe_revisit_angle_deg=revisit_deg), sequence[0].intrinsics)
    results = [(f.index, fe.track(f)) for f in stream]
    made = [i for i, r in results if r.is_keyframe]
    # every keyframe after initialisation says which rule made it; a frame that is none says nothing
    reasons = {i: r.info.get("keyframe_reason") for i, r in results}
    assert all(reasons[i] in ("relocalized", "tracked_ratio", "parallax", "interval") for i in made if i > made[1])
    assert all(reasons[i] is None for i, r in results if not r.is_keyframe)
    first_pass = [i for i in made if i < n]
    later = [i for i in made if i >= n + 2]  # the turn itself may still add one
    still = [i for i in made if i >= len(order) - 60]
    assert len(first_pass) >= 4
    if revisit_deg > 0:
        assert len(later) <= 1 and still == []  # (the tracked-ratio rule may still add one where tracks thin out)
        _, _, T_end = fe.trajectory()[-1]
        np.testing.assert_allclose(T_end[:3, 3], fe.trajectory()[n - 1][2][:3, 3], atol=0.02)  # still on the path
    else:
        assert len(later) >= 6 and len(still) >= 2  # the way back, the second pass, the still camera (by time)
