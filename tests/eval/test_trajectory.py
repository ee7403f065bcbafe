"""Trajectory IO, association, Umeyama, ATE / RPE: known answers, and agreement with evo on the shared TUM sequence."""

from __future__ import annotations

import json

import numpy as np
import pytest

from omgs_engine.eval.trajectory import associate, ate, read_tum, rpe, umeyama, write_tum
from omgs_engine.lie import make_pose, se3_exp, so3_exp


def _random_traj(rng, n=50):
    poses = [np.eye(4)]
    for _ in range(n - 1):
        poses.append(poses[-1] @ se3_exp(np.r_[rng.normal(0, 0.02, 3), rng.normal(0, 0.03, 3)]))
    return np.arange(n) * 0.1, np.stack(poses)


def test_tum_round_trip(tmp_path, rng):
    t, T = _random_traj(rng, 20)
    write_tum(tmp_path / "a.txt", t + 1305031229.5, T)
    t2, T2 = read_tum(tmp_path / "a.txt")
    np.testing.assert_allclose(t2, t + 1305031229.5, atol=1e-6)
    np.testing.assert_allclose(T2, T, atol=1e-8)
    first = (tmp_path / "a.txt").read_text().splitlines()[1].split()
    assert len(first) == 8 and first[0] == "1305031229.500000"


def test_read_tum_errors_name_the_line(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("# header\n0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad.txt:3: expected 8 values"):
        read_tum(p)
    p.write_text("0.0 0 0 x 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad.txt:1: not a number"):
        read_tum(p)
    p.write_text("0.0 0 0 0 0 0 0 0\n")
    with pytest.raises(ValueError, match="zero quaternion"):
        read_tum(p)
    with pytest.raises(FileNotFoundError):
        read_tum(tmp_path / "missing.txt")


def test_associate_one_to_one_nearest():
    a = np.array([0.0, 0.10, 0.11, 0.5])
    b = np.array([0.005, 0.104, 0.2, 0.9])
    ia, ib = associate(a, b, max_dt=0.02)
    # 0.10 and 0.11 both want 0.104; 0.10 is nearer (0.004 < 0.006) and wins; 0.5 has no partner
    assert ia.tolist() == [0, 1] and ib.tolist() == [0, 1]
    ia, ib = associate(a, b[::-1], max_dt=0.02)
    assert ia.tolist() == [0, 1] and ib.tolist() == [3, 2]
    assert len(associate(a, np.array([]))[0]) == 0


def test_umeyama_recovers_sim3(rng):
    src = rng.normal(size=(30, 3))
    R = so3_exp(np.array([0.3, -0.5, 0.8]))
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R2, t = umeyama(src, dst, with_scale=True)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(R2, R, atol=1e-10)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-10)
    s, _, _ = umeyama(src, dst / 2.5, with_scale=False)
    assert s == 1.0
    with pytest.raises(ValueError):
        umeyama(src[:2], dst[:2])


def test_ate_known_answer(rng):
    t, T = _random_traj(rng, 40)
    S = make_pose(so3_exp(np.array([0.1, 0.2, -0.3])), np.array([3.0, 1.0, -1.0]), s=0.4)
    est = np.stack([S @ X for X in T])
    r = ate(t, est, t, T, align="sim3")
    assert r.ate_rmse_m < 1e-9 and r.n_matched == 40 and r.scale == pytest.approx(1 / 0.4)
    # a constant offset of 0.1 m along x on every GT position, no alignment: every error is 0.1
    shifted = T.copy()
    shifted[:, 0, 3] += 0.1
    r = ate(t, shifted, t, T, align="none")
    assert r.ate_rmse_m == pytest.approx(0.1) and r.ate_max_m == pytest.approx(0.1)
    assert set(r.to_dict()) >= {"ate_rmse_m", "ate_mean_m", "ate_max_m", "n_matched", "scale"}
    with pytest.raises(ValueError, match="match a GT timestamp"):
        ate(t + 100, est, t, T)


def test_rpe_known_answer(rng):
    t, T = _random_traj(rng, 30)
    r = rpe(t, T, t, T, delta=1)
    assert r.rpe_trans_rmse_m < 1e-12 and r.rpe_rot_rmse_deg < 1e-5 and r.n_pairs == 29
    # every relative motion gets an extra 1 cm along its own x axis -> translational RPE exactly 0.01
    E = [T[0]]
    for i in range(1, len(T)):
        E.append(E[-1] @ np.linalg.inv(T[i - 1]) @ T[i] @ make_pose(np.eye(3), [0.01, 0, 0]))
    r = rpe(t, np.stack(E), t, T, delta=1, align="none")
    assert r.rpe_trans_rmse_m == pytest.approx(0.01, abs=1e-9) and r.rpe_rot_rmse_deg < 1e-5


