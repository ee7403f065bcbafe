"""Device pose priors: the robust Sim(3), the online alignment (jumps, single bad poses), the per-frame motion check,
and the session's answers (device pose before initialisation, carrying a lost frontend, provisional poses)."""

from __future__ import annotations

import numpy as np
import pytest

from omgs_engine.camera import Intrinsics
from omgs_engine.config import DevicePriorConfig
from omgs_engine.frame import DevicePose, Frame
from omgs_engine.lie import so3_exp, so3_log
from omgs_engine.system.device import PoseAnswerer
from omgs_engine.tracking.base import TrackResult, TrackStatus
from omgs_engine.tracking.prior import DeviceAlignment, check_device_motion, robust_sim3

A_S, A_R, A_T = 2.5, so3_exp(np.array([0.3, -0.8, 0.5])), np.array([1.0, -2.0, 0.5])


def _walk(n: int, seed: int = 0) -> np.ndarray:
    """A hand-held camera path in the device's world, metres: [n, 4, 4]."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    out = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        out[i, :3, :3] = so3_exp(np.array([0.3 * np.sin(t[i]), 0.5 * t[i], 0.1 * np.cos(2 * t[i])]))
        out[i, :3, 3] = [0.3 * np.sin(0.7 * t[i]), 0.1 * t[i], 0.05 * np.cos(1.3 * t[i])]
    out[:, :3, 3] += 0.001 * rng.normal(size=(n, 3))
    return out


def _to_est(T_dev: np.ndarray) -> np.ndarray:
    """The same cameras in a frontend's world: T_dev = A T_est with A = (A_S, A_R, A_T)."""
    out = np.array(T_dev)
    out[:, :3, :3] = np.einsum("ij,njk->nik", A_R.T, T_dev[:, :3, :3])
    out[:, :3, 3] = (T_dev[:, :3, 3] - A_T) @ A_R / A_S
    return out


def _noisy(T: np.ndarray, seed: int, noise_m: float = 0.01, noise_deg: float = 0.5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.array(T)
    for i in range(len(T)):
        out[i, :3, :3] = out[i, :3, :3] @ so3_exp(np.radians(noise_deg) / np.sqrt(3) * rng.normal(size=3))
        out[i, :3, 3] += noise_m / np.sqrt(3) * rng.normal(size=3)
    return out


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(R))))


def test_robust_sim3_recovers_a_known_similarity_despite_noise_and_outliers():
    dev = _walk(150)
    est = _to_est(dev)
    noisy = _noisy(dev, 1)
    noisy[40:46, :3, 3] += 0.5  # gross outliers
    fit = robust_sim3(est, noisy)
    assert fit.s == pytest.approx(A_S, rel=0.02)
    assert _angle_deg(fit.R.T @ A_R) < 0.3
    assert np.linalg.norm(fit.t - A_T) < 0.02
    assert not fit.inlier[40:46].any() and fit.inlier.sum() >= 140
    assert fit.residual_m < 0.02 and fit.scale_std < 0.02 * A_S
    # the mapping and its inverse
    T = fit.apply(est[10])
    assert np.linalg.norm(T[:3, 3] - dev[10, :3, 3]) < 0.02
    assert np.allclose(fit.inverse_apply(T), est[10], atol=1e-9)
    with pytest.raises(ValueError, match="3 pose pairs"):
        robust_sim3(est[:2], noisy[:2])


