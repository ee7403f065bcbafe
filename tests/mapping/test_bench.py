import json
import subprocess
import sys

import pytest
import torch

from omgs_engine.bench.render import random_scene, run_one
from omgs_engine.cli import main


def test_random_scene_is_in_front_of_the_camera():
    means, quats, scales, op, col, feat, vm, K = random_scene(500, 64, 48, 16)
    assert means.shape == (500, 3) and feat.shape == (500, 16)
    assert float(means[:, 2].min()) >= 2.0 and bool(((op >= 0.2) & (op <= 0.9)).all())
    u = means[:, 0] / means[:, 2] * K[0, 0] + K[0, 2]
    assert float(u.min()) >= 0 and float(u.max()) <= 64


def test_run_one_reports_the_configuration_it_timed():
    row = run_one(300, 32, 24, 4, 1, "torch", threads=1)
    assert {k: row[k] for k in ("gaussians", "width", "height", "feature_dim", "backend", "device", "threads",
                                "repeats")} == {"gaussians": 300, "width": 32, "height": 24, "feature_dim": 4,
                                                "backend": "torch", "device": "cpu", "threads": 1, "repeats": 1}
    # every Gaussian of the random scene has its centre inside the image, so the timed render drew all of them
    assert row["visible"] == 300
    # one timed repeat: the total is that repeat's forward + backward (each rounded to 0.01 ms)
    assert row["total_ms"] == pytest.approx(row["forward_ms"] + row["backward_ms"], abs=0.02)
    for k in ("forward_ms", "backward_ms", "forward_cpu_ms", "backward_cpu_ms"):
        assert 0 < row[k] < 60_000, (k, row[k])
    assert row["peak_rss_mb"] > 50  # the process's peak (torch alone is well above this), in MB not kB


def test_cli_prints_json_lines():
    out = subprocess.run([sys.executable, "-m", "omgs_engine.cli", "bench", "render", "--gaussians", "100",
                          "--size", "32x24", "--repeats", "1", "--feature-dim", "2", "--json"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = [json.loads(line) for line in out.stdout.strip().splitlines()]
    assert len(rows) == 1 and rows[0]["gaussians"] == 100 and rows[0]["width"] == 32


def test_gsplat_backend_without_cuda_is_one_clear_error(capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the gsplat benchmark can run")
    assert main(["bench", "render", "--gaussians", "100", "--size", "32x24", "--backend", "gsplat"]) == 2
    err = capsys.readouterr().err
    assert "--backend gsplat needs CUDA" in err and "Traceback" not in err


def test_omgs_bench_mapping_runs_the_mapping_bench(tmp_path, capsys):
    """``omgs bench mapping`` is the mapping bench's own command line, listed in ``omgs bench --help``."""
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--help"])
    assert exc.value.code == 0 and "mapping" in capsys.readouterr().out
    out = tmp_path / "m.json"
    assert main(["bench", "mapping", "--data", "synthetic:0", "--size", "32x24", "--frames", "6",
                 "--keyframe-every", "3", "--set", "iterations_per_keyframe=2", "--set", "final_iterations=2",
                 "--json-out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["command"].startswith("omgs bench mapping --data synthetic:0")
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == result
