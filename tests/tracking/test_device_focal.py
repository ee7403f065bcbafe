"""Focal length from the first frames (intrinsics withheld): the per-model costs, the estimate on a rotating camera
(projected points, and frames of the synthetic scene rendered by the ray caster), and too little motion."""

from __future__ import annotations

import numpy as np
import pytest

from omgs_engine.lie import so3_exp
from omgs_engine.tracking.focal import (essential_cost, estimate_focal, estimate_focal_from_pairs, homography_cost,
                                        pair_models)

F_TRUE, W, H = 140.0, 160, 120
CX, CY = (W - 1) / 2, (H - 1) / 2


def _K(f=F_TRUE):
    return np.array([[f, 0, CX], [0, f, CY], [0, 0, 1.0]])


def _project(X, R, t=np.zeros(3)):
    Y = X @ R.T + t
    return Y[:, :2] / Y[:, 2:] * F_TRUE + [CX, CY], Y[:, 2]


def _pairs(rotating: bool, n: int = 6, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-4, 4, (800, 2)), rng.uniform(3, 8, 800)]
    out = []
    for i in range(n):
        R1 = so3_exp(np.array([0.03 * i, 0.05 * i, 0.01 * i]))
        R2 = R1 @ so3_exp(np.array([0.05, 0.25, 0.03]))
        t = np.zeros(3) if rotating else np.array([0.6, 0.1, 0.2])
        a, za = _project(X, R1)
        b, zb = _project(X, R2, t)
        ok = (za > 0) & (zb > 0) & np.all((a > 0) & (a < [W, H]) & (b > 0) & (b < [W, H]), axis=1)
        out.append((a[ok] + 0.3 * rng.normal(size=a[ok].shape), b[ok] + 0.3 * rng.normal(size=b[ok].shape)))
    return out


def test_costs_are_smallest_at_the_true_focal_length():
    (a, b), = _pairs(True, 1)
    Hm, _, _, mask = pair_models(a, b)
    assert mask.mean() > 0.9
    costs = {f: homography_cost(Hm, f, CX, CY) for f in (0.7 * F_TRUE, F_TRUE, 1.4 * F_TRUE)}
    assert min(costs, key=costs.get) == F_TRUE
    # the essential-matrix test on the exact fundamental matrix of a translating camera: zero only at the true focal
    R, t = so3_exp(np.array([0.05, 0.25, 0.03])), np.array([0.6, 0.1, 0.2])
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    Fm = np.linalg.inv(_K()).T @ E @ np.linalg.inv(_K())
    assert essential_cost(Fm, F_TRUE, CX, CY) < 1e-9
    assert essential_cost(Fm, 0.7 * F_TRUE, CX, CY) > 0.01 and essential_cost(Fm, 1.4 * F_TRUE, CX, CY) > 0.01


@pytest.mark.parametrize("rotating", [True, False])
def test_focal_from_point_pairs(rotating):
    est = estimate_focal_from_pairs(_pairs(rotating), W, H)
    assert est is not None and est.pairs >= 3
    # the rotation model (with the joint refinement) is the accurate one; the essential test is weaker (per-pair
    # fundamental matrices from RANSAC, no refinement)
    assert est.f == pytest.approx(F_TRUE, rel=0.03 if rotating else 0.08)
    assert est.models["rotation" if rotating else "essential"] >= 3
    assert 0 < est.std < 0.08 * est.f
    assert est.to_dict()["rel_std"] == pytest.approx(est.std / est.f)


@pytest.fixture(scope="module")
def turning():
    """Frames of the synthetic scene seen by a camera turning on the spot, and their exact intrinsics."""
    from omgs_engine.datasets.synthetic import camera_path, make_scene, render_view, synthetic_intrinsics

    scene = make_scene(3, 6)
    K = synthetic_intrinsics(W, H)
    T0 = camera_path(3, 1, scene)[0]
    images = []
    for i in range(24):
        a = i / 30.0
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ so3_exp(np.array([0.15 * np.sin(2 * a), 0.6 * a, 0.05 * np.sin(3 * a)]))
        images.append(render_view(scene, T, K).image)
    return images, K


def test_focal_of_a_camera_turning_in_the_synthetic_scene(turning):
    images, K = turning
    est = estimate_focal(images)
    assert est is not None
    assert est.f == pytest.approx(K.fx, rel=0.05)
    # a camera that does not move gives no estimate rather than a guess
    assert estimate_focal([images[0]] * 10) is None


def test_session_holds_frames_back_then_tracks_with_the_estimate(turning):
    from dataclasses import replace

    from omgs_engine.frame import Frame
    from omgs_engine.system.device import FocalBuffer

    images, K = turning
    guess = replace(K, fx=1.3 * K.fx, fy=1.3 * K.fx)  # a 60-degree guess, say: 30 % off
    buf = FocalBuffer(frames=20, max_rel_std=0.1)
    frames = [Frame(i, i / 30.0, im, guess) for i, im in enumerate(images)]
    assert all(buf.add(f) == [] for f in frames[:19]) and buf.info["state"] == "collecting"
    ready = buf.add(frames[19])
    assert [f.index for f in ready] == list(range(20))
    assert buf.info["estimated"] and buf.info["f"] == pytest.approx(K.fx, rel=0.05)
    assert all(f.intrinsics.fx == buf.K.fx for f in ready)
    assert buf.add(frames[20])[0].intrinsics == buf.K  # later frames take the estimate too
    still = FocalBuffer(frames=6, max_rel_std=0.1)
    out = [still.add(Frame(i, i / 30.0, images[0], guess)) for i in range(6)][-1]
    assert still.info["state"] == "fallback" and "too little camera motion" in still.info["reason"]
    assert out[0].intrinsics == guess