def test_alignment_absorbs_a_jump_of_the_device_world_and_flags_a_single_bad_pose():
    n = 160
    dev = _walk(n, 2)
    est = _to_est(dev)
    raw = _noisy(dev, 3)
    jump = np.array([0.03, -0.04, 0.02])  # 5.4 cm, from frame 90 on
    raw[90:, :3, 3] += jump
    raw[120, :3, 3] += [0.0, 0.0, 0.3]  # one wild pose
    al = DeviceAlignment(min_pairs=8)
    found = []
    for i in range(n):
        j = al.add_pair(i, est[i], raw[i], 1.0)
        if j is not None:
            found.append(j)
    assert [j["frame"] for j in found] == [90]
    assert np.linalg.norm(al.offset - jump) < 0.01  # refined on the pairs around the jump
    assert al.outliers == [120]
    assert al.aligned
    st = al.status()
    assert st["scale"] == pytest.approx(A_S, rel=0.02) and st["jumps"][0]["frame"] == 90
    # the answered poses stay in the world before the jump
    T = al.to_device(est[150])
    assert np.linalg.norm(T[:3, 3] - dev[150, :3, 3]) < 0.015
    world = al.world_poses({i: est[i] for i in range(n)})
    err = [np.linalg.norm(world[i][:3, 3] - dev[i, :3, 3]) for i in range(n)]
    assert np.sqrt(np.mean(np.square(err))) < 0.01


def _unit(seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=3)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_jump_inside_the_device_noise_is_found_at_its_frame_and_costs_the_scale_nothing(seed):
    """A 3 cm jump under 1 cm of device noise: inside six sigmas of one frame-to-frame step, so the step test alone
    missed it now and then, and the scale then took the jump in (up to 24 % off on the TUM clip's path). The change
    point of the residuals finds it at its frame, and its offset is measured on the pairs around it."""
    n, at = 200, 80 + 10 * seed
    dev = _walk(n, 10 + seed)
    est = _to_est(dev)
    raw = _noisy(dev, 20 + seed)
    jump = 0.03 * _unit(seed)
    raw[at:, :3, 3] += jump
    al = DeviceAlignment(min_pairs=8)
    for i in range(n):
        al.add_pair(i, est[i], raw[i], 1.0)
    assert [j["frame"] for j in al.jumps] == [at]
    assert np.linalg.norm(al.offset - jump) < 0.01  # measured on 10 pairs on each side
    fit = al.fit_result
    assert fit.s == pytest.approx(A_S, rel=0.01)
    assert al.status()["jumps"][0]["size_m"] == pytest.approx(0.03, abs=0.01)


def test_a_jump_of_the_frontend_is_not_taken_for_the_device_s():
    n = 160
    dev = _walk(n, 4)
    est = _to_est(dev)
    est[100:, :3, 3] += np.array([0.05, 0.0, 0.0]) / A_S  # the frontend relocalised 5 cm off; the device is smooth
    raw = _noisy(dev, 5)
    al = DeviceAlignment(min_pairs=8)
    for i in range(n):
        al.add_pair(i, est[i], raw[i], 1.0)
    assert al.jumps == []
    assert np.allclose(al.offset, 0.0)


def test_wild_motion_is_named():
    a = np.eye(4)
    b = np.eye(4)
    b[:3, 3] = [1.0, 0.0, 0.0]
    assert "m/s" in check_device_motion(a, 1 / 30, b, 5.0, 1000.0)
    assert check_device_motion(a, 1.0, b, 5.0, 1000.0) is None
    c = np.eye(4)
    c[:3, :3] = so3_exp(np.array([0.0, 1.5, 0.0]))
    assert "deg/s" in check_device_motion(a, 1 / 30, c, 5.0, 1000.0)
    assert check_device_motion(None, 1 / 30, c, 5.0, 1000.0) is None


K = Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)


def _frame(i: int, T: np.ndarray | None, weight: float = 1.0, reason: str | None = None) -> Frame:
    dev = None if T is None else DevicePose(T, None, weight, reason)
    return Frame(i, i / 30.0, np.zeros((48, 64, 3), np.uint8), K, device=dev)


