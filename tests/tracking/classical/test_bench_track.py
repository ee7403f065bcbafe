"""`omgs bench track` end to end on a short synthetic sequence: the printed object and the written trajectory."""

from __future__ import annotations

import json

import numpy as np

from omgs_engine.cli import main
from omgs_engine.io.tum import read_tum


def test_bench_track_prints_the_issue_fields_and_writes_every_posed_frame(tmp_path, capsys):
    out = tmp_path / "track"
    assert main(["bench", "track", "--data", "synthetic:1?frames=40", "--size", "160x120", "--out", str(out),
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("frames", "frames_with_pose", "init_frames", "fps", "ate_rmse_m"):
        assert key in res
    assert res["size"] == "160x120" and res["frames"] == 40
    assert res["frames_with_pose"] == 40 and 1 <= res["init_frames"] < 40 and res["fps"] > 0
    assert res["ate_percent_of_path"] < 1.0  # the synthetic target
    ts, Ts = read_tum(out / "trajectory.txt")
    assert len(ts) == res["frames_with_pose"] and np.all(np.diff(ts) > 0)
    assert "pointmap_dense_median_rel_error_per_kf" in res  # the synthetic frames carry depth


def test_bench_track_defaults_to_the_data_resolution(tmp_path, capsys):
    assert main(["bench", "track", "--data", "synthetic:2?frames=12&size=96x72", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["size"] == "96x72"


def test_bench_track_brings_large_frames_to_640_px(tmp_path, capsys):
    assert main(["bench", "track", "--data", "synthetic:0?frames=3&size=800x600", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["size"] == "640x480"