@pytest.fixture(scope="module")
def walk():
    from omgs_engine.datasets.synthetic import render_sequence

    return list(render_sequence(0, 60, 320, 240))


def _tracked(frames, K, refine: bool):
    from dataclasses import replace

    from omgs_engine.config import ClassicalTrackingConfig
    from omgs_engine.eval.trajectory import ate
    from omgs_engine.tracking.classical import ClassicalFrontend

    fe = ClassicalFrontend(ClassicalTrackingConfig(), K)
    if refine:
        fe.refine_focal(K.fx, 0.1 * K.fx)
    for f in frames:
        fe.track(replace(f, intrinsics=K))
    fe.flush()
    traj = fe.trajectory()
    err = ate(np.array([t for _, t, _ in traj]), np.stack([T for _, _, T in traj]),
              np.array([f.timestamp for f in frames]), np.stack([f.gt_T_wc for f in frames])).ate_rmse_m
    return fe, err


@pytest.mark.parametrize("error", [0.08, -0.06])
def test_bundle_adjustment_refines_an_estimated_focal_length(walk, error):
    """The frontend told that its focal length is an estimate (8 % high, 6 % low) refines it in every bundle
    adjustment: it ends within 1 % of the truth, and the trajectory is more accurate than with the estimate held."""
    from dataclasses import replace

    K_true = walk[0].intrinsics
    K = replace(K_true, fx=K_true.fx * (1 + error), fy=K_true.fy * (1 + error))
    held, err_held = _tracked(walk, K, refine=False)
    fe, err = _tracked(walk, K, refine=True)
    assert held.focal_refined is None and held.K[0, 0] == K.fx
    assert fe.focal_refined["adjustments"] >= 3
    assert fe.focal_refined["f"] == pytest.approx(K_true.fx, rel=0.01)
    assert fe.K[0, 0] == fe.intrinsics.fx == fe.focal_refined["f"]
    assert 0 < fe.focal_refined["std"] < 0.02 * K_true.fx
    assert err < 0.8 * err_held
    # a checkpoint keeps the refined camera and the prior
    from omgs_engine.config import ClassicalTrackingConfig
    from omgs_engine.tracking.classical import ClassicalFrontend

    again = ClassicalFrontend(ClassicalTrackingConfig(), K)
    again.load_state_dict(fe.state_dict())
    assert again.K[0, 0] == fe.K[0, 0] and again.focal_prior == fe.focal_prior
    assert again.focal_refined == fe.focal_refined
    with pytest.raises(ValueError, match="positive and finite"):
        again.refine_focal(float("nan"), 1.0)


def test_a_session_without_intrinsics_reports_the_refined_focal_length():
    """SlamSystem with ``estimate_focal``: the status reports the estimate and, once bundle adjustment refined it,
    the focal length the frontend tracks with. This walk barely turns, so its estimate is poor (two frame pairs,
    about 23 % high; let through with a loose ``focal_max_rel_std``): the adjustments bring it close."""
    from dataclasses import replace

    from omgs_engine.config import OmgsConfig
    from omgs_engine.datasets.synthetic import render_sequence
    from omgs_engine.system import SlamSystem

    seq = list(render_sequence(0, 50, 160, 120))
    guess = replace(seq[0].intrinsics, fx=1.3 * seq[0].intrinsics.fx, fy=1.3 * seq[0].intrinsics.fx)
    cfg = OmgsConfig().merged({"mapping": {"map_resolution": 40, "iterations_per_keyframe": 1, "final_iterations": 1},
                               "semantics": {"enabled": False},
                               "system": {"track_long_side": None, "synchronous": True, "estimate_focal": True,
                                          "focal_frames": 30, "focal_max_rel_std": 0.5}})
    with SlamSystem(cfg) as system:
        for f in seq:
            system.push(replace(f, intrinsics=guess))
        live = system.status()["intrinsics_estimate"]
        system.finish()
        est = system.status()["intrinsics_estimate"]
    true_f = seq[0].intrinsics.fx
    assert est["estimated"] and abs(est["f"] / true_f - 1) > 0.1  # the estimate alone is far off
    # while streaming each adjustment only steps (0.5 % of f at this size, about 2 px at the corner), ...
    assert live["refined"]["adjustments"] >= 3 and live["refined"]["f"] < est["f"]
    # ... and the final one over every keyframe, under the estimate's loose prior, goes the rest of the way
    assert est["refined"]["adjustments"] > live["refined"]["adjustments"]
    assert abs(est["refined"]["f"] / true_f - 1) < 0.5 * abs(est["f"] / true_f - 1)


def test_local_adjustments_step_the_principal_point_and_the_final_one_takes_its_prior():
    """With ``focal_principal_sigma_px`` the principal point is refined like the focal length: a local adjustment
    may only step from the current point (half the PnP gate), the final one takes the loose prior it started from."""
    from omgs_engine.camera import Intrinsics
    from omgs_engine.config import ClassicalTrackingConfig
    from omgs_engine.tracking.classical import ClassicalFrontend

    cfg = ClassicalTrackingConfig()
    fe = ClassicalFrontend(cfg, Intrinsics(250.0, 250.0, 159.5, 119.5, 320, 240))
    try:
        assert fe._principal_prior_for(False) is None and fe._principal_prior_for(True) is None  # held
        fe.refine_focal(250.0, 25.0, 16.0)
        fe.K[0, 2], fe.K[1, 2] = 162.0, 117.0  # where earlier adjustments moved it
        assert fe._principal_prior_for(False) == (162.0, 117.0, 0.5 * cfg.pnp_reprojection_px)
        assert fe._principal_prior_for(True) == (159.5, 119.5, 16.0)
    finally:
        fe.close()