def _perturbed_estimate(tum_rpy_path, tmp_path, rng):
    from omgs_engine.datasets.io import read_list

    rgb_t, _ = read_list(tum_rpy_path / "rgb.txt")
    gt_t, gt_T = read_tum(tum_rpy_path / "groundtruth.txt")
    j = np.abs(gt_t[None, :] - rgb_t[:, None]).argmin(axis=1)
    S = make_pose(so3_exp(np.array([0.4, -1.1, 0.7])), np.array([-2.0, 5.0, 1.5]), s=0.37)
    est = []
    for k in j:
        noisy = gt_T[k] @ se3_exp(np.r_[rng.normal(0, 0.003, 3), rng.normal(0, 0.005, 3)])
        est.append(S @ noisy)
    write_tum(tmp_path / "est.txt", rgb_t, np.stack(est))
    return tmp_path / "est.txt"


def _evo_ate(gt_path, est_path, correct_scale=True):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(gt_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.02)
    est.align(ref, correct_scale=correct_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_all_statistics(), ref.num_poses


@pytest.mark.parametrize("align", ["sim3", "se3"])
def test_omgs_eval_matches_evo(tum_rpy_path, tmp_path, rng, capsys, align):
    pytest.importorskip("evo")
    from omgs_engine.cli import main

    est = _perturbed_estimate(tum_rpy_path, tmp_path, rng)
    gt = tum_rpy_path / "groundtruth.txt"
    stats, n = _evo_ate(gt, est, correct_scale=align == "sim3")
    assert main(["eval", "--gt", str(gt), "--est", str(est), "--align", align, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_matched"] == n == 200
    assert abs(report["ate_rmse_m"] - stats["rmse"]) < 1e-6
    assert abs(report["ate_mean_m"] - stats["mean"]) < 1e-6
    assert abs(report["ate_max_m"] - stats["max"]) < 1e-6
    if align == "sim3":
        assert report["scale"] == pytest.approx(1 / 0.37, rel=0.1)
        assert report["ate_rmse_m"] < 0.01


def test_omgs_eval_dataset_spec_and_outputs(tum_rpy_path, tmp_path, rng, capsys):
    from omgs_engine.cli import main

    est = _perturbed_estimate(tum_rpy_path, tmp_path, rng)
    out = tmp_path / "report"
    assert main(["eval", "--gt", f"tum:{tum_rpy_path}", "--est", str(est), "--json", "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_matched"] == 200
    saved = json.loads((out / "report.json").read_text())
    assert saved["ate_rmse_m"] == pytest.approx(report["ate_rmse_m"])
    png = (out / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    # a missing estimate is a clear user error (exit code 2), not a traceback
    assert main(["eval", "--gt", f"tum:{tum_rpy_path}", "--est", str(tmp_path / "nope.txt")]) == 2


def test_omgs_eval_renders_and_labels_on_a_synthetic_scene(tmp_path, capsys, monkeypatch):
    import cv2

    from omgs_engine.cli import main
    from omgs_engine.datasets.synthetic import render_sequence
    from omgs_engine.datasets.synthetic import write_tum as write_scene

    seq = render_sequence(0, frames=4, width=64, height=48, n_objects=3)
    write_scene(seq, tmp_path / "scene")
    t, T = seq.gt_trajectory()
    write_tum(tmp_path / "est.txt", t, T)
    (tmp_path / "renders").mkdir()
    (tmp_path / "labels").mkdir()
    rng = np.random.default_rng(1)
    for f, name in zip(seq, seq.frame_names()):
        noisy = np.clip(f.image.astype(float) + rng.normal(0, 8, f.image.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(tmp_path / "renders" / name), noisy[:, :, ::-1])
        pred = f.labels.copy()
        pred[:, :8] = 0  # a strip predicted as floor
        cv2.imwrite(str(tmp_path / "labels" / name), pred.astype(np.uint16))
    monkeypatch.setenv("OMGS_WEIGHTS_DIR", str(tmp_path / "no-weights"))
    assert main(["eval", "--gt", f"tum:{tmp_path / 'scene'}", "--est", str(tmp_path / "est.txt"), "--renders",
                 str(tmp_path / "renders"), "--labels", str(tmp_path / "labels"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["ate_rmse_m"] < 1e-6 and r["n_matched"] == 4
    assert r["images"]["n_images"] == 4 and 25 < r["images"]["psnr"] < 40 and 0 < r["images"]["ssim"] < 1
    assert r["images"]["lpips"] is None and "not found" in r["images"]["lpips_unavailable"]
    seg = r["segmentation"]
    assert seg["n_label_maps"] == 4 and 0.5 < seg["pixel_accuracy"] < 1.0 and seg["miou"] < 1.0
