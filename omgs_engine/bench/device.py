"""``omgs bench device``: device pose priors, provisional poses and focal-length estimation, measured.

A sequence with ground truth is tracked twice by the classical frontend and the session's pose answerer
(:class:`~omgs_engine.system.device.PoseAnswerer`, the code that answers every frame in ``SlamSystem.push``; mapping
is not run, it does not change the poses):

- **prior on**: each frame carries its ground-truth pose corrupted as a phone's tracker might be (:func:`corrupt`):
  white noise (``noise_m`` RMS position, ``noise_deg`` RMS angle), a slow drift growing to ``drift`` of the path
  length along a random direction, and one jump of ``jump_m`` (the device's world moves, and stays moved) at a
  seeded frame in the middle third;
- **prior off**: the same frames without device poses (the frontend alone; initialising frames get provisional
  rotation-only poses).

Figures: the first frame answered with a pose, the alignment's scale against the true one (the Sim(3) scale between
the frontend's trajectory and the ground truth), the metric ATE of the session's trajectory (SE(3) alignment, no
scale) against the frontend's ATE under Sim(3), the ATE of the per-frame answers, and the rotation error of the
provisional poses (relative to the first frame, against the ground truth's). Prints figures and asserts nothing.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from ..frame import DevicePose
from ..lie import so3_exp, so3_log


def corrupt(gt: np.ndarray, seed: int = 0, noise_m: float = 0.01, noise_deg: float = 0.5, drift: float = 0.01,
            jump_m: float = 0.05) -> tuple[np.ndarray, dict[str, Any]]:
    """Ground-truth poses [n, 4, 4] -> device-like poses [n, 4, 4] and what was done to them (seeded)."""
    rng = np.random.default_rng(seed)
    n = len(gt)
    out = np.array(gt, np.float64)
    steps = np.r_[0.0, np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)]
    path = np.cumsum(steps)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    jump_at = int(rng.integers(n // 3, max(n // 3 + 1, 2 * n // 3)))
    jd = rng.normal(size=3)
    jd /= np.linalg.norm(jd)
    for i in range(n):
        R_noise = so3_exp(np.radians(noise_deg) / np.sqrt(3.0) * rng.normal(size=3))
        out[i, :3, :3] = out[i, :3, :3] @ R_noise
        out[i, :3, 3] += noise_m / np.sqrt(3.0) * rng.normal(size=3) + drift * path[i] * d
        if i >= jump_at:
            out[i, :3, 3] += jump_m * jd
    return out, {"seed": seed, "noise_m_rms": noise_m, "noise_deg_rms": noise_deg, "drift_of_path": drift,
                 "path_m": float(path[-1]), "jump_m": jump_m, "jump_frame": jump_at}


def run_answers(frames, cfg, device: np.ndarray | None) -> dict[str, Any]:
    """Track ``frames`` (with ``device`` poses [n, 4, 4] or none) -> answers, trajectory, status, seconds."""
    from ..system.device import PoseAnswerer
    from ..tracking import make_frontend

    frontend = make_frontend(cfg, frames[0].intrinsics)
    answerer = PoseAnswerer(cfg.system.device_prior, provisional=cfg.system.provisional_poses)
    answers = []
    t0 = time.perf_counter()
    for n, fr in enumerate(frames):
        f = replace(fr, device=None if device is None else DevicePose(device[n]))
        f, verdict = answerer.screen(f)
        r = frontend.track(f)
        est = {i: T for i, _, T in frontend.trajectory()} \
            if answerer.device_world and r.moved_keyframes and r.new_keyframe is None else None
        answers.append(answerer.answer(f, r, verdict, est))
    seconds = time.perf_counter() - t0
    flush = getattr(frontend, "flush", None)
    if flush is not None:
        flush()
    raw = frontend.trajectory()
    traj = answerer.world_trajectory(raw)
    close = getattr(frontend, "close", None)
    if close is not None:
        close()
    return {"answers": answers, "trajectory": traj, "frontend_trajectory": raw, "status": answerer.status(),
            "seconds": seconds}


def _ate(traj, gt_of: dict[int, np.ndarray], align: str):
    from ..eval.trajectory import ate

    idx = [i for i, _, _ in traj if i in gt_of]
    if len(idx) < 3:
        return None
    est = np.stack([T for i, _, T in traj if i in gt_of])
    gt = np.stack([gt_of[i] for i in idx])
    t = np.array(idx, np.float64)
    return ate(t, est, t, gt, align=align, max_dt=0.5)


def _rotation_errors(answers, gt_of: dict[int, np.ndarray], first: int) -> list[float]:
    R0 = gt_of[first][:3, :3]
    errs = []
    for a in answers:
        if a.info.get("provisional") and a.T_wc is not None and a.index in gt_of:
            R_gt = R0.T @ gt_of[a.index][:3, :3]
            errs.append(float(np.degrees(np.linalg.norm(so3_log(R_gt.T @ a.T_wc[:3, :3])))))
    return errs


def _scale_error(traj, device: np.ndarray, frames, status, cfg) -> dict[str, Any] | None:
    from ..tracking.prior import robust_sim3

    pos = {f.index: n for n, f in enumerate(frames)}
    idx = [i for i, _, _ in traj if i in pos][-cfg.system.device_prior.window:]
    if len(idx) < 3:
        return None
    est = np.stack([T for i, _, T in traj if i in idx])
    gt = np.stack([frames[pos[i]].gt_T_wc for i in idx])
    dev = np.stack([device[pos[i]] for i in idx])
    jump = np.zeros(3)
    offset = np.asarray(status["alignment"]["offset_m"])
    first_jump = min((j["frame"] for j in status["alignment"]["jumps"]), default=None)
    dev[:, :3, 3] -= np.array([offset if first_jump is not None and i >= first_jump else jump for i in idx])
    s_gt = robust_sim3(est, gt).s
    s_dev = robust_sim3(est, dev).s
    return {"scale_device": s_dev, "scale_ground_truth": s_gt, "rel_error": abs(s_dev / s_gt - 1.0),
            "online_scale": status["alignment"].get("scale"), "frames": len(idx)}


def device_benchmark(frames, cfg, seed: int = 0, **corruption) -> dict[str, Any]:
    """Both runs on ``frames`` (which need ground truth) -> the figures (JSON-able)."""
    gt = np.stack([f.gt_T_wc for f in frames])
    gt_of = {f.index: f.gt_T_wc for f in frames}
    device, meta = corrupt(gt, seed, **corruption)
    on = run_answers(frames, cfg, device)
    off = run_answers(frames, cfg, None)
    out: dict[str, Any] = {"frames": len(frames), "corruption": meta}
    for name, run in (("prior_on", on), ("prior_off", off)):
        ans = run["answers"]
        posed = [a.index for a in ans if a.T_wc is not None]
        tracked = [a.index for a in ans if a.T_wc is not None and not a.info.get("provisional")]
        r: dict[str, Any] = {
            "first_posed_frame": posed[0] if posed else None,
            "first_non_provisional_frame": tracked[0] if tracked else None,
            "frames_with_pose": len(posed),
            "pose_sources": {s: sum(a.info.get("pose_source") == s for a in ans)
                             for s in ("tracked", "device", "rotation_only", "motion_model")},
            "status_counts": {s: sum(a.status.value == s for a in ans)
                              for s in ("initializing", "tracking", "lost", "relocalized")},
            "tracking_seconds": run["seconds"], "session_status": run["status"],
        }
        fe = _ate(run["frontend_trajectory"], gt_of, "sim3")
        r["frontend_ate_sim3_m"] = None if fe is None else fe.ate_rmse_m
        r["frontend_true_scale"] = None if fe is None else fe.scale  # est -> GT
        # the same on each half of the frontend's trajectory: how far one scale describes it at all (a monocular
        # frontend's scale drifts; a scale error under that spread is not measurable on this clip)
        ft = run["frontend_trajectory"]
        halves = [_ate(h, gt_of, "sim3") for h in (ft[: len(ft) // 2], ft[len(ft) // 2:])]
        r["frontend_true_scale_halves"] = [None if h is None else h.scale for h in halves]
        if name == "prior_on":
            st = run["status"]["alignment"]
            r["alignment_scale"] = st.get("scale")
            r["alignment_scale_std"] = st.get("scale_std")
            r["alignment_residual_m"] = st.get("residual_m")
            # the scale error of the prior: the alignment's scale on the device poses against the same robust fit on
            # the ground truth, same frames, same frontend poses (what the device's noise, drift and jump cost)
            r["scale_error"] = _scale_error(run["frontend_trajectory"], device, frames, run["status"], cfg)
            se3 = _ate(run["trajectory"], gt_of, "se3")
            sim = _ate(run["trajectory"], gt_of, "sim3")
            r["metric_ate_se3_m"] = None if se3 is None else se3.ate_rmse_m
            r["trajectory_sim3_scale_vs_gt"] = None if sim is None else sim.scale
            ans_traj = [(a.index, a.timestamp, a.T_wc) for a in ans if a.T_wc is not None]
            a3 = _ate(ans_traj, gt_of, "se3")
            r["answers_ate_se3_m"] = None if a3 is None else a3.ate_rmse_m
            dev_traj = [(f.index, f.timestamp, device[n]) for n, f in enumerate(frames)]
            d3 = _ate(dev_traj, gt_of, "se3")
            r["device_poses_ate_se3_m"] = None if d3 is None else d3.ate_rmse_m
        else:
            errs = _rotation_errors(ans, gt_of, frames[0].index)
            r["provisional_frames"] = len(errs)
            r["provisional_rotation_error_deg"] = {
                "median": float(np.median(errs)) if errs else None, "max": float(np.max(errs)) if errs else None,
                "mean": float(np.mean(errs)) if errs else None}
        out[name] = r
    on_r, off_r = out["prior_on"], out["prior_off"]
    if on_r.get("metric_ate_se3_m") is not None and off_r.get("frontend_ate_sim3_m") is not None:
        out["metric_ate_over_frontend_sim3_ate"] = on_r["metric_ate_se3_m"] / off_r["frontend_ate_sim3_m"]
    return out


__all__ = ["corrupt", "device_benchmark", "run_answers"]


def focal_benchmark(frames, cfg, max_frames: int = 80) -> dict[str, Any]:
    """The focal length estimated from the first ``max_frames`` frames with the intrinsics withheld, against the
    calibrated one, and the ATE (Sim(3)) of the frontend run with the estimate against the calibrated run; and the
    run whose bundle adjustments refine the estimate (``refined``: the focal length after the final adjustment)."""
    from ..eval.trajectory import ate
    from ..tracking import make_frontend
    from ..tracking.focal import estimate_focal
    from .track import run_tracking

    K = frames[0].intrinsics
    t0 = time.perf_counter()
    est = estimate_focal([f.image for f in frames[:max_frames]])
    out: dict[str, Any] = {"calibrated_fx": K.fx, "calibrated_fy": K.fy, "frames_used": min(len(frames), max_frames),
                           "seconds": time.perf_counter() - t0}
    if est is None:
        out["estimate"] = None
        return out
    out["estimate"] = est.to_dict()
    out["rel_error_fx"] = est.f / K.fx - 1.0
    gt_t = np.array([f.timestamp for f in frames])
    gt_T = np.stack([f.gt_T_wc for f in frames])
    K_est = replace(K, fx=est.f, fy=est.f, cx=(K.width - 1) / 2.0, cy=(K.height - 1) / 2.0)
    sigma = max(est.std, cfg.system.focal_prior_rel_std * est.f)  # what SlamSystem gives the frontend
    for name, k, refine in (("calibrated", K, False), ("estimated", K_est, False), ("refined", K_est, True)):
        fe = make_frontend(cfg, k)
        if refine:
            if not hasattr(fe, "refine_focal"):
                continue
            fe.refine_focal(est.f, sigma, cfg.system.focal_principal_sigma_px)
        run = run_tracking([replace(f, intrinsics=k) for f in frames], fe)
        if refine:
            out["refined"] = fe.focal_refined
            out["rel_error_fx_refined"] = None if fe.focal_refined is None else fe.focal_refined["f"] / K.fx - 1.0
        traj = fe.trajectory()
        close = getattr(fe, "close", None)
        if close is not None:
            close()
        r = ate(np.array([t for _, t, _ in traj]), np.stack([T for _, _, T in traj]), gt_t, gt_T, align="sim3") \
            if len(traj) >= 3 else None
        out[f"ate_sim3_m_{name}"] = None if r is None else r.ate_rmse_m
        out[f"frames_with_pose_{name}"] = len(traj)
        out[f"status_{name}"] = run["status"]
    if out.get("ate_sim3_m_calibrated") and out.get("ate_sim3_m_estimated") is not None:
        out["ate_ratio_estimated_over_calibrated"] = out["ate_sim3_m_estimated"] / out["ate_sim3_m_calibrated"]
    if out.get("ate_sim3_m_calibrated") and out.get("ate_sim3_m_refined") is not None:
        out["ate_ratio_refined_over_calibrated"] = out["ate_sim3_m_refined"] / out["ate_sim3_m_calibrated"]
    return out


__all__ += ["focal_benchmark"]


def synthetic_turn_focal(seed: int = 3, frames: int = 30, width: int = 160, height: int = 120) -> dict[str, Any]:
    """The focal estimate on the synthetic scene (exact intrinsics) seen by a camera turning on the spot, as a
    phone user looking around a room does: pan ~0.6 rad/s with a little tilt and roll."""
    from ..datasets.synthetic import camera_path, make_scene, render_view, synthetic_intrinsics
    from ..tracking.focal import estimate_focal

    scene = make_scene(seed, 6)
    K = synthetic_intrinsics(width, height)
    T0 = camera_path(seed, 1, scene)[0]
    images = []
    for i in range(frames):
        a = i / 30.0
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ so3_exp(np.array([0.15 * np.sin(2 * a), 0.6 * a, 0.05 * np.sin(3 * a)]))
        images.append(render_view(scene, T, K).image)
    t0 = time.perf_counter()
    est = estimate_focal(images)
    return {"scene_seed": seed, "frames": frames, "size": f"{width}x{height}", "true_fx": K.fx,
            "estimate": None if est is None else est.to_dict(),
            "rel_error_fx": None if est is None else est.f / K.fx - 1.0, "seconds": time.perf_counter() - t0}


__all__ += ["synthetic_turn_focal"]


def alignment_seeds(frames, cfg, seeds: int, **corruption) -> dict[str, Any]:
    """The online alignment (:class:`~omgs_engine.tracking.prior.DeviceAlignment`, the session's settings) alone, over
    ``seeds`` corruption seeds: the ground truth mapped by a known similarity stands for a perfect frontend, so what
    is left is the estimator's own error against the device's noise, drift and jump. Per seed: the jump frames found
    (against the true one), the error of the offset subtracted, the relative scale error; and a summary."""
    from ..tracking.prior import DeviceAlignment

    gt = np.stack([f.gt_T_wc for f in frames])
    s_true, R0, t0 = 2.0, so3_exp(np.array([0.3, -0.2, 0.5])), np.array([0.1, 0.2, -0.3])
    est = np.array(gt)  # est = A^-1 gt with A = (s_true, R0, t0): the frontend's world at half the metric scale
    est[:, :3, :3] = np.einsum("ji,njk->nik", R0, gt[:, :3, :3])
    est[:, :3, 3] = (gt[:, :3, 3] - t0) @ R0 / s_true
    rows = []
    for seed in range(seeds):
        dev, meta = corrupt(gt, seed, **corruption)
        al = DeviceAlignment.from_config(cfg.system.device_prior)
        for n in range(len(gt)):
            al.add_pair(n, est[n], dev[n], 1.0)
        k = meta["jump_frame"]
        # the jump as the device poses carry it (mean over the frames after it minus before, noise and drift in)
        true = (dev[k:, :3, 3] - gt[k:, :3, 3]).mean(0) - (dev[:k, :3, 3] - gt[:k, :3, 3]).mean(0)
        found = [j["frame"] for j in al.jumps]
        rows.append({"seed": seed, "jump_frame": k, "jumps_found": found, "jump_exact": found == [k],
                     "offset_error_m": float(np.linalg.norm(al.offset - true)) if found else None,
                     "scale_rel_error": abs(al.fit_result.s / s_true - 1.0),
                     "scale_rel_std": al.fit_result.scale_std / al.fit_result.s})
    err = np.array([r["scale_rel_error"] for r in rows])
    return {"frames": len(frames), "corruption": {**corruption, "seeds": seeds}, "per_seed": rows,
            "summary": {"jumps_exact": int(sum(r["jump_exact"] for r in rows)),
                        "jumps_missed": int(sum(not r["jumps_found"] for r in rows)),
                        "scale_rel_error_median": float(np.median(err)),
                        "scale_rel_error_rms": float(np.sqrt(np.mean(err ** 2))),
                        "scale_rel_error_max": float(err.max()),
                        "seeds_under_2_percent": int((err < 0.02).sum())}}


__all__ += ["alignment_seeds"]