def test_answers_with_device_poses_pose_every_frame_and_carry_a_lost_frontend():
    n = 60
    dev = _walk(n, 4)
    est = _to_est(dev)
    pa = PoseAnswerer(DevicePriorConfig(min_pairs=8))
    out = []
    for i in range(n):
        f, verdict = pa.screen(_frame(i, dev[i]))
        assert verdict == {"device_pose": "used"}
        if i < 3:
            r = TrackResult(i, i / 30.0, None, TrackStatus.INITIALIZING)
        elif 40 <= i < 45:
            r = TrackResult(i, i / 30.0, est[i] + 0.5, TrackStatus.LOST)  # a motion-model guess, off
        else:
            r = TrackResult(i, i / 30.0, est[i], TrackStatus.TRACKING)
        out.append(pa.answer(f, r, verdict))
        if 40 <= i < 45:
            assert pa.status()["carrying"]
    assert all(a.T_wc is not None for a in out)
    assert [a.info["pose_source"] for a in out[:3]] == ["device"] * 3
    assert all(a.info["pose_source"] == "device" for a in out[40:45])
    assert pa.counts["device_carried"] == 5
    assert all(a.info["pose_source"] == "tracked" for a in out[50:])
    assert all(a.info["world"] == "device" for a in out)
    err = max(np.linalg.norm(a.T_wc[:3, 3] - dev[a.index, :3, 3]) for a in out)
    assert err < 0.01
    st = pa.status()
    assert not st["carrying"] and st["alignment"]["aligned"]
    assert st["alignment"]["scale"] == pytest.approx(A_S, rel=0.02)
    # a view sent in the device's world comes back to the frontend's
    assert np.allclose(pa.from_world(out[55].T_wc), est[55], atol=0.01)


def test_bad_device_poses_are_rejected_per_frame_with_the_reason():
    pa = PoseAnswerer(DevicePriorConfig())
    T = np.eye(4)
    f, v = pa.screen(_frame(0, T))
    assert v["device_pose"] == "used" and f.device is not None
    far = np.eye(4)
    far[:3, 3] = [3.0, 0.0, 0.0]
    f, v = pa.screen(_frame(1, far))  # 3 m in 1/30 s
    assert v["device_pose"] == "rejected" and "m/s" in v["device_pose_reason"] and f.device is None
    f, v = pa.screen(_frame(2, T, 0.0, "device_pose has NaN or infinite values"))
    assert v == {"device_pose": "rejected", "device_pose_reason": "device_pose has NaN or infinite values"}
    f, v = pa.screen(_frame(3, T, 0.3, "the device reports limited tracking"))
    assert v["device_pose"] == "down_weighted" and f.device.weight == 0.3
    assert pa.counts["device_rejected"] == 2 and pa.counts["device_down_weighted"] == 1
    off = PoseAnswerer(DevicePriorConfig(enabled=False))
    f, v = off.screen(_frame(0, T))
    assert v["device_pose"] == "ignored" and f.device is None


def test_provisional_pose_while_initialising_without_a_device():
    pa = PoseAnswerer(DevicePriorConfig())
    R = so3_exp(np.array([0.0, 0.1, 0.0]))
    r = TrackResult(3, 0.1, None, TrackStatus.INITIALIZING, info={"provisional_R_wc": R})
    a = pa.answer(_frame(3, None), r, {})
    assert a.info["provisional"] and a.info["pose_source"] == "rotation_only" and a.status == TrackStatus.INITIALIZING
    assert np.allclose(a.T_wc[:3, :3], R) and np.allclose(a.T_wc[:3, 3], 0)
    assert "provisional_R_wc" not in a.info
    off = PoseAnswerer(DevicePriorConfig(), provisional=False)
    assert off.answer(_frame(3, None), r, {}).T_wc is None
    tracked = pa.answer(_frame(4, None), TrackResult(4, 0.13, np.eye(4), TrackStatus.TRACKING), {})
    assert not tracked.info["provisional"] and tracked.info["pose_source"] == "tracked"


