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


def test_run_one_reports_the_required_fields():
    row = run_one(300, 32, 24, 4, 1, "torch", threads=1)
    for k in ("gaussians", "width", "height", "forward_ms", "backward_ms", "peak_rss_mb", "forward_cpu_ms"):
        assert k in row
    assert row["gaussians"] == 300 and row["forward_ms"] > 0 and row["peak_rss_mb"] > 0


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
