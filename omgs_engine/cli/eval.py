"""``omgs eval``: ATE / RPE of an estimate against ground truth, plus image and segmentation metrics (see
:mod:`omgs_engine.eval.report`); a JSON report and a trajectory plot."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..choices import Align, names


def add_parser(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a trajectory (and renders / labels) against ground truth")
    p.add_argument("--gt", required=True, help="ground-truth trajectory (TUM format) or a dataset spec such as tum:PATH")
    p.add_argument("--est", required=True, help="estimated trajectory (TUM format)")
    p.add_argument("--align", choices=names(Align), default="sim3")
    p.add_argument("--max-dt", type=float, default=0.02, help="timestamp association tolerance, seconds")
    p.add_argument("--renders", default=None, help="folder of rendered PNGs named like the GT rgb files")
    p.add_argument("--labels", default=None, help="folder of predicted label PNGs (for mIoU)")
    p.add_argument("--out", default=None, help="folder for report.json and trajectory.png")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(_handler=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
    from ..eval.report import default_weights_dir, image_metrics, json_safe, label_metrics, load_gt, plot_trajectory
    from ..eval.trajectory import ate, read_tum, rpe

    gt_t, gt_T, ds = load_gt(args.gt)
    est_t, est_T = read_tum(args.est)
    res = ate(est_t, est_T, gt_t, gt_T, align=args.align, max_dt=args.max_dt)
    report: dict = {**res.to_dict(), "gt": str(args.gt), "est": str(args.est), "n_estimated": len(est_t),
                    "n_gt": len(gt_t)}
    if res.n_matched > 1:
        report["rpe"] = rpe(est_t, est_T, gt_t, gt_T, delta=1, align=args.align, max_dt=args.max_dt).to_dict()
    if args.renders or args.labels:
        if ds is None:
            raise ValueError("--renders / --labels need --gt to be a dataset spec (e.g. tum:PATH), not a file")
        if args.renders:
            report["images"] = image_metrics(ds, Path(args.renders), default_weights_dir())
        if args.labels:
            report["segmentation"] = label_metrics(ds, Path(args.labels))
    report = json_safe(report)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        plot_trajectory(res, out / "trajectory.png")
    if args.json:
        sys.stdout.write(json.dumps(report) + "\n")
    else:
        print(f"ATE RMSE {res.ate_rmse_m:.6f} m (mean {res.ate_mean_m:.6f}, median {res.ate_median_m:.6f}, "
              f"max {res.ate_max_m:.6f}) over {res.n_matched} poses, align {res.align}, scale {res.scale:.6f}")
        if "rpe" in report:
            r = report["rpe"]
            print(f"RPE (1 frame) {r['rpe_trans_rmse_m']:.6f} m, {r['rpe_rot_rmse_deg']:.4f} deg")
        for key in ("images", "segmentation"):
            if key in report:
                print(f"{key}: " + json.dumps({k: v for k, v in report[key].items() if k != "per_class_iou"}))
        if args.out:
            print(f"wrote {Path(args.out) / 'report.json'} and {Path(args.out) / 'trajectory.png'}")
    return 0