def test_the_device_gravity_gives_the_session_its_up_and_a_bad_reading_is_ignored():
    """Frames whose device poses carry gravity (ARKit's world: y up, gravity [0, -1, 0], with a little noise): the
    status reports the session's down and up; one reading 90 degrees off is ignored with the reason, its pose used."""
    pa = PoseAnswerer(DevicePriorConfig())
    rng = np.random.default_rng(0)
    for i in range(10):
        g = np.array([0.0, -9.81, 0.0]) + 0.05 * rng.normal(size=3)
        _, v = pa.screen(Frame(i, i / 30.0, np.zeros((4, 4, 3), np.uint8), Intrinsics(4, 4, 2, 2, 4, 4),
                               device=DevicePose(np.eye(4), g, 1.0, None)))
        assert v == {"device_pose": "used"}
    _, v = pa.screen(Frame(10, 10 / 30.0, np.zeros((4, 4, 3), np.uint8), Intrinsics(4, 4, 2, 2, 4, 4),
                           device=DevicePose(np.eye(4), np.array([1.0, 0.0, 0.0]), 1.0, None)))
    assert v["device_pose"] == "used" and "90.0 degrees" in v["gravity_reason"]
    g = pa.status()["gravity"]
    assert g["frames"] == 10 and g["ignored"] == 1
    np.testing.assert_allclose(g["up"], [0.0, 1.0, 0.0], atol=0.01)
    np.testing.assert_allclose(g["down"], -np.array(g["up"]))
    again = PoseAnswerer(DevicePriorConfig())
    again.load_state_dict(pa.state_dict())
    assert again.status()["gravity"] == g
    assert PoseAnswerer(DevicePriorConfig()).status() is None  # no device, no gravity


def _first_posed(noise_m: float, seed: int = 0):
    """The classical frontend on the synthetic walk with device poses = ground truth + ``noise_m`` RMS position noise:
    the result that ended initialisation and the device noise it estimated on the way."""
    from dataclasses import replace

    from omgs_engine.config import load_config
    from omgs_engine.datasets import open_dataset
    from omgs_engine.tracking import make_frontend

    frames = list(open_dataset("synthetic:0", size=(160, 120), max_frames=20))
    rng = np.random.default_rng(seed)
    fe = make_frontend(load_config(None), frames[0].intrinsics)
    noise = []
    try:
        for f in frames:
            T = f.gt_T_wc.copy()
            T[:3, 3] += noise_m / np.sqrt(3.0) * rng.normal(size=3)
            r = fe.track(replace(f, device=DevicePose(T, None, 1.0, None)))
            if r.info.get("init_device_noise_m") is not None:
                noise.append(r.info["init_device_noise_m"])
            if r.status is not TrackStatus.INITIALIZING:
                return f.index, r.info, noise
    finally:
        close = getattr(fe, "close", None)
        if close is not None:
            close()
    raise AssertionError("never initialised")


def test_a_precise_device_initialises_at_once_and_a_noisy_baseline_does_not_count():
    """The device baseline that triggers initialisation must beat the device's own noise: with 3 cm of noise a
    3-4 cm "baseline" is noise (on the TUM clip with 1 cm of noise it triggered a two-view pair of 0.5 degrees at frame
    5, and the frontend then lost 27 frames)."""
    at, info, _ = _first_posed(0.001)
    assert "init_by_device_baseline_m" in info and at <= 6
    at_noisy, info_noisy, noise = _first_posed(0.03)
    assert "init_by_device_baseline_m" not in info_noisy  # the frontend's own two-view test initialised
    assert noise and 0.02 < np.median(noise) < 0.04  # the noise is estimated from the device track itself
    assert at_noisy >= at


def test_the_alignment_bench_finds_each_seed_s_jump_on_a_perfect_frontend():
    """``omgs bench device --alignment-seeds``: the estimator alone over corruption seeds (1 cm, 0.5 degrees, 1 %
    drift, a 5 cm jump), the ground truth standing for a perfect frontend."""
    from omgs_engine.bench.device import alignment_seeds
    from omgs_engine.config import load_config
    from omgs_engine.datasets import open_dataset

    frames = list(open_dataset("synthetic:0", size=(80, 60), max_frames=120))
    out = alignment_seeds(frames, load_config(None), 3)
    assert len(out["per_seed"]) == 3 and out["summary"]["jumps_missed"] == 0
    assert all(abs(r["jumps_found"][0] - r["jump_frame"]) <= 1 for r in out["per_seed"])
    assert out["summary"]["scale_rel_error_max"] < 0.02  # the target of the device benchmark
